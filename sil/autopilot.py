"""Emulated multicopter autopilots: arming, modes, guided targets, geofence, battery failsafe.

Pure logic, no MAVLink and no clock: the world process feeds commands in, calls `move` for each
sub-step of simulated time and `after_slot` after each physics slot, and turns the results into
MAVLink. Mode numbers follow ArduCopter (STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9) so that
ground stations and SDKs that know ArduPilot name them correctly.

Motion: horizontal flight toward the target at the scenario speed v, vertical at a climb rate;
a vehicle arrives exactly on its target (no overshoot), which makes a lockstep session with one
waypoint of v t_d per slot reproduce the batched env's moves. RTL flies to the nearest point
inside a charging area (margin inside R_c) and holds there while the beam charges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wire.ardupilot import Landed, Mode
from world_model.dynamics import WorldModel


@dataclass(frozen=True)
class AutopilotConfig:
    climb_rate_mps: float = 2.5
    """Vertical speed for takeoff and landing."""
    failsafe_fraction: float = field(default=0.15, metadata={"flag": "--failsafe"})
    """Battery failsafe: below this fraction of capacity an airborne vehicle switches to RTL."""
    rtl_margin_m: float = 20.0
    """RTL target lies this far inside the charging-area boundary."""
    altitude_tolerance_m: float = 0.5
    """A vehicle within this of the mission altitude counts as at altitude (it collects, is charged)."""

    def validate(self) -> "AutopilotConfig":
        if not self.climb_rate_mps > 0:
            raise ValueError(f"climb_rate_mps = {self.climb_rate_mps}: must be > 0")
        if not 0 <= self.failsafe_fraction < 1:
            raise ValueError(f"failsafe_fraction = {self.failsafe_fraction}: must lie in [0, 1)")
        if self.rtl_margin_m < 0 or self.altitude_tolerance_m <= 0:
            raise ValueError("rtl_margin_m >= 0 and altitude_tolerance_m > 0 are required")
        return self


@dataclass
class Vehicle:
    index: int
    armed: bool = False
    mode: Mode = Mode.STABILIZE
    alt_m: float = 0.0                       # height above ground, up positive
    target_xy: np.ndarray | None = None      # horizontal target (x east, y north), metres
    target_alt_m: float | None = None
    failsafe: bool = False
    dead: bool = False
    speed_mps: float = 0.0                   # horizontal speed in the last sub-step
    climb_mps: float = 0.0                   # vertical speed in the last sub-step (up positive)

    @property
    def landed(self) -> Landed:
        if self.armed and self.target_alt_m is not None and self.target_alt_m > self.alt_m:
            return Landed.TAKEOFF
        if self.alt_m <= 0.0:
            return Landed.ON_GROUND
        if self.mode == Mode.LAND:
            return Landed.LANDING
        return Landed.IN_AIR


@dataclass(frozen=True)
class Result:
    ok: bool
    reason: str = ""


@dataclass
class Fleet:
    """The autopilots of one world (B = 1 batch row of the WorldState)."""

    model: WorldModel
    cfg: AutopilotConfig = field(default_factory=AutopilotConfig)

    def __post_init__(self) -> None:
        self.cfg.validate()
        self.vehicles = [Vehicle(i) for i in range(self.model.n_uav)]
        self.mission_alt_m = self.model.scenario.uav.altitude_m
        uav = self.model.scenario.uav
        self._energy = np.full(self.model.n_uav, uav.capacity_j * uav.initial_energy_fraction)

    def start_airborne(self, pos_xy: np.ndarray) -> None:
        """Put every vehicle armed, in GUIDED, holding at the mission altitude (the env's t = 0)."""
        for v in self.vehicles:
            v.armed, v.mode, v.alt_m = True, Mode.GUIDED, self.mission_alt_m
            v.target_alt_m, v.target_xy = self.mission_alt_m, np.array(pos_xy[v.index], dtype=np.float64)

    # --- commands -------------------------------------------------------------------------------
    def arm(self, i: int, arm: bool, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if not arm:
            if v.alt_m > 0.0:
                return Result(False, "cannot disarm in the air")
            v.armed = False
            return Result(True)
        v.armed = True
        v.target_xy = np.array(pos_xy, dtype=np.float64)
        return Result(True)

    def set_mode(self, i: int, mode: int, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        try:
            mode = Mode(mode)
        except ValueError:
            return Result(False, f"unknown mode {mode}")
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if mode == Mode.RTL:
            return self.rtl(i, pos_xy)
        if mode == Mode.LAND:
            v.mode, v.target_alt_m = Mode.LAND, 0.0
            v.target_xy = np.array(pos_xy, dtype=np.float64)
            return Result(True)
        if v.failsafe and mode == Mode.GUIDED and self._low_battery(i):
            return Result(False, "battery failsafe active")
        v.mode = mode
        if mode in (Mode.LOITER, Mode.GUIDED) and v.target_xy is None:
            v.target_xy = np.array(pos_xy, dtype=np.float64)
        if mode == Mode.GUIDED:
            v.failsafe = False
        return Result(True)

    def takeoff(self, i: int, alt_m: float, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if not v.armed:
            return Result(False, "not armed")
        if v.mode != Mode.GUIDED:
            return Result(False, "takeoff needs GUIDED mode")
        if not (math.isfinite(alt_m) and alt_m > 0):
            return Result(False, f"bad takeoff altitude {alt_m}")
        v.target_alt_m = float(alt_m)
        v.target_xy = np.array(pos_xy, dtype=np.float64)
        return Result(True)

    def goto(self, i: int, target_xy: np.ndarray, alt_m: float | None = None) -> Result:
        """Guided position target; a target outside the flight area is refused (geofence)."""
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if v.mode != Mode.GUIDED:
            return Result(False, f"position targets need GUIDED mode (mode is {v.mode.name})")
        if not v.armed or (v.alt_m <= 0.0 and (v.target_alt_m or 0.0) <= 0.0):
            return Result(False, "not flying")
        xy = np.asarray(target_xy, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            return Result(False, "target is not a finite position")
        sc = self.model.scenario
        if np.hypot(*(xy - self.model.center_m)) > sc.area.radius_m:
            return Result(False, "geofence: target outside the flight area")
        v.target_xy = xy
        if alt_m is not None and math.isfinite(alt_m) and alt_m > 0:
            v.target_alt_m = float(alt_m)
        return Result(True)

    def rtl(self, i: int, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        v.mode = Mode.RTL
        v.target_xy = self.rtl_point(pos_xy)
        v.target_alt_m = self.mission_alt_m
        return Result(True)

    def rtl_point(self, pos_xy: np.ndarray) -> np.ndarray:
        """Nearest point at least rtl_margin_m inside a charging area."""
        p = np.asarray(pos_xy, dtype=np.float64)
        sites = self.model.site_pos_m[:, :2]
        k = int(np.argmin(np.linalg.norm(sites - p, axis=1)))
        d = p - sites[k]
        r = float(np.hypot(*d))
        inner = max(self.model.scenario.laser.charging_radius_m - self.cfg.rtl_margin_m, 0.0)
        if r <= inner:
            return p.copy()
        return sites[k] + d / r * inner

    # --- time -----------------------------------------------------------------------------------
    def move(self, pos_xy: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance every vehicle's motion by dt_s; pos_xy (U, 2) -> new positions (U, 2)."""
        v_max = self.model.scenario.uav.speed_mps
        out = np.array(pos_xy, dtype=np.float64)
        for v in self.vehicles:
            v.speed_mps = v.climb_mps = 0.0
            if v.dead or not v.armed:
                continue
            if v.target_alt_m is not None:
                dz = v.target_alt_m - v.alt_m
                step = min(abs(dz), self.cfg.climb_rate_mps * dt_s)
                v.alt_m = v.target_alt_m if step == abs(dz) else v.alt_m + math.copysign(step, dz)
                v.climb_mps = math.copysign(step / dt_s, dz) if step else 0.0
                if v.alt_m <= 0.0 and v.mode == Mode.LAND:
                    v.alt_m, v.armed, v.target_alt_m = 0.0, False, None
            if v.alt_m <= 0.0 or v.target_xy is None or v.landed == Landed.TAKEOFF:
                continue
            d = v.target_xy - out[v.index]
            dist = float(np.hypot(*d))
            reach = v_max * dt_s
            if dist <= reach * (1.0 + 1e-9):
                # arrive exactly on the target (lockstep parity with the env); a last piece that
                # differs from a full step only by rounding counts as flown at full speed
                out[v.index] = v.target_xy
                v.speed_mps = v_max if dist >= reach * (1.0 - 1e-9) else dist / dt_s
            else:
                out[v.index] = out[v.index] + d / dist * reach
                v.speed_mps = v_max
        return out

    def at_altitude(self) -> np.ndarray:
        """(U,) bool: airborne at the mission altitude (these take part in the physics slot)."""
        tol = self.cfg.altitude_tolerance_m
        return np.array([(not v.dead) and v.armed and abs(v.alt_m - self.mission_alt_m) <= tol
                         for v in self.vehicles])

    def _low_battery(self, i: int, energy_j: float | None = None) -> bool:
        e = self._energy[i] if energy_j is None else energy_j
        return e < self.cfg.failsafe_fraction * self.model.scenario.uav.capacity_j

    def after_slot(self, pos_xy: np.ndarray, energy_j: np.ndarray, alive: np.ndarray) -> list[tuple[int, str]]:
        """Apply the battery failsafe and deaths after a physics slot; returns (vehicle, text) events."""
        self._energy = np.asarray(energy_j, dtype=np.float64)
        events = []
        for v in self.vehicles:
            if v.dead:
                continue
            if not alive[v.index]:
                v.dead, v.armed, v.mode, v.speed_mps = True, False, Mode.STABILIZE, 0.0
                events.append((v.index, "battery exhausted: vehicle down"))
                continue
            if v.alt_m > 0.0 and not v.failsafe and v.mode not in (Mode.RTL, Mode.LAND) and self._low_battery(v.index):
                v.failsafe = True
                self.rtl(v.index, pos_xy[v.index])
                events.append((v.index, "battery failsafe: RTL to the charging area"))
        return events
