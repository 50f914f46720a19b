"""How a multicopter flies to a position target: kinematic (the paper's) or ArduCopter-like.

The paper's model, and the default everywhere, is kinematic: a UAV flies straight at its target at
v and stops on it in the same step (what lockstep parity with the env needs). A real ArduCopter in
GUIDED does not: its position controller shapes a jerk-limited path toward the target, with the
speed limited to WPNAV_SPEED, the acceleration to WPNAV_ACCEL and the rate of change of the
acceleration to WPNAV_JERK; it accelerates out of each turn and brakes to a stop at a target it is
not sent past (docs/results.md: 4.72-4.77 m/s of mean ground speed at a cruise of 5 m/s).

`ShapedMotion` is that behaviour as this project models it (not ArduPilot's code), per vehicle and
batch-first (arrays (..., 2), east/north): from the position error e to the target,
  - the speed the vehicle may still have and stop on the target: a square-root braking curve
    sqrt(2 a_b (|e| - d_l / 2)) far from it and k_p |e| within d_l = a_b / k_p^2 of it, limited to
    the cruise speed, pointed at the target;
  - the acceleration that closes the velocity error with time constant 1 / k_v, limited to a_max;
  - the acceleration moves toward that by at most j_max dt (the jerk limit);
integrated at `substep_s`. k_p, a_b and k_v are fitted to tracks recorded from real ArduCopter
SITL (docs/results/arducopter_track.py, tests/world_model/test_motion.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODELS = ("kinematic", "arducopter")


@dataclass(frozen=True)
class MotionConfig:
    """How a UAV flies to a position target: the scenario's `[dynamics]` table, flown by the batched
    env and by the emulated autopilot alike."""

    model: str = "kinematic"
    """"kinematic" (straight at v, stops exactly on the target: the paper's model and lockstep
    parity) or "arducopter" (`ShapedMotion`: jerk-limited, accelerates and brakes)."""
    accel_mps2: float = 2.5
    """Horizontal acceleration limit (ArduCopter's WPNAV_ACCEL, 250 cm/s^2 by default)."""
    jerk_mps3: float = 5.0
    """Rate-of-change limit of the acceleration (ArduCopter's PSC_JERK_XY, 5 m/s^3 by default)."""
    brake_fraction: float = 0.5
    """Of `accel_mps2`, what the braking curve plans with (a_b): the rest is left for cornering."""
    pos_gain_per_s: float = 1.0
    """k_p: the braking curve's slope near the target (1/s)."""
    vel_gain_per_s: float = 4.0
    """k_v: how fast the velocity error is closed (1/s)."""
    substep_s: float = 0.02
    """Integration step (s); a longer step is flown in pieces of at most this."""

    def validate(self) -> MotionConfig:
        if self.model not in MODELS:
            raise ValueError(f"dynamics.model = {self.model!r}: choose {' or '.join(MODELS)}")
        for name in ("accel_mps2", "jerk_mps3", "pos_gain_per_s", "vel_gain_per_s", "substep_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"dynamics.{name} = {value!r}: must be a finite number > 0")
        if not (0 < self.brake_fraction <= 1):
            raise ValueError(f"dynamics.brake_fraction = {self.brake_fraction!r}: must lie in (0, 1]")
        return self


def guided_lead_m(speed_mps: float, slot_s: float, accel_mps2: float) -> float:
    """How far beyond a position target a runtime aims so that a vehicle that brakes at its targets
    keeps its speed (`RuntimeConfig.target_lead_m`): its braking distance v^2 / 2 a plus the slot
    (v t_d) that may pass before the next target is sent."""
    return speed_mps * slot_s + speed_mps**2 / (2.0 * accel_mps2)


def braking_speed(dist_m: np.ndarray, gain_per_s: float, brake_mps2: float) -> np.ndarray:
    """The speed from which the vehicle can still stop in `dist_m`: linear (k_p d) within
    d_l = a_b / k_p^2 of the target, a square-root curve sqrt(2 a_b (d - d_l / 2)) beyond (the two
    meet with equal value and slope at d_l)."""
    d = np.asarray(dist_m, dtype=np.float64)
    linear_m = brake_mps2 / gain_per_s**2
    far = np.sqrt(2.0 * brake_mps2 * np.maximum(d - 0.5 * linear_m, 0.0))
    return np.where(d > linear_m, far, gain_per_s * d)


def cruise_lead_m(speed_mps: float, cfg: MotionConfig) -> float:
    """How far ahead a target must lie for `ShapedMotion`'s braking curve to allow `speed_mps`:
    v^2 / 2 a_b + d_l / 2 (the inverse of `braking_speed` beyond d_l)."""
    brake = cfg.brake_fraction * cfg.accel_mps2
    return speed_mps**2 / (2.0 * brake) + 0.5 * brake / cfg.pos_gain_per_s**2


class ShapedMotion:
    """Position, velocity and acceleration of vehicles flying to position targets (`MotionConfig`
    model "arducopter"); arrays (..., 2) in metres, m/s and m/s^2, east/north."""

    def __init__(self, cfg: MotionConfig, pos_m: np.ndarray):
        self.cfg = cfg.validate()
        self.pos_m = np.array(pos_m, dtype=np.float64)
        if self.pos_m.shape[-1:] != (2,):
            raise ValueError(f"pos_m has shape {self.pos_m.shape}: the last axis must be (east, north)")
        self.vel_mps = np.zeros_like(self.pos_m)
        self.acc_mps2 = np.zeros_like(self.pos_m)

    def stop(self, mask: np.ndarray | None = None) -> None:
        """Vehicles (all, or where `mask`) at rest where they are (landed, disarmed, a new mode)."""
        where = np.ones(self.pos_m.shape[:-1], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.vel_mps[where] = 0.0
        self.acc_mps2[where] = 0.0

    def step(
        self, target_m: np.ndarray, speed_mps: np.ndarray | float, dt_s: float, wind_mps: np.ndarray | None = None
    ) -> np.ndarray:
        """Fly `dt_s` toward `target_m` (..., 2) at a cruise of at most `speed_mps` (scalar or (...));
        returns the new positions (also in `pos_m`). `mean_airspeed_mps` (...) is then the mean over
        the step of |velocity - `wind_mps`| (the air's velocity, broadcast to (..., 2); None: still air)."""
        c = self.cfg
        target = np.asarray(target_m, dtype=np.float64)
        if target.shape != self.pos_m.shape:
            raise ValueError(f"target_m has shape {target.shape}, the vehicles {self.pos_m.shape}")
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s = {dt_s!r}: must be a finite time >= 0")
        speed = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), self.pos_m.shape[:-1])[..., None]
        brake = c.brake_fraction * c.accel_mps2
        n = max(1, math.ceil(dt_s / c.substep_s - 1e-9))
        h = dt_s / n
        air = np.zeros(self.pos_m.shape[:-1])
        wind = np.zeros(2) if wind_mps is None else np.asarray(wind_mps, dtype=np.float64)
        for _ in range(n):
            err = target - self.pos_m
            dist = np.linalg.norm(err, axis=-1, keepdims=True)
            unit = np.divide(err, dist, out=np.zeros_like(err), where=dist > 1e-9)
            want = unit * np.minimum(braking_speed(dist, c.pos_gain_per_s, brake), speed)
            acc_cmd = (want - self.vel_mps) * c.vel_gain_per_s
            norm = np.linalg.norm(acc_cmd, axis=-1, keepdims=True)
            acc_cmd = np.where(norm > c.accel_mps2, acc_cmd * (c.accel_mps2 / np.maximum(norm, 1e-12)), acc_cmd)
            delta = acc_cmd - self.acc_mps2
            dnorm = np.linalg.norm(delta, axis=-1, keepdims=True)
            jmax = c.jerk_mps3 * h
            self.acc_mps2 = self.acc_mps2 + np.where(dnorm > jmax, delta * (jmax / np.maximum(dnorm, 1e-12)), delta)
            self.pos_m = self.pos_m + self.vel_mps * h + 0.5 * self.acc_mps2 * h * h
            self.vel_mps = self.vel_mps + self.acc_mps2 * h
            # the controller's speed limit: never above the cruise (so a slot covers at most
            # (v + a_max h / 2) t_d, which `planning.bound` relies on)
            vn = np.linalg.norm(self.vel_mps, axis=-1, keepdims=True)
            self.vel_mps = np.where(vn > speed, self.vel_mps * (speed / np.maximum(vn, 1e-12)), self.vel_mps)
            air += np.linalg.norm(self.vel_mps - wind, axis=-1)
        self.mean_airspeed_mps = air / n
        return self.pos_m
