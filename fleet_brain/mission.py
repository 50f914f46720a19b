"""What a runtime asks of the planner when it is given no plan file.

A fleet runtime flies its mission's tour and a `heuristic:cycle` runtime its fleet plan. Both are
planned off the vehicle (`lbdsil plan` writes a plan file, `fleet_brain.plan_file`) or, without
one, at the runtime's start by a `MissionPlanner` its caller hands in: the searches
(`planning.mission.SearchPlanner`) stay out of what flies, which only knows this protocol.
"""

from __future__ import annotations

from typing import Protocol

from world_model import Scenario, WorldModel

from .cycle_flight import CycleConfig, FleetPlan
from .driver import FleetTour
from .targets import TargetConfig

PLANNERS = ("heuristic:cycle",)
"""The planners a runtime flies by name (each flies its fleet plan: a plan file or planned at its start)."""


class MissionPlanner(Protocol):
    def tour(self, model: WorldModel, targets: TargetConfig) -> FleetTour:
        """The fleet's shared tour of the mission (its layout, flown from its start positions)."""

    def cycle_plan(self, scenario: Scenario, plan_cfg: CycleConfig) -> FleetPlan:
        """The cycle planner's fleet plan of the mission with these settings."""


def no_plan_error(policy: str) -> ValueError:
    """The error of a runtime that has neither a plan file nor a planner."""
    return ValueError(
        f"{policy}: no plan for this mission: give a plan file (`lbdsil plan`, then `--plan FILE`) or a planner "
        "(`lbdsil runtime` plans at its start)"
    )
