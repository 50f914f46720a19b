"""`lbdsil bench WHAT`: one config dataclass per benchmark (its flags, lbdsil/args.py), how it runs
and how a result reads on one line."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field

from training import registry
from world_model.scenario import ScenarioRef

from .args import add_config_args, config_from_args, int_list

DEFAULT_POLICY = "policies/paper_mappo_tm.lbdpolicy"


def positive_ints(text: str) -> list[int]:
    values = int_list(text)
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def algo_list(text: str, known: frozenset = frozenset(registry.names())) -> list[str]:
    """Comma-separated registry names (the fleet trainer's included: `bench train` times it too)."""
    algos = [a.strip() for a in text.split(",") if a.strip()]
    bad = [a for a in algos if a not in known]
    if bad or not algos:
        raise argparse.ArgumentTypeError(f"unknown algorithm(s) {bad or text!r}: choose from {', '.join(sorted(known))}")
    return algos


@dataclass(frozen=True)
class _Bench:
    """What every benchmark takes besides its own settings, and what it does with its report: one
    line per result (or one JSON object)."""

    json: bool = False
    """Print the report as one JSON object."""
    default_allocator: bool = False
    """Measure with glibc's default malloc settings (see lbdsil/perf.py)."""

    def run(self) -> dict:
        raise NotImplementedError

    def line(self, r: dict, report: dict) -> str:
        raise NotImplementedError

    def show(self, report: dict) -> None:
        for r in report["results"]:
            print(self.line(r, report))


@dataclass(frozen=True)
class EnvBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    num_envs: tuple[int, ...] = field(default=(1, 64, 1024, 4096), metadata={"type": positive_ints})
    """Batch sizes, e.g. 1,64,1024."""
    min_time_s: float = 1.0
    """Seconds to measure each case."""

    def run(self) -> dict:
        from benchmarks.env import bench_env

        return bench_env(self.scenario.load(), list(self.num_envs), min_time_s=self.min_time_s)

    def show(self, report: dict) -> None:
        print(f"{'envs':>6} {'agent-steps/s':>15} {'kernel agent-steps/s':>22} {'ratio':>6}")
        for r in report["results"]:
            steps = f"{r['agent_steps_per_s']:>15,} {r['kernel_agent_steps_per_s']:>22,}"
            print(f"{r['num_envs']:>6} {steps} {r['env_vs_kernel']:>6.2f}")


@dataclass(frozen=True)
class TrainBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    algo: tuple[str, ...] = field(default=registry.names(target_level=False), metadata={"type": algo_list, "csv": True})
    """Comma-separated algorithms (fleet: the fleet policy's trainer)."""
    iterations: int = 2
    """Timed iterations per algorithm."""

    def run(self) -> dict:
        from benchmarks.train import bench_train

        return bench_train(self.scenario.load(), list(self.algo), iterations=self.iterations)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['algo']:>17}: {r['agent_steps_per_s']:>9,} agent-steps/s, {r['env_steps_per_s']:>7,} env-steps/s"
            + (f", {r['decisions_per_s']:,} decisions/s" if "decisions_per_s" in r else "")
            + f" ({r['num_envs']} envs)"
        )


@dataclass(frozen=True)
class WorldBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    uavs: tuple[int, ...] = field(default=(4, 16, 64), metadata={"type": positive_ints})
    """Fleet sizes."""
    sim_s: float = field(default=60.0, metadata={"flag": "--sim-seconds"})
    """Simulated seconds per fleet size."""

    def run(self) -> dict:
        from benchmarks.world import bench_world

        return bench_world(self.scenario, list(self.uavs), sim_seconds=self.sim_s)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['uavs']:>4} UAVs: {r['real_time_factor']:>8.1f}x real time, "
            f"command RTT p50 {r['command_rtt_p50_us']} us, p99 {r['command_rtt_p99_us']} us"
        )


@dataclass(frozen=True)
class FloodBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    clock: str = "x4"
    """The world's clock."""
    rate_hz: float = 20_000.0
    """Bad samples per second."""
    flood_s: float = field(default=10.0, metadata={"flag": "--flood-seconds"})
    """Wall seconds of flooding."""
    pool: str = field(default="bad", metadata={"choices": ("bad", "fuzz"), "metavar": "{bad,fuzz}"})
    """Bad input (noise, damaged frames, slow and oversize samples) or fuzz (mutated signed companion
    frames, the world signing)."""

    def run(self) -> dict:
        from benchmarks.flood import bench_flood

        return bench_flood(self.scenario, clock=self.clock, rate_hz=self.rate_hz, flood_s=self.flood_s, pool=self.pool)

    def show(self, report: dict) -> None:
        r = report
        print(
            f"clock {r['clock']} (tick {r['nominal_tick_ms']} ms), {r['rate_sent_hz']:,} bad samples/s "
            f"for {r['flood_s']:g} s; RSS growth {r['rss_mb']['growth']} MB; every sample accounted for: "
            f"{r['accounted']}; tlog whole: {r['tlog']['whole']}"
        )
        super().show(report)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['phase']:>6}: tick jitter p50 {r['jitter_p50_ms']} ms, "
            f"p99 {r['jitter_p99_ms']} ms, max {r['jitter_max_ms']} ms ({r['ticks']} ticks)"
        )


