"""The SIL subcommands of `lbdsil`: world, runtime (and launch, router)."""

from __future__ import annotations

import argparse
import json
import signal
import threading


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so that a process closes its Zenoh session cleanly."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _rate(text: str) -> tuple[str, float]:
    name, _, hz = text.partition("=")
    try:
        return name.strip().upper(), float(hz)
    except ValueError:
        raise ValueError(f"--rate {text!r}: expected MESSAGE=HZ, e.g. GLOBAL_POSITION_INT=5") from None


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _link(args: argparse.Namespace):
    from wire.link import LinkConfig
    return LinkConfig(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect), session=args.session)


def cmd_world(args: argparse.Namespace) -> int:
    from sil.world import WorldConfig
    from sil.world_process import WorldProcessConfig, run
    from sil.autopilot import AutopilotConfig
    autopilot = AutopilotConfig() if args.failsafe is None else AutopilotConfig(failsafe_fraction=args.failsafe)
    cfg = WorldProcessConfig(scenario=args.scenario, overrides=tuple(args.overrides), link=_link(args), clock=args.clock,
                             duration_s=args.duration, airborne=args.airborne,
                             world=WorldConfig(seed=args.seed, gps_noise_m=args.gps_noise, autopilot=autopilot,
                                               battery_noise_fraction=args.battery_noise,
                                               rates_hz=tuple(_rate(r) for r in args.rate)),
                             drop_rate=args.drop_rate, latency_s=args.latency, jitter_s=args.jitter, tlog=args.tlog,
                             gcs=args.gcs, wait_for=tuple(args.wait_for), start_timeout_s=args.start_timeout,
                             summary=args.summary, lockstep_timeout_s=args.lockstep_timeout)
    report = run(cfg, stop_on_signals())
    report.pop("trajectory_m", None)   # in --summary; too long for the terminal
    print(json.dumps(report))
    return 0


def cmd_runtime(args: argparse.Namespace) -> int:
    from policy_runtime.estimator import EstimatorConfig
    from policy_runtime.runtime import RuntimeConfig
    from policy_runtime.process import RuntimeProcessConfig, run
    rt = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=args.fix_sigma, battery_sigma_j=args.battery_sigma),
                       backend=args.backend, waypoints=args.waypoints)
    cfg = RuntimeProcessConfig(policy=args.policy, sysid=args.sysid, link=_link(args), mavlink=args.mavlink,
                               scenario=args.scenario or "", overrides=tuple(args.overrides),
                               allow_scenario_change=args.allow_scenario_change, runtime=rt, log=args.log,
                               max_wall_s=args.max_wall, exit_at_end=not args.keep_running,
                               resume_fraction=args.resume_battery)
    print(json.dumps(run(cfg, stop_on_signals())))
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from sil.launch import LaunchConfig, run_launch
    cfg = LaunchConfig(scenario=args.scenario, overrides=tuple(args.overrides), policy=args.policy, clock=args.clock,
                       duration_s=args.duration, airborne=args.airborne, gps_noise_m=args.gps_noise,
                       drop_rate=args.drop_rate, latency_s=args.latency, jitter_s=args.jitter, failsafe=args.failsafe,
                       gcs=args.gcs, out=args.out, session=args.session, status_every_s=args.status_every,
                       seed=args.seed, waypoints=args.waypoints)
    summary = run_launch(cfg, stop_on_signals())
    keys = ("peak_aoi_s", "mean_aoi_s", "dead_uavs", "collisions", "min_battery_fraction", "real_time_factor")
    print(json.dumps({k: summary[k] for k in keys}))
    print(f"outputs in {args.out}: summary.json, trajectories.png, session.tlog, runtime-<sysid>.jsonl")
    return 0 if summary.get("peak_aoi_s") is not None else 1


def cmd_closed_loop(args: argparse.Namespace) -> int:
    import math

    from policy_runtime.artifact import load_artifact
    from policy_runtime.estimator import EstimatorConfig
    from policy_runtime.runtime import RuntimeConfig
    from sil.closed_loop import ClosedLoopConfig, run_closed_loop
    from world_model import load_scenario
    from sil.autopilot import AutopilotConfig
    from policy_runtime.fleet_artifact import is_fleet_artifact, load_fleet_artifact
    sc = load_scenario(args.scenario, args.overrides)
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
        runs.append({"seed": seed, "peak_aoi_s": res.peak_aoi_s, "mean_aoi_s": res.mean_aoi_s,
                     "dead_uavs": res.dead_uavs, "fix_rmse_m": rmse(res.fix_errors_m),
                     "estimate_rmse_m": rmse(res.estimate_errors_m)})
        if not args.json:
            print(json.dumps(runs[-1]))
    peaks = [r["peak_aoi_s"] for r in runs]
    report = {"policy": args.policy, "gps_noise_m": args.gps_noise, "fix_rate_hz": args.fix_rate, "runs": runs,
              "peak_aoi_s": {"mean": sum(peaks) / len(peaks), "per_seed": peaks}}
    print(json.dumps(report, indent=2 if args.json else None))
    return 0


def _add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--mode", choices=["peer", "client", "router"], default="peer")
    p.add_argument("--session", default="default", help="session name (key expression chunk)")


