"""Env throughput: agent-steps/s of the batched env (observations included) and of the bare kernel.

One agent-step = one UAV for one slot. Run with `lbdsil bench env --num-envs 1,64,1024,4096`.
"""

from __future__ import annotations

import time

import numpy as np

from world_model import BatchedEnv, Scenario, WorldState, advance_slot, apply_moves


def _measure(step, reset, min_time_s: float, min_steps: int, horizon: int) -> tuple[int, float]:
    reset()
    steps, t_in_episode = 0, 0
    start = time.perf_counter()
    while steps < min_steps or time.perf_counter() - start < min_time_s:
        if t_in_episode == horizon:
            reset()
            t_in_episode = 0
        step(steps)
        steps += 1
        t_in_episode += 1
    return steps, time.perf_counter() - start


def _bench_batch(scenario: Scenario, B: int, min_time_s: float, min_steps: int, seed: int) -> dict:
    """The env and its bare kernels (apply_moves + advance_slot) at B envs."""
    horizon = scenario.time.episode_slots
    env = BatchedEnv(scenario, B)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, env.n_actions, size=(64, B, env.n_uav))
    n, dt = _measure(lambda k: env.step(actions[k % 64]), lambda: env.reset(seed), min_time_s, min_steps, horizon)
    env_rate = n * B * env.n_uav / dt

    model = env.model
    holder: dict[str, WorldState] = {}
    start_state = WorldState.initial(model, env.layouts_for(seed))

    def kernel_reset() -> None:
        holder["w"] = start_state.copy()

    def kernel_step(k: int) -> None:
        w = holder["w"]
        pos, speed, _ = apply_moves(model, w, actions[k % 64])
        advance_slot(model, w, pos, speed)

    kn, kdt = _measure(kernel_step, kernel_reset, min_time_s, min_steps, horizon)
    kernel_rate = kn * B * env.n_uav / kdt
    return {
        "num_envs": B,
        "agent_steps_per_s": round(env_rate),
        "kernel_agent_steps_per_s": round(kernel_rate),
        "env_steps": n,
        "kernel_steps": kn,
        "env_vs_kernel": round(env_rate / kernel_rate, 3),
    }


def bench_env(scenario: Scenario, num_envs: list[int], min_time_s: float = 1.0, min_steps: int = 5, seed: int = 0) -> dict:
    results = [_bench_batch(scenario, B, min_time_s, min_steps, seed) for B in num_envs]
    return {
        "benchmark": "env",
        "scenario": scenario.name,
        "n_uav": scenario.uav.count,
        "n_sensor": scenario.sensors.count,
        "results": results,
    }
