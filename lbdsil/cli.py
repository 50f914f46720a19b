"""`lbdsil` console script: thin subcommands over run functions that tests call directly."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from training import registry

from .args import add_config_args, config_from_args, int_list

DEFAULT_SCENARIO = "scenarios/paper.toml"
DEFAULT_POLICY = "policies/paper_mappo_tm.lbdpolicy"


def _positive_ints(text: str) -> list[int]:
    values = int_list(text)
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    """--scenario and --set, from `world_model.scenario.ScenarioRef` (the flags every config with a
    scenario has)."""
    from world_model.scenario import ScenarioRef

    add_config_args(p, ScenarioRef, config_file=False)


def _scenario_ref(args: argparse.Namespace):
    from world_model.scenario import ScenarioRef

    return config_from_args(ScenarioRef, args)


def _scenario(args: argparse.Namespace):
    return _scenario_ref(args).load()


def _emit(args: argparse.Namespace, report: dict, line) -> int:
    """A benchmark report: one JSON object with --json, else one line per result."""
    if args.json:
        print(json.dumps(report))
    else:
        for r in report["results"]:
            print(line(r))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "train":
        from benchmarks.train import bench_train

        report = bench_train(_scenario(args), args.algo, iterations=args.iterations)
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['algo']:>17}: {r['agent_steps_per_s']:>9,} agent-steps/s, "
                f"{r['env_steps_per_s']:>7,} env-steps/s"
                + (f", {r['decisions_per_s']:,} decisions/s" if "decisions_per_s" in r else "")
                + f" ({r['num_envs']} envs)"
            ),
        )
    if args.what == "world":
        from benchmarks.world import bench_world

        report = bench_world(_scenario_ref(args), args.uavs, sim_seconds=args.sim_seconds)
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['uavs']:>4} UAVs: {r['real_time_factor']:>8.1f}x real time, "
                f"command RTT p50 {r['command_rtt_p50_us']} us, p99 {r['command_rtt_p99_us']} us"
            ),
        )
    if args.what == "flood":
        from benchmarks.flood import bench_flood

        rate_hz = 20_000.0 if args.rate is None else args.rate
        report = bench_flood(
            _scenario_ref(args), clock=args.clock or "x4", rate_hz=rate_hz, flood_s=args.flood_seconds, pool=args.pool
        )
        if not args.json:
            r = report
            print(
                f"clock {r['clock']} (tick {r['nominal_tick_ms']} ms), {r['rate_sent_hz']:,} bad samples/s "
                f"for {r['flood_s']:g} s; RSS growth {r['rss_mb']['growth']} MB; every sample accounted for: "
                f"{r['accounted']}; tlog whole: {r['tlog']['whole']}"
            )
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['phase']:>6}: tick jitter p50 {r['jitter_p50_ms']} ms, "
                f"p99 {r['jitter_p99_ms']} ms, max {r['jitter_max_ms']} ms ({r['ticks']} ticks)"
            ),
        )
    if args.what == "fuzz":
        from benchmarks.fuzz import bench_fuzz

        report = bench_fuzz(args.frames, policy=args.policy)
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['parser']:>7}: {r['samples']:,} mutated samples, "
                f"{r['escaped_exceptions']} escaped exceptions, {r['samples_per_s']:,} samples/s, "
                f"RSS growth {r['rss_growth_mb']} MB"
            ),
        )
    if args.what == "attack":
        from benchmarks.attack import bench_attack

        report = bench_attack(
            clock=args.clock or "x5", puts=args.puts, flood_s=args.flood_seconds, topology=args.topology, rate_hz=args.rate or 0.0
        )
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['case']:>13}: peak AoI {r['peak_aoi_s']} s, genuine samples "
                f"dropped: world {r['world_inbox']['dropped_genuine']}, runtimes "
                f"{r['runtime_inboxes']['dropped_genuine']}; junk dropped {r['world_inbox']['dropped_junk']} + "
                f"{r['runtime_inboxes']['dropped_junk']}; clock late p99 {r['clock_late_ms_p99']} ms"
                + (f"; {r['junk_puts']:,} junk puts in {r['flood_wall_s']} s" if "junk_puts" in r else "")
            ),
        )
    if args.what == "zipbomb":
        from benchmarks.zipbomb import bench_zipbomb

        report = bench_zipbomb(args.size_mb)
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['case']:>13}: a {r['member_mb']} MiB member ({r['file_mb']} MB "
                f"file) refused in {r['seconds']} s, peak RSS +{r['rss_growth_mb']} MB: {r['refused']}"
            ),
        )
    if args.what == "plan":
        from benchmarks.plan import bench_plan

        report = bench_plan(_scenario(args), args.layout_seeds)
        return _emit(
            args,
            report,
            lambda r: (
                f"layout {r['layout_seed']:>4}: plan {r['plan_s']:.2f} s (peak AoI "
                f"{r['peak_aoi_s']:.0f} s, {r['variant']}), bound {r['bound_s']:.2f} s ({r['lower_bound_s']:.0f} s)"
            ),
        )
    if args.what == "runtime":
        from benchmarks.runtime import bench_runtime

        report = bench_runtime(args.policy, decisions=args.decisions)
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['backend']:>12}: per decision p50 {r['p50_us']} us, p99 "
                f"{r['p99_us']} us, max {r['max_us']} us ({report['decisions']} decisions, 1 thread)"
            ),
        )
    if args.what == "session":
        from benchmarks.session import bench_session

        report = bench_session(
            _scenario_ref(args),
            args.uavs,
            policy=args.session_policy,
            clock=args.clock or "x5",
            slots=args.slots,
            teammates=args.teammates,
            out=args.out or "",
            runtimes_per_process=args.runtimes_per_process,
            fleet_beacon_refresh_slots=args.fleet_beacon_refresh_slots,
            autopilot=args.autopilot,
            sitl_binary=args.sitl_binary,
        )
        return _emit(
            args,
            report,
            lambda r: (
                f"{r['uavs']:>4} UAVs ({r['policy']}): {r['real_time_factor']:.2f}x real "
                f"time, runtime RSS {r['runtime_rss_mb']} MB, {r['frames_per_runtime_per_slot']} frames per "
                f"runtime and slot, decision p99 {r['decision_p99_us']} us, {r['runtimes_lost']} runtimes lost"
            ),
        )
    if args.what == "env":
        from benchmarks.env import bench_env
        from lbdsil.perf import tune_allocator

        report = bench_env(_scenario(args), args.num_envs, min_time_s=args.min_time)
        report["allocator_tuned"] = tune_allocator() if not args.default_allocator else False
        if args.json:
            print(json.dumps(report))
        else:
            print(f"{'envs':>6} {'agent-steps/s':>15} {'kernel agent-steps/s':>22} {'ratio':>6}")
            for r in report["results"]:
                print(
                    f"{r['num_envs']:>6} {r['agent_steps_per_s']:>15,} {r['kernel_agent_steps_per_s']:>22,} "
                    f"{r['env_vs_kernel']:>6.2f}"
                )
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    from world_model.summary import describe_scenario

    sc = _scenario(args)
    print(json.dumps(describe_scenario(sc), indent=2))
    return 0


def cmd_rollout(args: argparse.Namespace) -> int:
    from lbdsil.rollout import rollout

    report = rollout(_scenario(args), policy=args.policy, episodes=args.episodes, seed=args.seed)
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"scenario {report['scenario']}: {report['episodes']} episode(s) of {report['slots']} slots, "
            f"policy '{report['policy']}'"
        )
        print(f"  peak AoI  {report['peak_aoi_s']['mean']:.1f} s  (per episode {report['peak_aoi_s']['per_episode']})")
        print(f"  mean AoI  {report['mean_aoi_s']['mean']:.1f} s")
        print(
            f"  min battery {report['min_battery_fraction']:.1%}, dead UAVs {report['dead_uavs']}, "
            f"collisions {report['collisions']}, geofence refusals {report['geofence_refusals']}"
        )
        print(f"  energy used {report['energy_used_j']:.0f} J, received {report['energy_received_j']:.0f} J")
        print(f"  {report['agent_steps_per_s']:,.0f} agent-steps/s")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from training.train import TrainConfig, run

    report = run(config_from_args(TrainConfig, args))
    print(json.dumps(report))
    return 0


def cmd_fleet_train(args: argparse.Namespace) -> int:
    import torch

    from training.fleet_train import run

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.time_budget_min is not None and not args.time_budget_min > 0:
        raise ValueError(f"--time-budget-min = {args.time_budget_min}: must be > 0")

    def show(row: dict) -> None:
        if not args.quiet:
            keys = ("iteration", "phase", "uavs", "sensors", "peak_aoi_s", "dead_uavs", "accuracy", "wall_s")
            print(
                " ".join(f"{k}={row[k]:.3g}" if isinstance(row.get(k), float) else f"{k}={row.get(k)}" for k in keys if k in row),
                flush=True,
            )

    budget = None if args.time_budget_min is None else 60.0 * args.time_budget_min
    run(
        _scenario(args),
        args.fleet_overrides,
        args.out,
        seed=args.seed,
        time_budget_s=budget,
        log=show,
        init=args.init or None,
        init_phase=args.init_phase,
    )
    print(f"{args.out}: checkpoint.pt, log.jsonl, config.json")
    return 0


def _load_signed(path: str, trusted_key: str):
    """The artifact at `path` (paper or fleet) loaded as a vehicle would with `trusted_key`."""
    from policy_runtime.artifact import load_artifact
    from policy_runtime.fleet_artifact import load_fleet_artifact
    from policy_runtime.spec import PolicySpec

    spec = PolicySpec.parse(path)
    if not spec.is_artifact:
        raise ValueError(f"--trusted-key {trusted_key}: {path} is not a .lbdpolicy artifact (only artifacts are signed)")
    return (load_fleet_artifact if spec.is_fleet else load_artifact)(path, trusted_key=trusted_key)


def _export_mcap(args: argparse.Namespace) -> int:
    from sil.mcap_export import export_mcap

    if not args.session:
        raise ValueError("export mcap: give the session directory (export mcap SESSION_DIR -o F.mcap)")
    if args.onnx or args.fleet_tour or args.sign or args.trusted_key:
        raise ValueError("export mcap: --onnx, --fleet-tour, --sign and --trusted-key apply to policy exports")
    got = export_mcap(args.session, args.output)
    topics = ", ".join(f"{t} {n}" for t, n in sorted(got["messages"].items()) if t != "/mavlink")
    print(f"{args.output}: {got['messages'].get('/mavlink', 0)} MAVLink frames of {got['records']} records; {topics}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    if args.source == "mcap":
        return _export_mcap(args)
    if args.session:
        raise ValueError(f"export {args.source} {args.session}: a second path is only for 'export mcap SESSION_DIR'")
    from training.fleet_rollout import read_fleet_checkpoint
    from training.loading import checkpoint_path

    if args.trusted_key:
        if not args.sign:
            raise ValueError(
                f"--trusted-key {args.trusted_key}: the written artifact is checked against it, so give --sign KEY.pem too"
            )
        from policy_runtime.artifact_signing import fingerprint, load_private_key, load_public_key

        have, want = fingerprint(load_private_key(args.sign).public_key()), fingerprint(load_public_key(args.trusted_key))
        if have != want:  # before the export's work: this artifact would be refused where that key is trusted
            raise ValueError(f"--sign {args.sign} is the key {have}, not the trusted key {args.trusted_key} ({want})")
    if args.source.endswith(".lbdpolicy"):
        if not args.sign:
            raise ValueError(f"{args.source} is already an artifact: give --sign KEY.pem to write a signed copy of it")
        if args.onnx or args.fleet_tour:
            raise ValueError(f"{args.source} is already an artifact: --onnx and --fleet-tour apply to checkpoints")
        from training.export import sign_artifact

        manifest = sign_artifact(args.source, args.output, args.sign)
        print(f"{args.output}: signed copy of {args.source} ({manifest['algorithm']}; manifest and members unchanged)")
    elif read_fleet_checkpoint(checkpoint_path(args.source)) is not None:
        from training.export import export_fleet

        manifest = export_fleet(checkpoint_path(args.source), args.output, tour=args.fleet_tour or None, sign=args.sign or None)
        r = manifest["ranges"]
        print(
            f"{args.output}: fleet policy (entity layout v{manifest['entity_layout']['version']}) for "
            f"{r['uavs'][0]}-{r['uavs'][1]} UAVs, {r['sensors'][0]}-{r['sensors'][1]} sensors, area radius "
            f"{r['area_radius_m'][0]:g}-{r['area_radius_m'][1]:g} m, eta_le {r['eta_le'][0]:g}-{r['eta_le'][1]:g}; "
            f"tour {manifest['targets']['tour']}; "
            f"TorchScript + ONNX (max |diff| {manifest['onnx']['max_abs_diff']:.1e})"
        )
    else:
        from training.export import export_policy

        manifest = export_policy(args.source, args.output, onnx=args.onnx, sign=args.sign or None)
        print(
            f"{args.output}: {manifest['algorithm']} actor, obs layout v{manifest['obs_layout']['version']} "
            f"({manifest['obs_dim']} features), {len(manifest['actions']['names'])} actions, "
            f"scenario {manifest['scenario']['name']} (digest {manifest['scenario_digest']}), "
            f"from {manifest['source']['checkpoint']}"
            + (f"; ONNX too (max |logit diff| {manifest['onnx']['max_abs_diff']:.1e})" if "onnx" in manifest else "")
        )
    if args.sign:
        from policy_runtime.artifact_signing import fingerprint, load_private_key

        fp = fingerprint(load_private_key(args.sign).public_key())
        if args.trusted_key:
            _load_signed(args.output, args.trusted_key)  # read back as a vehicle trusting that key would
        print(f"  signed by {fp} (manifest.sig)" + (f"; verified with {args.trusted_key}" if args.trusted_key else ""))
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from policy_runtime.artifact_signing import write_key_pair

    priv, pub, fp = write_key_pair(args.private)
    print(f"{priv}: Ed25519 private key (mode 0600) for `lbdsil export --sign`; keep it off the vehicles")
    print(f"{pub}: its public key {fp}, for `--trusted-key` where artifacts are loaded")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from evaluation.evaluate import evaluate
    from training.loading import load_policy

    sc = _scenario(args)
    policy = load_policy(args.policy, sc, deterministic=not args.stochastic, trusted_key=args.trusted_key or None)
    report = evaluate(
        policy,
        sc,
        episodes=args.episodes,
        seeds=tuple(args.seeds),
        layout_seeds=tuple(args.layout_seeds) if args.layout_seeds else None,
        bound=not args.no_bound,
        peak_from_slot=args.peak_from_slot,
    )
    if args.json:
        print(json.dumps(report))
    else:
        p = report["peak_aoi_s"]
        print(
            f"{report['policy']}: peak AoI {p['mean']:.1f} ± {p['std']:.1f} s over {report['episodes']} episodes; "
            f"mean AoI {report['mean_aoi_s']['mean']:.1f} s; dead UAVs {report['dead_uavs']}; "
            f"collisions {report['collisions']}; min battery {report['min_battery_fraction']:.1%}"
            + (f"; lost UAVs {report['lost_uavs']}" if report["lost_uavs"] else "")
        )
        if report["episodes_not_covering"]:
            print(
                f"  warning: in {report['episodes_not_covering']} of {report['episodes']} episodes a sensor was never "
                f"collected ({report['sensors_never_collected']} in all): this controller does not cover every "
                "sensor, and its peak AoI is the horizon",
                file=sys.stderr,
            )
        if "peak_aoi_window_s" in report:
            print(f"  peak AoI from slot {report['peak_from_slot']} on: {report['peak_aoi_window_s']['mean']:.1f} s")
        if "lower_bound_s" in report:
            print(f"  proven lower bound {report['lower_bound_s']:.1f} s: ratio to the bound {report['ratio_to_bound']:.2f}")
        if "peak_aoi_s_per_layout" in report:
            print("  per layout: " + ", ".join(f"{k}: {v:.0f} s" for k, v in report["peak_aoi_s_per_layout"].items()))
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    import time

    from planning.fleet_driver import mission_tour
    from planning.plan_file import write_plan
    from policy_runtime.fleet_artifact import tour_settings
    from policy_runtime.planner import PLANNERS
    from world_model import WorldModel

    sc = _scenario(args)
    if args.policy in PLANNERS:  # the cycle planner's fleet plan, for a runtime of default settings
        from planning.plan_file import write_cycle_plan
        from policy_runtime.planner import mission_plan, planner_settings
        from policy_runtime.runtime import RuntimeConfig

        started = time.perf_counter()
        plan_cfg = planner_settings(RuntimeConfig())
        plan = mission_plan(sc, plan_cfg)
        doc = write_cycle_plan(args.output, sc, plan_cfg, plan, policy=args.policy)
        print(
            f"{args.output}: {plan.variant} cycle of {plan.length_m:.0f} m, simulated peak AoI "
            f"{plan.simulated_peak_s:.0f} s; scenario {sc.name} (digest {doc['scenario_digest']}); planned in "
            f"{time.perf_counter() - started:.1f} s (for a runtime of default estimator and wind settings)"
        )
        return 0
    settings = tour_settings(args.policy, sc, trusted_key=args.trusted_key or None)
    if settings is None:
        raise ValueError(
            f"--policy {args.policy}: neither a fleet policy, heuristic:tour-targets nor "
            f"{', '.join(PLANNERS)} (only their runtimes fly a plan)"
        )
    targets, name = settings
    started = time.perf_counter()
    tour = mission_tour(WorldModel.from_scenario(sc), targets)  # what every runtime would compute
    doc = write_plan(args.output, sc, targets, tour, policy=name)
    print(
        f"{args.output}: {targets.tour} tour of {len(tour.tour_pos)} sensors ({tour.source}), "
        f"{tour.length_m:.0f} m, entries {tour.entries.tolist()}; scenario {sc.name} (digest "
        f"{doc['scenario_digest']}); planned in {time.perf_counter() - started:.1f} s"
    )
    return 0


def cmd_bound(args: argparse.Namespace) -> int:
    from planning.bound import lower_bounds

    rows = lower_bounds(_scenario(args), args.layout_seeds)
    if args.json:
        print(json.dumps({"bounds": rows}))
    else:
        for r in rows:
            print(f"layout {r['layout_seed']}: peak AoI >= {r['lower_bound_s']:.0f} s ({r['method']})")
    return 0


def _algo_list(text: str, known: frozenset = frozenset(registry.names())) -> list[str]:
    algos = [a.strip() for a in text.split(",") if a.strip()]
    bad = [a for a in algos if a not in known]
    if bad or not algos:
        raise argparse.ArgumentTypeError(f"unknown algorithm(s) {bad or text!r}: choose from {', '.join(sorted(known))}")
    return algos


def cmd_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from evaluation import plot

    out = Path(args.output)
    if args.kind == "curves":
        plot.training_curves([Path(p) for p in args.inputs], out)
    elif args.kind == "fleet-curves":
        plot.fleet_curves([Path(p) for p in args.inputs], out)
    elif args.kind in ("peak", "eta"):
        points = []
        for path in args.inputs:
            try:
                doc = json.loads(Path(path).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"{path}: not an evaluation or experiment JSON file ({exc})") from None
            points += plot.peak_points(doc, path)
        if args.kind == "peak":
            data: dict = {}
            for label, _, peak in points:
                data.setdefault(label, []).append(peak)
            plot.peak_aoi_bars(data, out)
        else:
            curves: dict = {}
            for label, eta, peak in points:
                curves.setdefault(label, {}).setdefault(eta, []).append(peak)
            plot.eta_sweep(curves, out)
    else:
        from training.loading import load_policy

        sc = _scenario(args)
        plot.trajectories(load_policy(args.policy, sc), sc, out)
    print(out)
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from training.experiment import ExperimentConfig, run

    cfg = config_from_args(ExperimentConfig, args)
    summary = run(cfg)
    print(Path(cfg.out, "summary.md").read_text() if summary else "")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """`command`: the subcommand about to run (its config flags are built; the other SIL
    subcommands import nothing)."""
    parser = argparse.ArgumentParser(prog="lbdsil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_bench_parser(sub)
    _add_training_parsers(sub, command)
    _add_evaluation_parsers(sub)
    from lbdsil.cli_sil import add_sil_parsers

    add_sil_parsers(sub, command)
    return parser


def _add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="throughput/latency benchmarks")
    p.add_argument(
        "what",
        choices=["env", "train", "world", "runtime", "plan", "flood", "fuzz", "session", "zipbomb", "attack"],
        help="what to benchmark",
    )
    _add_scenario_args(p)
    p.add_argument("--num-envs", type=_positive_ints, default=[1, 64, 1024, 4096], help="batch sizes, e.g. 1,64,1024")
    p.add_argument("--min-time", type=float, default=1.0, help="env: seconds to measure each case (default: %(default)s)")
    p.add_argument(
        "--algo",
        type=lambda t: _algo_list(t, frozenset({*registry.names(), "fleet"})),
        default=list(registry.names()),
        help="train: comma-separated algorithms (fleet: the fleet policy's trainer)",
    )
    p.add_argument("--iterations", type=int, default=2, help="train: timed iterations per algorithm")
    p.add_argument("--uavs", type=_positive_ints, default=[4, 16, 64], help="world, session: fleet sizes")
    p.add_argument(
        "--session-policy",
        default="auto",
        help="session: what every runtime flies (auto: the fleet policy where its ranges allow, else heuristic:tour-targets)",
    )
    p.add_argument("--slots", type=int, default=300, help="session: slots per session (default: %(default)s)")
    p.add_argument(
        "--teammates",
        choices=["fleet", "telemetry"],
        default="fleet",
        help="session: the runtimes' source of teammate state (default: %(default)s)",
    )
    p.add_argument(
        "--runtimes-per-process",
        type=int,
        default=1,
        help="session: runtimes each runtime process runs (LaunchConfig.runtimes_per_process; default: 1)",
    )
    p.add_argument(
        "--fleet-beacon-refresh-slots",
        type=int,
        default=1,
        help="session: the world's age-table beacons on change plus a refresh every k slots "
        "(LaunchConfig.fleet_beacon_refresh_slots; default: 1, every slot)",
    )
    p.add_argument("--out", default="", help="session: output directory (default: a new temporary one)")
    p.add_argument(
        "--autopilot",
        choices=["emulated", "arducopter"],
        default="emulated",
        help="session: what flies the UAVs (ArduCopterConfig.autopilot; default: %(default)s)",
    )
    p.add_argument("--sitl-binary", default="", help="session: ArduCopter SITL binary (ArduCopterConfig.sitl_binary)")
    p.add_argument("--sim-seconds", type=float, default=60.0, help="world: simulated seconds per fleet size")
    p.add_argument("--policy", default=DEFAULT_POLICY, help="runtime: policy artifact (default: %(default)s)")
    p.add_argument("--decisions", type=int, default=5000, help="runtime: timed decisions")
    p.add_argument("--layout-seeds", type=int_list, default=[0, 101, 102, 103], help="plan: sensor layouts")
    p.add_argument("--clock", default=None, help="flood, session: the world's clock (default: x4 flood, x5 session)")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="flood, attack: bad samples per second (default: 20000 for flood, as fast as it can for attack)",
    )
    p.add_argument(
        "--flood-seconds", type=float, default=10.0, help="flood, attack: wall seconds of flooding (default: %(default)s)"
    )
    p.add_argument(
        "--pool",
        choices=["bad", "fuzz"],
        default="bad",
        help="flood: bad input (noise, damaged frames, slow and oversize samples) or fuzz (mutated signed "
        "companion frames, the world signing; default: %(default)s)",
    )
    p.add_argument("--puts", type=int, default=1_000_000, help="attack: keyless junk puts at most (default: %(default)s)")
    p.add_argument(
        "--topology",
        choices=["router", "world"],
        default="router",
        help="attack: the session's processes meet at a router (the junk reaches everyone) or at the "
        "world's listener (the junk reaches the world only) (default: %(default)s)",
    )
    p.add_argument("--size-mb", type=int, default=1024, help="zipbomb: MiB of zeros in the bomb member (default: %(default)s)")
    p.add_argument("--frames", type=int, default=1_000_000, help="fuzz: mutated samples per parser (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--default-allocator", action="store_true", help="measure with glibc's default malloc settings (see lbdsil/perf.py)"
    )
    p.set_defaults(func=cmd_bench)


def _add_training_parsers(sub, command: str | None) -> None:
    """train, fleet-train, experiment, export, keygen."""
    p = sub.add_parser("train", help="train a multi-agent policy")
    if command == "train":  # flags from TrainConfig (importing it loads torch: only when needed)
        from training.train import TrainConfig

        add_config_args(p, TrainConfig)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("fleet-train", help="train the fleet policy (target-level MAPPO-TM, entity encoder)")
    _add_scenario_args(p)
    p.add_argument("--out", required=True, help="run directory, e.g. runs/fleet-s0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--fleet-set",
        dest="fleet_overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="training config field (training.fleet_train.FleetTrainConfig), e.g. --fleet-set "
        "ppo_iters=200 --fleet-set ranges.uavs=[2,8]",
    )
    p.add_argument("--time-budget-min", type=float, default=None, help="stop after this many wall minutes")
    p.add_argument("--init", default="", metavar="CHECKPOINT", help="start from this fleet checkpoint")
    p.add_argument(
        "--init-phase",
        choices=("ppo", "imitation"),
        default="ppo",
        help="with --init: start PPO (no imitation), or go on imitating from the checkpoint's "
        "iteration up to imitation_iters (e.g. on wider ranges)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_fleet_train)

    p = sub.add_parser("experiment", help="train every algorithm x seed at one budget, evaluate, summarise")
    if command == "experiment":
        from training.experiment import ExperimentConfig

        add_config_args(p, ExperimentConfig)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser(
        "export",
        help="export a run's actor to a self-contained .lbdpolicy artifact; "
        "'export mcap SESSION_DIR -o F.mcap': a session's recording as MCAP",
    )
    p.add_argument(
        "source",
        help="runs/NAME (its best.pt) or path/to/checkpoint.pt; or X.lbdpolicy with --sign "
        "(a signed copy of an exported artifact); or mcap",
    )
    p.add_argument("session", nargs="?", default="", help="with 'mcap': the session directory (lbdsil launch --out)")
    p.add_argument("-o", "--output", required=True, help="artifact path, e.g. policies/NAME.lbdpolicy (or F.mcap)")
    p.add_argument("--onnx", action="store_true", help="also store the actor as ONNX (needs onnx, onnxruntime)")
    p.add_argument(
        "--fleet-tour",
        choices=["tspn", "cycle", "best"],
        default="",
        help="fleet checkpoints: the shared tour the artifact flies (targets.tour; default: the checkpoint's)",
    )
    p.add_argument(
        "--sign",
        default="",
        metavar="KEY.pem",
        help="sign the artifact with this Ed25519 private key (PEM, mode 0600; see lbdsil keygen)",
    )
    p.add_argument(
        "--trusted-key",
        default="",
        metavar="FILE",
        help="with --sign: the public key (PEM) the vehicles trust; a signing key that is not its pair "
        "is refused, and the written artifact is verified with it",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("keygen", help="write a new Ed25519 key pair for signing artifacts")
    p.add_argument(
        "private",
        metavar="PRIVATE.pem",
        help="private key to write (mode 0600); the public key goes next to it as PRIVATE.pub.pem",
    )
    p.set_defaults(func=cmd_keygen)


def _add_evaluation_parsers(sub) -> None:
    """evaluate, plan, bound, plot, scenario, rollout."""
    p = sub.add_parser("evaluate", help="evaluate a run, checkpoint, artifact or heuristic")
    p.add_argument(
        "--policy",
        required=True,
        help="runs/NAME | path/to/checkpoint.pt | path/to/X.lbdpolicy | heuristic:greedy | heuristic:tour | "
        "heuristic:lead | heuristic:cycle",
    )
    _add_scenario_args(p)
    p.add_argument("--episodes", type=int, default=4, help="episodes per seed and layout")
    p.add_argument("--seeds", type=int_list, default=[0])
    p.add_argument(
        "--layout-seeds",
        type=int_list,
        default=None,
        help="evaluate on these sensor layouts (sensors.layout_seed) instead of the scenario's",
    )
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of taking the argmax")
    p.add_argument("--no-bound", action="store_true", help="skip the lower bound on peak AoI (lower_bound_s)")
    p.add_argument(
        "--peak-from-slot",
        type=int,
        default=None,
        metavar="SLOT",
        help="also report the peak AoI over the slots from SLOT on (peak_aoi_window_s)",
    )
    p.add_argument(
        "--trusted-key",
        default="",
        metavar="FILE",
        help="Ed25519 public key (PEM): evaluate --policy only if it is an artifact signed by this key",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("plan", help="plan a fleet policy's tour of a mission once, for `lbdsil runtime --plan`")
    p.add_argument("--policy", required=True, help="the fleet policy (.lbdpolicy) the runtimes fly")
    _add_scenario_args(p)
    p.add_argument("-o", "--output", required=True, help="plan file to write (JSON), e.g. runs/plan.json")
    p.add_argument(
        "--trusted-key",
        default="",
        metavar="FILE",
        help="Ed25519 public key (PEM): plan only with an artifact signed by this key",
    )
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("bound", help="proven lower bound on peak AoI per sensor layout (docs/bounds.md)")
    _add_scenario_args(p)
    p.add_argument("--layout-seeds", type=int_list, default=[0], help="sensor layouts (sensors.layout_seed)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bound)

    p = sub.add_parser("plot", help="paper-style figures from runs and evaluations")
    p.add_argument(
        "kind",
        choices=["curves", "fleet-curves", "peak", "eta", "trajectories"],
        help="curves: Fig. 3 from run dirs; peak / eta: Fig. 4a / 4b from evaluate --json files; "
        "trajectories: Fig. 4c of --policy",
    )
    p.add_argument(
        "inputs", nargs="*", help="run directories (curves); evaluate --json files or experiment summary.json files (peak, eta)"
    )
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    p.add_argument("--policy", default="heuristic:greedy", help="trajectories: the policy to fly")
    _add_scenario_args(p)
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("scenario", help="print a resolved scenario and its derived quantities")
    _add_scenario_args(p)
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("rollout", help="run episodes of the batched env with a simple built-in policy")
    _add_scenario_args(p)
    p.add_argument("--policy", choices=["random", "hold"], default="random")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_rollout)


def main(argv: list[str] | None = None) -> int:
    from lbdsil.perf import tune_allocator
    from wire.supervision import exit_with_parent

    exit_with_parent()  # a child of `lbdsil launch` ends with it
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(next((a for a in argv if not a.startswith("-")), None))
    args = parser.parse_args(argv)
    from lbdsil.logs import configure_logging

    configure_logging(args.command)
    if not getattr(args, "default_allocator", False):
        tune_allocator()
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"lbdsil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`| head`): nothing more to say, and no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
