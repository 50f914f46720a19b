"""Per-decision latency of the policy runtime on one thread: fix ingest + Kalman filter +
observation + actor + waypoint, as a vehicle's runtime does it every slot.

The runtime is fed a realistic picture first (the paper scenario's sensors in its table,
teammates, a battery reading); then each timed decision ingests one noisy fix and decides. Run
with `lbdsil bench runtime --policy policies/paper_mappo_tm.lbdpolicy`.
"""

from __future__ import annotations

import importlib.util
import time

import numpy as np

from policy_runtime.artifact import load_artifact
from policy_runtime.backends import onnxruntime_available
from policy_runtime.runtime import PolicyRuntime, RuntimeConfig
from world_model import Scenario, WorldModel


def _latencies_us(rt: PolicyRuntime, sc: Scenario, decisions: int, warmup: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    model = WorldModel.from_scenario(sc)
    sensors = model.sensor_layout(None)
    radius = sc.observation.radius_m
    for s, p in enumerate(sensors):
        rt.on_beacon(0.0, s, p, float(rng.uniform(0, 300)), True, radio=bool(np.hypot(*p) <= radius))
    for v in range(sc.uav.count):
        if v != rt.uav:
            rt.on_teammate(0.0, v, rng.uniform(-200, 200, 2), 0.5 * sc.uav.capacity_j, True)
    rt.on_battery(0.0, 0.6 * sc.uav.capacity_j)
    # fly a circle of radius 150 m at the UAV speed: fixes every slot with 2 m noise
    omega = sc.uav.speed_mps / 150.0
    out = np.empty(decisions)
    for i in range(warmup + decisions):
        t = (i + 1) * sc.time.slot_s
        pos = 150.0 * np.array([np.cos(omega * t), np.sin(omega * t)]) + rng.normal(0.0, 2.0, 2)
        start = time.perf_counter_ns()
        rt.on_fix(t, pos)
        rt.decide(t, i % sc.time.episode_slots)
        if i >= warmup:
            out[i - warmup] = (time.perf_counter_ns() - start) / 1000.0
    return out


def bench_runtime(policy: str, scenario: Scenario | None = None, decisions: int = 5000, warmup: int = 500, seed: int = 0) -> dict:
    """Latency per backend: TorchScript if torch is installed; ONNX Runtime if installed and in the
    artifact (a torch-free runtime install measures ONNX Runtime only)."""
    has_torch = importlib.util.find_spec("torch") is not None
    if has_torch:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
    results = []
    try:
        art = load_artifact(policy, scenario)
        backends = (["torchscript"] if has_torch else []) + (
            ["onnxruntime"] if art.onnx_graph(0) is not None and onnxruntime_available() else []
        )
        for backend in backends:
            rt = PolicyRuntime(art, 0, RuntimeConfig(backend=backend))
            lat = _latencies_us(rt, art.scenario, decisions, warmup, seed)
            p50, p99, p999 = np.percentile(lat, [50, 99, 99.9])
            results.append(
                {
                    "backend": backend,
                    "p50_us": round(float(p50), 1),
                    "p99_us": round(float(p99), 1),
                    "p99_9_us": round(float(p999), 1),
                    "max_us": round(float(lat.max()), 1),
                    "mean_us": round(float(lat.mean()), 1),
                }
            )
    finally:
        if has_torch:
            torch.set_num_threads(threads)
    return {"policy": policy, "decisions": decisions, "threads": 1, "results": results}
