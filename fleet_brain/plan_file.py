"""The fleet's shared plan as a file: planned once off the vehicle, flown by every runtime.

A fleet runtime plans the tour of its mission at its start (`planning.tours.mission_tour`: a few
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

The cycle planner's plan (`heuristic:cycle`, `planning.cycle.plan_fleet`: seconds per runtime,
and 8 runtimes planning at once on 2 cores missed the world's start gate) is the same file with
kind "cycle_plan": `cycle_config` (the runtime's `CycleConfig`: its discs shrunk by the fix noise,
its guard budgeted for the wind) instead of `targets`, and `cycle` (the `FleetPlan`: cycle_m
(n, 2), entries_m (U, 2), entry_next (U,), virtual_arc_m (U,), period_s, predicted_peak_s,
length_m, margin_m, variant, simulated_peak_s, simulated_deaths) instead of `tour`.

A plan is refused (ValueError naming the file and what differs) unless its kind is the policy's,
its scenario digest and settings are the mission's and the policy's (the runtime's) and its
layout is the one this version derives from the scenario.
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

from .cycle_flight import CycleConfig, FleetPlan
from .driver import FleetTour
from .targets import TargetConfig

PLAN_FORMAT = 2
"""2: via paths of several points and entry routes (plans of format 1 fly differently: re-plan)."""
PLAN_KIND = "fleet_tour"
CYCLE_KIND = "cycle_plan"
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
        if p is not None and (
            not isinstance(p, list)
            or not 1 <= len(p) <= MAX_PATH_POINTS
            or any(not (isinstance(q, list) and len(q) == 2) for q in p)
        ):
            raise ValueError(f"{what}: tour.{key} entries must be null or 1..{MAX_PATH_POINTS} [x, y] points")
        try:
            rows.append(np.zeros((0, 2)) if p is None else np.array(p, dtype=np.float64))
        except (TypeError, ValueError):
            raise ValueError(f"{what}: tour.{key} is not numeric") from None
    out = np.full((n, max([len(r) for r in rows] + [1]), 2), np.nan)
    for i, r in enumerate(rows):
        if not np.isfinite(r).all():
            raise ValueError(f"{what}: tour.{key} holds a value that is not finite")
        out[i, : len(r)] = r
    return out


def tour_to_dict(tour: FleetTour) -> dict[str, Any]:
    return {
        "source": tour.source,
        "length_m": float(tour.length_m),
        "tour_pos": [float(v) for v in tour.tour_pos],
        "goal_m": [[float(x), float(y)] for x, y in tour.goal_m],
        "entries": [int(e) for e in tour.entries],
        "via_m": _paths_to_list(tour.via_m),
        "via_from": None if tour.via_from is None else [int(v) for v in tour.via_from],
        "entry_via_m": _paths_to_list(tour.entry_via_m),
    }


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
            raise ValueError(
                f"{what}: tour.{key} has shape {a.shape}, the mission needs {shape} ({n_sensor} sensors, {n_uav} UAVs)"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"{what}: tour.{key} holds a value that is not finite")
        if dtype is np.int64 and not (np.array_equal(a, np.round(a)) and np.all(np.abs(a) < 2**53)):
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


def _document(
    kind: str, scenario: Scenario, settings_key: str, settings: Any, body_key: str, body: dict, policy: str
) -> dict[str, Any]:
    model = WorldModel.from_scenario(scenario)
    return {
        "format": PLAN_FORMAT,
        "kind": kind,
        "policy": policy,
        "scenario_digest": scenario_digest(scenario),
        "scenario": json.loads(json.dumps(scenario.to_dict())),
        settings_key: json.loads(json.dumps(dataclasses.asdict(settings))),
        "sensor_pos_m": np.asarray(model.sensor_layout(), dtype=np.float64).tolist(),
        "start_pos_m": np.asarray(model.start_pos_m, dtype=np.float64).tolist(),
        body_key: body,
    }


def plan_document(scenario: Scenario, targets: TargetConfig, tour: FleetTour, policy: str = "") -> dict[str, Any]:
    """The plan file's content for `tour`, planned on `scenario` with `targets`."""
    return _document(PLAN_KIND, scenario, "targets", targets, "tour", tour_to_dict(tour), policy)


