"""How the world process paces its clock: `lockstep` waits for the runtimes' targets, `realtime` and
`x<k>` follow the wall clock (k times faster). One object per run, chosen from the clock mode."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable

import numpy as np

from wire.addresses import parse_clock

from .world import World
from .world_counters import WorldCounters

LOCKSTEP_PASS_BUDGET_S = 0.005
"""Lockstep: wall time one pass of the loop may spend parsing input (it then checks the slot)."""


class WorldClock:
    """What every clock mode records: the wall time each slot's clock tick went out, from `start`."""

    speed = 0.0
    """Simulated seconds per wall second (0: lockstep)."""

    def __init__(self, substep_s: float, budget_s: float):
        self.substep_s = substep_s
        self.budget_s = budget_s
        """Wall time one pass of the loop may always spend parsing input."""
        self.tick_wall_s: dict[int, float] = {}
        """Slot -> monotonic wall time its clock tick went out."""
        self.t0 = 0.0
        """Monotonic wall time at simulated time 0 (after the first tick)."""

    def start(self) -> None:
        self.t0 = time.monotonic()

    def hold(self, world: World, expected: list[int], replanning: Callable[[], frozenset[int]] = frozenset) -> bool:
        """True: the next sub-step must wait (the loop serves input meanwhile and asks again).
        `replanning()`: the vehicles whose runtime says it is re-planning (asked only when it matters)."""
        return False

    def pace(self, world: World, stop: threading.Event, serve: Callable[[float], None]) -> None:
        """After a sub-step: wait until the next one is due, calling `serve(until)` meanwhile."""

    def stats(self, slot_s: float) -> dict:
        return {"ticks": len(self.tick_wall_s)}


class LockstepClock(WorldClock):
    """A slot starts once every expected vehicle has sent its target for it, or after `timeout_s`
    of wall time (counted in `counters.lockstep_timeouts`); `replan_wait_s` instead while every
    vehicle it waits for has a runtime that says it is re-planning (a loss: the slot's targets come
    with the survivors' new tour, as in the evaluation; counted in `counters.replan_waits`). The
    sub-steps run back to back."""

    def __init__(self, substep_s: float, timeout_s: float, counters: WorldCounters, replan_wait_s: float = 0.0):
        super().__init__(substep_s, LOCKSTEP_PASS_BUDGET_S)
        self.timeout_s, self.counters = timeout_s, counters
        self.replan_wait_s = max(replan_wait_s, timeout_s)
        self._wait_since_s: float | None = None
        self._replan_counted = False

    def hold(self, world: World, expected: list[int], replanning: Callable[[], frozenset[int]] = frozenset) -> bool:
        waiting = world.waiting_for(expected) if world.substep == 0 else []
        if waiting:
            self._wait_since_s = self._wait_since_s or time.monotonic()
            waited = time.monotonic() - self._wait_since_s
            if waited < self.timeout_s:
                return True
            if waited < self.replan_wait_s and set(waiting) <= replanning():
                if not self._replan_counted:
                    self.counters.replan_waits += 1
                    self._replan_counted = True
                return True
            self.counters.lockstep_timeouts += 1
        self._wait_since_s = None
        self._replan_counted = False
        return False


class FreeRunningClock(WorldClock):
    """Sub-step k is due at `t0 + k * substep_s / speed`. Input is parsed in a tenth of a sub-step's
    wall time (0.5 to 5 ms) each pass, and in the idle time before each sub-step too."""

    def __init__(self, substep_s: float, speed: float):
        super().__init__(substep_s, min(max(0.1 * substep_s / speed, 0.0005), 0.005))
        self.speed = speed

    def pace(self, world: World, stop: threading.Event, serve: Callable[[float], None]) -> None:
        # answering commands while waiting keeps the round trip low; parsing stops when the next
        # sub-step is due, whatever is still queued
        while not stop.is_set():
            due = self.t0 + world.now_s / self.speed
            ahead = due - time.monotonic()
            if ahead <= 0:
                break
            time.sleep(min(ahead, 0.0005))
            serve(due)

    def stats(self, slot_s: float) -> dict:
        """How evenly the clock ticked: |interval between consecutive ticks - the nominal one|, and
        how late each tick went out after its slot's last sub-step was due."""
        wall, substep_s = self.tick_wall_s, self.substep_s
        slots = sorted(wall)
        nominal_s = slot_s / self.speed
        errors = [abs(wall[b] - wall[a] - nominal_s * (b - a)) for a, b in itertools.pairwise(slots)]
        late = [max(wall[k] - (self.t0 + (k * slot_s - substep_s) / self.speed), 0.0) for k in slots if k > 0]
        return super().stats(slot_s) | {
            "nominal_interval_ms": round(nominal_s * 1e3, 3),
            "interval_error_ms": _percentiles_ms(errors),
            "late_ms": _percentiles_ms(late),
        }


def make_clock(
    mode: str, substep_s: float, lockstep_timeout_s: float, counters: WorldCounters, replan_wait_s: float = 0.0
) -> WorldClock:
    """The clock of `mode` (lockstep, realtime or x<k>; `wire.addresses.parse_clock`)."""
    speed = parse_clock(mode)
    if speed == 0.0:
        return LockstepClock(substep_s, lockstep_timeout_s, counters, replan_wait_s)
    return FreeRunningClock(substep_s, speed)


def _percentiles_ms(values_s: list[float]) -> dict:
    if not values_s:
        return {"p50": None, "p99": None, "max": None}
    a = np.array(values_s) * 1e3
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
    }
