"""Training throughput: agent-steps/s of each learner, collection and learning included.

Off-policy learners are first filled past `learning_starts`, so the timed iterations update.
Run with `lbdsil bench train` (every registered algorithm; `--algo mappo-tm,fleet` for some).
"""

from __future__ import annotations

import time

from training import registry
from world_model import Scenario


def bench_fleet(scenario: Scenario, iterations: int, seed: int) -> list[dict]:
    """The fleet policy's trainer, imitation and PPO iterations timed apart. Worlds are drawn from
    the default ranges (2-8 UAVs, 30-100 sensors): a decision is one UAV choosing its next target."""
    spec = registry.get("fleet")
    cfg = spec.config_cls(imitation_iters=iterations, ppo_iters=iterations)
    tr = spec.learner_cls(scenario, cfg, seed)
    tr.imitation_step()  # compile and warm up the encoder and the tour solver
    out = []
    for phase, step in (("imitation", tr.imitation_step), ("ppo", tr.ppo_step)):
        s0, d0 = tr.env_steps, tr.decisions
        agents = 0
        start = time.perf_counter()
        for _ in range(iterations):
            row = step()
            agents += row["uavs"] * cfg.num_envs * scenario.time.episode_slots
        dt = time.perf_counter() - start
        out.append(
            {
                "algo": f"fleet ({phase})",
                "agent_steps_per_s": round(agents / dt),
                "env_steps_per_s": round((tr.env_steps - s0) / dt),
                "decisions_per_s": round((tr.decisions - d0) / dt),
                "iterations": iterations,
                "warmup_iterations": 1,
                "num_envs": cfg.num_envs,
                "seconds": round(dt, 2),
            }
        )
    return out


def bench_train(scenario: Scenario, algos: list[str], iterations: int = 2, seed: int = 0) -> dict:
    results = []
    for algo in algos:
        if registry.get(algo).capabilities.target_level:
            results += bench_fleet(scenario, iterations, seed)
            continue
        learner, cfg = registry.make_learner(algo, scenario, None, seed)
        fills_replay = not registry.get(algo).capabilities.on_policy
        warm = 0
        while fills_replay and learner.replay.size < cfg.learning_starts:
            learner.iterate()
            warm += 1
        steps0 = learner.env_steps
        start = time.perf_counter()
        for _ in range(iterations):
            learner.iterate()
        dt = time.perf_counter() - start
        env_steps = learner.env_steps - steps0
        results.append(
            {
                "algo": algo,
                "agent_steps_per_s": round(env_steps * scenario.uav.count / dt),
                "env_steps_per_s": round(env_steps / dt),
                "iterations": iterations,
                "warmup_iterations": warm,
                "num_envs": cfg.num_envs,
                "seconds": round(dt, 2),
            }
        )
    return {"benchmark": "train", "scenario": scenario.name, "results": results}
