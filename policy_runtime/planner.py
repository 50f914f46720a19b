"""The brain that flies a non-learned planner (`heuristic:cycle`) instead of an exported actor.

The plan is a deterministic function of the scenario (sensor layout, start positions, physics),
so every runtime process computes the same fleet plan the evaluation computes (with the planner its
caller hands it, `fleet_brain.mission`), or loads it from a plan file computed once off the vehicle
(`lbdsil plan`, as `lbdsil launch` does), and then flies its
own UAV's part from its filtered position, its battery and the slot: no plan on the wire, no
teammate telemetry needed. `CycleBrain` decides; inputs, estimator and commands are those of its
`PolicyRuntime`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fleet_brain.cycle_flight import CycleConfig, FleetController, FleetPlan
from fleet_brain.mission import PLANNERS, MissionPlanner, no_plan_error
from world_model import Scenario
from world_model.physics import inside_area

from .runtime import Command, PolicyRuntime, RuntimeConfig

LOOKAHEAD_STEPS = 3
"""`RuntimeConfig.waypoints = "target"` (a free-running clock): each slot's compass move is sent as
a waypoint this many moves ahead in its direction, so that the autopilot flies the whole slot at v.
A waypoint of one move from a position estimate is reached early whenever the estimate lags the
vehicle, and a lost waypoint leaves it hovering for a slot: either way the UAV falls behind its
schedule for good (docs/results.md, "Design rules, measured"). The next slot's waypoint takes
over long before it is reached."""
AT_START_STEPS = 3.0
"""A first decision with the UAV within this many moves (v t_d) of its start position begins the
plan's join there (a ground start: the climb to H takes the first ~30 slots), not a rejoin."""


MARGIN_SIGMAS = 2.0
"""Fix sigmas added to the plan's tracking margins when a runtime flies on noisy fixes (`noise_margins`)."""


def noise_margins(plan_cfg: CycleConfig, fix_sigma_m: float) -> CycleConfig:
    """The plan's discs shrunk by the fix noise as well: a UAV flying on a position estimate strays
    from the planned chords by the estimate's error on top of the compass path's ~2 m, and a disc
    passed at its edge is missed for a whole lap; one sigma was not enough, two cost the model
    little (docs/results.md, "Design rules, measured"). Every runtime of a session is given the same noise, so all
    compute the same plan; without noise it is the evaluated one."""
    return dataclasses.replace(plan_cfg, margins_m=tuple(m + MARGIN_SIGMAS * fix_sigma_m for m in plan_cfg.margins_m))


def planner_settings(cfg: RuntimeConfig, plan_cfg: CycleConfig | None = None) -> CycleConfig:
    """The planner's settings a runtime with `cfg` plans with: `plan_cfg` (None: the defaults with
    the discs shrunk by the fix noise too, `noise_margins`), its energy guard budgeted for the wind.
    What a plan file planned off the vehicle must have been planned with."""
    if plan_cfg is None:
        plan_cfg = noise_margins(CycleConfig(), cfg.estimator.fix_sigma_m)
    return dataclasses.replace(plan_cfg, guard=plan_cfg.guard.in_wind(cfg.guard_wind_mps))


