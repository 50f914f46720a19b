"""The energy safety rule shared by the planners and the flown policies.

A UAV may keep doing what its controller wants while its battery still covers the flight into
the charging area plus a reserve; when it does not, the rule takes over: fly straight into the
charging area (the worst-case compass-move length of the straight line is budgeted), keep moving
inside it (cruise draws less power than hover) until the battery is back at `resume_fraction`,
then hand back to the controller, which rejoins its schedule.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from world_model.physics import worst_wind_j_per_m

from .track import line_move

OCT_WORST = 2.0 * np.sin(np.pi / 8) / np.sin(np.pi / 4)  # worst compass-move factor of a straight line (1.082)


@dataclass(frozen=True)
class EnergyGuardConfig:
    reserve_fraction: float = 0.05
    """Battery kept in hand beyond the flight into the charging area, fraction of capacity."""
    resume_fraction: float = 0.9
    """A UAV that had to recharge resumes at this battery fraction."""
    home_margin_m: float = 10.0
    """'In the charging area' means this far inside its boundary."""
    wind_mps: float = 0.0
    """Steady wind speed the way home is budgeted for, from its worst direction: each metre costs the
    highest eq. (4) energy per metre over the directions (`worst_wind_j_per_m`; with this rotor a
    tailwind near v costs most, up to hover power, unless the airspeed limit slows a headwind leg).
    0: still air, P(v). The guard budgets at least the scenario's own `wind.budget_mps`."""

    def in_wind(self, wind_mps: float) -> EnergyGuardConfig:
        """This rule budgeting for `wind_mps` (unchanged when it is 0)."""
        return replace(self, wind_mps=float(wind_mps)).validate() if wind_mps else self

    def validate(self) -> EnergyGuardConfig:
        if not 0 <= self.reserve_fraction < 1:
            raise ValueError(f"guard.reserve_fraction = {self.reserve_fraction}: must lie in [0, 1)")
        if not self.reserve_fraction < self.resume_fraction <= 1:
            raise ValueError(f"guard.resume_fraction = {self.resume_fraction}: must lie in (reserve_fraction, 1]")
        if not self.home_margin_m >= 0:
            raise ValueError(f"guard.home_margin_m = {self.home_margin_m}: must be >= 0")
        if not (np.isfinite(self.wind_mps) and 0 <= self.wind_mps <= 30):
            raise ValueError(f"guard.wind_mps = {self.wind_mps}: must lie in [0, 30]")
        return self


def home_cost_j(site_xy: np.ndarray, home_r_m: float, j_per_m: float, pos_m: np.ndarray) -> np.ndarray:
    """Energy (...) to fly from `pos_m` (..., 2) straight into the charging area (worst compass factor)."""
    d = np.min(np.linalg.norm(pos_m[..., None, :] - site_xy, axis=-1), axis=-1)
    return np.maximum(d - home_r_m, 0.0) * OCT_WORST * j_per_m


class EnergyGuard:
    """The rule's constants for one scenario and its batched state switch (the one implementation:
    the cycle planner's per-UAV `EnergyRule`, the fleet policy's action mask and the runtime all
    call `update`)."""

    def __init__(self, cfg: EnergyGuardConfig, model):
        sc = model.scenario
        self.cfg = cfg.validate()
        self.site_xy = model.site_pos_m[:, :2]
        self.home_r = max(sc.laser.charging_radius_m - cfg.home_margin_m, 0.0)
        wind = max(cfg.wind_mps, sc.wind.budget_mps)
        v = sc.uav.speed_mps
        if wind == 0:
            move_w = model.move_power_w
            self.j_per_m = move_w / v
        else:
            self.j_per_m = worst_wind_j_per_m(v, wind, sc.rotor, sc.uav.max_airspeed_mps)
            move_w = self.j_per_m * v
        self.capacity = sc.uav.capacity_j
        self.step_j = max(move_w, model.hover_power_w) * sc.time.slot_s
        self.reserve_j = cfg.reserve_fraction * self.capacity

    def home_cost_j(self, pos_m: np.ndarray) -> np.ndarray:
        return home_cost_j(self.site_xy, self.home_r, self.j_per_m, np.asarray(pos_m, dtype=np.float64))

    def spare_j(self, pos_m: np.ndarray, energy_j: np.ndarray | float) -> np.ndarray:
        """Energy beyond the way home, two slots and the reserve (negative: must go home now)."""
        return energy_j - self.home_cost_j(pos_m) - 2 * self.step_j - self.reserve_j

    def update(self, charging: np.ndarray, pos_m: np.ndarray, energy_j: np.ndarray | float) -> np.ndarray:
        """New charging flags (...) from the old ones: resume once recharged, go once the spare is gone."""
        charging = np.asarray(charging, dtype=bool) & (energy_j < self.cfg.resume_fraction * self.capacity)
        return charging | (self.spare_j(pos_m, energy_j) <= 0.0)

    def inside_home(self, pos_m: np.ndarray) -> np.ndarray:
        d = np.min(np.linalg.norm(np.asarray(pos_m)[..., None, :] - self.site_xy, axis=-1), axis=-1)
        return d <= self.home_r


class EnergyRule:
    """Stateful per-UAV rule; `needs_charge` then `charge_move` fly the UAV while it applies."""

    def __init__(self, cfg: EnergyGuardConfig, model):
        self.guard = EnergyGuard(cfg, model)
        self.cfg, self.model = cfg, model
        self.site_xy, self.home_r = self.guard.site_xy, self.guard.home_r
        self.charging = False
        self.engaged = 0  # slots in which the rule flew the UAV

    def home_cost_j(self, pos_m: np.ndarray) -> float:
        return float(self.guard.home_cost_j(pos_m))

    def needs_charge(self, pos_m: np.ndarray, energy_j: float) -> bool:
        self.charging = bool(self.guard.update(np.array(self.charging), pos_m, np.float64(energy_j)))
        return self.charging

    def charge_move(self, pos_m: np.ndarray, slot: int) -> int:
        """Into the charging area, then to and fro inside it."""
        self.engaged += 1
        m = self.model
        site = self.site_xy[int(np.argmin(np.hypot(*(self.site_xy - pos_m).T)))]
        if np.hypot(*(pos_m - site)) > self.home_r:
            return line_move(pos_m, pos_m, site, m.step_m, m.center_m, m.scenario.area.radius_m)
        return 0 if slot % 2 == 0 else 4  # N / S shuttle keeps it inside at cruise power
