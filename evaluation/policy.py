"""The interface every controller implements, learned or not, so that one evaluation loop serves all."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from world_model import ACTION_DIRECTIONS, N_MOVES, BatchedEnv, StepResult


class Policy(Protocol):
    name: str

    def reset(self, env: BatchedEnv) -> None:
        """Called after `env.reset`, before the first `act` of an episode."""

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        """(B, U) action indices for the current slot."""


def heading_action(delta_xy: np.ndarray, n_moves: int = N_MOVES) -> np.ndarray:
    """Compass move whose direction is closest to `delta_xy` (..., 2); ties go to the lower index."""
    dirs = ACTION_DIRECTIONS[:n_moves]
    return np.argmax(delta_xy @ dirs.T, axis=-1)
