"""The world's per-slot metrics document as a type: `SlotMetrics`, the episode so far, every UAV and
sensor as the session view draws them, and each runtime's latest report.

The world builds it (`sil.world.World.metrics`), publishes its encoding sealed on the metrics key
and appends the same JSON to metrics.jsonl; the launcher's watcher and the session view read it
back through `SlotMetrics.decode`, which refuses another version, a missing field or one of the
wrong type or size with a `MessageError` naming it (`metrics.uavs[2].pos_m`). Every list and map
is bounded: whoever is on the network may send anything. The episode figures are
`world_model.metrics.EpisodeStats` (the one schema), flattened into the document under their own
names, as `lbdsil evaluate` reports them.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

from world_model.metrics import EPISODE_KEYS, EpisodeStats

from .ardupilot import MAX_VEHICLES
from .messages import MESSAGE_VERSION, MessageError, RuntimeReport, _check_version, _int

MAX_UAVS = MAX_VEHICLES
"""UAVs one document may list (a session's vehicles: one MAVLink system id each)."""
MAX_RUNTIMES = MAX_VEHICLES
"""Runtime reports one document may carry (one per vehicle, keyed by its sysid)."""
MAX_SENSORS = 100_000
"""Sensors one document may list."""
MAX_MODE_CHARS = 32
"""Longest flight-mode name (ArduCopter's, or MODE_<n> for one it does not name)."""
UNVERSIONED = 1
"""The version a document without "v" is read as where the reader allows it
(`decode(allow_unversioned=True)`: the session view replaying metrics.jsonl): recordings written
before the metrics carried a version have version 1's fields."""


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _field(where: str, doc: dict, name: str) -> Any:
    if name not in doc:
        raise MessageError(f"{where}.{name}: missing")
    return doc[name]


def _is_number(v: Any) -> bool:
    try:  # an integer too large for a float is no number of ours
        return type(v) in (int, float) and math.isfinite(v)
    except OverflowError:
        return False


def _number(where: str, v: Any, minimum: float | None = None) -> float:
    if not _is_number(v) or (minimum is not None and v < minimum):
        raise MessageError(f"{where}: {_show(v)} is not a finite number{'' if minimum is None else f' >= {minimum:g}'}")
    return float(v)


def _flag(where: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise MessageError(f"{where}: {_show(v)} is not true or false")
    return v


def _xy(where: str, v: Any) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise MessageError(f"{where}: {_show(v)} is not [x, y]")
    return _number(f"{where}[0]", v[0]), _number(f"{where}[1]", v[1])


def _list(where: str, v: Any, most: int) -> list:
    if not isinstance(v, list) or len(v) > most:
        raise MessageError(f"{where}: not a list of at most {most} ({_show(v) if not isinstance(v, list) else len(v)})")
    return v


def _numbers(where: str, v: Any, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise MessageError(f"{where}: not a list of {n} (one per sensor)")
    for k, x in enumerate(v):
        if not _is_number(x):
            raise MessageError(f"{where}[{k}]: {_show(x)} is not a finite number")
    return tuple(float(x) for x in v)


def _episode_kinds() -> dict[str, str]:
    """How each EpisodeStats field is read: counts are integers >= 0, figures finite numbers, the
    optional figures (the env's rewards: None in a SIL session) finite numbers or null."""
    kinds = {}
    for name, hint in typing.get_type_hints(EpisodeStats).items():
        if hint not in (int, float, float | None):  # a new kind of field in the schema: teach `_episode` it
            raise TypeError(f"EpisodeStats.{name}: {hint} has no wire form")
        kinds[name] = "count" if hint is int else "figure" if hint is float else "optional"
    if tuple(kinds) != EPISODE_KEYS:
        raise TypeError(f"EpisodeStats: hints {tuple(kinds)} are not its fields {EPISODE_KEYS}")
    return kinds


_EPISODE_KINDS = _episode_kinds()


def _episode(where: str, doc: dict) -> EpisodeStats:
    values: dict[str, Any] = {}
    for name, kind in _EPISODE_KINDS.items():
        v = _field(where, doc, name)
        if kind == "count":
            values[name] = _int(where, doc, name)
        else:
            values[name] = None if v is None and kind == "optional" else _number(f"{where}.{name}", v)
    return EpisodeStats(**values)


@dataclass(frozen=True)
class UavMetrics:
    """One UAV of the fleet as the world sees it at the slot's start."""

    sysid: int
    """MAVLink system id (UAV index + 1)."""
    mode: str
    """Flight mode name (GUIDED, RTL, ...)."""
    armed: bool
    alt_m: float
    """Height above home, m."""
    battery_fraction: float
    """Stored energy, fraction of capacity."""
    pos_m: tuple[float, float]
    """Position in the local frame (x, y), m."""
    charging: bool
    """A laser beam is on it."""
    alive: bool
    """Its battery has not run out."""
    target_m: tuple[float, float] | None
    """The guided target it flies to (None: none)."""

    def encode(self) -> dict:
        return {
            "sysid": self.sysid,
            "mode": self.mode,
            "armed": self.armed,
            "alt_m": self.alt_m,
            "battery_fraction": self.battery_fraction,
            "pos_m": list(self.pos_m),
            "charging": self.charging,
            "alive": self.alive,
            "target_m": None if self.target_m is None else list(self.target_m),
        }

    @classmethod
    def decode(cls, doc: Any, where: str) -> UavMetrics:
        if not isinstance(doc, dict):
            raise MessageError(f"{where}: not a JSON object")
        sysid = _int(where, doc, "sysid", minimum=1)
        if sysid > MAX_VEHICLES:
            raise MessageError(f"{where}.sysid: {sysid} is above {MAX_VEHICLES}")
        mode = _field(where, doc, "mode")
        if not isinstance(mode, str) or not 0 < len(mode) <= MAX_MODE_CHARS:
            raise MessageError(f"{where}.mode: {_show(mode)} is not a mode name")
        target = _field(where, doc, "target_m")
        return cls(
            sysid=sysid,
            mode=mode,
            armed=_flag(f"{where}.armed", _field(where, doc, "armed")),
            alt_m=_number(f"{where}.alt_m", _field(where, doc, "alt_m")),
            battery_fraction=_number(f"{where}.battery_fraction", _field(where, doc, "battery_fraction")),
            pos_m=_xy(f"{where}.pos_m", _field(where, doc, "pos_m")),
            charging=_flag(f"{where}.charging", _field(where, doc, "charging")),
            alive=_flag(f"{where}.alive", _field(where, doc, "alive")),
            target_m=None if target is None else _xy(f"{where}.target_m", target),
        )


@dataclass(frozen=True)
class SensorMetrics:
    """Every sensor, as columns of one length (the session view colours them by age)."""

    x_m: tuple[float, ...]
    y_m: tuple[float, ...]
    """Position in the local frame, m."""
    age_s: tuple[float, ...]
    """Age of the latest update the fleet collected from it, s."""
    ok: tuple[bool, ...]
    """Operational (not faulty, not depleted)."""

    def encode(self) -> dict:
        return {"x_m": list(self.x_m), "y_m": list(self.y_m), "age_s": list(self.age_s), "ok": list(self.ok)}

    @classmethod
    def decode(cls, doc: Any, where: str) -> SensorMetrics:
        if not isinstance(doc, dict):
            raise MessageError(f"{where}: not a JSON object")
        n = len(_list(f"{where}.x_m", _field(where, doc, "x_m"), MAX_SENSORS))
        ok = _field(where, doc, "ok")
        if not isinstance(ok, list) or len(ok) != n:
            raise MessageError(f"{where}.ok: not a list of {n} (one per sensor)")
        bad = next((k for k, v in enumerate(ok) if not isinstance(v, bool)), None)
        if bad is not None:
            raise MessageError(f"{where}.ok[{bad}]: {_show(ok[bad])} is not true or false")
        return cls(
            x_m=_numbers(f"{where}.x_m", doc["x_m"], n),
            y_m=_numbers(f"{where}.y_m", _field(where, doc, "y_m"), n),
            age_s=_numbers(f"{where}.age_s", _field(where, doc, "age_s"), n),
            ok=tuple(ok),
        )


@dataclass(frozen=True)
class SlotMetrics:
    """The world's metrics at the start of a slot: put on the metrics key once per slot and
    recorded in metrics.jsonl."""

    KIND: ClassVar[str] = "metrics"
    slot: int
    """Slots completed so far."""
    sim_time_s: float
    """Simulated seconds since the start."""
    episode: EpisodeStats
    """The episode so far (in the document: its fields at the top level)."""
    max_age_s: float
    """Oldest age of an operational sensor now, s (0: none operational)."""
    mean_age_s: float
    """Mean age of the operational sensors now, s."""
    uavs: tuple[UavMetrics, ...]
    sensors: SensorMetrics
    runtimes: dict[int, RuntimeReport] = field(default_factory=dict)
    """Each runtime's latest report by its vehicle's sysid (what the world heard)."""

    def encode(self) -> dict:
        return {
            "v": MESSAGE_VERSION,
            "slot": self.slot,
            "sim_time_s": self.sim_time_s,
            **self.episode.to_dict(),
            "max_age_s": self.max_age_s,
            "mean_age_s": self.mean_age_s,
            "uavs": [u.encode() for u in self.uavs],
            "sensors": self.sensors.encode(),
            "runtimes": {str(k): r.encode() for k, r in sorted(self.runtimes.items())},
        }

    @classmethod
    def decode(cls, doc: Any, allow_unversioned: bool = False) -> SlotMetrics:
        """The document's metrics; `allow_unversioned`: one without "v" is read as `UNVERSIONED`
        (an old recording; never on the wire)."""
        w = cls.KIND
        if allow_unversioned and isinstance(doc, dict) and "v" not in doc:
            doc = doc | {"v": UNVERSIONED}
        doc = _check_version(w, doc)
        uavs = tuple(UavMetrics.decode(u, f"{w}.uavs[{k}]") for k, u in enumerate(_list(f"{w}.uavs", doc.get("uavs"), MAX_UAVS)))
        seen: set[int] = set()
        for k, u in enumerate(uavs):
            if u.sysid in seen:
                raise MessageError(f"{w}.uavs[{k}].sysid: {u.sysid} is listed twice")
            seen.add(u.sysid)
        return cls(
            slot=_int(w, doc, "slot"),
            sim_time_s=_number(f"{w}.sim_time_s", _field(w, doc, "sim_time_s"), minimum=0),
            episode=_episode(w, doc),
            max_age_s=_number(f"{w}.max_age_s", _field(w, doc, "max_age_s"), minimum=0),
            mean_age_s=_number(f"{w}.mean_age_s", _field(w, doc, "mean_age_s"), minimum=0),
            uavs=uavs,
            sensors=SensorMetrics.decode(_field(w, doc, "sensors"), f"{w}.sensors"),
            runtimes=_runtimes(w, _field(w, doc, "runtimes")),
        )


def _runtimes(where: str, doc: Any) -> dict[int, RuntimeReport]:
    if not isinstance(doc, dict) or len(doc) > MAX_RUNTIMES:
        raise MessageError(f"{where}.runtimes: not an object of at most {MAX_RUNTIMES} reports")
    out = {}
    for key, report in doc.items():
        # canonical decimal only: "01" and "1" would name one vehicle twice
        if not (
            isinstance(key, str)
            and 0 < len(key) <= 3
            and key.isascii()
            and key.isdigit()
            and key == str(int(key))
            and 1 <= int(key) <= MAX_VEHICLES
        ):
            raise MessageError(f"{where}.runtimes: key {_show(key)} is not a sysid in [1, {MAX_VEHICLES}]")
        out[int(key)] = RuntimeReport.decode(report, f"{where}.runtimes[{key}]")
    return out
