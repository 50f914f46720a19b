"""The fleet brain's part after a loss (`FleetBrain` takes it in): the re-plan asked of the helper
process and taken when it comes, and what the state file keeps of it for a restarted process.

In lockstep the slot of the loss waits for the tour (`Command` "wait"), which the step then takes as
the evaluation's driver does in the same slot; on a free-running clock the fleet re-spaces at once and
takes the tour of the slot it was planned for (`runtime.replan_lead_s` ahead) when it comes. The
tour the fleet flies since a loss is kept for a reconnect (in memory) and for a restart (in the state
file, `policy_runtime.tour_memory`), with a loss whose re-plan was still under way.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from fleet_brain.driver import FleetDriver, FleetTour
from fleet_brain.replan_frames import Ahead
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from world_model import Scenario, WorldModel

from . import tour_memory
from .replan_helper import ReplanHelper
from .tour_memory import ReplannedTour

if TYPE_CHECKING:
    from .runtime import PolicyRuntime, RuntimeConfig

log = logging.getLogger(__name__)


class LossReplan:
    """`FleetBrain`'s methods after a loss (it sets the attributes declared here)."""

    driver: FleetDriver
    helper: ReplanHelper | None
    rt: PolicyRuntime
    cfg: RuntimeConfig
    model: WorldModel
    scenario: Scenario
    targets: TargetConfig
    state_file: str
    state_file_error: str  # why the state file could not be read or written ("" = it could)
    resumed: bool  # this process took up a re-planned tour from the state file
    replan_holds: int  # slots held for a re-plan (lockstep)
    replan_failed: str  # why the last re-plan gave no tour ("" = it did, or none yet)
    _keys: Iterator[int]
    _pending: _PendingReplan | None
    _replanned: ReplannedTour | None  # the fleet's tour since a loss (all U entries)
    _ready: FleetTour | None  # the tour the driver's next step takes after a loss
    _resume_loss: np.ndarray | None  # (U,) UAVs whose loss a former process was re-planning
    _state_read: bool  # the state file is read once, at this process's first decision

    def mission_tour(self) -> FleetTour:
        raise NotImplementedError  # (FleetBrain's)

    @property
    def replanning(self) -> bool:
        """A re-plan asked for and not answered yet."""
        return self._pending is not None

    def _await_replan(self, slot: int, inputs: tuple) -> bool:
        """Before a step that loses a UAV: ask the helper for the survivors' tour from this picture
        (once per loss). In lockstep, True (hold the slot) until the tour has come or
        `replan_timeout_s` has passed: the step then takes it, as the evaluation's driver does in
        the same slot. On a free-running clock the tour is asked for the slot it is expected at
        (`_ahead`), the step re-spaces, and a later step takes the tour (`_take_late_replan`)."""
        asks = self.driver.replan_requests(*inputs)
        self._ready = None
        helper = self.helper
        if 0 not in asks or helper is None:
            return False
        alive = np.asarray(inputs[2][0], dtype=bool)
        p = self._pending
        if p is None or p.slot != slot or not np.array_equal(p.alive, alive):
            sensor_pos, pos, energy, age, ok, left = asks[0]
            lead = 0 if self.rt.lockstep else self._lead_slots()
            if lead >= left:  # it would come after the episode's end: re-space, and spare the cores
                self.replan_failed = f"a re-plan ({self.cfg.replan_lead_s:g} s) would come after the episode's end"
                return False
            ahead = self._ahead(inputs, lead) if lead > 0 else None
            p = _PendingReplan(next(self._keys), slot, alive.copy(), time.monotonic(), slot + (ahead.slots if ahead else 0))
            self._pending = p
            helper.request(p.key, sensor_pos, pos, energy, age, ok, left, ahead=ahead)
            assert self.driver.alive_was is not None  # (a loss is a change since the last step)
            self._save(slot, self.driver.alive_was[0] & ~alive)  # a restart during the re-plan re-asks
        if not self.rt.lockstep:
            return False
        if p.reply is None:
            p.reply = helper.reply(p.key)
        if p.reply is None and time.monotonic() - p.asked_wall_s < self.cfg.replan_timeout_s:
            if p.held_slot != slot:
                p.held_slot = slot
                self.replan_holds += 1
            return True
        self._ready = self._settle(p)
        return False

    def _lead_slots(self) -> int:
        """Slots of this clock in `RuntimeConfig.replan_lead_s` of wall time: when the tour is expected."""
        return math.ceil(self.cfg.replan_lead_s * self.rt.clock_speed / self.scenario.time.slot_s - 1e-9)

    def _ahead(self, inputs: tuple, lead: int) -> Ahead:
        """What the helper flies `lead` slots ahead to plan for the slot the tour is expected at."""
        pos, energy, alive, slot = inputs[0][0], inputs[1][0], inputs[2][0], int(inputs[3][0])
        return Ahead(self.driver.replica(TourTeacher()), pos.copy(), energy.copy(), alive.copy(), slot, lead)

    def _take_late_replan(self, inputs: tuple) -> None:
        """Free-running: the tour of a re-plan asked for at an earlier step, once it has come, if the
        fleet is still the one it was planned for (else it is dropped: a new loss asks again)."""
        p = self._pending
        if p is None:  # (in lockstep the loss's own step settled it)
            return
        if p.reply is None:
            p.reply = self.helper.reply(p.key) if self.helper is not None else None
        timed_out = time.monotonic() - p.asked_wall_s >= self.cfg.replan_timeout_s
        if p.reply is None and not timed_out:
            return
        if p.reply is not None and int(inputs[3][0]) < p.apply_slot:
            return  # planned for the state at its slot: taken then
        tour = self._settle(p)
        pos, energy, alive, slot, _, age, ok = inputs
        if tour is not None and np.array_equal(alive[0], p.alive):
            self.driver.adopt_tour(0, tour, pos[0], energy[0], alive[0], age[0], ok[0])
            self._remember(int(slot[0]), tour, p.alive)

    def _settle(self, p: _PendingReplan) -> FleetTour | None:
        """The pending re-plan's tour (None: none, or none in time; `replan_failed` says why); done."""
        self._pending = None
        if p.reply is None:
            self.replan_failed = f"no re-plan within {self.cfg.replan_timeout_s:g} s"
            self._save()  # (the fleet re-spaces: no loss left to re-plan)
            return None
        tour, why = p.reply
        self.replan_failed = "" if tour is not None else why
        if tour is None:
            self._save()
        return tour

    def _replanned_tour(self, model, sensor_pos_m, pos_m, energy_j, age_s, sensor_ok, slots_left) -> FleetTour | None:
        """The driver's `Replanner`: the tour the helper planned for this step's loss, if it came."""
        tour, self._ready = self._ready, None
        if tour is None or len(tour.entries) != len(pos_m):  # (the driver would refuse it: re-space)
            return None
        alive = np.asarray(self.rt.fleet_alive[0], dtype=bool)
        self._remember(self.model.scenario.time.episode_slots - int(slots_left), tour, alive)
        return tour

    def _remember(self, slot: int, tour: FleetTour, alive: np.ndarray) -> None:
        """The tour the fleet flies from `slot` on, with the entries of every UAV (the survivors'
        from the re-plan, the others' as they were), for a runtime that reconnects later (and, in
        the state file, for this runtime's process restarted)."""
        entries = self.driver.entry_sensor[0].copy()
        entries[alive] = tour.entries
        via = None
        if tour.entry_via_m is not None:
            via = np.full((self.model.n_uav, *tour.entry_via_m.shape[1:]), np.nan)
            via[alive] = tour.entry_via_m
        full = replace(tour, entries=entries, entry_via_m=via)
        self._replanned = ReplannedTour(slot, np.array(alive, dtype=bool), self.rt.fleet_pos[0].copy(), full)
        self._save()

    def _save(self, pending_slot: int = -1, lost: np.ndarray | None = None) -> None:
        """The state file: the re-planned tour (if any), and the loss being re-planned (if any)."""
        if not self.state_file:
            return
        try:
            tour_memory.save(self.state_file, self._mission(), tour_memory.FleetMemory(self._replanned, pending_slot, lost))
            self.state_file_error = ""
        except (OSError, ValueError) as exc:  # flying goes on; a restart would fly the plan's tour
            self._state_trouble(f"state file not written: {exc}")

    def _mission(self) -> str:
        return tour_memory.mission_digest(self.scenario, self.mission_tour())

    def _read_state(self, slot: int) -> None:
        """At this process's first decision: the tour a previous process of this runtime re-planned
        this mission to (`policy_runtime.tour_memory`), unless it knows one already; one from after
        `slot` is a former mission's, and goes."""
        if self._state_read or not self.state_file:
            return
        self._state_read = True
        try:
            mem = tour_memory.load(self.state_file, self._mission(), self.model.n_sensor, self.model.n_uav)
        except ValueError as exc:  # a bad file is never fatal: the plan's tour is flown
            self._state_trouble(f"state file not read: {exc}")
            return
        if mem is None or self._replanned is not None:
            return
        rec = mem.replanned
        if (rec is not None and slot < rec.slot) or slot < mem.pending_slot:
            self._forget_replan()  # a former mission's
            return
        if rec is not None:
            self._replanned, self.resumed = rec, True
        if mem.pending_slot >= 0:  # a loss was being re-planned: the first step sees it again, and asks
            self._resume_loss = mem.pending_lost

    def _state_trouble(self, why: str) -> None:
        self.state_file_error = why
        self.rt.counters["state_file_errors"] += 1
        log.warning(why)

    def _forget_replan(self) -> None:
        """A new mission (or the episode's end): the re-planned tour is no longer the fleet's."""
        self._replanned = None
        if self.state_file:
            try:
                tour_memory.forget(self.state_file)
            except OSError as exc:
                self._state_trouble(f"state file not removed: {exc}")

    def end_mission(self) -> None:
        """The episode is over: the next one starts on the mission's tour, and a re-plan still
        running is of no use (its child, ~440 MB and a core, is stopped)."""
        self._forget_replan()
        self._pending = None
        if self.helper is not None:
            self.helper.close()


@dataclass
class _PendingReplan:
    key: int
    slot: int  # the slot of the loss
    alive: np.ndarray  # (U,) the fleet it plans for
    asked_wall_s: float
    apply_slot: int  # the slot the tour is planned for (the loss's, or later with a lead)
    reply: tuple[FleetTour | None, str] | None = None
    held_slot: int = -1  # the slot last counted in replan_holds
