"""State estimation for one UAV: a constant-velocity Kalman filter (filterpy) on the horizontal
position and velocity, a level-and-trend Kalman filter on the battery energy, and gating.

filterpy gives a well-tested predict/update; F, H, Q and R are built here explicitly (its
`kinematic_kf` helper has a wrong H for more than one dimension). State x = [x, y, vx, vy] in the
scenario frame (x east, y north, metres); the battery state is [energy_j, rate_w].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

# A noise-free sensor still gets a tiny R so that S = H P H' + R stays invertible; the
# posterior then equals the measurement to ~1e-12 relative.
_MIN_SIGMA = 1e-6


@dataclass(frozen=True)
class EstimatorConfig:
    fix_sigma_m: float = 2.0
    """Std of a position fix per axis (GPS noise), m."""
    velocity_sigma_mps: float = 0.5
    """Std of a reported velocity per axis, m/s."""
    accel_sigma_mps2: float = 2.0
    """Std of the white-noise acceleration of the constant-velocity model, m/s^2."""
    max_speed_mps: float = 15.0
    """Gate: a fix farther from the prediction than max_speed * dt + gate_sigmas * sigma is refused."""
    gate_sigmas: float = 5.0
    """Gate width in fix standard deviations (added to the physical-speed bound)."""
    reinit_after_rejects: int = 10
    """Consecutive fixes beyond the speed gate after which the filter restarts at the latest one (a real jump,
    e.g. a reset of the vehicle's local frame, must not lock the estimate out forever)."""
    battery_sigma_j: float = 300.0
    """Std of a battery reading, J."""
    battery_rate_sigma_w: float = 5.0
    """Std of the change of the battery power per second (level-and-trend model), W/s."""

    def validate(self) -> EstimatorConfig:
        for name in ("fix_sigma_m", "velocity_sigma_mps", "battery_sigma_j"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"estimator.{name} = {v}: must be a finite value >= 0")
        for name in ("accel_sigma_mps2", "max_speed_mps", "gate_sigmas", "battery_rate_sigma_w"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"estimator.{name} = {v}: must be a finite value > 0")
        if self.reinit_after_rejects < 1:
            raise ValueError(f"estimator.reinit_after_rejects = {self.reinit_after_rejects}: must be >= 1")
        return self


def constant_velocity_matrices(dt_s: float, accel_sigma: float, dims: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of a constant-velocity model with white-noise acceleration, state [p (dims), v (dims)]."""
    eye = np.eye(dims)
    F = np.block([[eye, dt_s * eye], [np.zeros((dims, dims)), eye]])
    q = accel_sigma**2
    Q = q * np.block([[dt_s**3 / 3 * eye, dt_s**2 / 2 * eye], [dt_s**2 / 2 * eye, dt_s * eye]])
    return F, Q


class UavEstimator:
    """Filtered position/velocity and battery of one UAV, fed with timestamped measurements."""

    def __init__(self, cfg: EstimatorConfig = EstimatorConfig()):
        self.cfg = cfg.validate()
        self.kf = KalmanFilter(dim_x=4, dim_z=2)
        self.kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
        self.kf.R = np.eye(2) * max(cfg.fix_sigma_m, _MIN_SIGMA) ** 2
        self._H_vel = np.hstack([np.zeros((2, 2)), np.eye(2)])
        self._R_vel = np.eye(2) * max(cfg.velocity_sigma_mps, _MIN_SIGMA) ** 2
        self.bat = KalmanFilter(dim_x=2, dim_z=1)
        self.bat.H = np.array([[1.0, 0.0]])
        self.bat.R = np.array([[max(cfg.battery_sigma_j, _MIN_SIGMA) ** 2]])
        self._models: dict[tuple[float, int], tuple[np.ndarray, np.ndarray]] = {}
        self.reset()

    def reset(self) -> None:
        self.t_s: float | None = None  # time of the filter state
        self.last_fix_s: float | None = None  # time of the last accepted fix
        self.bat_t_s: float | None = None
        self.rejected = 0  # fixes refused in a row
        self.jumps = 0  # of which beyond the speed gate
        self.rejected_total = 0

    @property
    def initialised(self) -> bool:
        return self.t_s is not None

    # --- position -----------------------------------------------------------------------------
    def _model(self, dt_s: float, dims: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        key = (round(dt_s, 9), dims)  # fixes come at a few fixed intervals: build F, Q once each
        m = self._models.get(key)
        if m is None:
            if len(self._models) > 64:
                self._models.clear()
            m = self._models[key] = constant_velocity_matrices(dt_s, sigma, dims)
        return m

    def _predict_to(self, t_s: float) -> None:
        dt = t_s - (t_s if self.t_s is None else self.t_s)
        if dt > 0:
            F, Q = self._model(dt, 2, self.cfg.accel_sigma_mps2)
            self.kf.predict(F=F, Q=Q)
            self.t_s = t_s

    def _start(self, t_s: float, z: np.ndarray, vel: np.ndarray | None) -> None:
        self.kf.x = np.array([z[0], z[1], 0.0, 0.0]) if vel is None else np.array([z[0], z[1], vel[0], vel[1]])
        v0 = self.cfg.max_speed_mps**2 if vel is None else max(self.cfg.velocity_sigma_mps, _MIN_SIGMA) ** 2
        self.kf.P = np.diag([self.kf.R[0, 0], self.kf.R[1, 1], v0, v0])
        self.t_s = self.last_fix_s = t_s
        self.rejected = self.jumps = 0

    def fix(self, t_s: float, pos_m, vel_mps=None) -> bool:
        """Ingest a position fix (and velocity if the source gives it). False if refused by the gate."""
        z = np.asarray(pos_m, dtype=np.float64).reshape(2)
        vel = None if vel_mps is None else np.asarray(vel_mps, dtype=np.float64).reshape(2)
        if not (math.isfinite(t_s) and math.isfinite(z[0]) and math.isfinite(z[1])):
            return self._refuse()
        if vel is not None and not np.all(np.isfinite(vel)):
            vel = None
        if not self.initialised:
            self._start(t_s, z, vel)
            return True
        if self.t_s is None or self.last_fix_s is None or t_s < self.t_s:  # out of order: older than the state
            return self._refuse()
        self._predict_to(t_s)
        since = t_s - self.last_fix_s
        bound = (
            self.cfg.max_speed_mps * since
            + self.cfg.gate_sigmas * max(self.cfg.fix_sigma_m, 0.1)
            + self.cfg.gate_sigmas * math.sqrt(self.kf.P[0, 0] + self.kf.P[1, 1])
        )
        if math.hypot(*(z - self.kf.x[:2])) > bound:
            if self.jumps + 1 >= self.cfg.reinit_after_rejects:
                self._start(t_s, z, vel)
                return True
            self.jumps += 1
            return self._refuse()
        self.kf.update(z)
        if vel is not None:
            self.kf.update(vel, R=self._R_vel, H=self._H_vel)
        if self.cfg.fix_sigma_m == 0:
            self.kf.x[:2] = z  # the R -> 0 limit, without the rounding of the tiny-R update
        self.last_fix_s = t_s
        self.rejected = self.jumps = 0
        return True

    def _refuse(self) -> bool:
        self.rejected += 1
        self.rejected_total += 1
        return False

    def position(self, t_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(pos_m, vel_mps) predicted to t_s (default: the state time), without changing the state."""
        if not self.initialised:
            raise RuntimeError("no position fix yet")
        x = self.kf.x
        dt = 0.0 if t_s is None or self.t_s is None else max(t_s - self.t_s, 0.0)
        return x[:2] + dt * x[2:4], x[2:4].copy()

    def fix_age_s(self, t_s: float) -> float:
        return math.inf if self.last_fix_s is None else t_s - self.last_fix_s

    # --- battery ------------------------------------------------------------------------------
    def battery(self, t_s: float, energy_j: float) -> bool:
        """Ingest a battery reading (J). NaN or negative readings are refused."""
        if not (math.isfinite(t_s) and math.isfinite(energy_j) and energy_j >= 0):
            return False
        if self.bat_t_s is None:
            self.bat.x = np.array([energy_j, 0.0])
            self.bat.P = np.diag([self.bat.R[0, 0], 100.0**2])
            self.bat_t_s = t_s
            return True
        dt = t_s - self.bat_t_s
        if dt < 0:
            return False
        if dt > 0:
            F, Q = self._model(dt, 1, self.cfg.battery_rate_sigma_w)
            self.bat.predict(F=F, Q=Q)
            self.bat_t_s = t_s
        self.bat.update(np.array([energy_j]))
        if self.cfg.battery_sigma_j == 0:
            self.bat.x[0] = energy_j
        return True

    def energy_j(self, t_s: float | None = None) -> float:
        """Battery energy predicted to t_s; NaN before the first reading."""
        if self.bat_t_s is None:
            return math.nan
        dt = 0.0 if t_s is None else max(t_s - self.bat_t_s, 0.0)
        return max(float(self.bat.x[0] + dt * self.bat.x[1]), 0.0)
