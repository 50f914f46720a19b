"""Run the paper's comparison unattended: every algorithm x seed at one env-step budget, in
parallel training processes, then evaluate each final policy on the training layout and on
unseen layouts, and write `summary.json` and `summary.md` (mean ± std over seeds).

`lbdsil experiment --seeds 0,1,2 --env-steps 6000000 --parallel 2 --out runs/exp-paper` trains
every registered algorithm (`--algos mappo-tm,mappo` for some). Runs already complete in `out` are
kept (rerun to resume after a stop: unfinished runs continue from their checkpoint), and so are
the baselines' figures (`baselines.json`, while the scenario and layouts match). `--backend ray`
trains the same runs as Ray tasks, on this machine or on a cluster (training/experiment_ray.py).

Each run is reported twice: its final policy (`checkpoint.pt`, the honest number) and its
`best.pt` (best periodic evaluation on the training layout, so only its unseen-layout numbers are
free of selection). Wall time includes the warm start when there is one.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from evaluation.evaluate import evaluate
from planning.bound import lower_bounds
from world_model.interface import scenario_digest
from world_model.scenario import ScenarioRef, to_plain_dict

from .loading import load_policy
from .registry import get, names
from .train import TrainConfig


@dataclass(frozen=True)
class ExperimentConfig:
    algos: tuple[str, ...] = field(default=names(target_level=False), metadata={"csv": True, "metavar": "ALGO,ALGO,..."})
    """Algorithms to compare (training.registry names; default: all but the target-level fleet trainer)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds per algorithm."""
    env_steps: int = 6_000_000
    """The same budget for every run."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario (TOML file and overrides) of training and evaluation."""
    parallel: int = 2
    """Training runs at once (each one process with one torch thread; with backend ray, one CPU each)."""
    unseen_layouts: tuple[int, ...] = (101, 102, 103)
    """Sensor layout seeds never used in training."""
    out: str = "runs/experiment"
    """Output directory: one run directory per algorithm and seed, plus the summaries."""
    warm_start: str = ""
    """Teacher of a DAgger warm start for every run (PPO learners only), e.g. heuristic:lead."""
    warm_start_rounds: int = 4
    """DAgger rounds of the warm start."""
    algo_overrides: tuple[str, ...] = field(default=(), metadata={"flag": "--algo-set", "metavar": "KEY=VALUE"})
    """Algorithm config overrides (KEY=VALUE) for every run."""
    baselines: tuple[str, ...] = field(
        default=("heuristic:cycle", "heuristic:tour", "heuristic:greedy", "heuristic:lead"),
        metadata={"csv": True, "metavar": "POLICY,POLICY,..."},
    )
    """Non-learned policies evaluated beside the runs."""
    backend: str = field(default="local", metadata={"choices": ("local", "ray"), "metavar": "local|ray"})
    """Where the runs train: local (processes on this machine) or ray (one Ray task per run; pip install "lbdsil[ray]")."""
    address: str = field(default="", metadata={"metavar": "auto|HOST:PORT"})
    """Ray cluster of backend ray: auto (the one `ray start --head` started on this machine) or HOST:PORT; empty: a
    Ray instance started for the experiment with `parallel` CPUs. On several nodes `out` and the scenario file must be
    on a filesystem every node shares."""

    def validate(self) -> ExperimentConfig:
        self.scenario.validate()
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend = {self.backend!r}: use local or ray")
        if self.address and self.backend != "ray":
            raise ValueError(f"address = {self.address!r}: a Ray cluster address needs backend ray")
        host, _, port = self.address.rpartition(":")
        if self.address not in ("", "auto") and not (host and port.isdigit() and 0 < int(port) < 65536):
            raise ValueError(f"address = {self.address!r}: use auto or HOST:PORT, e.g. 127.0.0.1:6380")
        if self.backend == "ray" and importlib.util.find_spec("ray") is None:
            raise ValueError(f'backend = {self.backend!r}: ray is not installed (pip install "lbdsil[ray]")')
        if self.parallel < 1:
            raise ValueError(f"parallel = {self.parallel}: must be >= 1")
        if self.env_steps < 1:
            raise ValueError(f"env_steps = {self.env_steps}: must be >= 1")
        if not self.algos or not self.seeds:
            raise ValueError("give at least one algorithm and one seed")
        for algo in self.algos:  # an unknown name fails here, not in a training process after other runs
            if get(algo).capabilities.target_level:
                raise ValueError(f"algos: {algo} is trained with lbdsil fleet-train, not in an experiment")
        if self.warm_start and (bad := sorted({a for a in self.algos if not get(a).capabilities.warm_start})):
            raise ValueError(f"warm_start works with {' and '.join(names(warm_start=True))} only, not {bad}")
        if self.warm_start_rounds < 1:
            raise ValueError(f"warm_start_rounds = {self.warm_start_rounds}: must be >= 1")
        return self


