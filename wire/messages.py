"""The session's JSON control messages as types: the world's clock tick and what a runtime reports
(the world's per-slot metrics, which carry these reports: wire/metrics_message.py).

Both sides build and read these through the dataclasses below, never through dicts whose key lists
are copied between processes. Each encoded sample carries `"v": MESSAGE_VERSION` (a part nested in
one, like the metrics' runtime reports, goes by the sample's); `decode` refuses another version, a
missing field or a field of the wrong type with a `MessageError` that names it (a running process
counts such a sample and drops it). The samples are sealed on the wire by
`wire.json_seal` (which adds and removes its own `_seal` field).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar

from .addresses import CLOCK_NAME_MAX

MESSAGE_VERSION = 1
"""Of every message below; bumped when a field changes meaning or goes."""


class MessageError(ValueError):
    """A control message that is not what its type says (names the message and the field)."""


def _check_version(kind: str, doc: Any) -> dict:
    if not isinstance(doc, dict):
        raise MessageError(f"{kind}: not a JSON object")
    if doc.get("v") != MESSAGE_VERSION:
        raise MessageError(f"{kind}: version {doc.get('v')!r}, this build reads {MESSAGE_VERSION}")
    return doc


def _int(kind: str, doc: dict, name: str, minimum: int | None = 0) -> int:
    v = doc.get(name)
    if isinstance(v, bool) or not isinstance(v, int) or (minimum is not None and v < minimum):
        raise MessageError(f"{kind}.{name}: {v!r} is not an integer >= {minimum}")
    return v


@dataclass(frozen=True)
class ClockTick:
    """The world's clock: put on the clock key once per slot (and again while a lockstep slot waits)."""

    KIND: ClassVar[str] = "clock"
    slot: int
    """Slots completed so far."""
    sim_time_s: float
    """Simulated seconds since the start."""
    clock: str
    """The world's clock mode: lockstep, realtime or x<k>."""

    def encode(self) -> dict:
        return {"v": MESSAGE_VERSION, "slot": self.slot, "sim_time_s": self.sim_time_s, "clock": self.clock}

    @classmethod
    def decode(cls, doc: Any) -> ClockTick:
        doc = _check_version(cls.KIND, doc)
        t = doc.get("sim_time_s")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
            raise MessageError(f"clock.sim_time_s: {t!r} is not a time >= 0")
        clock = doc.get("clock")
        if not isinstance(clock, str) or not 0 < len(clock) <= CLOCK_NAME_MAX:
            raise MessageError(f"clock.clock: {clock!r} is not a clock mode")
        return cls(slot=_int(cls.KIND, doc, "slot"), sim_time_s=float(t), clock=clock)


@dataclass(frozen=True)
class RuntimeReport:
    """What the world forwards of each runtime's status in its metrics (and the launcher shows): the
    phase, the last slot decided and the counters of what it sent and refused."""

    KIND: ClassVar[str] = "runtime report"
    phase: str
    """The runtime's phase (policy_runtime.mission.Phase value)."""
    slot: int
    """The last slot it decided (-1 before the first)."""
    targets_sent: int = 0
    resets: int = 0
    """Episode resets (a new clock or a world restart)."""
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_foreign: int = 0
    """Frames refused by cause (signing)."""
    replanning: bool = False
    """It is re-planning the fleet after a loss (a lockstep world waits for it longer; absent in
    the reports of recordings made before it existed: false)."""

    @classmethod
    def from_status(cls, status: Any) -> RuntimeReport:
        """The report within a runtime's full status document (the runtime's own `status()`)."""
        return cls._read("runtime status", _check_version("runtime status", status))

    @classmethod
    def decode(cls, doc: Any, where: str = "runtime report") -> RuntimeReport:
        """A report as `encode` wrote it, inside a versioned document (it carries no version of its
        own); errors name the field under `where`, e.g. `metrics.runtimes[2].slot`."""
        if not isinstance(doc, dict):
            raise MessageError(f"{where}: not a JSON object")
        return cls._read(where, doc)

    @classmethod
    def _read(cls, where: str, doc: dict) -> RuntimeReport:
        phase = doc.get("phase")
        if not isinstance(phase, str) or not 0 < len(phase) <= 32:
            raise MessageError(f"{where}.phase: {phase!r} is not a phase name")
        slot = _int(where, doc, "slot", minimum=-1)
        replanning = doc.get("replanning", False)
        if not isinstance(replanning, bool):
            raise MessageError(f"{where}.replanning: {replanning!r} is not true or false")
        counters = {f.name: _int(where, doc, f.name) for f in fields(cls) if f.name not in ("phase", "slot", "replanning")}
        return cls(phase=phase, slot=slot, replanning=replanning, **counters)

    def encode(self) -> dict:
        return asdict(self)
