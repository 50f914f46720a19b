"""The experiment loop shared by every learner: iterate, log, evaluate, checkpoint, resume.

One env-step = one slot of one env (all UAVs move); the budget `env_steps` is the same unit for
every algorithm. Outputs in `out/`: config.json, metrics.jsonl and metrics.csv (one row per
iteration), checkpoint.pt (latest) and best.pt (best deterministic evaluation without deaths).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from evaluation.evaluate import run_episodes
from world_model import BatchedEnv
from world_model.interface import check_interface
from world_model.scenario import ScenarioRef, parse_override

from . import registry
from .learner import load_checkpoint, save_checkpoint


@dataclass(frozen=True)
class TrainConfig:
    algo: str = field(metadata={"metavar": "ALGO"})
    """Algorithm name, one of training.registry.names(target_level=False)."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    algo_overrides: tuple[str, ...] = field(default=(), metadata={"flag": "--algo-set", "metavar": "KEY=VALUE"})
    """Algorithm config overrides (--algo-set lr_actor=3e-4)."""
    env_steps: int = 1_000_000
    """Budget in env-steps (slots x envs), rounded up to whole iterations: an iteration's rollout is
    one batch, never cut short (the summary says how many were flown)."""
    seed: int = 0
    """Seed of networks, sampling and (per-episode) layouts."""
    out: str = "runs/default"
    """Output directory."""
    resume: bool = False
    """Continue from out/checkpoint.pt."""
    eval_every: int = 5
    """Evaluate the deterministic policy every this many iterations (0 = only at the end)."""
    eval_episodes: int = 2
    """Episodes per evaluation (one batch, seed 10_000; the same layout unless per_episode)."""
    checkpoint_every: int = 5
    """Write out/checkpoint.pt every this many iterations."""
    threads: int = 0
    """torch CPU threads (0 = torch's default)."""
    progress: bool = True
    """Show a progress bar."""
    warm_start: str = ""
    """Imitate this observation-only teacher before PPO (e.g. heuristic:lead; '' = none; PPO learners)."""
    warm_start_rounds: int = 4
    """DAgger rounds of the warm start."""

    def validate(self) -> TrainConfig:
        if registry.get(self.algo).capabilities.target_level:
            raise ValueError(f"algo = {self.algo!r}: a target-level learner, trained with lbdsil fleet-train")
        self.scenario.validate()
        if self.env_steps < 1:
            raise ValueError(f"env_steps = {self.env_steps}: must be >= 1")
        if self.eval_every < 0 or self.checkpoint_every < 1 or self.eval_episodes < 1 or self.threads < 0:
            raise ValueError("eval_every >= 0, checkpoint_every >= 1, eval_episodes >= 1 and threads >= 0 are required")
        return self


def algo_config_dict(items: tuple[str, ...]) -> dict:
    data: dict = {}
    for item in items:
        path, value = parse_override(item)
        if len(path) != 1:
            raise ValueError(f"--algo-set {item!r}: algorithm fields are not nested")
        data[path[0]] = value
    return data


def _row(it: int, env_steps: int, wall: float, episodes, losses: dict, evaluation: dict | None) -> dict:
    mean = lambda xs: float(np.mean(xs)) if xs else math.nan  # noqa: E731
    row = {
        "iteration": it,
        "env_steps": env_steps,
        "wall_s": round(wall, 2),
        "episodes": len(episodes),
        "return": mean([e.episode_return for e in episodes]),
        "aoi_reward": mean([e.aoi_reward for e in episodes]),
        "energy_reward": mean([e.energy_reward for e in episodes]),
        "collection_reward": mean([e.collection_reward for e in episodes]),
        "peak_aoi_s": mean([e.peak_aoi_s for e in episodes]),
        "mean_aoi_s": mean([e.mean_aoi_s for e in episodes]),
        "deaths": mean([e.dead_uavs for e in episodes]),
        "eval_peak_aoi_s": evaluation["peak"] if evaluation else math.nan,
        "eval_deaths": evaluation["deaths"] if evaluation else math.nan,
        "eval_mean_aoi_s": evaluation["mean"] if evaluation else math.nan,
    }
    row.update({f"loss.{k}": v for k, v in losses.items()})
    return row


def _evaluation(learner, env: BatchedEnv) -> dict:
    """The greedy policy's mean peak AoI, deaths and mean AoI over the evaluation episodes."""
    eps = run_episodes(learner.policy(True), env, 10_000)
    return {
        "peak": float(np.mean([e.peak_aoi_s for e in eps])),
        "deaths": float(np.mean([e.dead_uavs for e in eps])),
        "mean": float(np.mean([e.mean_aoi_s for e in eps])),
    }


def _resume(cfg: TrainConfig, scenario, learner, ckpt_path: Path) -> dict:
    """The best evaluation so far: a resumed run's (its learner state loaded), else none yet."""
    best = {"peak": math.inf, "deaths": math.inf, "mean": math.inf}
    if cfg.resume:
        payload = load_checkpoint(ckpt_path)
        if payload["algo"] != cfg.algo:
            raise ValueError(f"{ckpt_path} holds a {payload['algo']} run, not {cfg.algo}")
        check_interface(payload["interface"], scenario, what=f"checkpoint {ckpt_path}")
        learner.load_state_dict(payload["learner"])
        best = payload.get("best", best)
    elif ckpt_path.exists():
        raise ValueError(f"{ckpt_path.parent} already holds a run: pass --resume to continue it or choose another --out")
    return best