def _done(run_dir: Path, budget: int) -> bool:
    metrics = run_dir / "metrics.jsonl"
    if not metrics.exists():
        return False
    lines = metrics.read_text().strip().splitlines()
    return bool(lines) and json.loads(lines[-1])["env_steps"] >= budget


def run_name(algo: str, seed: int) -> str:
    return f"{algo}-s{seed}"


def train_config(cfg: ExperimentConfig, algo: str, seed: int) -> TrainConfig:
    """The training of one run of the grid, the same on every backend: one torch thread, no
    progress bar, resumed when the run left a checkpoint (decided when the run starts)."""
    run_dir = Path(cfg.out) / run_name(algo, seed)
    return TrainConfig(
        algo=algo,
        scenario=cfg.scenario,
        algo_overrides=cfg.algo_overrides,
        env_steps=cfg.env_steps,
        seed=seed,
        out=str(run_dir),
        threads=1,
        progress=False,
        warm_start=cfg.warm_start,
        warm_start_rounds=cfg.warm_start_rounds,
        resume=(run_dir / "checkpoint.pt").exists(),
    ).validate()


def start_run(cfg: ExperimentConfig, algo: str, seed: int) -> tuple[subprocess.Popen, IO[str]]:
    """Start one run's `lbdsil train --config` process (this Python's), its output appended to
    out/NAME.log; returns the process and the open log."""
    out = Path(cfg.out)
    name = run_name(algo, seed)
    # the run's config in a file: no command line assembled by hand
    spec = out / f"{name}.config.json"
    spec.write_text(json.dumps(to_plain_dict(train_config(cfg, algo, seed)), indent=2))
    cmd = [sys.executable, "-m", "lbdsil.cli", "train", "--config", str(spec)]
    log = open(out / f"{name}.log", "a")  # noqa: SIM115 (the run's life; the caller closes it)
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log


def _train_local(cfg: ExperimentConfig, todo: list[tuple[str, int]]) -> None:
    running: list[tuple[subprocess.Popen, IO[str]]] = []
    while todo or running:
        while todo and len(running) < cfg.parallel:
            running.append(start_run(cfg, *todo.pop(0)))
        time.sleep(0.2)
        for proc, log in list(running):
            if proc.poll() is not None:
                log.close()
                running.remove((proc, log))
                if proc.returncode != 0:
                    raise RuntimeError(f"training failed (exit {proc.returncode}); see {log.name}")


def _absolute_paths(cfg: ExperimentConfig) -> ExperimentConfig:
    """`cfg` with absolute `out` and scenario file: a Ray worker may start anywhere, on any node.
    (os.path.abspath keeps symlinks: a shared mount is named the same on every node, its target may not be.)"""
    scenario = dataclasses.replace(cfg.scenario, path=os.path.abspath(cfg.scenario.path) if cfg.scenario.path else "")
    return dataclasses.replace(cfg, out=os.path.abspath(cfg.out), scenario=scenario)


def train_all(cfg: ExperimentConfig) -> list[Path]:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [(a, s) for a in cfg.algos for s in cfg.seeds if not _done(out / run_name(a, s), cfg.env_steps)]
    if cfg.backend == "ray":
        from .experiment_ray import train_on_ray

        shared = _absolute_paths(cfg)
        train_on_ray(
            [(run_name(a, s), functools.partial(start_run, shared, a, s)) for a, s in todo],
            address=cfg.address,
            parallel=cfg.parallel,
        )
    else:
        _train_local(cfg, todo)
    return [out / run_name(a, s) for a in cfg.algos for s in cfg.seeds]


