"""`SearchPlanner`: the `fleet_brain.mission.MissionPlanner` a runtime is handed to plan its mission
at its start (`lbdsil runtime` without `--plan`), and what `lbdsil plan` writes to a plan file.

The searches are imported when first asked, so a runtime that flies a plan file never loads them
(nor LKH and the compiled kernels they bring).
"""

from __future__ import annotations

from fleet_brain.cycle_flight import CycleConfig, FleetPlan
from fleet_brain.driver import FleetTour, Replanner
from fleet_brain.targets import TargetConfig
from world_model import Scenario, WorldModel

from .workers import PlanWorkers


class SearchPlanner:
    """The tour search (`planning.tours.mission_tour`), the cycle planner (`planning.cycle.plan_fleet`)
    and the re-plan after a loss (`planning.replan`),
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

    def replanner(self, targets: TargetConfig) -> Replanner:
        return _FirstLossImport(targets)


class _FirstLossImport:
    """`planning.replan.TourReplanner`, imported at the first loss: a runtime that never loses a
    teammate never loads the searches (nor numba)."""

    def __init__(self, targets: TargetConfig):
        self.targets = targets
        self.replanner: Replanner | None = None

    def __call__(self, *args) -> FleetTour | None:
        if self.replanner is None:
            from .replan import TourReplanner

            self.replanner = TourReplanner(self.targets)
        return self.replanner(*args)
