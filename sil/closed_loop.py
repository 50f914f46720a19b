"""The world and one policy runtime per UAV in one process, without a transport.

The same `World` as the world process (physics, autopilots, sub-step motion) and the same
`PolicyRuntime` as the runtime process; what a link would carry is handed over directly: noisy
position fixes at every sub-step, battery and sensor beacons (radio range and fleet age table)
and teammates' reports at every slot, and each runtime's waypoint as the vehicle's guided target.
Used to check the runtime against the batched env (parity, noise) and to benchmark it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from policy_runtime.fleet import FleetRuntime
from policy_runtime.fleet_artifact import FleetArtifact
from policy_runtime.runtime import Command, PolicyRuntime, RuntimeConfig
from world_model.metrics import EpisodeStats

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
    rts = [FleetRuntime(artifact, sc, u, cfg.runtime) if fleet else PolicyRuntime(artifact, u, cfg.runtime)
           for u in range(U)]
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
        ok = world.model.sensor_operational(st.slot, st.sensor_energy_j)[0]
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
            cmd = rt.decide(t, slot) if world.state.uav_alive[0, u] else None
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
        peak_aoi_s=stats.peak_aoi_s, mean_aoi_s=stats.mean_aoi_s, dead_uavs=stats.dead_uavs, commands=commands, stats=stats,
        positions_m=np.array(positions), fix_errors_m=np.array(fix_err), estimate_errors_m=np.array(est_err),
        runtime_status=[rt.status() for rt in rts])