def add_sil_parsers(sub, add_scenario_args) -> None:
    p = sub.add_parser("world", help="run the world-model process (emulated autopilots over MAVLink/Zenoh)")
    add_scenario_args(p)
    _add_link_args(p)
    p.add_argument("--clock", default="lockstep", help="lockstep | realtime | x<k>")
    p.add_argument("--duration", type=float, default=0.0, help="simulated seconds (0 = one episode)")
    p.add_argument("--airborne", action="store_true", help="start the vehicles in the air in GUIDED")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gps-noise", type=float, default=0.0, help="std of reported position noise, m")
    p.add_argument("--battery-noise", type=float, default=0.0, help="std of the reported battery fraction")
    p.add_argument("--failsafe", type=float, default=None, help="battery failsafe fraction (0 = off; default 0.15)")
    p.add_argument("--drop-rate", type=float, default=0.0)
    p.add_argument("--latency", type=float, default=0.0, help="s")
    p.add_argument("--jitter", type=float, default=0.0, help="s")
    p.add_argument("--tlog", default="", help="telemetry log path")
    p.add_argument("--gcs", default="", help="ground-station bridge udp:HOST:PORT (MAVProxy, QGroundControl)")
    p.add_argument("--rate", action="append", default=[], metavar="MESSAGE=HZ",
                   help="telemetry rate, e.g. --rate GLOBAL_POSITION_INT=5 (0 turns it off; repeatable)")
    p.add_argument("--wait-for", type=_int_list, default=[], metavar="SYSIDS",
                   help="runtimes (system ids, e.g. 1,2,3,4) to wait for before the first slot")
    p.add_argument("--start-timeout", type=float, default=60.0, help="s to wait for --wait-for")
    p.add_argument("--lockstep-timeout", type=float, default=2.0,
                   help="lockstep: wall s to wait for a missing target before running the slot anyway")
    p.add_argument("--summary", default="", help="write the summary JSON (with trajectories) here")
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("runtime", help="fly one UAV with an exported policy (MAVLink over Zenoh or UDP)")
    p.add_argument("--policy", required=True, help="policies/NAME.lbdpolicy")
    p.add_argument("--sysid", type=int, required=True, help="MAVLink system id of the vehicle (UAV index + 1)")
    _add_link_args(p)
    p.add_argument("--mavlink", default="", help="udp:HOST:PORT: MAVLink over UDP (real autopilot, SITL, GCS bridge)")
    p.add_argument("--scenario", default="", help="scenario TOML (default: the artifact's own)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--allow-scenario-change", action="store_true",
                   help="fly a scenario other than the artifact's (the observation must still match)")
    p.add_argument("--fix-sigma", type=float, default=2.0, help="position fix std for the Kalman filter, m (0 = exact)")
    p.add_argument("--battery-sigma", type=float, default=300.0, help="battery reading std, J (0 = exact)")
    p.add_argument("--backend", default="auto", choices=["auto", "torchscript", "onnxruntime"])
    p.add_argument("--waypoints", choices=["slot", "target"], default="slot",
                   help="fleet policies: per-slot move waypoints (lockstep parity) or the target as one guided waypoint")
    p.add_argument("--log", default="", help="decision log (JSON lines)")
    p.add_argument("--max-wall", type=float, default=0.0, help="stop after this many wall seconds (0 = no limit)")
    p.add_argument("--keep-running", action="store_true", help="stay up after the episode ends (for restarts)")
    p.add_argument("--resume-battery", type=float, default=0.4,
                   help="after a failsafe RTL, take GUIDED back above this battery fraction")
    p.set_defaults(func=cmd_runtime)

    p = sub.add_parser("launch", help="run a SIL session: the world and one runtime process per UAV")
    add_scenario_args(p)
    p.add_argument("--policy", default="policies/fleet_mappo_tm.lbdpolicy")
    p.add_argument("--clock", default="x20", help="lockstep | realtime | x<k> (default: %(default)s)")
    p.add_argument("--duration", type=float, default=0.0, help="simulated seconds (0 = one episode)")
    p.add_argument("--airborne", action="store_true", help="start in the air (the env's t = 0; parity)")
    p.add_argument("--gps-noise", type=float, default=0.0, help="m; the runtimes' filter uses the same")
    p.add_argument("--drop-rate", type=float, default=0.0)
    p.add_argument("--latency", type=float, default=0.0, help="link delay, simulated s")
    p.add_argument("--jitter", type=float, default=0.0, help="simulated s")
    p.add_argument("--failsafe", type=float, default=None, help="battery failsafe fraction (0 = off)")
    p.add_argument("--gcs", default="", help="ground-station bridge udp:HOST:PORT")
    p.add_argument("--out", default="runs/sil", help="output directory (default: %(default)s)")
    p.add_argument("--session", default="sil")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--waypoints", choices=["auto", "slot", "target"], default="auto",
                   help="fleet policies: per-slot move waypoints (lockstep parity), the target as one guided "
                        "waypoint, or auto: slot in lockstep, target otherwise")
    p.add_argument("--status-every", type=float, default=1.0, help="status view refresh, s (0 = none)")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("closed-loop", help="fly an artifact in-process: the world and one runtime per UAV, "
                                           "noisy fixes at the sub-step rate (robustness to GPS noise)")
    add_scenario_args(p)
    p.add_argument("--policy", default="policies/fleet_mappo_tm.lbdpolicy")
    p.add_argument("--allow-scenario-change", action="store_true")
    p.add_argument("--gps-noise", type=float, default=0.0, help="std per axis, m; the runtimes' filter uses the same")
    p.add_argument("--fix-rate", type=float, default=10.0, help="fixes per second (default: %(default)s)")
    p.add_argument("--seeds", type=_int_list, default=[0], help="noise seeds, e.g. 0,1,2")
    p.add_argument("--backend", choices=["auto", "torchscript", "onnxruntime"], default="auto")
    p.add_argument("--waypoints", choices=["slot", "target"], default="target",
                   help="fleet policies: the target as one guided waypoint (what flies; default), or per-slot "
                        "move waypoints (noise-free, equal to evaluate)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_closed_loop)

    from wire.router import add_router_parser
    add_router_parser(sub)
