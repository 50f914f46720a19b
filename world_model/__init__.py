"""The paper's system model: scenario, physics, world dynamics, observation encoder, batched env.

Pure: no sockets, no wall clock, no plotting. Processes that add I/O live elsewhere. The RL env
(`BatchedEnv`, `StepResult`: env.py with the rewards) is exported lazily: what flies imports the
model, the encoder and the scenario, never the env, unless it asks for it.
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
from .observation import OBS_LAYOUT_VERSION, ObservationLayout, encode_global_state, encode_observations
from .scenario import Scenario, load_scenario, scenario_from_dict

__all__ = [
    "ACTION_DIRECTIONS",
    "ACTION_NAMES",
    "HOLD_ACTION",
    "N_MOVES",
    "OBS_LAYOUT_VERSION",
    "BatchedEnv",
    "ObservationLayout",
    "Scenario",
    "SlotEvents",
    "StepResult",
    "WorldModel",
    "WorldState",
    "advance_slot",
    "apply_moves",
    "encode_global_state",
    "encode_observations",
    "load_scenario",
    "scenario_from_dict",
]


_LAZY = {"BatchedEnv": ".env", "StepResult": ".env"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
