"""The paper's system model: scenario, physics, world dynamics, observation encoder, batched env.

Pure: no sockets, no wall clock, no plotting. Processes that add I/O live elsewhere.
"""

from .dynamics import (
                       ACTION_DIRECTIONS,
                       ACTION_NAMES,
                       HOLD_ACTION,
                       N_MOVES,
                       SlotEvents,
                       WorldModel,
                       WorldState,
                       advance_slot,
                       apply_moves,
)
from .env import BatchedEnv, StepResult
from .observation import OBS_LAYOUT_VERSION, ObservationLayout, encode_global_state, encode_observations
from .scenario import Scenario, load_scenario, scenario_from_dict

__all__ = [
    "ACTION_DIRECTIONS", "ACTION_NAMES", "BatchedEnv", "HOLD_ACTION", "N_MOVES", "OBS_LAYOUT_VERSION",
    "ObservationLayout", "Scenario", "SlotEvents", "StepResult", "WorldModel", "WorldState", "advance_slot",
    "apply_moves", "encode_global_state", "encode_observations", "load_scenario", "scenario_from_dict",
]
