"""A runtime that flies a non-learned planner (`heuristic:cycle`) instead of an exported actor.

The plan is a deterministic function of the scenario (sensor layout, start positions, physics),
so every runtime process computes the same fleet plan the evaluation computes, and then flies its
own UAV's part from its filtered position, its battery and the slot: no plan on the wire, no
teammate telemetry needed. Inputs, estimator and commands are those of `PolicyRuntime`.
"""

from __future__ import annotations

import numpy as np

from planning.cycle import CycleConfig, FleetController, plan_fleet
from world_model import Scenario
from world_model.dynamics import compass_moves

from .runtime import Command, PolicyRuntime, RuntimeConfig

PLANNERS = ("heuristic:cycle",)


class _NoActor:
    name = "planner"

    def reset(self) -> None:
        pass


class PlannerRuntime(PolicyRuntime):
    """`PolicyRuntime` whose decision is the planner's move for this UAV."""

    def __init__(self, planner: str, scenario: Scenario, uav_index: int, cfg: RuntimeConfig = RuntimeConfig(),
                 plan_cfg: CycleConfig = CycleConfig()):
        if planner not in PLANNERS:
            raise ValueError(f"planner {planner!r}: a runtime can fly {', '.join(PLANNERS)} or a .lbdpolicy file")
        self._init_inputs(scenario, uav_index, cfg)
        self.artifact = None
        self.step = _NoActor()
        self.planner, self.plan_cfg = planner, plan_cfg
        self.start_pos_m = self.model.start_pos_m.copy()
        self.plan = plan_fleet(scenario, self.model.sensor_layout(), self.start_pos_m, plan_cfg)
        self._new_controller()

    def _new_controller(self) -> None:
        self.controller = FleetController(self.plan, self.model, self.start_pos_m, self.plan_cfg)
        self._fresh = True

    def reset_memory(self) -> None:
        """A new mission or a reconnect: fly the plan from its start again."""
        self._new_controller()

    def warm_up(self) -> None:
        self._new_controller()     # the plan was computed (and its code compiled) in __init__

    def _choose(self, t_s: float, slot: int) -> Command:
        pos = np.asarray(self.est.position(t_s)[0], dtype=np.float64)
        energy = self.est.energy_j(t_s)
        if self._fresh and slot > 0:    # (re)started mid-mission: rejoin the schedule, not the start
            self.controller.followers[self.uav] = self.controller.rejoin(self.uav, pos, int(slot))
        self._fresh = False
        action = self.controller.act_one(self.uav, pos, float(energy), int(slot))
        here = pos.reshape(1, 1, 2)
        target, _, refused = compass_moves(self.model, here, self._alive_one, np.array([[action]]))
        if refused[0, 0]:
            self.counters["holds"] += 1
            return Command(slot, "hold", target[0, 0].copy(), self.scenario.uav.altitude_m, action, "geofence")
        return Command(slot, "move", target[0, 0].copy(), self.scenario.uav.altitude_m, action, "planner")

    def status(self) -> dict:
        return {"uav": self.uav, "stale_telemetry": self.stale, "fixes_rejected": self.est.rejected_total,
                "planner": self.planner, "plan_peak_s": self.plan.simulated_peak_s, "backend": "planner",
                **self.counters}