class CycleBrain:
    """The `heuristic:cycle` planner's move for this UAV, from the fleet plan of the mission."""

    def __init__(
        self,
        policy: str,
        scenario: Scenario,
        plan_cfg: CycleConfig | None = None,
        plan: FleetPlan | None = None,
        planner: MissionPlanner | None = None,
    ):
        """`policy`: the planner's name; `plan_cfg`: its settings (None: `planner_settings`' defaults
        for the runtime's estimator and wind); `plan`: the fleet plan computed with them off the
        vehicle (a plan file), None: computed by `planner` when bound to its runtime."""
        if policy not in PLANNERS:
            raise ValueError(f"planner {policy!r}: a runtime can fly {', '.join(PLANNERS)} or a .lbdpolicy file")
        if plan is None and planner is None:
            raise no_plan_error(policy)
        self.policy, self.scenario = policy, scenario
        self._plan_cfg, self._plan, self._planner = plan_cfg, plan, planner

    def bind(self, rt: PolicyRuntime) -> None:
        self.rt, self.model = rt, rt.model
        self.plan_cfg = planner_settings(rt.cfg, self._plan_cfg)
        self.start_pos_m = self.model.start_pos_m.copy()
        if self._plan is not None:
            self.plan = self._plan
        elif self._planner is not None:
            self.plan = self._planner.cycle_plan(self.scenario, self.plan_cfg)
        else:
            raise no_plan_error(self.policy)
        self.reset()

    def reset(self) -> None:
        """A new mission or a reconnect: fly the plan from its start again."""
        self.controller = FleetController(self.plan, self.model, self.start_pos_m, self.plan_cfg)
        self._fresh = True
        self.begin_slot = self.scenario.uav.takeoff_slots  # the slot this UAV's schedule counts from

    def warm_up(self) -> None:
        self.reset()  # the plan was computed (and its code compiled) when bound

    def choose(self, t_s: float, slot: int) -> Command:
        rt, u = self.rt, self.rt.uav
        pos = np.asarray(rt.est.position(t_s)[0], dtype=np.float64)
        energy = rt.est.energy_j(t_s)
        if self._fresh and slot > 0:
            if np.hypot(*(pos - self.start_pos_m[u])) <= AT_START_STEPS * self.model.step_m:
                # not begun (from the ground, the mission begins at H): the plan's join from the
                # start, its schedule counted from now. Rejoining the schedule of slot 0 instead sent
                # each UAV chasing a point ~30 s of flight ahead (298 s against 239 s in the model).
                self.begin_slot = int(slot)
            else:  # restarted mid-mission: rejoin the schedule, not the start
                self.controller.followers[u] = self.controller.rejoin(u, pos, int(slot))
        self._fresh = False
        # the env's slot had the UAV begun when the plan says (uav.takeoff_slots, whose schedule the
        # controller counts from), however late its own start really was
        plan_slot = int(slot) - self.begin_slot + self.scenario.uav.takeoff_slots
        action = self.controller.act_one(u, pos, float(energy), plan_slot)
        ahead = (lambda goal: self._ahead(pos, goal)) if rt.cfg.waypoints == "target" else None
        return rt._move_command(slot, pos.reshape(1, 1, 2), action, "planner", ahead=ahead)

    def _ahead(self, pos_m: np.ndarray, step_target_m: np.ndarray) -> np.ndarray:
        """The one-move waypoint carried `LOOKAHEAD_STEPS` moves ahead, as far as it stays inside
        the flight area (the autopilot refuses a waypoint outside it)."""
        step = step_target_m - pos_m
        for k in range(LOOKAHEAD_STEPS, 1, -1):
            p = pos_m + k * step
            if inside_area(p, self.model.center_m, self.scenario.area.radius_m):
                return p
        return step_target_m

    def on_teammate_target(self, t_s: float, index: int, target_m) -> bool:
        return True  # the plan needs no teammate telemetry

    def status(self) -> dict:
        return {"planner": self.policy, "plan_peak_s": self.plan.simulated_peak_s, "backend": "planner"}


def planner_policy_runtime(
    policy: str,
    scenario: Scenario,
    uav_index: int,
    cfg: RuntimeConfig = RuntimeConfig(),
    plan_cfg: CycleConfig | None = None,
    plan: FleetPlan | None = None,
    planner: MissionPlanner | None = None,
) -> PolicyRuntime:
    """The runtime of UAV `uav_index` flying the planner `policy` (`CycleBrain`): the plan given, or
    computed by `planner`."""
    return PolicyRuntime(CycleBrain(policy, scenario, plan_cfg, plan, planner), uav_index, cfg)
