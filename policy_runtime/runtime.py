"""The control loop of one UAV's policy runtime, without I/O, and the `Brain` it decides through.

A transport (sil/ or a real autopilot link) feeds it timestamped telemetry and asks for one
command per slot:

    rt = PolicyRuntime(load_artifact("policies/paper_mappo_tm.lbdpolicy", scenario), uav_index=0)
    rt = PolicyRuntime(make_brain(PolicySpec.parse(policy), scenario, cfg, plan="plan.json"), uav_index=0, cfg=cfg)
    # any policy; a fleet policy or a planner flies a plan file (`lbdsil plan`) or, with
    # make_brain(..., planner=planning.mission.SearchPlanner()), plans at its start
    rt.on_fix(t_s, pos_m)                       # position fixes (scenario frame: x east, y north)
    rt.on_battery(t_s, energy_j)
    rt.on_beacon(t_s, sensor_id, pos_m, age_s, ok, radio=True)   # heard directly
    rt.on_beacon(t_s, sensor_id, pos_m, age_s, ok, radio=False)  # from the fleet's age table
    rt.on_teammate(t_s, index, pos_m, energy_j, alive)
    cmd = rt.decide(t_s, slot)                  # Command: move to cmd.target_m or hold

The runtime keeps what every policy decides on (the filtered own state, the teammates' last
reports, the sensor table), holds the UAV while its telemetry is stale, and asks its brain for the
slot's command otherwise: `PaperBrain` here (the paper's per-UAV LSTM actor on the observation of
`world_model.encode_observations`, the function the env uses), `FleetBrain` (the fleet policy or
its tour teacher, `policy_runtime.fleet_runtime`) or `CycleBrain` (`heuristic:cycle`,
`policy_runtime.planner`). Every brain's compass move becomes a command through one path
(`PolicyRuntime._move_command`, the env's move rule `world_model.dynamics.compass_moves`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from world_model import HOLD_ACTION, ObservationLayout, Scenario, WorldModel, encode_observations
from world_model.dynamics import compass_moves

from .artifact import PolicyArtifact
from .backends import BACKENDS, make_step
from .estimator import EstimatorConfig, UavEstimator


@dataclass(frozen=True)
class RuntimeConfig:
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    """Kalman filter noise and gating."""
    stale_fix_s: float = 2.0
    """No accepted position fix for longer than this: stop moving, hold, report stale telemetry."""
    heard_timeout_s: float = 1.5
    """A sensor counts as heard (radio block) if a radio beacon came within this time."""
    teammate_lost_s: float = 10.0
    """A teammate heard from before and silent for longer than this counts as lost: the fleet
    policy re-plans the fleet without it (`replan_after_loss`), and re-spaces it when it is heard again."""
    deterministic: bool = True
    """Greedy (argmax) actions; False samples from the policy."""
    seed: int = 0
    """Seed of the action sampler (deterministic = False)."""
    backend: str = "auto"
    """Actor backend: "torchscript", "onnxruntime" (artifact exported with --onnx, package
    installed) or "auto" (ONNX Runtime when possible)."""

    waypoints: str = "slot"
    """Target-level policies (the fleet policy): "slot" sends the move rule's waypoint for each
    slot (what lockstep parity with the env needs); "target" sends the target itself as one guided
    waypoint and lets the autopilot fly there (straight, at its own speed)."""
    target_lead_m: float = 0.0
    """With "target" waypoints: a sensor's touch point (or a route's bend) nearer than this is sent
    as a point this far beyond it on the line of approach, so that an autopilot that brakes to a
    stop at each guided target (ArduCopter: v^2 / 2 WPNAV_ACCEL before it) passes through it at
    speed; the next target follows once it is reached. 0: the point itself (the emulated
    autopilot arrives at speed). (`heuristic:cycle` sends its moves ahead whatever the lead.)"""
    guard_wind_mps: float = 0.0
    """Steady wind (m/s) the energy guard budgets the way home for, from its worst direction
    (`EnergyGuardConfig.wind_mps` in `fleet_brain.safety`); replaces the policy's or planner's own
    setting when > 0."""

    replan_after_loss: bool = True
    """Fleet policies: after a teammate is lost, re-plan the survivors' tour from this runtime's
    picture in a helper process started then (`policy_runtime.replan_helper`: it needs numba, the
    `jit` extra, and takes about 440 MB at its peak and 10-15 s for the paper scenario). False, the
    policy's own `targets.replan_after_loss` off, or no numba installed: re-space on the old tour."""
    replan_lead_s: float = 30.0
    """Free-running: the wall time a re-plan is expected to take. The helper plans for the state the
    model predicts that far ahead (in the clock's slots: `x<k>` makes it k times as many), flying the
    replica on with the tour rule, and the survivors take the tour at that slot, or when it comes
    if later. 0: a tour for the state at the loss, taken when it comes. A re-plan expected after
    the episode's end is not asked for (at `--clock x20`, 30 s are 600 slots). (Lockstep waits
    instead.)"""
    replan_timeout_s: float = 120.0
    """How long a runtime waits for its re-plan before it re-spaces on the old tour instead. In
    lockstep its slot waits for the tour (the world waits while the runtime says it is re-planning);
    on a free-running clock the fleet re-spaces meanwhile and takes the tour when it comes."""

    def validate(self) -> RuntimeConfig:
        self.estimator.validate()
        if self.waypoints not in ("slot", "target"):
            raise ValueError(f"runtime.waypoints = {self.waypoints!r}: choose slot or target")
        if self.backend not in BACKENDS:
            raise ValueError(f"runtime.backend = {self.backend!r}: choose from {', '.join(BACKENDS)}")
        if not (math.isfinite(self.replan_lead_s) and 0 <= self.replan_lead_s <= 3600):
            raise ValueError(f"runtime.replan_lead_s = {self.replan_lead_s}: must lie in [0, 3600] s")
        for name in ("stale_fix_s", "heard_timeout_s", "teammate_lost_s", "replan_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"runtime.{name} = {v}: must be a finite value > 0")
        if not (math.isfinite(self.target_lead_m) and 0 <= self.target_lead_m <= 100):
            raise ValueError(f"runtime.target_lead_m = {self.target_lead_m}: must lie in [0, 100] m")
        if not (math.isfinite(self.guard_wind_mps) and 0 <= self.guard_wind_mps <= 30):
            raise ValueError(f"runtime.guard_wind_mps = {self.guard_wind_mps}: must lie in [0, 30] m/s")
        if self.target_lead_m and self.waypoints != "target":
            raise ValueError("runtime.target_lead_m needs waypoints = target (slot waypoints are one move each)")
        return self


@dataclass(frozen=True)
class Command:
    slot: int
    """The slot this command is for (transports stamp it on the position target)."""
    kind: str
    """"move" (fly to target_m), "hold" (stay; target_m is the position to hold, or None if unknown)
    or "wait" (no command yet: the slot is decided once the brain is ready, `FleetBrain`'s re-plan
    in lockstep; target_m is None)."""
    target_m: np.ndarray | None
    """Horizontal waypoint in the scenario frame (x east, y north), m."""
    altitude_m: float
    """Flight altitude H, m."""
    action: int | None
    """Action index of the policy (None when the policy was not asked)."""
    reason: str
    """"policy", "geofence" (the move would leave the area), "stale telemetry", "no battery reading",
    "give way" (a teammate with the right of way crosses the UAV's line, `FleetBrain._give_way`),
    "takeoff" (at H before the slot the mission's plan begins, `uav.takeoff_slots`: held over its start)."""
    logits: np.ndarray | None = None
    """The actor's logits for this decision."""
    decided: str = ""
    """Fleet runtimes: why the UAV took a new target in this slot (`fleet_brain.targets.DECIDE_CAUSES`;
    "" = it kept its target), for the decision log."""
    fleet_target: int | None = None
    """Fleet runtimes: the target the UAV flies to (a sensor index; the sensor count = the charging
    area), for the decision log."""
    rule_target: int | None = None
    """Fleet runtimes, in a slot the UAV decided: the target the tour teacher's rule picks on the same
    tokens (where a network's `fleet_target` differs, the network overruled the rule), for the log."""
    mates_deciding: tuple[tuple[int, int], ...] = ()
    """Fleet runtimes, in a slot the UAV decided: (sysid, target) of each teammate that decided in
    the same slot in this runtime's replica of the fleet (two deciding at once take different
    sensors, the lower sysid first), for the log."""


class Brain(Protocol):
    """What decides for a `PolicyRuntime`: made for a mission (`make_brain`), then bound to the one
    runtime whose picture it reads and whose `_move_command` its moves go through."""

    scenario: Scenario
    """The mission it flies (the runtime's scenario)."""

    def bind(self, rt: PolicyRuntime) -> None:
        """Take up the runtime it decides for (once, when the runtime is made)."""

    def reset(self) -> None:
        """A new mission or a reconnect: forget what it remembers (LSTM state, plan progress, targets)."""

    def warm_up(self) -> None:
        """Compute or run once what the first decision would otherwise wait for, then forget it."""

    def choose(self, t_s: float, slot: int) -> Command:
        """The slot's command, with the runtime's telemetry fresh (own fix and battery)."""

    def on_teammate_target(self, t_s: float, index: int, target_m) -> bool:
        """Where another UAV's autopilot is flying to; False if the report is refused."""

    def status(self) -> dict:
        """What it shows in the runtime's status (its "backend" among it)."""


class PolicyRuntime:
    """The control loop of one UAV: inputs, estimator, stale-telemetry holds, one command per slot
    from its `brain`."""

    def __init__(self, brain: Brain | PolicyArtifact, uav_index: int, cfg: RuntimeConfig = RuntimeConfig()):
        """`brain`: what decides (`make_brain`); a paper-policy artifact flies its actor (`PaperBrain`)."""
        self.brain: Brain = PaperBrain(brain) if isinstance(brain, PolicyArtifact) else brain
        sc = self.brain.scenario
        self.cfg = cfg.validate()
        self.scenario = sc
        self.model = WorldModel.from_scenario(sc)
        self.layout = ObservationLayout.from_scenario(sc)
        U, S = sc.uav.count, sc.sensors.count
        if not 0 <= uav_index < U:
            raise ValueError(f"uav_index = {uav_index}: must lie in [0, {U})")
        self.uav = uav_index
        self.est = UavEstimator(cfg.estimator)
        # fleet arrays in the encoder's (B = 1) shapes
        self.fleet_pos = np.zeros((1, U, 2))
        self.fleet_energy = np.zeros((1, U))
        self.fleet_alive = np.zeros((1, U), dtype=bool)
        self.mate_heard_s = np.full(U, -np.inf)  # time of each teammate's last report
        self.sensor_pos = np.zeros((1, S, 2))
        self.sensor_age = np.zeros((1, S))  # age at sensor_age_t
        self.sensor_age_t = np.zeros(S)
        self.sensor_ok = np.zeros((1, S), dtype=bool)
        self.sensor_seen = np.zeros(S, dtype=bool)  # any beacon (radio or fleet) so far
        self.heard_t = np.full(S, -np.inf)  # time of the last radio beacon
        self.agent_index = np.array([[uav_index]])
        self._alive_one = np.ones((1, 1), dtype=bool)
        self.counters = {"decisions": 0, "holds": 0, "stale_holds": 0, "bad_beacons": 0, "bad_teammates": 0, "bad_battery": 0}
        self.stale = False
        self.clock_speed = 1.0  # simulated seconds per wall second (0: lockstep; the transport says)
        self.brain.bind(self)

    @property
    def lockstep(self) -> bool:
        """The world's clock waits for every command."""
        return self.clock_speed == 0.0

    @property
    def replanning(self) -> bool:
        """Whether the brain is re-planning the fleet (a lockstep world waits for it longer)."""
        return bool(getattr(self.brain, "replanning", False))

    def end_mission(self) -> None:
        """The world's episode is over: what the brain kept for a restart mid-mission goes."""
        end = getattr(self.brain, "end_mission", None)
        if end is not None:
            end()

    def close(self) -> None:
        """Stop what the brain runs beside the runtime (a fleet brain's re-plan helper)."""
        close = getattr(self.brain, "close", None)
        if close is not None:
            close()

    # --- lifecycle ----------------------------------------------------------------------------
    def reset_memory(self) -> None:
        """At mission start and after a reconnect: the brain forgets (LSTM state, plan, targets)."""
        self.brain.reset()

    def reset(self) -> None:
        """Forget everything (new mission): the brain's memory, estimator, sensor table, teammates."""
        self.reset_memory()
        self.est.reset()
        self.sensor_seen[:] = False
        self.sensor_ok[:] = False
        self.heard_t[:] = -np.inf
        self.fleet_alive[:] = False
        self.mate_heard_s[:] = -np.inf

    def warm_up(self) -> None:
        """Before the first decision (a lockstep world would time out on a slow first one)."""
        self.brain.warm_up()

    # --- inputs -------------------------------------------------------------------------------
    def on_fix(self, t_s: float, pos_m, vel_mps=None) -> bool:
        """A position fix; False if the gate refused it (NaN, out of order, beyond physical speed)."""
        return self.est.fix(t_s, pos_m, vel_mps)

    def on_battery(self, t_s: float, energy_j: float) -> bool:
        ok = self.est.battery(t_s, energy_j)
        self.counters["bad_battery"] += not ok
        return ok

    def on_beacon(self, t_s: float, sensor_id: int, pos_m, age_s: float, ok: bool, radio: bool) -> bool:
        """A sensor beacon: heard directly (radio) or from the fleet's shared age table."""
        S = self.sensor_age.shape[1]
        pos = np.asarray(pos_m, dtype=np.float64).reshape(2)
        if not (0 <= sensor_id < S and math.isfinite(t_s) and math.isfinite(age_s) and age_s >= 0 and np.all(np.isfinite(pos))):
            self.counters["bad_beacons"] += 1
            return False
        if self.sensor_seen[sensor_id] and t_s < self.sensor_age_t[sensor_id]:
            return True  # older than what we know: keep the newer age
        self.sensor_pos[0, sensor_id] = pos
        self.sensor_age[0, sensor_id] = age_s
        self.sensor_age_t[sensor_id] = t_s
        self.sensor_ok[0, sensor_id] = bool(ok)
        self.sensor_seen[sensor_id] = True
        if radio:
            self.heard_t[sensor_id] = t_s
        return True

    def on_teammate(self, t_s: float, index: int, pos_m, energy_j: float, alive: bool) -> bool:
        """Another UAV's position, battery and liveness (fleet telemetry)."""
        try:  # plain floats: called for every teammate frame, numpy's overhead would dominate
            x, y = (float(v) for v in pos_m)
            energy = float(energy_j)
        except (TypeError, ValueError):
            x = y = energy = math.nan
        if not (
            0 <= index < self.fleet_pos.shape[1]
            and index != self.uav
            and math.isfinite(x)
            and math.isfinite(y)
            and math.isfinite(energy)
        ):
            self.counters["bad_teammates"] += 1
            return False
        self.fleet_pos[0, index, 0], self.fleet_pos[0, index, 1] = x, y
        self.fleet_energy[0, index] = energy
        self.fleet_alive[0, index] = bool(alive)
        self.mate_heard_s[index] = max(self.mate_heard_s[index], float(t_s))
        return True

    def on_teammate_target(self, t_s: float, index: int, target_m) -> bool:
        """Where another UAV's autopilot is flying to (POSITION_TARGET_LOCAL_NED); only
        target-level brains use it."""
        return self.brain.on_teammate_target(t_s, index, target_m)

    # --- decision -----------------------------------------------------------------------------
    def own_state(self, t_s: float) -> None:
        """The filtered own position and battery at t_s into the fleet arrays."""
        pos, _ = self.est.position(t_s)
        u = self.uav
        self.fleet_pos[0, u] = pos
        self.fleet_energy[0, u] = self.est.energy_j(t_s)
        self.fleet_alive[0, u] = True

    def observation(self, t_s: float, slot: int) -> np.ndarray:
        """The encoder's (1, 1, D) observation of this UAV at t_s."""
        self.own_state(t_s)
        age = self.sensor_age + (t_s - self.sensor_age_t)[None]  # ages grow with time between reports
        known = ((t_s - self.heard_t) <= self.cfg.heard_timeout_s)[None, None]
        return encode_observations(
            self.layout,
            self.fleet_pos,
            self.fleet_energy,
            self.fleet_alive,
            np.array([slot]),
            self.sensor_pos,
            age,
            self.sensor_ok & self.sensor_seen[None],
            agent_index=self.agent_index,
            sensor_known=known,
        )

    def _hold(self, slot: int, reason: str, target: np.ndarray | None) -> Command:
        self.counters["holds"] += 1
        return Command(slot, "hold", target, self.scenario.uav.altitude_m, None, reason)

    def decide(self, t_s: float, slot: int) -> Command:
        """The command for `slot`, decided at time t_s (normally the slot's start); of kind "wait"
        while the brain is not ready for it (ask again)."""
        cmd = self._decide(t_s, slot)
        if cmd.kind != "wait":
            self.counters["decisions"] += 1
        return cmd

    def _decide(self, t_s: float, slot: int) -> Command:
        if not self.est.initialised or self.est.fix_age_s(t_s) > self.cfg.stale_fix_s:
            self.stale = True
            self.counters["stale_holds"] += 1
            return self._hold(slot, "stale telemetry", None)
        self.stale = False
        if math.isnan(self.est.energy_j(t_s)):
            return self._hold(slot, "no battery reading", self.est.position(t_s)[0])
        return self.brain.choose(t_s, slot)

    def _move_command(
        self,
        slot: int,
        here: np.ndarray,
        action: int,
        reason: str,
        logits: np.ndarray | None = None,
        hold_action_holds: bool = False,
        ahead: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> Command:
        """One compass move from `here` (1, 1, 2) as the slot's command, the one path every brain's
        move takes: a move the flight area refuses holds where the move rule leaves the UAV
        ("geofence"); with `hold_action_holds` the hold action is a hold too ("policy"), else a
        move to where the UAV is; `ahead(goal)` may carry a move's waypoint further."""
        target, _, refused = compass_moves(self.model, here, self._alive_one, np.array([[action]]))
        goal = target[0, 0].copy()
        held = hold_action_holds and action == HOLD_ACTION
        if held or refused[0, 0]:
            self.counters["holds"] += 1
            return Command(slot, "hold", goal, self.scenario.uav.altitude_m, action, "policy" if held else "geofence", logits)
        return Command(slot, "move", goal if ahead is None else ahead(goal), self.scenario.uav.altitude_m, action, reason, logits)

    def status(self) -> dict:
        return {
            "uav": self.uav,
            "stale_telemetry": self.stale,
            "fixes_rejected": self.est.rejected_total,
            **self.brain.status(),
            **self.counters,
        }


class PaperBrain:
    """The paper policy: the artifact's per-UAV LSTM actor on the encoder's observation."""

    def __init__(self, artifact: PolicyArtifact):
        self.artifact = artifact
        self.scenario = artifact.scenario

    def bind(self, rt: PolicyRuntime) -> None:
        if rt.layout.dim != self.artifact.obs_dim:
            raise ValueError(f"observation layout has {rt.layout.dim} features, the policy expects {self.artifact.obs_dim}")
        self.rt = rt
        self.step = make_step(self.artifact, rt.uav, rt.cfg.backend)
        self.rng = np.random.default_rng(rt.cfg.seed)

    def reset(self) -> None:
        """Zero the LSTM state."""
        self.step.reset()

    def warm_up(self) -> None:
        """Run the encoder and the actor once on a blank picture, then forget it: the first real
        decision must not pay for the encoder's JIT compilation or the backend's first call."""
        rt = self.rt
        saved = (rt.fleet_pos.copy(), rt.fleet_energy.copy(), rt.fleet_alive.copy())
        self.step(
            encode_observations(
                rt.layout,
                *saved,
                np.array([0]),
                rt.sensor_pos,
                rt.sensor_age,
                rt.sensor_ok,
                agent_index=rt.agent_index,
                sensor_known=np.zeros((1, 1, rt.sensor_age.shape[1]), dtype=bool),
            )
        )
        self.reset()

    def choose(self, t_s: float, slot: int) -> Command:
        """The actor's move."""
        rt = self.rt
        lg = self.step(rt.observation(t_s, slot))
        if rt.cfg.deterministic:
            action = int(lg.argmax())
        else:
            p = np.exp(lg - lg.max())
            action = int(self.rng.choice(len(p), p=p / p.sum()))
        return rt._move_command(slot, rt.fleet_pos[:, rt.uav : rt.uav + 1], action, "policy", lg.copy(), hold_action_holds=True)

    def on_teammate_target(self, t_s: float, index: int, target_m) -> bool:
        return True  # a per-slot policy: where a teammate flies to is not in its observation

    def status(self) -> dict:
        return {"sensors_known": int(self.rt.sensor_seen.sum()), "backend": self.step.name}