def _write(path: str | Path, doc: dict[str, Any]) -> dict[str, Any]:
    # one top-level key per line, each value on one line (arrays of hundreds of numbers)
    lines = [f" {json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in doc.items()]
    Path(path).write_text("{\n" + ",\n".join(lines) + "\n}\n")
    return doc


def write_plan(path: str | Path, scenario: Scenario, targets: TargetConfig, tour: FleetTour, policy: str = "") -> dict[str, Any]:
    """Write the plan file (see the module doc); returns its content."""
    return _write(path, plan_document(scenario, targets, tour, policy))


def _read(
    path: Path,
    scenario: Scenario,
    kind: str,
    settings_key: str,
    settings: Any,
    body_key: str,
    settings_owner: str,
    settings_label: str,
) -> dict:
    """The plan file's content, if it is of `kind`, was planned for this mission (`scenario`) with
    these `settings` and on this layout; else ValueError naming the file and what differs."""
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"plan file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a plan file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("kind") != kind:
        raise ValueError(
            f"{path}: not a plan file of this policy (kind {doc.get('kind') if isinstance(doc, dict) else None!r}, "
            f"expected {kind!r}; `lbdsil plan` writes one)"
        )
    if doc.get("format") != PLAN_FORMAT:
        raise ValueError(f"{path}: plan format {doc.get('format')!r}, this version reads {PLAN_FORMAT}")
    for key in ("scenario", "scenario_digest", settings_key, "sensor_pos_m", "start_pos_m", body_key):
        if key not in doc:
            raise ValueError(f"{path}: plan file lacks {key!r}")
    saved = doc["scenario"]
    if not isinstance(saved, dict) or _digest(saved) != doc["scenario_digest"]:
        raise ValueError(f"{path}: the plan's scenario does not match its scenario_digest (modified?)")
    here = json.loads(json.dumps(scenario.to_dict()))
    if doc["scenario_digest"] != scenario_digest(scenario):
        diffs = dict_diff(saved, here, "scenario", ("plan", "mission"))
        raise ValueError(
            f"{path} was planned for another scenario (digest {doc['scenario_digest']}, the mission's "
            f"{scenario_digest(scenario)}): " + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else "")
        )
    want = json.loads(json.dumps(dataclasses.asdict(settings)))
    diffs = dict_diff(doc[settings_key], want, settings_key, ("plan", settings_owner))
    if diffs:
        raise ValueError(f"{path} was planned with other {settings_label} than the {settings_owner}'s: " + "; ".join(diffs[:6]))
    model = WorldModel.from_scenario(scenario)
    for key, mine in (("sensor_pos_m", model.sensor_layout()), ("start_pos_m", model.start_pos_m)):
        try:
            theirs = np.asarray(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {key} is not numeric") from None
        if theirs.shape != np.shape(mine) or not np.all(np.abs(theirs - mine) <= LAYOUT_TOLERANCE_M):
            raise ValueError(
                f"{path}: {key} is not what this version derives from the scenario (planned by "
                "another version of lbdsil? plan it again)"
            )
    return doc


def load_plan(path: str | Path, scenario: Scenario, targets: TargetConfig) -> FleetTour:
    """The tour in the plan file at `path`, if it was planned for this mission (`scenario`) and
    these target settings (the policy's); else ValueError naming the file and what differs."""
    path = Path(path)
    doc = _read(path, scenario, PLAN_KIND, "targets", targets, "tour", "policy", "target settings")
    model = WorldModel.from_scenario(scenario)
    return tour_from_dict(doc["tour"], model.n_sensor, model.n_uav, what=str(path))


def cycle_plan_to_dict(plan: FleetPlan) -> dict[str, Any]:
    return {
        "variant": plan.variant,
        "cycle_m": np.asarray(plan.cycle_m, dtype=np.float64).tolist(),
        "entries_m": np.asarray(plan.entries_m, dtype=np.float64).tolist(),
        "entry_next": [int(i) for i in plan.entry_next],
        "virtual_arc_m": [float(a) for a in plan.virtual_arc_m],
        "period_s": float(plan.period_s),
        "predicted_peak_s": float(plan.predicted_peak_s),
        "length_m": float(plan.length_m),
        "margin_m": float(plan.margin_m),
        "simulated_peak_s": None if math.isnan(plan.simulated_peak_s) else float(plan.simulated_peak_s),
        "simulated_deaths": int(plan.simulated_deaths),
    }


def cycle_plan_from_dict(d: Any, n_uav: int, what: str = "plan") -> FleetPlan:
    """A `FleetPlan` for U = n_uav UAVs; ValueError naming the bad field."""
    if not isinstance(d, dict):
        raise ValueError(f"{what}: cycle must be an object")

    def array(key: str, shape: tuple[int | None, ...]) -> np.ndarray:
        try:
            a = np.asarray(d[key], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{what}: cycle.{key} is missing or not numeric") from None
        if a.ndim != len(shape) or any(want is not None and got != want for got, want in zip(a.shape, shape, strict=True)):
            raise ValueError(
                f"{what}: cycle.{key} has shape {a.shape}, the mission needs "
                f"{tuple('n' if w is None else w for w in shape)} ({n_uav} UAVs)"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"{what}: cycle.{key} holds a value that is not finite")
        return a

    def number(key: str, nullable: bool = False) -> float:
        v = d.get(key)
        if v is None and nullable:
            return float("nan")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{what}: cycle.{key} = {v!r}: must be a finite number")
        return float(v)

    cycle = array("cycle_m", (None, 2))
    if not 3 <= len(cycle) <= 100_000:
        raise ValueError(f"{what}: cycle.cycle_m has {len(cycle)} points: a cycle needs 3 to 100000")
    entry_next = array("entry_next", (n_uav,))
    if not np.array_equal(entry_next, np.round(entry_next)) or np.any((entry_next < 0) | (entry_next >= len(cycle))):
        raise ValueError(f"{what}: cycle.entry_next must be indices of cycle_m points in [0, {len(cycle)})")
    deaths = d.get("simulated_deaths")
    if isinstance(deaths, bool) or not isinstance(deaths, int):
        raise ValueError(f"{what}: cycle.simulated_deaths = {deaths!r}: must be an integer")
    return FleetPlan(
        cycle,
        array("entries_m", (n_uav, 2)),
        entry_next.astype(np.int64),
        array("virtual_arc_m", (n_uav,)),
        number("period_s"),
        number("predicted_peak_s"),
        number("length_m"),
        number("margin_m"),
        str(d.get("variant", "")),
        number("simulated_peak_s", nullable=True),
        deaths,
    )


def write_cycle_plan(
    path: str | Path, scenario: Scenario, plan_cfg: CycleConfig, plan: FleetPlan, policy: str = "heuristic:cycle"
) -> dict[str, Any]:
    """Write the cycle planner's fleet plan (planned on `scenario` with `plan_cfg`); returns its content."""
    return _write(path, _document(CYCLE_KIND, scenario, "cycle_config", plan_cfg, "cycle", cycle_plan_to_dict(plan), policy))


def load_cycle_plan(path: str | Path, scenario: Scenario, plan_cfg: CycleConfig) -> FleetPlan:
    """The cycle plan in the file at `path`, if it was planned for this mission with these planner
    settings (the runtime's: its fix noise and wind shrink the discs and budget the guard); else
    ValueError naming the file and what differs."""
    path = Path(path)
    doc = _read(path, scenario, CYCLE_KIND, "cycle_config", plan_cfg, "cycle", "runtime", "planner settings")
    return cycle_plan_from_dict(doc["cycle"], WorldModel.from_scenario(scenario).n_uav, what=str(path))


def _digest(scenario_dict: dict) -> str:
    """`world_model.interface.scenario_digest` of a scenario given as its dict."""
    return hashlib.sha256(json.dumps(scenario_dict, sort_keys=True).encode()).hexdigest()[:16]
