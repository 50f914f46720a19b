"""Training throughput: agent-steps/s of each learner, collection and learning included.

Off-policy learners are first filled past `learning_starts`, so the timed iterations update.
Run with `lbdsil bench train --algo mappo-tm,mappo,matd3,maddpg`.
"""

from __future__ import annotations

import time

from training.registry import make_learner
from world_model import Scenario


def bench_train(scenario: Scenario, algos: list[str], iterations: int = 2, seed: int = 0) -> dict:
    results = []
    for algo in algos:
        learner, cfg = make_learner(algo, scenario, None, seed)
        warm = 0
        while getattr(learner, "replay", None) is not None and learner.replay.size < cfg.learning_starts:
            learner.iterate()
            warm += 1
        steps0 = learner.env_steps
        start = time.perf_counter()
        for _ in range(iterations):
            learner.iterate()
        dt = time.perf_counter() - start
        env_steps = learner.env_steps - steps0
        results.append({"algo": algo, "agent_steps_per_s": round(env_steps * scenario.uav.count / dt),
                        "env_steps_per_s": round(env_steps / dt), "iterations": iterations,
                        "warmup_iterations": warm, "num_envs": cfg.num_envs, "seconds": round(dt, 2)})
    return {"benchmark": "train", "scenario": scenario.name, "results": results}
