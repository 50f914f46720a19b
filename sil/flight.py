"""The emulated multicopter's motion, one sub-step of simulated time at a time (`Flight.move`).

Horizontal flight toward the target at the scenario speed v (or a DO_CHANGE_SPEED), vertical at a
climb rate, both at once (a takeoff, and RTL from below, climb first); a vehicle arrives exactly on
its target (no overshoot), which makes a lockstep session with one waypoint of v t_d per slot
reproduce the batched env's moves. With the scenario's `dynamics.model = "arducopter"` a position
target is flown as ArduCopter's position controller flies it instead (`world_model.motion.ShapedMotion`:
jerk-limited, accelerating out of each turn and braking at each target; velocity commands and the
vertical stay as above). A guided velocity is flown for VELOCITY_TIMEOUT_S unless renewed. The nose
follows the direction of travel, or a commanded heading, turning at YAW_SLEW_DPS.
"""

from __future__ import annotations

import math

import numpy as np

from wire.ardupilot import Mode
from world_model.disturbance import wind_moves

from .autopilot_state import Vehicle

YAW_SLEW_DPS = 60.0
"""How fast the emulated multicopter turns toward a commanded heading (ArduCopter's ATC_SLEW_YAW: 60 deg/s)."""
MIN_VELOCITY_ALT_M = 1.0
"""Under velocity control the vehicle does not descend below this height (it never lands by a velocity)."""


