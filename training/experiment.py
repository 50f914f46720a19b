"""Run the paper's comparison unattended: every algorithm x seed at one env-step budget, in
parallel training processes, then evaluate each final policy on the training layout and on
unseen layouts, and write `summary.json` and `summary.md` (mean ± std over seeds).

`lbdsil experiment --algos mappo-tm,mappo,matd3,maddpg --seeds 0,1,2 --env-steps 6000000
--parallel 2 --out runs/exp-paper`. Runs already complete in `out` are kept (rerun to resume
after a stop: unfinished runs continue from their checkpoint).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world_model import load_scenario

from .evaluate import evaluate
from .loading import load_policy


@dataclass(frozen=True)
class ExperimentConfig:
    algos: tuple[str, ...] = ("mappo-tm", "mappo", "matd3", "maddpg")
    """Algorithms to compare."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds per algorithm."""
    env_steps: int = 6_000_000
    """The same budget for every run."""
    scenario: str = "scenarios/paper.toml"
    """Scenario TOML file."""
    overrides: tuple[str, ...] = ()
    """Scenario --set overrides (applied to training and evaluation)."""
    parallel: int = 2
    """Training processes at once (each gets one torch thread)."""
    unseen_layouts: tuple[int, ...] = (101, 102, 103)
    """Sensor layout seeds never used in training."""
    out: str = "runs/experiment"
    """Output directory: one run directory per algorithm and seed, plus the summaries."""


def _done(run_dir: Path, budget: int) -> bool:
    metrics = run_dir / "metrics.jsonl"
    if not metrics.exists():
        return False
    lines = metrics.read_text().strip().splitlines()
    return bool(lines) and json.loads(lines[-1])["env_steps"] >= budget


def train_all(cfg: ExperimentConfig) -> list[Path]:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(a, s, out / f"{a}-s{s}") for a in cfg.algos for s in cfg.seeds]
    todo = [j for j in jobs if not _done(j[2], cfg.env_steps)]
    running: list[tuple[subprocess.Popen, object]] = []
    while todo or running:
        while todo and len(running) < cfg.parallel:
            algo, seed, run_dir = todo.pop(0)
            cmd = [sys.executable, "-m", "lbdsil.cli", "train", "--algo", algo, "--scenario", cfg.scenario,
                   "--env-steps", str(cfg.env_steps), "--seed", str(seed), "--out", str(run_dir), "--threads", "1",
                   "--no-progress"]
            cmd += [x for o in cfg.overrides for x in ("--set", o)]
            if (run_dir / "checkpoint.pt").exists():
                cmd.append("--resume")
            log = open(out / f"{run_dir.name}.log", "a")
            running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log))
        time.sleep(1.0)
        for proc, log in list(running):
            if proc.poll() is not None:
                log.close()
                running.remove((proc, log))
                if proc.returncode != 0:
                    raise RuntimeError(f"training failed (exit {proc.returncode}); see {log.name}")
    return [j[2] for j in jobs]


def summarise(cfg: ExperimentConfig, run_dirs: list[Path]) -> dict:
    sc = load_scenario(cfg.scenario, cfg.overrides)
    per_algo: dict[str, dict] = {}
    for run_dir in run_dirs:
        algo = json.loads((run_dir / "config.json").read_text())["train"]["algo"]
        policy = load_policy(str(run_dir / "checkpoint.pt"), sc)
        train_layout = evaluate(policy, sc, episodes=1)
        unseen = evaluate(policy, sc, episodes=1, layout_seeds=cfg.unseen_layouts)
        a = per_algo.setdefault(algo, {"peak": [], "peak_unseen": [], "mean": [], "deaths": []})
        a["peak"].append(train_layout["peak_aoi_s"]["mean"])
        a["peak_unseen"].append(unseen["peak_aoi_s"]["mean"])
        a["mean"].append(train_layout["mean_aoi_s"]["mean"])
        a["deaths"].append(train_layout["dead_uavs"] + unseen["dead_uavs"])
    for name in ("heuristic:greedy", "heuristic:tour"):
        pol = load_policy(name, sc)
        per_algo[name] = {"peak": [evaluate(pol, sc, episodes=1)["peak_aoi_s"]["mean"]],
                          "peak_unseen": [evaluate(pol, sc, episodes=1, layout_seeds=cfg.unseen_layouts)["peak_aoi_s"]["mean"]],
                          "mean": [evaluate(pol, sc, episodes=1)["mean_aoi_s"]["mean"]], "deaths": [0]}
    summary = {"env_steps": cfg.env_steps, "seeds": list(cfg.seeds), "results": {
        k: {m: {"mean": float(np.mean(v)), "std": float(np.std(v)), "values": v} for m, v in d.items()}
        for k, d in per_algo.items()}}
    out = Path(cfg.out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    rows = ["| policy | peak AoI, training layout (s) | peak AoI, unseen layouts (s) | mean AoI (s) | deaths |",
            "|---|---:|---:|---:|---:|"]
    for k, d in summary["results"].items():
        rows.append(f"| {k} | {d['peak']['mean']:.0f} ± {d['peak']['std']:.0f} | {d['peak_unseen']['mean']:.0f} ± "
                    f"{d['peak_unseen']['std']:.0f} | {d['mean']['mean']:.1f} ± {d['mean']['std']:.1f} | "
                    f"{sum(d['deaths']['values'])} |")
    (out / "summary.md").write_text("\n".join(rows) + "\n")
    return summary


def run(cfg: ExperimentConfig) -> dict:
    if cfg.parallel < 1 or cfg.env_steps < 1 or not cfg.algos or not cfg.seeds:
        raise ValueError("parallel >= 1, env_steps >= 1 and at least one algorithm and seed are required")
    return summarise(cfg, train_all(cfg))