@dataclass(frozen=True)
class FuzzBench(_Bench):
    frames: int = 1_000_000
    """Mutated samples per parser."""
    policy: str = DEFAULT_POLICY
    """The runtime's policy artifact."""

    def run(self) -> dict:
        from benchmarks.fuzz import bench_fuzz

        return bench_fuzz(self.frames, policy=self.policy)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['parser']:>7}: {r['samples']:,} mutated samples, {r['escaped_exceptions']} escaped exceptions, "
            f"{r['samples_per_s']:,} samples/s, RSS growth {r['rss_growth_mb']} MB"
        )


@dataclass(frozen=True)
class AttackBench(_Bench):
    clock: str = "x5"
    """The session's clock."""
    puts: int = 1_000_000
    """Keyless junk puts at most."""
    flood_s: float = field(default=10.0, metadata={"flag": "--flood-seconds"})
    """Wall seconds of flooding."""
    topology: str = field(default="router", metadata={"choices": ("router", "world"), "metavar": "{router,world}"})
    """The session's processes meet at a router (the junk reaches everyone) or at the world's listener
    (the junk reaches the world only)."""
    rate_hz: float = 0.0
    """Junk puts per second (0 = as fast as it can)."""

    def run(self) -> dict:
        from benchmarks.attack import bench_attack

        return bench_attack(clock=self.clock, puts=self.puts, flood_s=self.flood_s, topology=self.topology, rate_hz=self.rate_hz)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['case']:>13}: peak AoI {r['peak_aoi_s']} s, genuine samples "
            f"dropped: world {r['world_inbox']['dropped_genuine']}, runtimes "
            f"{r['runtime_inboxes']['dropped_genuine']}; junk dropped {r['world_inbox']['dropped_junk']} + "
            f"{r['runtime_inboxes']['dropped_junk']}; clock late p99 {r['clock_late_ms_p99']} ms"
            + (f"; {r['junk_puts']:,} junk puts in {r['flood_wall_s']} s" if "junk_puts" in r else "")
        )


@dataclass(frozen=True)
class ZipbombBench(_Bench):
    size_mb: int = 1024
    """MiB of zeros in the bomb member."""

    def run(self) -> dict:
        from benchmarks.zipbomb import bench_zipbomb

        return bench_zipbomb(self.size_mb)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['case']:>13}: a {r['member_mb']} MiB member ({r['file_mb']} MB "
            f"file) refused in {r['seconds']} s, peak RSS +{r['rss_growth_mb']} MB: {r['refused']}"
        )


@dataclass(frozen=True)
class PlanBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    layout_seeds: tuple[int, ...] = (0, 101, 102, 103)
    """Sensor layouts."""
    processes: int = 2
    """Processes that share each plan search (`planning.workers.PlanWorkers`); each layout is also
    planned by one process alone, and the two plans must be the same."""

    def validate(self) -> PlanBench:
        from planning.workers import check_processes

        check_processes(self.processes)
        return self

    def run(self) -> dict:
        from benchmarks.plan import bench_plan

        return bench_plan(self.scenario.load(), list(self.layout_seeds), self.processes)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"layout {r['layout_seed']:>4}: plan {r['plan_s']:.2f} s with {report['processes']} processes, "
            f"{r['plan_one_process_s']:.2f} s with one (peak AoI "
            f"{r['peak_aoi_s']:.0f} s, {r['variant']}), bound {r['bound_s']:.2f} s ({r['lower_bound_s']:.0f} s)"
        )


@dataclass(frozen=True)
class RuntimeBench(_Bench):
    policy: str = DEFAULT_POLICY
    """The policy artifact."""
    decisions: int = 5000
    """Timed decisions."""

    def run(self) -> dict:
        from benchmarks.runtime import bench_runtime

        return bench_runtime(self.policy, decisions=self.decisions)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['backend']:>12}: per decision p50 {r['p50_us']} us, p99 "
            f"{r['p99_us']} us, max {r['max_us']} us ({report['decisions']} decisions, 1 thread)"
        )


