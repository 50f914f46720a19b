"""The evaluation subcommands of `lbdsil`: evaluate, plan, bound, plot, scenario, rollout. One config
dataclass per command (its flags, lbdsil/args.py); the scenario is a nested `ScenarioRef`
(--scenario, --set), evaluate's settings a nested `evaluation.config.EvaluationConfig`."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from evaluation.config import EvaluationConfig
from world_model.scenario import ScenarioRef

from .args import add_config_args, config_from_args

TRUSTED_KEY = {"metavar": "FILE"}
"""Metadata of a --trusted-key field (an Ed25519 public key file)."""


def _nonempty(name: str, value: str, what: str) -> None:
    if not value:
        raise ValueError(f"{name} = '': give {what}")


@dataclass(frozen=True)
class EvaluateCommand:
    """`lbdsil evaluate`: evaluate a run, checkpoint, artifact or heuristic."""

    policy: str
    """What to evaluate: runs/NAME | path/to/checkpoint.pt | path/to/X.lbdpolicy | heuristic:greedy |
    heuristic:tour | heuristic:lead | heuristic:cycle."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    """Episodes, seeds, layouts and the bound."""
    stochastic: bool = False
    """Sample actions instead of taking the argmax."""
    trusted_key: str = field(default="", metadata=TRUSTED_KEY)
    """Ed25519 public key (PEM): evaluate --policy only if it is an artifact signed by this key."""
    json: bool = False
    """Print the report as one JSON object."""

    def validate(self) -> EvaluateCommand:
        _nonempty("policy", self.policy, "the policy to evaluate")
        self.scenario.validate()
        self.evaluation.validate()
        return self


@dataclass(frozen=True)
class PlanCommand:
    """`lbdsil plan`: a fleet policy's tour of a mission (or the cycle planner's plan), planned once."""

    policy: str
    """The policy the runtimes fly: a fleet policy (.lbdpolicy), heuristic:tour-targets or heuristic:cycle."""
    output: str = field(metadata={"aliases": ("-o",), "metavar": "FILE"})
    """Plan file to write (JSON), e.g. runs/plan.json."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The mission's scenario: TOML file and overrides."""
    trusted_key: str = field(default="", metadata=TRUSTED_KEY)
    """Ed25519 public key (PEM): plan only with an artifact signed by this key."""
    processes: int = 2
    """Processes that share the search (`planning.workers.PlanWorkers`; 1 = this one alone): the plan
    is the same for any number."""

    def validate(self) -> PlanCommand:
        _nonempty("policy", self.policy, "the policy to plan for")
        _nonempty("output", self.output, "the plan file to write")
        from planning.workers import check_processes

        check_processes(self.processes)
        self.scenario.validate()
        return self


@dataclass(frozen=True)
class BoundCommand:
    """`lbdsil bound`: the proven lower bound on peak AoI per sensor layout (docs/bounds.md)."""

    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    layout_seeds: tuple[int, ...] = (0,)
    """Sensor layouts (sensors.layout_seed)."""
    json: bool = False
    """Print the bounds as one JSON object."""

    def validate(self) -> BoundCommand:
        self.scenario.validate()
        if not self.layout_seeds:
            raise ValueError("layout_seeds = (): give at least one sensor layout")
        return self


PLOT_KINDS = ("curves", "fleet-curves", "peak", "eta", "trajectories")


