"""Flying a fleet plan of the shared-cycle planner (`heuristic:cycle`): the plan, its settings and
the per-UAV controller.

`planning.cycle` searches the plan (a deterministic function of the scenario, the layout and the
start positions); `FleetController` flies it, one UAV at a time from its own position, battery
and slot, so a runtime process flies exactly what the whole fleet does in the env. The energy
guard (`fleet_brain.safety`) sends a UAV to charge when its battery would not last to the next
pass through the charging area; recharged, it rejoins its scheduled place on the cycle.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from world_model import WorldModel
from world_model.geometry import octagonal_length

from .safety import EnergyGuardConfig, EnergyRule
from .track import PolylineFollower


@dataclass(frozen=True)
class CycleConfig:
    margins_m: tuple[float, ...] = (3.0,)
    """Tracking margins tried: each disc is shrunk by this much so that the compass-move path,
    which strays up to ~2 m from the planned chords, still passes inside it."""
    area_margin_m: float = 4.0
    """Touch points stay this far inside the flight area (moves outside it are refused)."""
    tsp_runs: int = 10
    """LKH runs per ordering."""
    gates: tuple[int, ...] = (0, 3, 4, 6)
    """Cycle variants: how many charging gates (`charging_gates`) each must pass through."""
    gate_depth_m: float = 100.0
    """How deep inside the charging boundary a gate forces the cycle."""
    gate_radius_m: float = 40.0
    """Radius of a gate disc."""
    portal_fractions: tuple[float, ...] = (0.72,)
    """Rosette variants (`rosette_cycle`, with U petals and, for an even fleet, U / 2): distance of
    the petal portals from the LBD site as a fraction of the charging radius (0.72: 180 m of the
    paper's 250 m, best of 100-220 m on the paper's layouts)."""
    portal_radius_m: float = 30.0
    """Radius of a portal disc."""
    rotations: int = 4
    """Rosette variants: sector rotations tried."""
    reverse: bool = True
    """Also try every cycle flown the other way round."""
    top_formula: int = 40
    """Entry choices per UAV order (best by the join formula) scored on ideal kinematics."""
    refine_top: int = 8
    """Best-scored plans (over all cycles) whose entries are refined by coordinate descent on
    ideal kinematics."""
    simulate_top: int = 3
    """Best-scored plans (over all cycles and entry choices) flown in the env with the compass tracker."""
    guard: EnergyGuardConfig = dataclasses.field(default_factory=EnergyGuardConfig)
    """The energy safety rule."""

    def validate(self) -> CycleConfig:
        if not self.margins_m or any(not (0 <= m < 50) for m in self.margins_m):
            raise ValueError(f"cycle.margins_m = {self.margins_m}: give margins in [0, 50) m")
        if not 0 <= self.area_margin_m < 50:
            raise ValueError(f"cycle.area_margin_m = {self.area_margin_m}: must lie in [0, 50) m")
        if self.tsp_runs < 1:
            raise ValueError(f"cycle.tsp_runs = {self.tsp_runs}: must be >= 1")
        if any(not 0 <= f <= 1 for f in self.portal_fractions):
            raise ValueError(f"cycle.portal_fractions = {self.portal_fractions}: give fractions of the charging radius in [0, 1]")
        if not self.gates and not self.portal_fractions:
            raise ValueError("cycle.gates and cycle.portal_fractions are both empty: no candidate cycle")
        if self.rotations < 1 or self.simulate_top < 1 or self.refine_top < 0 or self.top_formula < 1:
            raise ValueError(
                f"cycle.rotations = {self.rotations}, simulate_top = {self.simulate_top}, "
                f"refine_top = {self.refine_top}, top_formula = {self.top_formula}: "
                "need rotations, simulate_top, top_formula >= 1 and refine_top >= 0"
            )
        self.guard.validate()
        return self


@dataclass(frozen=True)
class FleetPlan:
    """The plan of one episode: the cycle and each UAV's way onto it."""

    cycle_m: np.ndarray  # (n, 2) closed polyline, world frame
    entries_m: np.ndarray  # (U, 2) entry point of each UAV on the cycle
    entry_next: np.ndarray  # (U,) index of the cycle point after each entry
    virtual_arc_m: np.ndarray  # (U,) arc where each UAV would have been at slot 0 had it started on the cycle
    period_s: float  # patrol period L / (U v)
    predicted_peak_s: float  # P of the join formula (before simulation)
    length_m: float  # octagonal cycle length
    margin_m: float
    variant: str = ""  # which candidate family the cycle came from
    simulated_peak_s: float = float("nan")
    simulated_deaths: int = -1

    def followers(self, model: WorldModel, start_pos_m: np.ndarray) -> list[PolylineFollower]:
        R = model.scenario.area.radius_m
        return [
            PolylineFollower(
                np.stack([start_pos_m[u], self.entries_m[u]]),
                model.step_m,
                model.center_m,
                R,
                cycle_m=self.cycle_m,
                cycle_start=int(self.entry_next[u]),
            )
            for u in range(len(start_pos_m))
        ]