@dataclass(frozen=True)
class SessionBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    uavs: tuple[int, ...] = field(default=(4, 16, 64), metadata={"type": positive_ints})
    """Fleet sizes."""
    policy: str = field(default="auto", metadata={"aliases": ("--session-policy",)})
    """What every runtime flies (auto: the fleet policy where its ranges allow, else heuristic:tour-targets)."""
    clock: str = "x5"
    """The world's clock."""
    slots: int = 300
    """Slots per session."""
    teammates: str = field(default="fleet", metadata={"choices": ("fleet", "telemetry"), "metavar": "{fleet,telemetry}"})
    """The runtimes' source of teammate state (RuntimeProcessConfig.teammates)."""
    out: str = ""
    """Output directory ('' = a new temporary one)."""
    runtimes_per_process: int = 1
    """Runtimes each runtime process runs (LaunchConfig.runtimes_per_process)."""
    fleet_beacon_refresh_slots: int = 1
    """The world's age-table beacons on change plus a refresh every k slots (WorldConfig.fleet_beacon_refresh_slots;
    1 = every slot)."""
    autopilot: str = field(default="emulated", metadata={"choices": ("emulated", "arducopter"), "metavar": "AUTOPILOT"})
    """What flies the UAVs (ArduCopterConfig.autopilot)."""
    sitl_binary: str = field(default="", metadata={"metavar": "PATH"})
    """ArduCopter SITL binary (ArduCopterConfig.sitl_binary)."""

    def run(self) -> dict:
        from benchmarks.session import bench_session

        return bench_session(
            self.scenario,
            list(self.uavs),
            policy=self.policy,
            clock=self.clock,
            slots=self.slots,
            teammates=self.teammates,
            out=self.out,
            runtimes_per_process=self.runtimes_per_process,
            fleet_beacon_refresh_slots=self.fleet_beacon_refresh_slots,
            autopilot=self.autopilot,
            sitl_binary=self.sitl_binary,
        )

    def line(self, r: dict, report: dict) -> str:
        return (
            f"{r['uavs']:>4} UAVs ({r['policy']}): {r['real_time_factor']:.2f}x real "
            f"time, runtime RSS {r['runtime_rss_mb']} MB, {r['frames_per_runtime_per_slot']} frames per "
            f"runtime and slot, decision p99 {r['decision_p99_us']} us, {r['runtimes_lost']} runtimes lost"
        )


@dataclass(frozen=True)
class ReplanBench(_Bench):
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    layout_seeds: tuple[int, ...] = (0, 101, 102, 103)
    """Sensor layouts."""
    lost_slot: int = 200
    """The slot after which a UAV is taken out of the fleet."""
    lost_uav: int = 0
    """The UAV taken out."""

    def validate(self) -> ReplanBench:
        n_uav = self.scenario.load().uav.count
        if not 0 <= self.lost_uav < n_uav or n_uav < 2:
            raise ValueError(f"--lost-uav {self.lost_uav}: the scenario's fleet has UAVs 0..{n_uav - 1} (and needs 2 or more)")
        if not 0 < self.lost_slot < self.scenario.load().time.episode_slots:
            raise ValueError(f"--lost-slot {self.lost_slot}: must lie inside the episode")
        return self

    def run(self) -> dict:
        from benchmarks.replan import bench_replan

        return bench_replan(self.scenario.load(), list(self.layout_seeds), self.lost_slot, self.lost_uav)

    def line(self, r: dict, report: dict) -> str:
        return (
            f"layout {r['layout_seed']:>4}: re-plan {r['replan_s']:.2f} s, {r['replan_cycles_built_s']:.2f} s with the "
            f"cycles built (peak AoI {r['flown_peak_s']:.0f} s over the rest, {r['variant']})"
        )


BENCHES: dict[str, tuple[type, str]] = {
    "env": (EnvBench, "env and bare-kernel throughput"),
    "train": (TrainBench, "training throughput (fleet: decisions/s too)"),
    "world": (WorldBench, "the world's real-time factor and command round trip"),
    "runtime": (RuntimeBench, "per-decision latency of a runtime"),
    "plan": (PlanBench, "planning time of heuristic:cycle and of the bound"),
    "replan": (ReplanBench, "time of the survivors' re-plan after a loss"),
    "flood": (FloodBench, "the world's clock under a flood of bad input"),
    "fuzz": (FuzzBench, "mutated MAVLink through the world's and the runtime's parsers"),
    "session": (SessionBench, "accelerated sessions per fleet size: real-time factor, runtime memory"),
    "zipbomb": (ZipbombBench, "an artifact with a decompression bomb member, refused"),
    "attack": (AttackBench, "a keyless flood against a signed session"),
}
"""`lbdsil bench` subcommand -> its config and what it measures."""


def cmd_bench(args: argparse.Namespace) -> int:
    from lbdsil.perf import tune_allocator

    cfg = config_from_args(BENCHES[args.what][0], args)
    tuned = False if cfg.default_allocator else tune_allocator()
    report = cfg.run()
    if args.what == "env":
        report["allocator_tuned"] = tuned
    if cfg.json:
        print(json.dumps(report))
    else:
        cfg.show(report)
    return 0


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="throughput/latency benchmarks")
    what = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    for name, (cls, text) in BENCHES.items():
        q = what.add_parser(name, help=text, description=text)
        add_config_args(q, cls, config_file=False)
    p.set_defaults(func=cmd_bench, tunes_allocator=True)  # as its --default-allocator says