def run_timing(run_dir: Path, target_peak_s: float) -> dict:
    """Wall time, throughput and the time until the periodic evaluation first beat `target_peak_s`
    with no deaths. The warm start's time (from warm_start.json) is added when there is one."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    warm = run_dir / "warm_start.json"
    warm_s = 0.0
    if warm.exists():  # runs before "wall_s" was recorded: config.json is written just before the warm start
        warm_s = json.loads(warm.read_text()).get("wall_s", warm.stat().st_mtime - (run_dir / "config.json").stat().st_mtime)
    # wall_s restarts at 0 on --resume: accumulate over segments
    offset, prev, walls = 0.0, 0.0, []
    for r in rows:
        if r["wall_s"] < prev:
            offset += prev
        prev = r["wall_s"]
        walls.append(offset + r["wall_s"])
    beat = next(
        (warm_s + w for r, w in zip(rows, walls, strict=True) if r["eval_deaths"] == 0 and r["eval_peak_aoi_s"] < target_peak_s),
        None,
    )
    total = warm_s + walls[-1]
    return {
        "wall_s": round(total, 1),
        "warm_start_s": round(warm_s, 1),
        "env_steps": rows[-1]["env_steps"],
        "env_steps_per_s": round(rows[-1]["env_steps"] / max(walls[-1], 1e-9), 1),
        "time_to_beat_s": None if beat is None else round(beat, 1),
    }


def _evaluate_both(policy, sc, unseen: tuple[int, ...]) -> dict:
    train_layout = evaluate(policy, sc, episodes=1)
    other = evaluate(policy, sc, episodes=1, layout_seeds=unseen)
    return {
        "peak": train_layout["peak_aoi_s"]["mean"],
        "mean": train_layout["mean_aoi_s"]["mean"],
        "deaths": train_layout["dead_uavs"],
        "peak_unseen": other["peak_aoi_s"]["mean"],
        "peak_unseen_per_layout": other["peak_aoi_s_per_layout"],
        "mean_unseen": other["mean_aoi_s"]["mean"],
        "deaths_unseen": other["dead_uavs"],
    }


def _stats(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "values": values}


def yardsticks(cfg: ExperimentConfig, sc) -> tuple[dict, list[dict]]:
    """The baselines' figures and the lower bounds. They depend on the scenario, the layouts and the
    (deterministic) baselines only, and the cycle planner takes seconds per layout, so they are kept
    in `out/baselines.json` and reused while those match (delete the file to evaluate them again)."""
    key = {
        "scenario_digest": scenario_digest(sc),
        "unseen_layouts": [int(x) for x in cfg.unseen_layouts],
        "baselines": list(cfg.baselines),
    }
    path = Path(cfg.out) / "baselines.json"
    try:
        kept = json.loads(path.read_text())
        if kept.get("key") == key:
            return kept["baselines"], kept["bounds"]
    except (OSError, ValueError, AttributeError, KeyError):
        pass  # none yet, or unreadable: evaluate afresh
    baselines = {name: _evaluate_both(load_policy(name, sc), sc, cfg.unseen_layouts) for name in cfg.baselines}
    bounds = lower_bounds(sc, (sc.sensors.layout_seed, *cfg.unseen_layouts))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"key": key, "baselines": baselines, "bounds": bounds}, indent=2))
    return baselines, bounds


def summarise(cfg: ExperimentConfig, run_dirs: list[Path]) -> dict:
    sc = cfg.scenario.load()
    baselines, bounds = yardsticks(cfg, sc)
    bound = {
        "peak": bounds[0]["lower_bound_s"],
        "peak_unseen": float(np.mean([b["lower_bound_s"] for b in bounds[1:]])),
        "per_layout": bounds,
    }
    target = baselines.get("heuristic:greedy", {}).get("peak", float("-inf"))
    runs: dict[str, dict] = {}
    per_algo: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        algo = json.loads((run_dir / "config.json").read_text())["train"]["algo"]
        entry = {
            "algo": algo,
            **run_timing(run_dir, target),
            "final": _evaluate_both(load_policy(str(run_dir / "checkpoint.pt"), sc), sc, cfg.unseen_layouts),
        }
        if (run_dir / "best.pt").exists():
            entry["best"] = _evaluate_both(load_policy(str(run_dir / "best.pt"), sc), sc, cfg.unseen_layouts)
        runs[run_dir.name] = entry
        per_algo.setdefault(algo, []).append(entry)
    results = {}
    for algo, entries in per_algo.items():
        results[algo] = {
            which: {
                m: _stats([e[which][m] for e in entries])
                for m in ("peak", "peak_unseen", "mean", "mean_unseen", "deaths", "deaths_unseen")
            }
            for which in ("final", "best")
            if all(which in e for e in entries)
        }
        results[algo]["wall_s"] = _stats([e["wall_s"] for e in entries])
    summary = {
        "env_steps": cfg.env_steps,
        "seeds": list(cfg.seeds),
        "overrides": list(cfg.scenario.overrides),
        "algo_overrides": list(cfg.algo_overrides),
        "warm_start": cfg.warm_start,
        "eta_le": sc.laser.efficiency,
        "lower_bound": bound,
        "baselines": baselines,
        "runs": runs,
        "results": results,
    }
    out = Path(cfg.out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.md").write_text(summary_markdown(summary))
    return summary


def summary_markdown(summary: dict) -> str:
    """Tables of one experiment: per algorithm (mean ± std over seeds), per run, and the baselines."""

    def pm(d: dict, fmt: str = ".0f") -> str:
        return f"{d['mean']:{fmt}} ± {d['std']:{fmt}}"

    lb = summary.get("lower_bound")

    def ratio(peak: float, key: str) -> str:
        return f" ({peak / lb[key]:.2f}x)" if lb else ""

    rows = [
        f"Budget {summary['env_steps']:,} env-steps per run, seeds {summary['seeds']}, "
        f"eta_le = {summary['eta_le']}"
        + (f", warm start {summary['warm_start']}" if summary["warm_start"] else "")
        + (f", {' '.join(summary['algo_overrides'])}" if summary["algo_overrides"] else "")
        + ".",
        "",
        "| policy | peak AoI, layout 0 (s) (x bound) | peak AoI, unseen (s) (x bound) | mean AoI, layout 0 (s) "
        "| deaths (layout 0 / unseen) | wall (min) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for algo, r in summary["results"].items():
        for which in ("final", "best"):
            if which in r:
                d = r[which]
                rows.append(
                    f"| {algo} ({which}) | {pm(d['peak'])}{ratio(d['peak']['mean'], 'peak')} | "
                    f"{pm(d['peak_unseen'])}{ratio(d['peak_unseen']['mean'], 'peak_unseen')} | {pm(d['mean'], '.1f')} | "
                    f"{sum(d['deaths']['values']):.0f} / {sum(d['deaths_unseen']['values']):.0f} | "
                    f"{r['wall_s']['mean'] / 60:.0f} |"
                )
    if lb:
        rows.append(f"| lower bound (proven, docs/bounds.md) | {lb['peak']:.0f} | {lb['peak_unseen']:.0f} | — | — | — |")
    for name, b in summary["baselines"].items():
        rows.append(
            f"| {name} | {b['peak']:.0f}{ratio(b['peak'], 'peak')} | "
            f"{b['peak_unseen']:.0f}{ratio(b['peak_unseen'], 'peak_unseen')} | {b['mean']:.1f} | "
            f"{b['deaths']} / {b['deaths_unseen']} | — |"
        )
    rows += [
        "",
        "| run | final: peak / unseen peak / mean (s) | best: peak / unseen peak / mean (s) | wall (min) | "
        "env-steps/s | first eval below greedy (min) |",
        "|---|---|---|---:|---:|---:|",
    ]
    for name, e in summary["runs"].items():

        def cell(which, e=e):
            d = e.get(which)
            return "—" if d is None else f"{d['peak']:.0f} / {d['peak_unseen']:.0f} / {d['mean']:.1f}"

        beat = "never" if e["time_to_beat_s"] is None else f"{e['time_to_beat_s'] / 60:.1f}"
        rows.append(
            f"| {name} | {cell('final')} | {cell('best')} | {e['wall_s'] / 60:.1f} | {e['env_steps_per_s']:,.0f} | {beat} |"
        )
    return "\n".join(rows) + "\n"


def run(cfg: ExperimentConfig) -> dict:
    cfg.validate()
    return summarise(cfg, train_all(cfg))
