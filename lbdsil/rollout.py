"""`lbdsil rollout`: a few episodes of the batched env with a trivial built-in policy (demo, smoke)."""

from __future__ import annotations

import time

import numpy as np

from evaluation.evaluate import summarise
from world_model import HOLD_ACTION, BatchedEnv, Scenario


def rollout(sc: Scenario, policy: str = "random", episodes: int = 4, seed: int = 0) -> dict:
    if episodes < 1:
        raise ValueError(f"--episodes = {episodes}: must be >= 1")
    if policy == "hold" and not sc.actions.allow_hold:
        raise ValueError("--policy hold needs the hold action: add --set actions.allow_hold=true")
    env = BatchedEnv(sc, episodes)
    rng = np.random.default_rng(seed)
    res = env.reset(seed)
    start = time.perf_counter()
    while not res.done.all():
        if policy == "random":
            actions = rng.integers(0, env.n_actions, size=(episodes, env.n_uav))
        elif policy == "hold":
            actions = np.full((episodes, env.n_uav), HOLD_ACTION)
        else:
            raise ValueError(f"unknown policy {policy!r}")
        res = env.step(actions)
    elapsed = time.perf_counter() - start
    stats = [env.metrics.stats(env.world, sc.uav.capacity_j, b) for b in range(episodes)]
    return summarise(
        policy,
        stats,
        scenario=sc.name,
        slots=sc.time.episode_slots,
        agent_steps_per_s=sc.time.episode_slots * episodes * env.n_uav / elapsed,
    )
