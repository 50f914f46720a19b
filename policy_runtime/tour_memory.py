"""The fleet's re-planned tour on disk, for a runtime process restarted mid-mission.

After a loss the survivors fly a tour re-planned from the state of the loss (`FleetBrain`). A
runtime that reconnects keeps it in memory; a runtime whose process is restarted (by its supervisor,
after a crash) would take up its plan file's tour, which its teammates no longer fly, and fly it
among them. With `--state-file` the runtime writes down the tour it took, the slot it took it at
and where each UAV stood then. A restarted runtime takes it up instead of the plan's if it is this
mission's (the same scenario and mission tour) and the slot it resumes at is not before it; a slot
before it (a new mission) or the episode's end removes the file. A loss whose re-plan was still
under way is written down too: a runtime restarted then sees the loss again and re-plans.

The file is JSON: format 2, kind "fleet_replan", `mission` (`mission_digest`), `replanned` (null, or
the tour's `slot`, `alive` (U booleans: the fleet it was planned for), `pos_m` (U x [x, y]) and
`tour` (as in a plan file, with every UAV's entry)) and `pending` (null, or the loss's `slot` and
`lost`, U booleans: the UAVs it took out). It is written under a temporary name, synced and renamed
over the old one, so a crash while writing leaves the last whole file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet_brain.driver import FleetTour
from fleet_brain.plan_file import tour_from_dict, tour_to_dict
from world_model import Scenario
from world_model.interface import scenario_digest

FORMAT = 2
KIND = "fleet_replan"
MAX_BYTES = 4 << 20
"""A state file larger than this is refused unread (a tour of 1000 sensors takes ~0.2 MB)."""


@dataclass(frozen=True)
class ReplannedTour:
    """The tour the fleet flies since `slot`, with the entries of all U UAVs."""

    slot: int
    alive: np.ndarray  # (U,) the UAVs it was planned for
    pos_m: np.ndarray  # (U, 2) where each UAV stood when it was taken: where its way onto it begins
    tour: FleetTour


@dataclass(frozen=True)
class FleetMemory:
    """What the state file keeps: the re-planned tour (None: the mission's), and a loss whose
    re-plan was under way (`pending_slot` -1: none)."""

    replanned: ReplannedTour | None = None
    pending_slot: int = -1
    pending_lost: np.ndarray | None = None  # (U,) the UAVs that loss took out


def mission_digest(scenario: Scenario, tour: FleetTour) -> str:
    """16 hex digits naming the mission: its scenario and the tour it was planned with."""
    h = hashlib.sha256(scenario_digest(scenario).encode())
    h.update(np.ascontiguousarray(tour.tour_pos, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(tour.entries, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def save(path: str | Path, mission: str, memory: FleetMemory) -> None:
    """Write `memory` for `mission` (OSError if it cannot be written)."""
    path = Path(path)
    rec, lost = memory.replanned, memory.pending_lost
    doc = {
        "format": FORMAT,
        "kind": KIND,
        "mission": mission,
        "replanned": None
        if rec is None
        else {
            "slot": int(rec.slot),
            "alive": [bool(a) for a in rec.alive],
            "pos_m": [[float(x), float(y)] for x, y in rec.pos_m],
            "tour": tour_to_dict(rec.tour),
        },
        "pending": None
        if memory.pending_slot < 0 or lost is None
        else {"slot": int(memory.pending_slot), "lost": [bool(a) for a in lost]},
    }
    try:
        text = json.dumps(doc, allow_nan=False)
    except ValueError as exc:  # (a NaN or infinity in the tour or the positions)
        raise ValueError(f"{path}: the tour or the positions hold a value that is not finite ({exc})") from None
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())  # on disk before it replaces the last whole file (a companion loses power)
    os.replace(tmp, path)


def load(path: str | Path, mission: str, n_sensor: int, n_uav: int) -> FleetMemory | None:
    """The memory at `path` if it is `mission`'s; None if there is none or it is another mission's;
    ValueError naming the file and what is wrong with it."""
    path = Path(path)
    if not path.exists():
        return None
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)  # (a size that changes under us is bounded too)
        if len(data) > MAX_BYTES:
            raise ValueError(f"more than a state file's {MAX_BYTES} bytes")
        doc = json.loads(data.decode())
    except (OSError, ValueError, RecursionError, MemoryError) as exc:  # (too deep, too long a number, not UTF-8)
        raise ValueError(f"{path}: not a state file ({type(exc).__name__}: {exc})") from None
    try:
        return _record(path, doc, mission, n_sensor, n_uav)
    except (TypeError, KeyError, IndexError, AttributeError, OverflowError, RecursionError) as exc:
        raise ValueError(f"{path}: not a state file ({type(exc).__name__}: {exc})") from None


def _record(path: Path, doc, mission: str, n_sensor: int, n_uav: int) -> FleetMemory | None:
    if not isinstance(doc, dict) or doc.get("kind") != KIND or doc.get("format") != FORMAT:
        raise ValueError(f"{path}: not a state file of format {FORMAT} (kind {KIND!r})")
    if doc.get("mission") != mission:
        return None

    def slot_of(d: dict, where: str) -> int:
        slot = d.get("slot")
        if isinstance(slot, bool) or not isinstance(slot, int) or slot < 0:
            raise ValueError(f"{path}: {where}.slot = {slot!r}: must be an integer >= 0")
        return slot

    def flags(d: dict, key: str, where: str) -> np.ndarray:
        v = d.get(key)
        if not (isinstance(v, list) and len(v) == n_uav and all(isinstance(a, bool) for a in v)):
            raise ValueError(f"{path}: {where}.{key} must be {n_uav} booleans")
        return np.array(v, dtype=bool)

    rec = doc.get("replanned")
    replanned = None
    if rec is not None:
        if not isinstance(rec, dict):
            raise ValueError(f"{path}: replanned must be an object or null")
        try:
            pos = np.asarray(rec.get("pos_m"), dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: replanned.pos_m is not numeric") from None
        if pos.shape != (n_uav, 2) or not np.isfinite(pos).all():
            raise ValueError(f"{path}: replanned.pos_m must be {n_uav} finite [x, y] points")
        slot, alive = slot_of(rec, "replanned"), flags(rec, "alive", "replanned")
        tour = tour_from_dict(rec.get("tour") or {}, n_sensor, n_uav, what=str(path))
        replanned = ReplannedTour(slot, alive, pos, tour)
    pending = doc.get("pending")
    if pending is None:
        return FleetMemory(replanned)
    if not isinstance(pending, dict):
        raise ValueError(f"{path}: pending must be an object or null")
    return FleetMemory(replanned, slot_of(pending, "pending"), flags(pending, "lost", "pending"))


def forget(path: str | Path) -> None:
    """Remove the record (nothing if there is none)."""
    Path(path).unlink(missing_ok=True)
