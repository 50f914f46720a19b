"""The SIL subcommands of `lbdsil`: world, runtime, launch, closed-loop, conformance, view and router
(one config dataclass each: its flags, lbdsil/args.py)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass, field

from wire.supervision import STOP_DEADLINE_S, stop_on_signals

from .args import add_config_args, config_from_args


def cmd_world(args: argparse.Namespace) -> int:
    from sil.arducopter import SitlError
    from sil.recordings import RecordingError
    from sil.world_process import WorldProcessConfig, run

    try:
        report = run(config_from_args(WorldProcessConfig, args), stop_on_signals(STOP_DEADLINE_S))
    except (RecordingError, SitlError) as exc:  # disk full, an ArduCopter gone: one line, what was saved is kept
        print(f"lbdsil world: error: {exc}", file=sys.stderr)
        return 1
    report.pop("trajectory_m", None)  # in --summary; too long for the terminal
    print(json.dumps(report))
    return 0


def cmd_runtime(args: argparse.Namespace) -> int:
    from planning.mission import SearchPlanner
    from policy_runtime.process import RuntimeProcessConfig, run

    # without --plan the runtime plans its mission at its start with the searches (imported only then)
    planner = SearchPlanner()
    for status in run(config_from_args(RuntimeProcessConfig, args), stop_on_signals(STOP_DEADLINE_S), planner):
        print(json.dumps(status))  # one line per runtime of the process
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from sil.launch import LaunchConfig, run_launch
    from sil.view import DEFAULT_ADDRESS as DEFAULT_VIEW_ADDRESS

    cfg = config_from_args(LaunchConfig, args)
    # no deadline for the supervisor: stopping its children in order takes their grace periods
    try:
        summary = run_launch(cfg, stop_on_signals(None))
    except OSError as exc:  # a full disk, a read-only --out: say so, no traceback
        why = exc.strerror or str(exc)
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(
            f"lbdsil launch: error: cannot write the session's files in {cfg.out}{where}: {why}; the children "
            "were stopped (their own output, if any, is in that directory)",
            file=sys.stderr,
        )
        return 1
    if "error" in summary:
        print(f"lbdsil launch: error: {summary['error']} (details in {cfg.out}/error.json)", file=sys.stderr)
        return 1
    keys = ("peak_aoi_s", "mean_aoi_s", "dead_uavs", "collisions", "min_battery_fraction", "real_time_factor")
    print(json.dumps({k: summary[k] for k in keys}))
    outputs = summary["outputs"]
    written = [outputs["summary"], outputs["tlog"], outputs["metrics"], outputs["trajectories"], *outputs["decision_logs"]]
    print(f"outputs in {cfg.out}: " + ", ".join(os.path.basename(p) for p in written if p))
    if outputs["metrics"]:
        print(
            f"watch it again: lbdsil view {cfg.out}  (a web page on {DEFAULT_VIEW_ADDRESS}; "
            "`lbdsil launch --view` shows a session live)"
        )
    if outputs["previous_session"]:
        print(f"the earlier session's files are in {outputs['previous_session']}")
    return 0 if summary.get("peak_aoi_s") is not None else 1


@dataclass(frozen=True)
class ConformanceCommand:
    """`lbdsil conformance`: scripted MAVLink conversations played against a real ArduCopter SITL and
    the emulated vehicle (sil/conformance.py), and where they differ."""

    sitl_binary: str = field(default="", metadata={"metavar": "PATH"})
    """ArduCopter SITL binary ('' = $LBDSIL_SITL_BINARY, else ../shared/sitl/arducopter of the checkout;
    ArduCopterConfig.sitl_binary)."""
    speedup: float = 10.0
    """SITL speedup (simulated seconds per wall second), in (0, 50]."""
    cases: tuple[str, ...] = field(default=(), metadata={"csv": True, "metavar": "A,B,..."})
    """Only these cases (sil.conformance.CASES; empty: all)."""
    json: bool = False
    """Print the report as JSON."""

    def validate(self) -> ConformanceCommand:
        from sil.conformance import CASES

        if not (math.isfinite(self.speedup) and 0 < self.speedup <= 50):
            raise ValueError(f"speedup = {self.speedup}: must lie in (0, 50]")
        known = [c.name for c in CASES]
        unknown = sorted(set(self.cases) - set(known))
        if unknown:
            raise ValueError(f"cases = {','.join(self.cases)}: unknown case(s) {', '.join(unknown)} (known: {', '.join(known)})")
        return self


def cmd_conformance(args: argparse.Namespace) -> int:
    from sil.arducopter import resolve_sitl_binary
    from sil.conformance import run_suite

    cfg = config_from_args(ConformanceCommand, args)
    report = run_suite(resolve_sitl_binary(cfg.sitl_binary), cfg.speedup, list(cfg.cases) or None)
    if cfg.json:
        print(json.dumps({k: v for k, v in report.items() if k != "observations"} | {"observations": report["observations"]}))
    else:
        print(
            f"{report['cases']} cases, {report['match']} match, {len(report['deliberate'])} deliberate "
            f"difference(s), {len(report['mismatch'])} mismatch(es)"
        )
        for d in report["mismatch"]:
            print(f"  MISMATCH {d['case']}.{d['key']}: ArduCopter {d['sitl']!r}, emulated {d['emulated']!r}")
        for d in report["deliberate"]:
            print(f"  deliberate {d['case']}.{d['key']}: ArduCopter {d['sitl']!r}, emulated {d['emulated']!r} ({d['why']})")
    return 0 if not report["mismatch"] else 1


def cmd_closed_loop(args: argparse.Namespace) -> int:
    from sil.closed_loop import ClosedLoopStudy

    study = config_from_args(ClosedLoopStudy, args)
    report = study.run()
    if not study.json:
        for run in report["runs"]:
            print(json.dumps(run))
    print(json.dumps(report, indent=2 if study.json else None))
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from sil.view import ViewConfig, replay

    cfg = config_from_args(ViewConfig, args)
    try:
        report = replay(cfg, stop_on_signals(None), on_serving=lambda url: print(f"view: {url}", flush=True))
    except OSError as exc:  # the address is taken, or not this host's
        print(f"lbdsil view: error: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    from wire.router import RouterConfig, run_router

    # a --zenoh-config without --listen keeps the file's listen endpoints
    given = vars(args)
    fixed = {"listen": ()} if "cfg:config_file" in given and "cfg:listen" not in given else {}
    cfg = config_from_args(RouterConfig, args, **fixed)
    if hasattr(zenoh, "try_init_log_from_env"):
        zenoh.try_init_log_from_env()  # RUST_LOG=info shows zenoh's own connection log
    stop = threading.Event()
    signalled: list[int] = []

    def on_signal(signum: int, _frame) -> None:
        if not signalled:  # once: a second signal inside the first's Event.set would deadlock on its lock
            signalled.append(signum)
            stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = run_router(cfg, stop)
    except zenoh.ZError as exc:  # e.g. port in use: exit non-zero so systemd retries
        print(f"lbdsil router: error: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(json.dumps(summary))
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


def add_sil_parsers(sub, command: str | None = None) -> None:
    """world, runtime, launch, closed-loop, conformance, view and router take their flags (and view
    its SESSION_DIR) from their config dataclasses (lbdsil/args.py); only the one about to run is
    imported (a runtime loads no simulator code to parse its flags)."""
    for name, func, text in (
        ("world", cmd_world, "run the world-model process (emulated autopilots over MAVLink/Zenoh)"),
        ("runtime", cmd_runtime, "fly one UAV with an exported policy (MAVLink over Zenoh or UDP)"),
        ("launch", cmd_launch, "run a SIL session: the world and one runtime process per UAV"),
    ):
        p = sub.add_parser(name, help=text, description=text)
        if name == command:
            add_config_args(p, _config_class(name))
        p.set_defaults(func=func)

    p = sub.add_parser(
        "closed-loop",
        help="fly an artifact in-process: the world and one runtime per UAV, "
        "noisy fixes at the sub-step rate (robustness to GPS noise)",
    )
    if command == "closed-loop":  # (imports the simulator: only when it is the one to run)
        from sil.closed_loop import ClosedLoopStudy

        add_config_args(p, ClosedLoopStudy)
    p.set_defaults(func=cmd_closed_loop)

    p = sub.add_parser(
        "conformance",
        help="play scripted MAVLink conversations against a real ArduCopter SITL and "
        "the emulated vehicle, and list where they differ",
    )
    add_config_args(p, ConformanceCommand)
    p.set_defaults(func=cmd_conformance)

    p = sub.add_parser(
        "view",
        help="replay a finished session in the session view (a web page)",
        description="replay a finished session (its metrics.jsonl) in the session view",
    )
    if command == "view":
        from sil.view import ViewConfig

        add_config_args(p, ViewConfig)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("router", help="run a Zenoh router for multi-host sessions (stops on SIGINT/SIGTERM)")
    if command == "router":
        from wire.router import RouterConfig

        add_config_args(p, RouterConfig, config_file=False)
    p.set_defaults(func=cmd_router)
