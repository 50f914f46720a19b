"""Paper-style figures from run directories and evaluation JSON files (matplotlib, Agg backend).

Fig. 3: (a) cumulative, (b) AoI and (c) energy reward per episode against env-steps, mean and a
band of one standard deviation over the seeds of each algorithm.
Fig. 4: (a) peak AoI per policy, (b) peak AoI against eta_le, (c) UAV trajectories of one episode
with the charging circle and the sensors.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from world_model import BatchedEnv, Scenario

from .policy import Policy


def _save(fig, out_png: Path) -> Path:
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise ValueError(f"{run_dir}: no metrics.jsonl (not a training run directory)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _algo_of(run_dir: Path) -> str:
    cfg = Path(run_dir) / "config.json"
    return json.loads(cfg.read_text())["train"]["algo"] if cfg.exists() else Path(run_dir).name


def training_curves(run_dirs: list[Path], out_png: Path, points: int = 60) -> Path:
    """Fig. 3 (a)-(c): reward components per episode vs env-steps, grouped by algorithm."""
    groups: dict[str, list[list[dict]]] = defaultdict(list)
    for d in run_dirs:
        groups[_algo_of(d)].append(read_metrics(d))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    keys = [("return", "(a) cumulative reward"), ("aoi_reward", "(b) AoI reward"), ("energy_reward", "(c) energy reward")]
    for algo, runs in sorted(groups.items()):
        top = min(r[-1]["env_steps"] for r in runs)
        grid = np.linspace(0, top, points)
        for ax, (key, title) in zip(axes, keys, strict=True):
            ys = np.array([np.interp(grid, [row["env_steps"] for row in r], [row[key] for row in r]) for r in runs])
            m, s = ys.mean(0), ys.std(0)
            ax.plot(grid, m, label=f"{algo} ({len(runs)} seeds)")
            ax.fill_between(grid, m - s, m + s, alpha=0.2)
            ax.set_title(title)
            ax.set_xlabel("env-steps")
    axes[0].legend()
    return _save(fig, out_png)


def fleet_curves(logs: list[Path], out_png: Path, window: int = 10) -> Path:
    """The fleet trainer's log.jsonl files: (a) agreement with the teacher on each new batch (before
    learning from it), (b) peak AoI of the training episodes (a rolling mean over `window`
    iterations; every iteration draws another world, so this is noisy), against wall minutes."""
    fig, axes = plt.subplots(1, 2, figsize=(12.5, 4))
    for path in logs:
        rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
        if not rows or "phase" not in rows[0]:
            raise ValueError(f"{path}: not a fleet training log (log.jsonl of lbdsil fleet-train)")
        label = Path(path).stem
        t = np.array([r["wall_s"] for r in rows]) / 60.0
        imi = [i for i, r in enumerate(rows) if r["phase"] == "imitation"]
        axes[0].plot(t[imi], [rows[i]["accuracy"] for i in imi], label=label)
        peak = np.array([r["peak_aoi_s"] for r in rows])
        roll = np.convolve(peak, np.ones(window) / window, mode="valid")
        axes[1].plot(t[window - 1 :], roll, label=label)
        if len(imi) < len(rows):
            axes[1].axvline(t[len(imi)], color="grey", lw=0.8, ls="--")
    axes[0].set_title("(a) agreement with the teacher (new batch)")
    axes[0].set_xlabel("wall minutes")
    axes[1].set_title(f"(b) training-episode peak AoI ({window}-iteration mean; dashed: PPO)")
    axes[1].set_xlabel("wall minutes")
    axes[1].set_ylabel("s")
    axes[0].legend()
    return _save(fig, out_png)


LOWER_BOUND = "lower bound"


def peak_points(doc: dict, source: str = "") -> list[tuple[str, float, float]]:
    """(label, eta_le, peak AoI) points of one JSON document: an `lbdsil evaluate --json` result
    (one point per episode) or an experiment `summary.json` (one point per run's final policy on
    the training layout, plus one per baseline)."""
    if "runs" in doc and "baselines" in doc:
        eta = float(doc["eta_le"])
        points = [(run["algo"], eta, float(run["final"]["peak"])) for run in doc["runs"].values()]
        if "lower_bound" in doc:
            points.append((LOWER_BOUND, eta, float(doc["lower_bound"]["peak"])))
        return points + [(name, eta, float(b["peak"])) for name, b in doc["baselines"].items()]
    if "peak_aoi_s" in doc and "policy" in doc:
        points = [(doc.get("label", doc["policy"]), float(doc["eta_le"]), float(v)) for v in doc["peak_aoi_s"]["per_episode"]]
        if "lower_bound_s" in doc:
            points.append((LOWER_BOUND, float(doc["eta_le"]), float(doc["lower_bound_s"])))
        return points
    raise ValueError(
        f"{source or 'input'}: neither an evaluation JSON (policy, peak_aoi_s) nor an experiment summary.json (runs, baselines)"
    )


def peak_aoi_bars(evaluations: dict[str, list[float]], out_png: Path) -> Path:
    """Fig. 4 (a): mean and std of peak AoI per policy (values: one peak AoI per seed/episode)."""
    names = list(evaluations)
    if LOWER_BOUND in names:  # the proven bound first, hatched: no controller can go below it
        names = [LOWER_BOUND] + [n for n in names if n != LOWER_BOUND]
    means = [float(np.mean(evaluations[n])) for n in names]
    stds = [float(np.std(evaluations[n])) for n in names]
    fig, ax = plt.subplots(figsize=(6, 4))
    bars = ax.bar(names, means, yerr=stds, capsize=4)
    if names and names[0] == LOWER_BOUND:
        bars[0].set_hatch("//")
        bars[0].set_facecolor("white")
        bars[0].set_edgecolor("black")
        ax.axhline(means[0], color="black", lw=0.8, ls=":")
    ax.set_ylabel("peak AoI (s)")
    ax.set_title("(a) peak AoI")
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right")
    return _save(fig, out_png)


def eta_sweep(curves: dict[str, dict[float, list[float]]], out_png: Path) -> Path:
    """Fig. 4 (b): peak AoI against eta_le, one line per policy (mean and std over seeds)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, by_eta in curves.items():
        etas = sorted(by_eta)
        m = [float(np.mean(by_eta[e])) for e in etas]
        s = [float(np.std(by_eta[e])) for e in etas]
        ax.errorbar(etas, m, yerr=s, marker="o", capsize=3, label=name)
    ax.set_xlabel("laser-to-electricity efficiency eta_le")
    ax.set_ylabel("peak AoI (s)")
    ax.set_title("(b) peak AoI vs eta_le")
    ax.legend()
    return _save(fig, out_png)


