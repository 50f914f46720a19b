"""`make_brain`: the one place a policy argument becomes the `Brain` a runtime flies.

The paper policy's artifact flies its own scenario (or `scenario` if allowed); the fleet policy
and the heuristics fly the mission they are given, with the tour or fleet plan of a plan file
(`lbdsil plan`) when there is one, else with what the caller's planner (`fleet_brain.mission`)
plans at the start.
"""

from __future__ import annotations

from fleet_brain.mission import MissionPlanner
from fleet_brain.plan_file import load_cycle_plan, load_plan
from fleet_brain.teacher import TEACHER_POLICY, TEACHER_TARGETS
from world_model import Scenario

from .artifact import load_artifact
from .fleet_artifact import load_fleet_artifact
from .fleet_runtime import FleetBrain
from .planner import CycleBrain, planner_settings
from .runtime import Brain, PaperBrain, RuntimeConfig
from .spec import PolicySpec


def make_brain(
    spec: PolicySpec,
    scenario: Scenario | None,
    cfg: RuntimeConfig = RuntimeConfig(),
    plan: str = "",
    state_file: str = "",
    trusted_key: str | None = None,
    allow_scenario_change: bool = False,
    planner: MissionPlanner | None = None,
) -> Brain:
    """The brain of the policy `spec` names, for a runtime with `cfg` flying `scenario` (None: the
    paper artifact's own). `plan`: a plan file planned off the vehicle ('' = plan at start, with
    `planner`); `state_file`: where a fleet brain keeps its re-planned tour for a restart
    (`policy_runtime.tour_memory`); `trusted_key`: fly an artifact only if signed by this key."""
    if spec.is_heuristic:  # a planner: the plan is computed from the scenario
        if scenario is None:
            raise ValueError(f"--policy {spec.text} needs --scenario (the plan is computed from it)")
        if spec.text == TEACHER_POLICY:  # the fleet driver with the tour teacher, any fleet size
            tour = load_plan(plan, scenario, TEACHER_TARGETS) if plan else None
            return FleetBrain(None, scenario, tour, planner, state_file=state_file)
        # the fleet plan from the plan file (planned once off the vehicle), else computed when bound
        fleet_plan = load_cycle_plan(plan, scenario, planner_settings(cfg)) if plan else None
        return CycleBrain(spec.text, scenario, plan=fleet_plan, planner=planner)
    if spec.is_fleet:  # the fleet policy flies any scenario in its ranges
        if scenario is None:
            raise ValueError(f"--policy {spec.text} is a fleet policy: give the mission with --scenario")
        fleet = load_fleet_artifact(spec.text, scenario, trusted_key=trusted_key)
        tour = load_plan(plan, scenario, fleet.targets) if plan else None  # checked against the mission
        return FleetBrain(fleet, scenario, tour, planner, state_file=state_file)
    return PaperBrain(load_artifact(spec.text, scenario, allow_scenario_change=allow_scenario_change, trusted_key=trusted_key))
