"""The world's physics for B episodes, slot by slot, without observations or rewards.

`SlotStepper` turns each slot's compass moves into the next state: the moves (`apply_moves`,
geofence refusals), the takeoff (UAVs on the ground until `uav.takeoff_slots`), the ArduCopter-like
motion (`dynamics.model = "arducopter"`, `ShapedMotion`) and `advance_slot`. The batched env adds
its observations, rewards and metrics on top; a planner that only needs a plan's peak AoI and its
deaths steps this alone (the encoders and rewards cost more than the physics).
"""

from __future__ import annotations

import numpy as np

from .dynamics import SlotEvents, WorldModel, WorldState, advance_slot, apply_moves
from .motion import ShapedMotion, cruise_lead_m


class SlotStepper:
    """B episodes of one scenario: `reset(sensor_pos_m, ...)`, then `step(actions)` per slot."""

    def __init__(self, model: WorldModel):
        self.model = model
        self.scenario = model.scenario
        self.world: WorldState | None = None
        self.shaped: ShapedMotion | None = None  # dynamics.model = "arducopter": the UAVs' velocities

    def layouts_for(self, num_envs: int, seed: int) -> np.ndarray:
        """(B, S, 2) sensor positions for an episode with `seed` (copy b uses seed + b if per-episode)."""
        if self.scenario.sensors.layout == "per_episode":
            return np.stack([self.model.sensor_layout(seed + b) for b in range(num_envs)])
        return np.broadcast_to(self.model.sensor_layout(), (num_envs, self.model.n_sensor, 2))

    def reset(
        self, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray | None = None, seed: int = 0, first_episode: int = 0
    ) -> WorldState:
        """A new episode in every copy: sensor_pos_m (B, S, 2); start_pos_m (B, U, 2) or the scenario's;
        copy b's wind and events those of episode first_episode + b of `seed` (a batch flown in parts)."""
        self.world = WorldState.initial(self.model, sensor_pos_m, start_pos_m, seed=seed, first_episode=first_episode)
        self.shaped = None
        if self.scenario.dynamics.model == "arducopter":
            self.shaped = ShapedMotion(self.scenario.dynamics, self.world.uav_pos_m)
        return self.world

    @property
    def done(self) -> bool:
        """Every copy has flown its last slot."""
        return self.world is not None and bool(np.all(self.world.slot >= self.scenario.time.episode_slots))

    def step(self, actions: np.ndarray) -> tuple[SlotEvents, np.ndarray]:
        """Fly one slot of (B, U) compass moves; returns the slot's events and the refused moves (B, U)."""
        w = self.world
        if w is None:
            raise RuntimeError("call reset() before step()")
        if np.any(w.slot >= self.scenario.time.episode_slots):
            raise RuntimeError("episode is over: call reset()")
        new_pos, speed, refused = apply_moves(self.model, w, np.asarray(actions))
        flying = None
        if self.scenario.uav.takeoff_slots:  # still on the ground or climbing: no move, no part in the slot
            flying = np.broadcast_to((w.slot >= self.scenario.uav.takeoff_slots)[:, None], w.uav_alive.shape)
            new_pos = np.where(flying[..., None], new_pos, w.uav_pos_m)
            refused = refused & flying
        if self.shaped is not None:
            new_pos, speed = self._fly_shaped(self.shaped, w, new_pos, flying)
        return advance_slot(self.model, w, new_pos, speed, flying=flying), refused

    def _fly_shaped(self, shaped: ShapedMotion, w: WorldState, move_to_m: np.ndarray, flying: np.ndarray | None):
        """Each move's kinematic target flown as a guided target by `ShapedMotion`, carried
        `cruise_lead_m` further along the move (so that a UAV on a straight line keeps v to the
        slot's end, as a runtime leads a vehicle that brakes at its targets); a hold, a refused move
        and a UAV on the ground or lost stop where they are. Returns the positions after the slot
        and the mean airspeeds."""
        sc = self.scenario
        t_d, v = sc.time.slot_s, sc.uav.speed_mps
        step = move_to_m - w.uav_pos_m
        length = np.linalg.norm(step, axis=-1)
        unit = np.divide(step, length[..., None], out=np.zeros_like(step), where=length[..., None] > 1e-9)
        lead = cruise_lead_m(v, sc.dynamics)
        target = np.where((length > 1e-9)[..., None], move_to_m + lead * unit, shaped.pos_m)
        still = ~w.uav_alive if flying is None else ~(w.uav_alive & flying)
        shaped.stop(still)
        target = np.where(still[..., None], shaped.pos_m, target)
        cruise = np.where(length > 1e-9, length / t_d, v)
        wind = w.disturbances.wind_at(w.slot)
        shaped.step(target, cruise, t_d, None if wind is None else wind[:, None, :])
        return shaped.pos_m.copy(), shaped.mean_airspeed_mps
