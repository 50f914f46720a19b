"""`lbdsil` console script: thin subcommands over run functions that tests call directly."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .args import add_config_args, config_from_args, int_list
from .bench import add_bench_parser
from .cli_training import add_training_parsers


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

    from fleet_brain.plan_file import write_plan
    from planning.mission import SearchPlanner
    from policy_runtime.fleet_artifact import tour_settings
    from policy_runtime.planner import PLANNERS
    from world_model import WorldModel

    planner = SearchPlanner()  # what every runtime planning at its start would compute

    sc = _scenario(args)
    if args.policy in PLANNERS:  # the cycle planner's fleet plan, for a runtime of default settings
        from fleet_brain.plan_file import write_cycle_plan
        from policy_runtime.planner import planner_settings
        from policy_runtime.runtime import RuntimeConfig

        started = time.perf_counter()
        plan_cfg = planner_settings(RuntimeConfig())
        plan = planner.cycle_plan(sc, plan_cfg)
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
    tour = planner.tour(WorldModel.from_scenario(sc), targets)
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


def cmd_plot(args: argparse.Namespace) -> int:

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


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """`command`: the subcommand about to run (its config flags are built; the other SIL
    subcommands import nothing)."""
    parser = argparse.ArgumentParser(prog="lbdsil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_bench_parser(sub)
    add_training_parsers(sub, command)
    _add_evaluation_parsers(sub)
    from lbdsil.cli_sil import add_sil_parsers

    add_sil_parsers(sub, command)
    return parser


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
