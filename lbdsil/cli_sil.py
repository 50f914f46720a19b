"""The SIL subcommands of `lbdsil`: world, runtime (and launch, router)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading

from .args import add_config_args, config_from_args, int_list


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so that a process closes its Zenoh session cleanly."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def cmd_world(args: argparse.Namespace) -> int:
    from sil.recordings import RecordingError
    from sil.world_process import WorldProcessConfig, run
    try:
        report = run(config_from_args(WorldProcessConfig, args), stop_on_signals())
    except RecordingError as exc:     # disk full, read-only, not a directory: one line, what was saved is kept
        print(f"lbdsil world: error: {exc}", file=sys.stderr)
        return 1
    report.pop("trajectory_m", None)   # in --summary; too long for the terminal
    print(json.dumps(report))
    return 0


def cmd_runtime(args: argparse.Namespace) -> int:
    from policy_runtime.process import RuntimeProcessConfig, run
    print(json.dumps(run(config_from_args(RuntimeProcessConfig, args), stop_on_signals())))
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from sil.launch import LaunchConfig, run_launch
    cfg = config_from_args(LaunchConfig, args)
    summary = run_launch(cfg, stop_on_signals())
    if "error" in summary:
        print(f"lbdsil launch: error: {summary['error']} (details in {cfg.out}/error.json)", file=sys.stderr)
        return 1
    keys = ("peak_aoi_s", "mean_aoi_s", "dead_uavs", "collisions", "min_battery_fraction", "real_time_factor")
    print(json.dumps({k: summary[k] for k in keys}))
    outputs = summary["outputs"]
    written = [outputs["summary"], outputs["tlog"], outputs["trajectories"], *outputs["decision_logs"]]
    print(f"outputs in {cfg.out}: " + ", ".join(os.path.basename(p) for p in written if p))
    return 0 if summary.get("peak_aoi_s") is not None else 1


def cmd_closed_loop(args: argparse.Namespace) -> int:
    import math

    from policy_runtime.artifact import load_artifact
    from policy_runtime.estimator import EstimatorConfig
    from policy_runtime.fleet_artifact import is_fleet_artifact, load_fleet_artifact
    from policy_runtime.runtime import RuntimeConfig
    from sil.autopilot import AutopilotConfig
    from sil.closed_loop import ClosedLoopConfig, run_closed_loop
    from world_model.scenario import ScenarioRef
    sc = config_from_args(ScenarioRef, args).load()
    if is_fleet_artifact(args.policy):
        art = load_fleet_artifact(args.policy, sc)
    else:
        art, sc = load_artifact(args.policy, sc, allow_scenario_change=args.allow_scenario_change), None
    rt = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=args.gps_noise, battery_sigma_j=0.0), backend=args.backend,
                       waypoints=args.waypoints)
    rmse = lambda e: math.sqrt(float((e ** 2).sum(1).mean())) if len(e) else 0.0   # noqa: E731
    runs = []
    for seed in args.seeds:
        res = run_closed_loop(art, ClosedLoopConfig(fix_rate_hz=args.fix_rate, gps_sigma_m=args.gps_noise, seed=seed,
                                                    runtime=rt, autopilot=AutopilotConfig(failsafe_fraction=0.0)),
                              scenario=sc)
        runs.append({"seed": seed, **res.stats.to_dict(), "fix_rmse_m": rmse(res.fix_errors_m),
                     "estimate_rmse_m": rmse(res.estimate_errors_m)})
        if not args.json:
            print(json.dumps(runs[-1]))
    peaks = [r["peak_aoi_s"] for r in runs]
    report = {"policy": args.policy, "gps_noise_m": args.gps_noise, "fix_rate_hz": args.fix_rate, "runs": runs,
              "peak_aoi_s": {"mean": sum(peaks) / len(peaks), "per_seed": peaks}}
    print(json.dumps(report, indent=2 if args.json else None))
    return 0


def _config_class(command: str):
    if command == "world":
        from sil.world_process import WorldProcessConfig
        return WorldProcessConfig
    if command == "runtime":
        from policy_runtime.process import RuntimeProcessConfig
        return RuntimeProcessConfig
    from sil.launch import LaunchConfig
    return LaunchConfig


def add_sil_parsers(sub, add_scenario_args, command: str | None = None) -> None:
    """world, runtime and launch take every flag from their config dataclass (lbdsil/args.py); only
    the one about to run is imported (a runtime loads no simulator code to parse its flags)."""
    for name, func, text in (
            ("world", cmd_world, "run the world-model process (emulated autopilots over MAVLink/Zenoh)"),
            ("runtime", cmd_runtime, "fly one UAV with an exported policy (MAVLink over Zenoh or UDP)"),
            ("launch", cmd_launch, "run a SIL session: the world and one runtime process per UAV")):
        p = sub.add_parser(name, help=text, description=text)
        if name == command:
            add_config_args(p, _config_class(name))
        p.set_defaults(func=func)

    p = sub.add_parser("closed-loop", help="fly an artifact in-process: the world and one runtime per UAV, "
                                           "noisy fixes at the sub-step rate (robustness to GPS noise)")
    add_scenario_args(p)
    p.add_argument("--policy", default="policies/fleet_mappo_tm.lbdpolicy")
    p.add_argument("--allow-scenario-change", action="store_true")
    p.add_argument("--gps-noise", type=float, default=0.0, help="std per axis, m; the runtimes' filter uses the same")
    p.add_argument("--fix-rate", type=float, default=10.0, help="fixes per second (default: %(default)s)")
    p.add_argument("--seeds", type=int_list, default=[0], help="noise seeds, e.g. 0,1,2")
    p.add_argument("--backend", choices=["auto", "torchscript", "onnxruntime"], default="auto")
    p.add_argument("--waypoints", choices=["slot", "target"], default="target",
                   help="fleet policies: the target as one guided waypoint (what flies; default), or per-slot "
                        "move waypoints (noise-free, equal to evaluate)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_closed_loop)

    from wire.router import add_router_parser
    add_router_parser(sub)