def trajectories(policy: Policy, scenario: Scenario, out_png: Path, seed: int = 0) -> Path:
    """Fig. 4 (c): one episode's UAV paths with the charging circle(s) and the sensors."""
    env = BatchedEnv(scenario, 1)
    res = env.reset(seed)
    policy.reset(env)
    paths = [env.world.uav_pos_m[0].copy()]
    while not res.done.all():
        res = env.step(policy.act(env, res))
        paths.append(env.world.uav_pos_m[0].copy())
    title = f"(c) trajectories, {getattr(policy, 'name', '')}; peak AoI {res.info['peak_aoi_s'][0]:.0f} s"
    return draw_trajectories(scenario, np.array(paths), env.world.sensor_pos_m[0], title, out_png)


def draw_trajectories(scenario: Scenario, paths_m: np.ndarray, sensor_pos_m: np.ndarray, title: str, out_png: Path) -> Path:
    """UAV paths (T+1, U, 2) over the flight area, charging circle(s) and sensors (also the SIL
    session's trajectory plot)."""
    from world_model import WorldModel

    p = np.asarray(paths_m)
    fig, ax = plt.subplots(figsize=(6, 6))
    area = plt.Circle(scenario.area.center_m, scenario.area.radius_m, fill=False, ls=":", color="grey")
    ax.add_patch(area)
    for site in WorldModel.from_scenario(scenario).site_pos_m:
        ax.add_patch(plt.Circle(site[:2], scenario.laser.charging_radius_m, fill=True, alpha=0.12, color="orange"))
    s = np.asarray(sensor_pos_m)
    ax.scatter(s[:, 0], s[:, 1], marker="^", color="k", s=20, label="IoT sensors")
    for u in range(p.shape[1]):
        ax.plot(p[:, u, 0], p[:, u, 1], lw=1, label=f"UAV {u}")
    ax.set_aspect("equal")
    r = scenario.area.radius_m
    ax.set_xlim(-r * 1.05, r * 1.05)
    ax.set_ylim(-r * 1.05, r * 1.05)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper right")
    return _save(fig, out_png)
