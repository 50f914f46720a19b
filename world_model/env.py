"""Batched multi-UAV environment: the paper's POMDP over B independent copies of the world.

Episodes have a fixed length of T slots, so every env in a batch ends together and `reset`
starts the next round. Observations come from the one encoder in `observation.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import WorldModel, WorldState
from .metrics import EpisodeMetrics
from .motion import ShapedMotion
from .observation import ObservationLayout, encode_global_state, encode_observations, global_state_dim, normalised_sensor_xy
from .rewards import RewardParts, compute_rewards, staleness_potential
from .scenario import Scenario
from .stepper import SlotStepper


@dataclass
class StepResult:
    obs: np.ndarray  # (B, U, obs_dim) float32 local observations
    state: np.ndarray  # (B, state_dim) float32 global state
    reward: np.ndarray  # (B, U) total reward
    parts: RewardParts  # r_a, r_p, r_s and total, each (B, U)
    done: np.ndarray  # (B,) bool, episode over (slot == T)
    alive: np.ndarray  # (B, U) bool, UAVs still flying (use as the agent mask)
    info: dict[str, np.ndarray]


class BatchedEnv:
    """B envs x N_U UAVs. `reset(seed)` then `step(actions)` with actions (B, U) ints."""

    def __init__(self, scenario: Scenario, num_envs: int = 1):
        if num_envs < 1:
            raise ValueError(f"num_envs = {num_envs}: must be >= 1")
        self.scenario = scenario
        self.model = WorldModel.from_scenario(scenario)
        self.layout = ObservationLayout.from_scenario(scenario)
        self.num_envs = num_envs
        self.n_uav = self.model.n_uav
        self.n_actions = self.model.n_actions
        self.obs_dim = self.layout.dim
        self.state_dim = global_state_dim(self.model.n_uav, self.model.n_sensor)
        self.stepper = SlotStepper(self.model)  # the physics; this class adds observations and rewards
        self.obs_position_noise_m = 0.0
        self._noise_rng = np.random.default_rng(0)

    def set_observation_noise(self, position_sigma_m: float, seed: int = 0) -> None:
        """Training-time augmentation: add N(0, sigma^2) per axis to every UAV position the local
        observations are encoded from (own and teammates', one draw per UAV and slot, as from one
        broadcast fix). The global state, the dynamics and the rewards keep the true positions.
        Deployed UAVs see filtered GPS; a policy trained on exact positions can flip its choices
        on metre-sized errors."""
        if not position_sigma_m >= 0 or not np.isfinite(position_sigma_m):
            raise ValueError(f"position_sigma_m = {position_sigma_m}: must be a finite number >= 0")
        self.obs_position_noise_m = float(position_sigma_m)
        self._noise_rng = np.random.default_rng(seed)

    def layouts_for(self, seed: int) -> np.ndarray:
        """(B, S, 2) sensor positions for a reset with `seed` (env b uses seed + b if per-episode)."""
        return self.stepper.layouts_for(self.num_envs, seed)

    def reset(self, seed: int = 0, start_pos_m: np.ndarray | None = None) -> StepResult:
        """Start a new episode in every env. `start_pos_m` (B, U, 2) replaces the scenario's start
        positions (training-time exploring starts); evaluation leaves it None."""
        self.stepper.reset(self.layouts_for(seed), start_pos_m, seed=seed)
        self._sensor_xy = normalised_sensor_xy(self.layout, self.world.sensor_pos_m)
        self.metrics = EpisodeMetrics(self.world)
        self._shaping = self.scenario.reward.staleness_shaping > 0
        self._potential = staleness_potential(self.model, self.world) if self._shaping else None
        zeros = np.zeros((self.num_envs, self.n_uav))
        parts = RewardParts(zeros, zeros, zeros, zeros)
        return self._result(parts, extra={})

    def step(self, actions: np.ndarray) -> StepResult:
        w = self.world
        if w is None:
            raise RuntimeError("call reset() before step()")
        alive_before = w.uav_alive
        energy_before = w.uav_energy_j
        ev, refused = self.stepper.step(actions)
        shaping = None
        if self._shaping:  # potential-based: Phi(s') - Phi(s), with Phi = 0 after the last slot
            last = w.slot >= self.scenario.time.episode_slots
            after = np.where(last, 0.0, staleness_potential(self.model, w))
            shaping, self._potential = after - self._potential, after
        parts = compute_rewards(self.model, w, ev, refused, alive_before, shaping)
        self.metrics.add_slot(self.model, w, ev, refused)
        extra = {
            "refused": refused,
            "collision": ev.separation,
            "died": ev.died,
            "charging": ev.charging_site >= 0,
            "received_power_w": ev.received_power_w,
            "collected": ev.collected_count,
            "energy_delta_j": w.uav_energy_j - energy_before,
        }
        return self._result(parts, extra=extra)

    @property
    def world(self) -> WorldState | None:
        """The state of the B episodes (None before the first reset)."""
        return self.stepper.world

    @property
    def shaped(self) -> ShapedMotion | None:
        """dynamics.model = "arducopter": the UAVs' velocities."""
        return self.stepper.shaped

    def _result(self, parts: RewardParts, extra: dict) -> StepResult:
        w = self.world
        ok = self.model.sensor_operational(w)
        seen_pos_m = w.uav_pos_m
        if self.obs_position_noise_m > 0:
            seen_pos_m = w.uav_pos_m + self._noise_rng.normal(0.0, self.obs_position_noise_m, w.uav_pos_m.shape)
        obs = encode_observations(
            self.layout, seen_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok
        )
        state = encode_global_state(
            self.layout,
            w.uav_pos_m,
            w.uav_energy_j,
            w.uav_alive,
            w.slot,
            w.sensor_pos_m,
            w.sensor_age_s,
            ok,
            sensor_xy=self._sensor_xy,
        )
        # state arrays are replaced (not mutated) by advance_slot, so they can be handed out as they are
        info = {
            "slot": w.slot,
            "peak_aoi_s": w.peak_aoi_s,
            "mean_aoi_s": w.mean_aoi_s(),
            "energy_j": w.uav_energy_j,
            "min_energy_j": self.metrics.min_energy_j,
            "energy_used_j": self.metrics.energy_used_j,
            "energy_received_j": self.metrics.energy_received_j,
            "collisions": self.metrics.collisions,
            "geofence_refusals": self.metrics.geofence_refusals,
            "dead": ~w.uav_alive & ~w.uav_lost,  # battery deaths; an event's loss is "lost"
            "lost": w.uav_lost,
            "sensor_ok": ok,
            **extra,
        }
        done = w.slot >= self.scenario.time.episode_slots
        return StepResult(obs=obs, state=state, reward=parts.total, parts=parts, done=done, alive=w.uav_alive, info=info)
