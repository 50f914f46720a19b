"""One evaluation loop for every controller: heuristics, checkpoints and exported artifacts."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from world_model import BatchedEnv, Scenario, StepResult
from world_model.metrics import EpisodeStats

from .config import EvaluationConfig
from .policy import Policy


class EpisodeTracker:
    """Accumulates per-episode reward sums over slots (the env's `EpisodeMetrics` keeps the rest);
    `finish` turns the last step into stats."""

    def __init__(self, num_envs: int):
        self.sums = {k: np.zeros(num_envs) for k in ("total", "aoi", "penalty", "collection")}

    def add(self, res: StepResult) -> None:
        self.sums["total"] += res.reward.sum(axis=1)
        self.sums["aoi"] += res.parts.aoi.sum(axis=1)
        self.sums["penalty"] += res.parts.penalty.sum(axis=1)
        self.sums["collection"] += res.parts.collection.sum(axis=1)

    def finish(self, env: BatchedEnv, res: StepResult, peak_from_slot: int | None = None) -> list[EpisodeStats]:
        s = self.sums
        return [
            env.metrics.stats(
                env.world,
                env.scenario.uav.capacity_j,
                b,
                rewards={
                    "episode_return": float(s["total"][b]),
                    "aoi_reward": float(s["aoi"][b]),
                    "energy_reward": float(s["penalty"][b]),
                    "collection_reward": float(s["collection"][b]),
                },
                from_slot=peak_from_slot,
            )
            for b in range(env.num_envs)
        ]


def run_episodes(policy: Policy, env: BatchedEnv, seed: int, peak_from_slot: int | None = None) -> list[EpisodeStats]:
    """Run one episode in each of the env's B copies with `policy`; returns B stats (with the peak
    over the slots from `peak_from_slot` on, if given)."""
    res = env.reset(seed)
    policy.reset(env)
    tracker = EpisodeTracker(env.num_envs)
    while not res.done.all():
        res = env.step(policy.act(env, res))
        tracker.add(res)
    return tracker.finish(env, res, peak_from_slot)


def _mean_std(values: list[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "per_episode": a.tolist()}


def summarise(name: str, stats: list[EpisodeStats], **extra) -> dict:
    """The evaluation JSON over episodes in the one episode schema (`world_model.metrics`): what
    `lbdsil evaluate` and `lbdsil rollout` print. Reward sums appear when the episodes have them."""
    peak = _mean_std([s.peak_aoi_s for s in stats])
    mean = _mean_std([s.mean_aoi_s for s in stats])
    mean.pop("per_episode")
    out = {
        "policy": name,
        "episodes": len(stats),
        "peak_aoi_s": peak,
        "mean_aoi_s": mean,
        "min_battery_fraction": float(min(s.min_battery_fraction for s in stats)),
        "dead_uavs": int(sum(s.dead_uavs for s in stats)),
        "lost_uavs": int(sum(s.lost_uavs for s in stats)),
        "sensors_never_collected": int(sum(s.sensors_never_collected for s in stats)),
        "episodes_not_covering": int(sum(s.sensors_never_collected > 0 for s in stats)),
        "collisions": int(sum(s.collisions for s in stats)),
        "geofence_refusals": int(sum(s.geofence_refusals for s in stats)),
        "energy_used_j": float(np.mean([s.energy_used_j for s in stats])),
        "energy_received_j": float(np.mean([s.energy_received_j for s in stats])),
    }
    if stats and all(s.peak_aoi_window_s is not None for s in stats):
        out["peak_aoi_window_s"] = _mean_std([s.peak_aoi_window_s for s in stats])
    if all(s.energy_reward is not None for s in stats):
        out["energy_reward"] = _mean_std([s.energy_reward for s in stats])
        out["energy_reward"].pop("per_episode")
        out["episode_return"] = float(np.mean([s.episode_return for s in stats]))
    out.update(extra)
    return out


def evaluate(
    policy: Policy,
    scenario: Scenario,
    episodes: int = 4,
    seeds: tuple[int, ...] = (0,),
    layout_seeds: tuple[int, ...] | None = None,
    bound: bool = False,
    peak_from_slot: int | None = None,
) -> dict:
    """Evaluate `policy` for `episodes` episodes per seed (and per sensor layout, if given).
    With `peak_from_slot`, the report also holds `peak_aoi_window_s`: the peak over the slots from
    it on (after a UAV is lost there, say).

    With `bound`, the report also holds the proven lower bound on peak AoI of every layout flown
    (`planning.bound`), its mean `lower_bound_s` and the policy's `ratio_to_bound` (mean peak /
    mean bound; 1 would be optimal). The arguments are checked as an `EvaluationConfig`."""
    EvaluationConfig(episodes, tuple(seeds), tuple(layout_seeds or ()), bound, peak_from_slot).validate()
    if peak_from_slot is not None and not 0 <= peak_from_slot < scenario.time.episode_slots:
        raise ValueError(f"peak_from_slot = {peak_from_slot}: must lie in [0, {scenario.time.episode_slots})")
    layouts = [None] if not layout_seeds else list(layout_seeds)
    stats: list[EpisodeStats] = []
    per_layout = {}
    bounds: dict[bytes, float] = {}
    if bound:
        from planning.bound import peak_aoi_lower_bound
    start = time.perf_counter()
    for layout in layouts:
        sc = (
            scenario
            if layout is None
            else dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, layout_seed=int(layout))).validate()
        )
        env = BatchedEnv(sc, episodes)
        got = []
        for seed in seeds:
            got += run_episodes(policy, env, seed, peak_from_slot)
            if bound:
                for lay in env.world.sensor_pos_m:
                    key = lay.tobytes()
                    if key not in bounds:
                        bounds[key] = peak_aoi_lower_bound(sc, lay).lower_bound_s  # from the start positions
        stats += got
        if layout is not None:
            per_layout[str(layout)] = float(np.mean([s.peak_aoi_s for s in got]))
    extra = {
        "scenario": scenario.name,
        "eta_le": scenario.laser.efficiency,
        "seeds": list(seeds),
        **({} if peak_from_slot is None else {"peak_from_slot": peak_from_slot}),
        "wall_time_s": round(time.perf_counter() - start, 3),
    }
    if per_layout:
        extra["peak_aoi_s_per_layout"] = per_layout
    if bound:
        extra["lower_bound_s"] = float(np.mean(list(bounds.values())))
        extra["ratio_to_bound"] = float(np.mean([s.peak_aoi_s for s in stats]) / extra["lower_bound_s"])
        if per_layout:
            extra["lower_bound_s_per_layout"] = dict(zip(per_layout, bounds.values(), strict=True))
    return summarise(getattr(policy, "name", type(policy).__name__), stats, **extra)
