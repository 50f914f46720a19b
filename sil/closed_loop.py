"""The world and one policy runtime per UAV in one process, without a transport.

The same `World` as the world process (physics, autopilots, sub-step motion) and the same
`PolicyRuntime` as the runtime process; what a link would carry is handed over directly: noisy
position fixes at every sub-step, battery and sensor beacons (radio range and fleet age table)
and teammates' reports at every slot, and each runtime's waypoint as the vehicle's guided target.
Used to check the runtime against the batched env (parity, noise) and to benchmark it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from planning.mission import SearchPlanner
from policy_runtime.fleet_artifact import FleetArtifact
from policy_runtime.fleet_runtime import fleet_policy_runtime
from policy_runtime.runtime import Command, PolicyRuntime, RuntimeConfig
from world_model.checks import check_number
from world_model.metrics import EpisodeStats
from world_model.scenario import ScenarioRef

from .autopilot import AutopilotConfig
from .world import World, WorldConfig


@dataclass(frozen=True)
class ClosedLoopConfig:
    fix_rate_hz: float = 10.0
    """Position fixes per second (the world's motion sub-steps per slot follow from it)."""
    gps_sigma_m: float = 0.0
    """Std of the Gaussian noise on each fix, per axis, m."""
    battery_sigma_j: float = 0.0
    """Std of the Gaussian noise on each battery reading, J."""
    seed: int = 0
    """Seed of the noise."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Configuration of every runtime (filter noise should match the noise above)."""
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    """Emulated autopilots; failsafe_fraction = 0 turns off the battery failsafe, which the
    batched env does not have (for parity with it)."""


@dataclass
class ClosedLoopResult:
    peak_aoi_s: float
    mean_aoi_s: float
    dead_uavs: int
    commands: list[list[Command]]
    """Per slot, the command of each UAV (None for a UAV that is not flying)."""
    positions_m: np.ndarray
    """(T + 1, U, 2) true positions at the slot boundaries."""
    fix_errors_m: np.ndarray
    """(N, 2) raw fix minus true position, for every fix given."""
    estimate_errors_m: np.ndarray
    """(N, 2) filtered estimate minus true position, right after each fix."""
    runtime_status: list[dict]
    stats: EpisodeStats | None = None
    """The episode in the schema of `lbdsil evaluate`."""


def run_closed_loop(artifact, cfg: ClosedLoopConfig = ClosedLoopConfig(), scenario=None) -> ClosedLoopResult:
    """`artifact`: a `PolicyArtifact` (flies its own scenario) or a `FleetArtifact` (flies `scenario`)."""
    fleet = isinstance(artifact, FleetArtifact)
    if fleet and scenario is None:
        raise ValueError("a fleet policy needs the scenario it flies")
    sc = scenario if fleet else artifact.scenario
    substeps = int(round(cfg.fix_rate_hz * sc.time.slot_s))
    if substeps < 1 or not math.isclose(substeps, cfg.fix_rate_hz * sc.time.slot_s):
        raise ValueError(f"fix_rate_hz = {cfg.fix_rate_hz}: must be a whole number of fixes per slot of {sc.time.slot_s} s")
    world = World(sc, WorldConfig(substeps=substeps, seed=cfg.seed, snap_moves_m=0.0, autopilot=cfg.autopilot), airborne=True)
    rng = np.random.default_rng(cfg.seed)
    U = world.model.n_uav
    planner = SearchPlanner()  # each fleet runtime plans the mission's tour at its start, as in a session
    rts = [
        fleet_policy_runtime(artifact, sc, u, cfg.runtime, planner=planner) if fleet else PolicyRuntime(artifact, u, cfg.runtime)
        for u in range(U)
    ]
    for rt in rts:
        rt.clock_speed = 0.0  # lockstep: every slot is decided before its physics runs
    try:
        return _fly(world, rts, cfg, rng, sc, U, substeps)
    finally:
        for rt in rts:
            rt.close()  # (a fleet runtime's re-plan helper)


def _decide(rt: PolicyRuntime, t_s: float, slot: int) -> Command:
    """The runtime's command for the slot, asked again while it re-plans (its own
    `replan_timeout_s` bounds the wait)."""
    cmd = rt.decide(t_s, slot)
    while cmd.kind == "wait":
        time.sleep(0.01)
        cmd = rt.decide(t_s, slot)
    return cmd


def _fly(world: World, rts: list[PolicyRuntime], cfg: ClosedLoopConfig, rng, sc, U: int, substeps: int) -> ClosedLoopResult:
    fix_err, est_err = [], []

    def noisy_fixes(t_s: float) -> np.ndarray:
        fixes = world.pos + (rng.normal(0.0, cfg.gps_sigma_m, world.pos.shape) if cfg.gps_sigma_m > 0 else 0.0)
        for u, rt in enumerate(rts):
            if world.state.uav_alive[0, u]:
                rt.on_fix(t_s, fixes[u])
                fix_err.append(fixes[u] - world.pos[u])
                est_err.append(rt.est.position()[0] - world.pos[u])
        return fixes

    def slot_reports(t_s: float, fixes: np.ndarray) -> None:
        st = world.state
        energy = st.uav_energy_j[0] + (rng.normal(0.0, cfg.battery_sigma_j, U) if cfg.battery_sigma_j > 0 else 0.0)
        ok = world.model.sensor_operational(st)[0]
        sens, age = st.sensor_pos_m[0], st.sensor_age_s[0]
        radius = sc.observation.radius_m
        for u, rt in enumerate(rts):
            if not st.uav_alive[0, u]:
                continue
            rt.on_battery(t_s, max(float(energy[u]), 0.0))
            near = np.hypot(*(sens - world.pos[u]).T) <= radius
            for s in range(len(sens)):
                rt.on_beacon(t_s, s, sens[s], float(age[s]), bool(ok[s]), radio=bool(near[s]))
            for v in range(U):
                if v != u:
                    rt.on_teammate(t_s, v, fixes[v], float(energy[v]), bool(st.uav_alive[0, v]))

    t = 0.0
    fixes = noisy_fixes(t)
    slot_reports(t, fixes)
    commands: list[list[Command]] = []
    positions = [world.pos.copy()]
    while not world.done:
        slot = world.slot
        row = []
        for u, rt in enumerate(rts):
            cmd = _decide(rt, t, slot) if world.state.uav_alive[0, u] else None
            row.append(cmd)
            if cmd is not None and cmd.target_m is not None:
                world.fleet.goto(u, cmd.target_m)
        commands.append(row)
        for k in range(substeps):
            world.step()
            t = (slot + (k + 1) / substeps) * sc.time.slot_s if k + 1 < substeps else (slot + 1) * sc.time.slot_s
            fixes = noisy_fixes(t)
        slot_reports(t, fixes)
        positions.append(world.pos.copy())
    stats = world.episode_stats()
    return ClosedLoopResult(
        peak_aoi_s=stats.peak_aoi_s,
        mean_aoi_s=stats.mean_aoi_s,
        dead_uavs=stats.dead_uavs,
        commands=commands,
        stats=stats,
        positions_m=np.array(positions),
        fix_errors_m=np.array(fix_err),
        estimate_errors_m=np.array(est_err),
        runtime_status=[rt.status() for rt in rts],
    )


@dataclass(frozen=True)
class ClosedLoopStudy:
    """`lbdsil closed-loop`: one artifact flown in-process over several noise seeds (GPS-noise studies)."""

    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario a fleet policy flies (a paper policy flies its own unless allow_scenario_change)."""
    policy: str = "policies/fleet_mappo_tm.lbdpolicy"
    """The .lbdpolicy to fly."""
    allow_scenario_change: bool = False
    """Fly a paper policy on the given scenario instead of its own (the observation layout must match)."""
    gps_noise_m: float = 0.0
    """Std of the fix noise per axis; the runtimes' filter is told the same."""
    fix_rate_hz: float = 10.0
    """Position fixes per second (a whole number per slot)."""
    seeds: tuple[int, ...] = field(default=(0,), metadata={"metavar": "SEEDS"})
    """Noise seeds, e.g. 0,1,2: one episode each."""
    backend: str = field(default="auto", metadata={"choices": ("auto", "torchscript", "onnxruntime")})
    """Actor backend of the runtimes."""
    waypoints: str = field(default="target", metadata={"choices": ("slot", "target")})
    """Fleet policies: the target as one guided waypoint (what flies), or per-slot move waypoints
    (noise-free, equal to evaluate)."""
    json: bool = False
    """Print the report as one indented JSON object (else one line per run, then the report)."""

    def validate(self) -> ClosedLoopStudy:
        self.scenario.validate()
        check_number("gps_noise_m", self.gps_noise_m, 0)
        check_number("fix_rate_hz", self.fix_rate_hz, 0, low_open=True)
        if not self.seeds:
            raise ValueError("seeds = (): give at least one noise seed")
        return self

    def run(self) -> dict:
        """Every seed's episode (`EpisodeStats` plus fix and estimate RMSE) and the mean peak AoI. The
        battery failsafe is off (the batched env has none), so the numbers compare with evaluate."""
        self.validate()
        from policy_runtime.artifact import load_artifact
        from policy_runtime.estimator import EstimatorConfig
        from policy_runtime.fleet_artifact import load_fleet_artifact
        from policy_runtime.spec import PolicySpec

        sc = self.scenario.load()
        if PolicySpec.parse(self.policy).is_fleet:
            art, fly = load_fleet_artifact(self.policy, sc), sc
        else:
            art, fly = load_artifact(self.policy, sc, allow_scenario_change=self.allow_scenario_change), None
        rt = RuntimeConfig(
            estimator=EstimatorConfig(fix_sigma_m=self.gps_noise_m, battery_sigma_j=0.0),
            backend=self.backend,
            waypoints=self.waypoints,
        )

        def rmse(e: np.ndarray) -> float:
            return math.sqrt(float((e**2).sum(1).mean())) if len(e) else 0.0

        runs = []
        for seed in self.seeds:
            res = run_closed_loop(
                art,
                ClosedLoopConfig(
                    fix_rate_hz=self.fix_rate_hz,
                    gps_sigma_m=self.gps_noise_m,
                    seed=seed,
                    runtime=rt,
                    autopilot=AutopilotConfig(failsafe_fraction=0.0),
                ),
                scenario=fly,
            )
            if res.stats is None:
                raise RuntimeError(f"seed {seed}: the closed loop ended without episode statistics")
            runs.append(
                {
                    "seed": seed,
                    **res.stats.to_dict(),
                    "fix_rmse_m": rmse(res.fix_errors_m),
                    "estimate_rmse_m": rmse(res.estimate_errors_m),
                }
            )
        peaks = [r["peak_aoi_s"] for r in runs]
        return {
            "policy": self.policy,
            "gps_noise_m": self.gps_noise_m,
            "fix_rate_hz": self.fix_rate_hz,
            "runs": runs,
            "peak_aoi_s": {"mean": sum(peaks) / len(peaks), "per_seed": peaks},
        }