def _warm_start(cfg: TrainConfig, scenario, learner, eval_env: BatchedEnv, out: Path) -> dict:
    """Imitation of `cfg.warm_start` before RL (warm_start.json, best.pt); its evaluation."""
    from .imitation import ImitationConfig, warm_start

    if not registry.get(cfg.algo).capabilities.warm_start:
        raise ValueError(
            f"--warm-start works with the PPO learners ({', '.join(registry.names(warm_start=True))}), not {cfg.algo}"
        )
    began = time.perf_counter()
    info = warm_start(
        learner,
        ImitationConfig(teacher=cfg.warm_start, rounds=cfg.warm_start_rounds),
        cfg.seed,
        log=lambda text: print(text, file=sys.stderr),
    )
    info["wall_s"] = round(time.perf_counter() - began, 2)
    best = _evaluation(learner, eval_env)
    (out / "warm_start.json").write_text(json.dumps(info | {"eval_after": best}, indent=2))
    save_checkpoint(out / "best.pt", cfg.algo, learner, scenario, {"best": best})
    return best


class _MetricsFiles:
    """metrics.jsonl and metrics.csv of a run, appended one row per iteration (flushed each time)."""

    def __init__(self, out: Path):
        self.out = out
        self.jsonl = open(out / "metrics.jsonl", "a")  # noqa: SIM115 (the run's life; closed in close())
        self.csv_file = None
        self.writer: csv.DictWriter | None = None

    def write(self, row: dict) -> None:
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()
        if self.writer is None:
            new = not (self.out / "metrics.csv").exists()
            self.csv_file = open(self.out / "metrics.csv", "a", newline="")  # noqa: SIM115
            self.writer = csv.DictWriter(self.csv_file, fieldnames=list(row), extrasaction="ignore")
            if new:
                self.writer.writeheader()
        self.writer.writerow(row)
        self.csv_file.flush()

    def close(self) -> None:
        self.jsonl.close()
        if self.csv_file is not None:
            self.csv_file.close()


def run(cfg: TrainConfig) -> dict:
    cfg.validate()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    scenario = cfg.scenario.load()
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    learner, algo_cfg = registry.make_learner(cfg.algo, scenario, algo_config_dict(cfg.algo_overrides), cfg.seed)
    best = _resume(cfg, scenario, learner, ckpt_path)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {"train": dataclasses.asdict(cfg), "algo_config": dataclasses.asdict(algo_cfg), "scenario": scenario.to_dict()},
            indent=2,
        )
    )
    eval_env = BatchedEnv(scenario, cfg.eval_episodes)
    if cfg.warm_start and not cfg.resume:
        best = _warm_start(cfg, scenario, learner, eval_env, out)
    log = _MetricsFiles(out)
    start = time.perf_counter()
    start_steps = learner.env_steps
    bar = tqdm(
        total=cfg.env_steps,
        initial=min(learner.env_steps, cfg.env_steps),
        unit="step",
        disable=not cfg.progress,
        dynamic_ncols=True,
    )
    try:
        while learner.env_steps < cfg.env_steps:
            before = learner.env_steps
            result = learner.iterate()
            it = learner.iteration
            done = learner.env_steps >= cfg.env_steps
            evaluation = None
            if (cfg.eval_every and it % cfg.eval_every == 0) or done:
                evaluation = _evaluation(learner, eval_env)
                # best = fewest deaths, then lowest peak AoI, then lowest mean AoI
                key = (evaluation["deaths"], evaluation["peak"], evaluation["mean"])
                if key < (best["deaths"], best["peak"], best.get("mean", math.inf)):
                    best = dict(evaluation)
                    save_checkpoint(out / "best.pt", cfg.algo, learner, scenario, {"best": best})
            row = _row(it, learner.env_steps, time.perf_counter() - start, result.episodes, result.losses, evaluation)
            log.write(row)
            if it % cfg.checkpoint_every == 0 or done:
                save_checkpoint(ckpt_path, cfg.algo, learner, scenario, {"best": best})
            elapsed = time.perf_counter() - start
            if cfg.progress and (before == start_steps or learner.env_steps > bar.total):  # whole iterations
                per_it = max(learner.env_steps - before, 1)
                bar.total = before + math.ceil(max(cfg.env_steps - before, 0) / per_it) * per_it
            bar.update(learner.env_steps - before)
            bar.set_postfix(
                {
                    "sps": f"{(learner.env_steps - start_steps) / max(elapsed, 1e-9):,.0f}",
                    "ret": f"{row['return']:.1f}",
                    "peakAoI": f"{row['peak_aoi_s']:.0f}",
                    **({"eval": f"{evaluation['peak']:.0f}"} if evaluation else {}),
                }
            )
    finally:
        bar.close()
        log.close()
    wall = time.perf_counter() - start
    return {
        "algo": cfg.algo,
        "out": str(out),
        "env_steps": learner.env_steps,
        "env_steps_budget": cfg.env_steps,
        "iterations": learner.iteration,
        "wall_time_s": round(wall, 1),
        "best_eval": best,
        "env_steps_per_s": (learner.env_steps - start_steps) / max(wall, 1e-9),
    }
