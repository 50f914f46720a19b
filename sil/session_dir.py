"""A session's output directory: what a session writes there, an earlier session moved aside, and
the summary of the session written at its end."""

from __future__ import annotations

import contextlib
import json
import math
import time
from pathlib import Path

import numpy as np

from world_model.metrics import EPISODE_KEYS

from .recordings import write_json_atomic
from .view import RECORDING as METRICS_RECORDING

SESSION_FILES = (
    "summary.json",
    "error.json",
    "world.json",
    "plan.json",
    "pids.json",
    "session.key",
    "session.tlog",
    METRICS_RECORDING,
    "rejected.log",
    "trajectories.png",
    "world.config.json",
    "world.out",
    "world.err",
    "runtime-*.config.json",
    "runtime-*.out",
    "runtime-*.err",
    "runtime-*.jsonl",
)
"""What a session writes into its output directory (`previous/` holds earlier sessions)."""


def archive_previous_session(out: Path) -> Path | None:
    """Move an earlier session's files out of the way, into `out/previous/<its start time>/`, so
    that the directory holds one session: the .tlog and decision logs append, the stdout logs are
    rewritten, and two sessions in one file (or a lost one) would mislead whoever reads them.
    Files a session does not write (a scenario kept there, say) stay. Returns the new folder."""
    files = sorted({f for pattern in SESSION_FILES for f in out.glob(pattern) if f.is_file()})
    if not files:
        return None
    started = min(f.stat().st_mtime for f in files)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(started))
    dest = out / "previous" / stamp
    k = 1
    while dest.exists():
        k += 1
        dest = out / "previous" / f"{stamp}-{k}"
    try:
        dest.mkdir(parents=True)
        for f in files:
            f.rename(dest / f.name)
    except OSError as exc:
        raise ValueError(
            f"out = {str(out)!r}: an earlier session's files could not be moved to {dest} ({exc.strerror or exc})"
        ) from None
    return dest


def output_dir(path: str) -> Path:
    """The output directory, created; a clear error if it cannot be (a file, read-only, ...)."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".lbdsil-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"out = {path!r}: not a writable directory ({exc.strerror or exc})") from None
    return out


SESSION_KEYS = (
    "real_time_factor",
    "slots",
    "sim_time_s",
    "lockstep_timeouts",
    "replan_waits",
    "command_latency_us",
    "events",
    "autopilot",
)
"""What the summary takes over from the world's own summary, besides the episode's figures."""


def summarise(
    cfg,
    sc,
    out: Path,
    exits: dict,
    gone: dict,
    wall_s: float,
    interrupted: bool,
    processes: dict[str, tuple[int, ...]],
    bad_metrics: int = 0,
    previous: Path | None = None,
) -> dict:
    """summary.json of a session of `cfg` (a LaunchConfig) that ended; the trajectory plot next to it."""
    world = {}
    with contextlib.suppress(OSError, ValueError):
        world = json.loads((out / "world.json").read_text())
    trajectory = world.pop("trajectory_m", None)
    final = {k: v for name, g in processes.items() for k, v in final_statuses(out / f"{name}.out").items() if k in g}
    rts = {sysid: final.get(sysid) for sysid in range(1, sc.uav.count + 1)}
    lat = [r["decision_latency_us"] for r in rts.values() if r]
    summary = {
        "scenario": sc.name,
        "scenario_overrides": list(cfg.scenario.overrides),
        "policy": cfg.policy,
        "clock": cfg.clock,
        "interrupted": interrupted,
        "takeoff_slots": sc.uav.takeoff_slots,  # what the plan allowed for the takeoff (0: airborne)
        **{k: world.get(k) for k in EPISODE_KEYS},  # None when the world wrote no summary
        **{k: world.get(k) for k in SESSION_KEYS},
        # ArduCopter: its version, the wind, per vehicle its failsafe events and SITL pace
        **({"arducopter": world["arducopter"]} if "arducopter" in world else {}),
        "messages": {
            "sent": world.get("frames_out"),
            "fleet_state_sent": world.get("fleet_frames_out"),
            "received": world.get("frames_in"),
            "dropped": world.get("dropped"),
            "samples_out": world.get("samples_out"),
            "bad_samples": world.get("bad_samples"),
        },
        "security": world.get("security"),
        "gcs": world.get("gcs"),  # the ground-station bridge's counters (None: no --gcs)
        "dynamics": sc.dynamics.model,
        "decision_latency_us": {
            "p50_max": max((x["p50"] for x in lat), default=None),
            "p99_max": max((x["p99"] for x in lat), default=None),
        },
        "runtimes": rts,
        "runtime_lost_at_wall_s": {str(k): round(v, 2) for k, v in gone.items()},
        "exit_codes": exits,
        "runtime_processes": {name: list(g) for name, g in processes.items()},
        "wall_time_s": round(wall_s, 2),
        # only what exists (the trajectory plot is drawn after this summary is written)
        "outputs": {
            "summary": str(out / "summary.json"),
            "tlog": str(out / "session.tlog") if (out / "session.tlog").is_file() else None,
            "metrics": str(out / METRICS_RECORDING) if (out / METRICS_RECORDING).is_file() else None,
            "trajectories": str(out / "trajectories.png") if trajectory else None,
            "decision_logs": [
                str(out / f"runtime-{u}.jsonl") for u in range(1, sc.uav.count + 1) if (out / f"runtime-{u}.jsonl").is_file()
            ],
            "previous_session": str(previous) if previous else None,
        },
    }
    summary["bad_metrics_samples"] = bad_metrics
    write_json_atomic(str(out / "summary.json"), summary, indent=2)
    if trajectory:
        from evaluation.plot import draw_trajectories
        from world_model import WorldModel

        sensors = WorldModel.from_scenario(sc).sensor_layout(None if sc.sensors.layout == "fixed" else cfg.world.world.seed)
        peak = summary["peak_aoi_s"]
        finite = isinstance(peak, (int, float)) and math.isfinite(peak)
        title = f"SIL session ({cfg.clock}); peak AoI {peak:.0f} s" if finite else "SIL session"
        draw_trajectories(sc, np.array(trajectory), sensors, title, out / "trajectories.png")
    return summary


def final_statuses(path: Path) -> dict[int, dict]:
    """sysid -> the last status line a runtime process printed for it (one per runtime it ran)."""
    found: dict[int, dict] = {}
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.startswith("{")]
    except OSError:
        return found
    for ln in lines:
        try:
            doc = json.loads(ln)
        except ValueError:
            continue
        if isinstance(doc, dict) and isinstance(doc.get("sysid"), int):
            found[doc["sysid"]] = doc
    return found