class Flight:
    """The motion half of `sil.autopilot.Fleet`, which supplies the vehicles, the model, the config, the
    shaped-motion state, and the fence and AUTO hooks a sub-step calls (`inside`, `_watch_fence`,
    `_fence_stop`, `_auto_progress`)."""

    def move(self, pos_xy: np.ndarray, dt_s: float, wind_mps: np.ndarray | None = None) -> np.ndarray:
        """Advance every vehicle's motion by dt_s; pos_xy (U, 2) -> new positions (U, 2). In the wind
        `wind_mps` (2,) a position target is flown at the ground speed the airspeed limit allows
        (`world_model.disturbance.wind_moves`, the env's rule) and `airspeed_mps` is |velocity - wind|."""
        v_max = self.model.scenario.uav.speed_mps
        out = np.array(pos_xy, dtype=np.float64)
        for v in self.vehicles:
            self._move_one(v, out, dt_s, v_max, wind_mps)
            v.airspeed_mps = (
                v.speed_mps
                if wind_mps is None
                else min(
                    float(np.hypot(v.vel_en_mps[0] - wind_mps[0], v.vel_en_mps[1] - wind_mps[1])),
                    self.model.scenario.uav.max_airspeed_mps,
                )
            )
        for v in self.vehicles:
            self._watch_fence(v, out[v.index])
        return out

    def _move_one(self, v: Vehicle, out: np.ndarray, dt_s: float, v_max: float, wind_mps: np.ndarray | None) -> None:
        """One vehicle's sub-step of `move` (its position in `out`, updated in place)."""
        v.speed_mps = v.climb_mps = 0.0
        v.vel_en_mps = (0.0, 0.0)
        start = out[v.index].copy()
        shaped = self.shaped[v.index] if self.shaped is not None else None
        if shaped is not None and (
            v.dead or not v.armed or v.velocity_cmd is not None or v.alt_m <= 0.0 or v.target_xy is None or v.climb_first
        ):
            shaped.stop()  # not flying a position target: the next one starts from rest
        if v.dead or not v.armed:
            v.yaw_rate_dps = 0.0
            return
        climb_rate = v.climb_limit_mps or self.cfg.climb_rate_mps
        if v.velocity_cmd is not None:
            self._fly_velocity(v, out, dt_s, v.speed_limit_mps or v_max, climb_rate)
            self._turn(v, out[v.index] - start, dt_s)
            return
        if v.target_alt_m is not None:
            dz = v.target_alt_m - v.alt_m
            step = min(abs(dz), climb_rate * dt_s)
            v.alt_m = v.target_alt_m if step == abs(dz) else v.alt_m + math.copysign(step, dz)
            v.climb_mps = math.copysign(step / dt_s, dz) if step else 0.0
            if v.alt_m == v.target_alt_m:
                v.climb_first = False
            if v.alt_m <= 0.0 and (v.mode == Mode.LAND or (v.mode == Mode.AUTO and v.target_alt_m == 0.0)):
                v.alt_m, v.armed, v.target_alt_m = 0.0, False, None
        if v.alt_m <= 0.0 or v.target_xy is None or v.climb_first:
            self._turn(v, np.zeros(2), dt_s)
            if v.mode == Mode.AUTO:
                self._auto_progress(v, out[v.index], dt_s)
            return
        d = v.target_xy - out[v.index]
        dist = float(np.hypot(*d))
        speed = v.speed_limit_mps or v.cruise_mps or v_max
        if wind_mps is not None and dist > 0.0:  # the ground speed the airspeed limit allows
            speed = float(
                wind_moves(
                    (d / dist)[None, None],
                    np.ones((1, 1), dtype=bool),
                    wind_mps[None],
                    speed,
                    self.model.scenario.uav.max_airspeed_mps,
                )[0][0, 0]
            )
        reach = speed * dt_s
        if shaped is not None:
            shaped.pos_m = out[v.index].copy()  # where the world has it
            out[v.index] = shaped.step(v.target_xy, speed, dt_s)
            v.speed_mps = float(np.hypot(*(out[v.index] - start))) / dt_s
        elif dist <= reach * (1.0 + 1e-9):
            # arrive exactly on the target (lockstep parity with the env); a last piece that
            # differs from a full step only by rounding counts as flown at full speed
            out[v.index] = v.target_xy
            v.speed_mps = speed if dist >= reach * (1.0 - 1e-9) else dist / dt_s
        else:
            out[v.index] = out[v.index] + d / dist * reach
            v.speed_mps = speed
        if v.mode == Mode.AUTO and not self.inside(out[v.index], v.index) and self.inside(start, v.index):
            # an AUTO leg stops where it would leave the fence (ArduPilot's breach: here a hold)
            out[v.index] = start
            v.speed_mps = 0.0
            self._fence_stop(v, start, f"item {v.mission_seq} leg stopped at the fence")
        moved = out[v.index] - start
        v.vel_en_mps = (float(moved[0]) / dt_s, float(moved[1]) / dt_s)
        self._turn(v, moved, dt_s)
        if v.mode == Mode.AUTO:
            self._auto_progress(v, out[v.index], dt_s)

    def _fly_velocity(self, v: Vehicle, out: np.ndarray, dt_s: float, speed_max: float, climb_rate: float) -> None:
        ve, vn, vu = v.velocity_cmd or (0.0, 0.0, 0.0)  # the caller flies velocity only while one is set
        horizontal = math.hypot(ve, vn)
        if horizontal > speed_max:
            ve, vn = ve * speed_max / horizontal, vn * speed_max / horizontal
        p = out[v.index] + np.array([ve, vn]) * dt_s
        if not self.inside(p, v.index):  # the fence stops it at the edge of the flight area
            p = out[v.index]
        moved = p - out[v.index]
        out[v.index] = p
        v.speed_mps = float(np.hypot(*moved)) / dt_s
        v.vel_en_mps = (float(moved[0]) / dt_s, float(moved[1]) / dt_s)
        floor_m = min(v.alt_m, MIN_VELOCITY_ALT_M)  # (one still below the floor does not jump up)
        alt = min(max(v.alt_m + max(-climb_rate, min(climb_rate, vu)) * dt_s, floor_m), max(v.tuning.alt_max_m, v.alt_m))
        v.climb_mps = (alt - v.alt_m) / dt_s
        v.alt_m = v.target_alt_m = alt
        v.velocity_left_s -= dt_s
        if v.velocity_left_s <= 1e-9:  # no new velocity in time: stop and hold, as ArduCopter does
            v.velocity_cmd = None
            v.target_xy = out[v.index].copy()

    @staticmethod
    def _turn(v: Vehicle, moved_en_m: np.ndarray, dt_s: float) -> None:
        """Heading: a commanded rate, else toward the commanded heading, else the direction of travel."""
        before = v.heading_deg
        if v.yaw_rate_cmd_dps is not None:
            v.heading_deg = (v.heading_deg + max(-YAW_SLEW_DPS, min(YAW_SLEW_DPS, v.yaw_rate_cmd_dps)) * dt_s) % 360.0
        else:
            want = v.yaw_target_deg
            if want is None and float(np.hypot(*moved_en_m)) > 1e-6:
                want = math.degrees(math.atan2(moved_en_m[0], moved_en_m[1])) % 360.0
            if want is not None:
                diff = (want - v.heading_deg + 180.0) % 360.0 - 180.0
                step = max(-YAW_SLEW_DPS * dt_s, min(YAW_SLEW_DPS * dt_s, diff))
                v.heading_deg = (v.heading_deg + step) % 360.0
        v.yaw_rate_dps = ((v.heading_deg - before + 180.0) % 360.0 - 180.0) / dt_s
