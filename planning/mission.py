"""`SearchPlanner`: the `fleet_brain.mission.MissionPlanner` a runtime is handed to plan its mission
at its start (`lbdsil runtime` without `--plan`), and what `lbdsil plan` writes to a plan file.

The searches are imported when first asked, so a runtime that flies a plan file never loads them
(nor LKH and the compiled kernels they bring).
"""

from __future__ import annotations

from fleet_brain.cycle_flight import CycleConfig, FleetPlan
from fleet_brain.driver import FleetTour
from fleet_brain.targets import TargetConfig
from world_model import Scenario, WorldModel

from .workers import PlanWorkers


class SearchPlanner:
    """The tour search (`planning.tours.mission_tour`) and the cycle planner (`planning.cycle.plan_fleet`),
    shared with `workers` (`planning.workers.PlanWorkers`) if given: the same results either way."""

    def __init__(self, workers: PlanWorkers | None = None):
        self.workers = workers

    def tour(self, model: WorldModel, targets: TargetConfig) -> FleetTour:
        from .tours import mission_tour

        return mission_tour(model, targets, self.workers)

    def cycle_plan(self, scenario: Scenario, plan_cfg: CycleConfig) -> FleetPlan:
        from .cycle import plan_fleet

        model = WorldModel.from_scenario(scenario)
        return plan_fleet(scenario, model.sensor_layout(), model.start_pos_m, plan_cfg, workers=self.workers)
