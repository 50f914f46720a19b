"""Exploring starts: training episodes that begin with the UAVs spread over the flight area.

From the paper's start (all UAVs at the LBD site) a young policy never reaches the sensors near
the edge, so no training episode ever has a peak AoI below T and the peak term of the reward
carries no signal. Starting a fraction of the rollout envs from uniformly random positions lets
the learner see those states; evaluation always uses the scenario's start positions.
"""

from __future__ import annotations

import numpy as np

from world_model import BatchedEnv


def exploring_starts(env: BatchedEnv, fraction: float, seed: int) -> np.ndarray | None:
    """(B, U, 2) start positions: the scenario's, except round(fraction B) envs (chosen at random)
    whose UAVs start uniformly in the flight area. None when fraction is 0."""
    if fraction <= 0:
        return None
    B, U = env.num_envs, env.n_uav
    rng = np.random.default_rng(seed)
    start = np.broadcast_to(env.model.start_pos_m, (B, U, 2)).copy()
    rows = rng.choice(B, size=int(round(fraction * B)), replace=False)
    radius = env.scenario.area.radius_m * np.sqrt(rng.uniform(0.0, 1.0, (len(rows), U)))
    angle = rng.uniform(0.0, 2 * np.pi, (len(rows), U))
    start[rows] = env.model.center_m + np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    return start