class FleetController:
    """Per-UAV controllers of a plan; each needs only its own position, energy and slot, so one
    instance per runtime process flies exactly as the whole fleet does in the env."""

    def __init__(self, plan: FleetPlan, model: WorldModel, start_pos_m: np.ndarray, cfg: CycleConfig):
        self.plan, self.model = plan, model
        self.followers = plan.followers(model, start_pos_m)
        self.rules = [EnergyRule(cfg.guard, model) for _ in range(len(start_pos_m))]
        self.arc, self.arc_pts, self.arc_seg, self.L = arc_table(plan.cycle_m)

    def act_one(self, u: int, pos_m: np.ndarray, energy_j: float, slot: int) -> int:
        """The compass move of UAV u for `slot`, from its own position and battery."""
        pos = np.asarray(pos_m, dtype=np.float64)
        rule = self.rules[u]
        was_charging = rule.charging
        if rule.needs_charge(pos, energy_j):
            return rule.charge_move(pos, slot)
        if was_charging:  # recharged: rejoin the place the schedule has reached meanwhile
            self.followers[u] = self.rejoin(u, pos, slot)
        a = self.followers[u].act(pos)
        return 0 if a is None else a

    def rejoin(self, u: int, pos: np.ndarray, slot: int) -> PolylineFollower:
        """A route from `pos` to where UAV u's schedule will be when it gets there, then the cycle."""
        v = self.model.scenario.uav.speed_mps
        dt = self.model.scenario.time.slot_s
        tau = 0.0
        for _ in range(4):  # the schedule moves on while the UAV flies there
            flown_s = (slot - self.model.scenario.uav.takeoff_slots) * dt  # the schedule began at the takeoff
            i = int(np.searchsorted(self.arc, (self.plan.virtual_arc_m[u] + v * (flown_s + tau)) % self.L, side="right") - 1)
            tau = float(octagonal_length(self.arc_pts[i] - pos)) / v
        R = self.model.scenario.area.radius_m
        return PolylineFollower(
            np.stack([pos, self.arc_pts[i]]),
            self.model.step_m,
            self.model.center_m,
            R,
            cycle_m=self.plan.cycle_m,
            cycle_start=int((self.arc_seg[i] + 1) % len(self.plan.cycle_m)),
        )


def arc_table(cycle: np.ndarray, spacing_m: float = 2.5):
    """Points along the closed cycle every ~spacing_m of octagonal arc: (arc (M,), xy (M, 2), seg (M,))."""
    nxt = np.roll(cycle, -1, axis=0)
    seg_len = octagonal_length(nxt - cycle)
    arcs, pts, segs = [], [], []
    s0 = 0.0
    for i, (a, b, L) in enumerate(zip(cycle, nxt, seg_len, strict=True)):
        k = max(1, int(np.ceil(L / spacing_m)))
        f = np.arange(k) / k
        arcs.append(s0 + f * L)
        pts.append(a + f[:, None] * (b - a))
        segs.append(np.full(k, i))
        s0 += L
    return np.concatenate(arcs), np.concatenate(pts), np.concatenate(segs), s0
