"""The fleet's shared tour as a file: planned once off the vehicle, flown by every runtime.

A fleet runtime plans the tour of its mission at its start (`planning.fleet.mission_tour`: a few
seconds with numba, minutes as plain Python). `lbdsil plan` computes it once and writes it here;
`lbdsil runtime --plan FILE` loads it instead, checks that it was planned for this mission and
flies it: the same tour, bit for bit (floats are written as Python's shortest round-trip repr).

The file is JSON:

    format 2, kind "fleet_tour"
    scenario, scenario_digest   the mission's scenario (as `Scenario.to_dict()`) and its digest
    targets                     the policy's target settings (`TargetConfig`: the kind of tour)
    sensor_pos_m, start_pos_m   the layout and start positions the tour was planned on
    policy                      the artifact it was planned with (for people; not checked)
    tour                        the `FleetTour`: source, length_m, tour_pos (S,), goal_m (S, 2),
                                entries (U,), via_m (S entries, each null or a list of [x, y]
                                points) and via_from (S,), or null for both; entry_via_m (U entries,
                                each null or a list of [x, y] points) or null

A plan is refused (ValueError naming the file and what differs) unless its scenario digest and
target settings are the mission's and the policy's and its layout is the one this version
derives from the scenario.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from world_model import Scenario, WorldModel
from world_model.interface import dict_diff, scenario_digest

from .fleet import FleetTour
from .targets import TargetConfig

PLAN_FORMAT = 2
"""2: via paths of several points and entry routes (plans of format 1 fly differently: re-plan)."""
PLAN_KIND = "fleet_tour"
LAYOUT_TOLERANCE_M = 1e-6
"""The plan's layout may differ from the mission's by this much (another machine's libm)."""


MAX_PATH_POINTS = 64
"""Points of one via path or entry route a plan may hold."""


def _paths_to_list(paths: np.ndarray | None) -> list | None:
    """(N, K, 2) NaN-padded paths -> N entries, each null or a list of [x, y]."""
    if paths is None:
        return None
    out: list = []
    for row in np.asarray(paths, dtype=np.float64).reshape(len(paths), -1, 2):
        pts = [[float(x), float(y)] for x, y in row if not (math.isnan(x) or math.isnan(y))]
        out.append(pts or None)
    return out


def _paths_from_list(value: Any, n: int, key: str, what: str) -> np.ndarray:
    """The inverse of `_paths_to_list` ((N, max(k, 1), 2)); a bare [x, y] is a one-point path."""
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{what}: tour.{key} must list {n} entries, each null or a list of [x, y] points")
    rows = []
    for p in value:
        if p is not None and len(p) == 2 and all(isinstance(c, (int, float)) for c in p):
            p = [p]
        if p is not None and (not isinstance(p, list) or not 1 <= len(p) <= MAX_PATH_POINTS
                              or any(not (isinstance(q, list) and len(q) == 2) for q in p)):
            raise ValueError(f"{what}: tour.{key} entries must be null or 1..{MAX_PATH_POINTS} [x, y] points")
        try:
            rows.append(np.zeros((0, 2)) if p is None else np.array(p, dtype=np.float64))
        except (TypeError, ValueError):
            raise ValueError(f"{what}: tour.{key} is not numeric") from None
    out = np.full((n, max([len(r) for r in rows] + [1]), 2), np.nan)
    for i, r in enumerate(rows):
        if not np.isfinite(r).all():
            raise ValueError(f"{what}: tour.{key} holds a value that is not finite")
        out[i, :len(r)] = r
    return out


def tour_to_dict(tour: FleetTour) -> dict[str, Any]:
    return {"source": tour.source, "length_m": float(tour.length_m),
            "tour_pos": [float(v) for v in tour.tour_pos],
            "goal_m": [[float(x), float(y)] for x, y in tour.goal_m],
            "entries": [int(e) for e in tour.entries],
            "via_m": _paths_to_list(tour.via_m),
            "via_from": None if tour.via_from is None else [int(v) for v in tour.via_from],
            "entry_via_m": _paths_to_list(tour.entry_via_m)}


def tour_from_dict(d: dict, n_sensor: int, n_uav: int, what: str = "plan") -> FleetTour:
    """A `FleetTour` of S = n_sensor sensors and U = n_uav UAVs; ValueError naming the bad field."""
    if not isinstance(d, dict):
        raise ValueError(f"{what}: tour must be an object")

    def array(key: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        try:
            a = np.asarray(d[key], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{what}: tour.{key} is missing or not numeric") from None
        if a.shape != shape:
            raise ValueError(f"{what}: tour.{key} has shape {a.shape}, the mission needs {shape} "
                             f"({n_sensor} sensors, {n_uav} UAVs)")
        if not np.isfinite(a).all():
            raise ValueError(f"{what}: tour.{key} holds a value that is not finite")
        if dtype is np.int64 and not np.array_equal(a, np.round(a)):
            raise ValueError(f"{what}: tour.{key} must hold integers (sensor indices)")
        return a.astype(dtype)

    S, U = n_sensor, n_uav
    tour_pos = array("tour_pos", (S,), np.float64)
    goal = array("goal_m", (S, 2), np.float64)
    entries = array("entries", (U,), np.int64)
    if np.any((entries < 0) | (entries >= S)):
        raise ValueError(f"{what}: tour.entries must be sensor indices in [0, {S})")
    length = d.get("length_m")
    if isinstance(length, bool) or not isinstance(length, (int, float)) or not math.isfinite(length) or length < 0:
        raise ValueError(f"{what}: tour.length_m = {length!r}: must be a finite length >= 0")
    via_m, via_from = d.get("via_m"), d.get("via_from")
    if (via_m is None) != (via_from is None):
        raise ValueError(f"{what}: tour.via_m and tour.via_from must both be given or both be null")
    if via_m is not None:
        via_m = _paths_from_list(via_m, S, "via_m", what)
        via_from = array("via_from", (S,), np.int64)
        if np.any((via_from < -1) | (via_from >= S)):
            raise ValueError(f"{what}: tour.via_from must be sensor indices in [-1, {S})")
    entry_via = d.get("entry_via_m")
    entry_via = None if entry_via is None else _paths_from_list(entry_via, U, "entry_via_m", what)
    return FleetTour(tour_pos, float(length), goal, entries, str(d.get("source", "")), via_m, via_from, entry_via)


def plan_document(scenario: Scenario, targets: TargetConfig, tour: FleetTour, policy: str = "") -> dict[str, Any]:
    """The plan file's content for `tour`, planned on `scenario` with `targets`."""
    model = WorldModel.from_scenario(scenario)
    return {"format": PLAN_FORMAT, "kind": PLAN_KIND, "policy": policy,
            "scenario_digest": scenario_digest(scenario), "scenario": json.loads(json.dumps(scenario.to_dict())),
            "targets": json.loads(json.dumps(dataclasses.asdict(targets))),
            "sensor_pos_m": np.asarray(model.sensor_layout(), dtype=np.float64).tolist(),
            "start_pos_m": np.asarray(model.start_pos_m, dtype=np.float64).tolist(),
            "tour": tour_to_dict(tour)}


def write_plan(path: str | Path, scenario: Scenario, targets: TargetConfig, tour: FleetTour,
               policy: str = "") -> dict[str, Any]:
    """Write the plan file (see the module doc); returns its content."""
    doc = plan_document(scenario, targets, tour, policy)
    # one top-level key per line, each value on one line (arrays of hundreds of numbers)
    lines = [f" {json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in doc.items()]
    Path(path).write_text("{\n" + ",\n".join(lines) + "\n}\n")
    return doc


def load_plan(path: str | Path, scenario: Scenario, targets: TargetConfig) -> FleetTour:
    """The tour in the plan file at `path`, if it was planned for this mission (`scenario`) and
    these target settings (the policy's); else ValueError naming the file and what differs."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"plan file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a plan file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("kind") != PLAN_KIND:
        raise ValueError(f"{path}: not a plan file (kind {doc.get('kind') if isinstance(doc, dict) else None!r}, "
                         f"expected {PLAN_KIND!r}; `lbdsil plan` writes one)")
    if doc.get("format") != PLAN_FORMAT:
        raise ValueError(f"{path}: plan format {doc.get('format')!r}, this version reads {PLAN_FORMAT}")
    for key in ("scenario", "scenario_digest", "targets", "sensor_pos_m", "start_pos_m", "tour"):
        if key not in doc:
            raise ValueError(f"{path}: plan file lacks {key!r}")
    saved = doc["scenario"]
    if not isinstance(saved, dict) or _digest(saved) != doc["scenario_digest"]:
        raise ValueError(f"{path}: the plan's scenario does not match its scenario_digest (modified?)")
    here = json.loads(json.dumps(scenario.to_dict()))
    if doc["scenario_digest"] != scenario_digest(scenario):
        diffs = dict_diff(saved, here, "scenario", ("plan", "mission"))
        raise ValueError(f"{path} was planned for another scenario (digest {doc['scenario_digest']}, the mission's "
                         f"{scenario_digest(scenario)}): " + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else ""))
    want = json.loads(json.dumps(dataclasses.asdict(targets)))
    diffs = dict_diff(doc["targets"], want, "targets", ("plan", "policy"))
    if diffs:
        raise ValueError(f"{path} was planned with other target settings than the policy's: " + "; ".join(diffs[:6]))
    model = WorldModel.from_scenario(scenario)
    for key, mine in (("sensor_pos_m", model.sensor_layout()), ("start_pos_m", model.start_pos_m)):
        try:
            theirs = np.asarray(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {key} is not numeric") from None
        if theirs.shape != np.shape(mine) or not np.all(np.abs(theirs - mine) <= LAYOUT_TOLERANCE_M):
            raise ValueError(f"{path}: {key} is not what this version derives from the scenario (planned by "
                             "another version of lbdsil? plan it again)")
    return tour_from_dict(doc["tour"], model.n_sensor, model.n_uav, what=str(path))



def _digest(scenario_dict: dict) -> str:
    """`world_model.interface.scenario_digest` of a scenario given as its dict."""
    return hashlib.sha256(json.dumps(scenario_dict, sort_keys=True).encode()).hexdigest()[:16]