@dataclass(frozen=True)
class PlotCommand:
    """`lbdsil plot KIND INPUTS... -o F.png`: paper-style figures from runs and evaluations."""

    kind: str = field(metadata={"positional": True, "choices": PLOT_KINDS})
    """curves: Fig. 3 from run dirs; fleet-curves: from fleet-train log.jsonl files; peak / eta: Fig. 4a
    / 4b from evaluate --json files; trajectories: Fig. 4c of --policy."""
    output: str = field(metadata={"aliases": ("-o",), "metavar": "PNG"})
    """PNG file to write."""
    inputs: tuple[str, ...] = field(default=(), metadata={"positional": True})
    """Run directories (curves), log.jsonl files (fleet-curves), evaluate --json files or experiment
    summary.json files (peak, eta); none for trajectories."""
    policy: str = "heuristic:greedy"
    """Trajectories: the policy to fly."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """Trajectories: the scenario flown (TOML file and overrides)."""

    def validate(self) -> PlotCommand:
        if self.kind not in PLOT_KINDS:
            raise ValueError(f"kind = {self.kind!r}: one of {', '.join(PLOT_KINDS)}")
        _nonempty("output", self.output, "the PNG file to write")
        if self.kind == "trajectories":
            if self.inputs:
                raise ValueError(f"inputs = {self.inputs}: trajectories reads no files, it flies --policy")
            self.scenario.validate()
        elif not self.inputs:
            raise ValueError(f"inputs = (): {self.kind} plots files, give at least one")
        return self


@dataclass(frozen=True)
class ScenarioCommand:
    """`lbdsil scenario`: print a resolved scenario and its derived quantities."""

    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""

    def validate(self) -> ScenarioCommand:
        self.scenario.validate()
        return self


ROLLOUT_POLICIES = ("random", "hold")


@dataclass(frozen=True)
class RolloutCommand:
    """`lbdsil rollout`: episodes of the batched env with a simple built-in policy (lbdsil/rollout.py)."""

    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    policy: str = field(default="random", metadata={"choices": ROLLOUT_POLICIES, "metavar": "{random,hold}"})
    """random: uniform random actions; hold: every UAV hovers (needs actions.allow_hold)."""
    episodes: int = 4
    """Episodes, run side by side."""
    seed: int = 0
    """Seed of the episodes and of the random actions."""
    json: bool = False
    """Print the report as one JSON object."""

    def validate(self) -> RolloutCommand:
        self.scenario.validate()
        if self.policy not in ROLLOUT_POLICIES:
            raise ValueError(f"policy = {self.policy!r}: one of {', '.join(ROLLOUT_POLICIES)}")
        if self.episodes < 1:
            raise ValueError(f"episodes = {self.episodes}: must be >= 1")
        return self


def cmd_scenario(args: argparse.Namespace) -> int:
    from world_model.summary import describe_scenario

    cfg = config_from_args(ScenarioCommand, args)
    print(json.dumps(describe_scenario(cfg.scenario.load()), indent=2))
    return 0


def cmd_rollout(args: argparse.Namespace) -> int:
    from lbdsil.rollout import rollout

    cfg = config_from_args(RolloutCommand, args)
    report = rollout(cfg.scenario.load(), policy=cfg.policy, episodes=cfg.episodes, seed=cfg.seed)
    if cfg.json:
        print(json.dumps(report))
        return 0
    print(
        f"scenario {report['scenario']}: {report['episodes']} episode(s) of {report['slots']} slots, policy '{report['policy']}'"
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

    cfg = config_from_args(EvaluateCommand, args)
    sc, e = cfg.scenario.load(), cfg.evaluation
    policy = load_policy(cfg.policy, sc, deterministic=not cfg.stochastic, trusted_key=cfg.trusted_key or None)
    report = evaluate(
        policy,
        sc,
        episodes=e.episodes,
        seeds=e.seeds,
        layout_seeds=e.layout_seeds or None,
        bound=e.bound,
        peak_from_slot=e.peak_from_slot,
    )
    if cfg.json:
        print(json.dumps(report))
    else:
        _print_evaluation(report)
    return 0


def _print_evaluation(report: dict) -> None:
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


def cmd_plan(args: argparse.Namespace) -> int:
    from planning.workers import PlanWorkers

    cfg = config_from_args(PlanCommand, args)
    with PlanWorkers(cfg.processes) as workers:
        return _plan(cfg, workers)


def _plan(cfg: PlanCommand, workers) -> int:
    import time

    from fleet_brain.mission import PLANNERS  # (not through policy_runtime.planner: filterpy, scipy.stats)
    from fleet_brain.plan_file import write_plan
    from planning.mission import SearchPlanner
    from policy_runtime.fleet_artifact import tour_settings
    from world_model import WorldModel

    planner = SearchPlanner(workers)  # what every runtime planning at its start would compute
    sc = cfg.scenario.load()
    if cfg.policy in PLANNERS:  # the cycle planner's fleet plan, for a runtime of default settings
        from fleet_brain.plan_file import write_cycle_plan
        from policy_runtime.planner import planner_settings
        from policy_runtime.runtime import RuntimeConfig

        started = time.perf_counter()
        plan_cfg = planner_settings(RuntimeConfig())
        plan = planner.cycle_plan(sc, plan_cfg)
        doc = write_cycle_plan(cfg.output, sc, plan_cfg, plan, policy=cfg.policy)
        print(
            f"{cfg.output}: {plan.variant} cycle of {plan.length_m:.0f} m, simulated peak AoI "
            f"{plan.simulated_peak_s:.0f} s; scenario {sc.name} (digest {doc['scenario_digest']}); planned in "
            f"{time.perf_counter() - started:.1f} s (for a runtime of default estimator and wind settings)"
        )
        return 0
    settings = tour_settings(cfg.policy, sc, trusted_key=cfg.trusted_key or None)
    if settings is None:
        raise ValueError(
            f"--policy {cfg.policy}: neither a fleet policy, heuristic:tour-targets nor "
            f"{', '.join(PLANNERS)} (only their runtimes fly a plan)"
        )
    targets, name = settings
    started = time.perf_counter()
    tour = planner.tour(WorldModel.from_scenario(sc), targets)
    doc = write_plan(cfg.output, sc, targets, tour, policy=name)
    print(
        f"{cfg.output}: {targets.tour} tour of {len(tour.tour_pos)} sensors ({tour.source}), "
        f"{tour.length_m:.0f} m, entries {tour.entries.tolist()}; scenario {sc.name} (digest "
        f"{doc['scenario_digest']}); planned in {time.perf_counter() - started:.1f} s"
    )
    return 0


def cmd_bound(args: argparse.Namespace) -> int:
    from planning.bound import lower_bounds

    cfg = config_from_args(BoundCommand, args)
    rows = lower_bounds(cfg.scenario.load(), list(cfg.layout_seeds))
    if cfg.json:
        print(json.dumps({"bounds": rows}))
    else:
        for r in rows:
            print(f"layout {r['layout_seed']}: peak AoI >= {r['lower_bound_s']:.0f} s ({r['method']})")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from evaluation import plot

    cfg = config_from_args(PlotCommand, args)
    out = Path(cfg.output)
    if cfg.kind == "curves":
        plot.training_curves([Path(p) for p in cfg.inputs], out)
    elif cfg.kind == "fleet-curves":
        plot.fleet_curves([Path(p) for p in cfg.inputs], out)
    elif cfg.kind in ("peak", "eta"):
        points = []
        for path in cfg.inputs:
            try:
                doc = json.loads(Path(path).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"{path}: not an evaluation or experiment JSON file ({exc})") from None
            points += plot.peak_points(doc, path)
        if cfg.kind == "peak":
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

        sc = cfg.scenario.load()
        plot.trajectories(load_policy(cfg.policy, sc), sc, out)
    print(out)
    return 0


COMMANDS: dict[str, tuple[type, object, str]] = {
    "evaluate": (EvaluateCommand, cmd_evaluate, "evaluate a run, checkpoint, artifact or heuristic"),
    "plan": (PlanCommand, cmd_plan, "plan a fleet policy's tour of a mission once, for `lbdsil runtime --plan`"),
    "bound": (BoundCommand, cmd_bound, "proven lower bound on peak AoI per sensor layout (docs/bounds.md)"),
    "plot": (PlotCommand, cmd_plot, "paper-style figures from runs and evaluations"),
    "scenario": (ScenarioCommand, cmd_scenario, "print a resolved scenario and its derived quantities"),
    "rollout": (RolloutCommand, cmd_rollout, "run episodes of the batched env with a simple built-in policy"),
}
"""Subcommand -> its config, its function and its help."""


def add_evaluation_parsers(sub) -> None:
    """evaluate, plan, bound, plot, scenario, rollout: every flag from the command's config (the
    scenario command's one setting is its scenario: no --config file)."""
    for name, (cls, func, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        add_config_args(p, cls, config_file=name != "scenario")
        p.set_defaults(func=func)
