"""Emulated multicopter autopilots: arming, modes, guided targets, AUTO missions, geofence (the flight area and
uploaded zones), battery and companion failsafes, each vehicle's writable parameters (`Tuning`).

Pure logic, no MAVLink and no clock: the world process feeds commands in, calls `move` for each
sub-step of simulated time and `after_slot` after each physics slot, and turns the results into
MAVLink. Mode numbers follow ArduCopter (STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9,
POSHOLD 16, BRAKE 17) so that ground stations and SDKs that know ArduPilot name them correctly.

The motion model is `sil.flight.Flight`, AUTO's mission stepping `sil.auto_mission.AutoMission`, the
state they change `sil.autopilot_state`; this module holds the commands, the mode changes, the fence
and the failsafes. RTL flies to the nearest point inside a charging area (margin inside R_c) and holds
there while the beam charges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wire.ardupilot import HOLD_MODES, Mode
from world_model.dynamics import WorldModel
from world_model.motion import ShapedMotion

from .auto_mission import AutoMission
from .autopilot_state import Result, Tuning, Vehicle
from .flight import Flight


@dataclass(frozen=True)
class AutopilotConfig:
    climb_rate_mps: float = 2.5
    """Vertical speed for takeoff and landing."""
    failsafe_fraction: float = field(default=0.15, metadata={"flag": "--failsafe"})
    """Battery failsafe: below this fraction of capacity an airborne vehicle switches to RTL."""
    companion_timeout_s: float = 5.0
    """Companion-loss failsafe (param FS_COMP_TIMEOUT; ArduPilot's GCS failsafe, for the runtime): a vehicle in
    GUIDED whose companion computer was heard once and then sent neither a heartbeat nor a command for this
    many simulated seconds switches to RTL. 0 = off."""
    rtl_margin_m: float = 20.0
    """RTL target lies this far inside the charging-area boundary."""
    altitude_tolerance_m: float = 0.5
    """A vehicle within this of the mission altitude counts as at altitude (it collects, is charged)."""

    def validate(self) -> AutopilotConfig:
        if not self.climb_rate_mps > 0:
            raise ValueError(f"climb_rate_mps = {self.climb_rate_mps}: must be > 0")
        if not 0 <= self.failsafe_fraction < 1:
            raise ValueError(f"failsafe_fraction = {self.failsafe_fraction}: must lie in [0, 1)")
        if not (math.isfinite(self.companion_timeout_s) and self.companion_timeout_s >= 0):
            raise ValueError(f"companion_timeout_s = {self.companion_timeout_s}: must be finite and >= 0 s (0 = off)")
        if self.rtl_margin_m < 0 or self.altitude_tolerance_m <= 0:
            raise ValueError("rtl_margin_m >= 0 and altitude_tolerance_m > 0 are required")
        return self


VELOCITY_TIMEOUT_S = 3.0
"""A guided velocity target is flown this long, then the vehicle stops (ArduCopter's GUID_TIMEOUT)."""
MAX_SPEED_MPS = 20.0
"""Fastest horizontal speed DO_CHANGE_SPEED may ask for (ArduCopter's WPNAV_SPEED upper bound)."""
ARDUCOPTER_MODES = {
    1: "ACRO",
    2: "ALT_HOLD",
    7: "CIRCLE",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
    28: "TURTLE",
}
"""ArduCopter modes the emulation does not fly (named in the refusal)."""
NO_ARMING_MODES = (Mode.AUTO, Mode.RTL, Mode.LAND, Mode.BRAKE)
"""Modes ArduCopter refuses to arm in (Mode::allows_arming)."""


@dataclass
class Fleet(AutoMission, Flight):
    """The autopilots of one world (B = 1 batch row of the WorldState)."""

    model: WorldModel
    cfg: AutopilotConfig = field(default_factory=AutopilotConfig)

    def __post_init__(self) -> None:
        self.cfg.validate()
        self.mission_alt_m = self.model.scenario.uav.altitude_m
        # ArduPilot's altitude fence (FENCE_ALT_MAX, default 100 m), never below 1.5 x the mission altitude
        self.alt_max_m = max(100.0, 1.5 * self.mission_alt_m)
        self.vehicles = [Vehicle(i, self.default_tuning()) for i in range(self.model.n_uav)]
        # ArduCopter-like flight: each vehicle's commanded velocity and acceleration (None: kinematic)
        motion = self.model.scenario.dynamics
        self.shaped = [ShapedMotion(motion, np.zeros(2)) for _ in self.vehicles] if motion.model == "arducopter" else None
        uav = self.model.scenario.uav
        self._energy = np.full(self.model.n_uav, uav.capacity_j * uav.initial_energy_fraction)

    def default_tuning(self) -> Tuning:
        return Tuning(
            self.mission_alt_m,
            self.cfg.failsafe_fraction,
            self.cfg.companion_timeout_s,
            self.model.scenario.area.radius_m,
            self.alt_max_m,
        )

    def alt_max(self, i: int) -> float:
        return self.vehicles[i].tuning.alt_max_m

    def start_airborne(self, pos_xy: np.ndarray) -> None:
        """Put every vehicle armed, in GUIDED, holding at the mission altitude (the env's t = 0)."""
        for v in self.vehicles:
            v.armed, v.mode, v.alt_m = True, Mode.GUIDED, self.mission_alt_m
            v.target_alt_m, v.target_xy = self.mission_alt_m, np.array(pos_xy[v.index], dtype=np.float64)

    def arm(self, i: int, arm: bool, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if not arm:
            if v.alt_m > 0.0:
                return Result(False, "cannot disarm in the air")
            v.armed, v.climb_first, v.velocity_cmd = False, False, None
            return Result(True)
        if v.armed:
            return Result(True)
        if v.mode in NO_ARMING_MODES:
            return Result(False, f"arming not allowed in {v.mode.name}")
        if self._low_battery(i):
            return Result(False, "pre-arm: battery below the failsafe level")
        v.armed = True
        v.target_xy = np.array(pos_xy, dtype=np.float64)
        return Result(True)

    def set_mode(self, i: int, mode: int, pos_xy: np.ndarray) -> Result:
        """ArduCopter's mode change: the same mode again changes nothing; a hold mode (LOITER, POSHOLD,
        BRAKE) and GUIDED stop where the vehicle is."""
        v = self.vehicles[i]
        try:
            mode = Mode(mode)
        except ValueError:
            name = ARDUCOPTER_MODES.get(mode)
            return Result(False, f"mode {mode} ({name}) is not emulated" if name else f"unknown mode {mode}")
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if mode == v.mode:
            return Result(True)
        if mode == Mode.RTL:
            return self.rtl(i, pos_xy)
        if mode == Mode.AUTO:
            return self._auto(i, pos_xy)
        if mode == Mode.STABILIZE and v.alt_m > 0.0:
            return Result(False, "STABILIZE in flight: no RC is emulated")
        if v.failsafe and mode == Mode.GUIDED and self._low_battery(i):
            return Result(False, "battery failsafe active")
        self._enter(v, mode)
        if mode == Mode.LAND:
            v.target_alt_m = 0.0
            v.target_xy = np.array(pos_xy, dtype=np.float64)
            return Result(True)
        if mode in (Mode.GUIDED, *HOLD_MODES):
            self._hold_here(v, pos_xy)
        if mode == Mode.GUIDED:
            v.failsafe = False
        return Result(True)

    def _enter(self, v: Vehicle, mode: Mode) -> None:
        """A new mode: what the previous one was doing ends (ArduCopter re-initialises its controllers)."""
        v.mode = mode
        v.climb_first, v.velocity_cmd, v.paused, v.companion_rtl = False, None, None, False
        v.yaw_target_deg = v.yaw_rate_cmd_dps = v.speed_limit_mps = v.climb_limit_mps = v.cruise_mps = None
        v.land_after, v.hold_left_s = False, 0.0

    @staticmethod
    def _hold_here(v: Vehicle, pos_xy: np.ndarray) -> None:
        v.target_xy = np.array(pos_xy, dtype=np.float64)
        if v.alt_m > 0.0:
            v.target_alt_m = v.alt_m

    def takeoff(self, i: int, alt_m: float, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if alt_m > v.tuning.alt_max_m:
            return Result(False, f"takeoff: {alt_m:.4g} m above FENCE_ALT_MAX {v.tuning.alt_max_m:.0f}")
        if not (math.isfinite(alt_m) and alt_m > 0):
            return Result(False, f"bad takeoff altitude {alt_m}")
        if not v.armed:
            return Result(False, "not armed")
        if v.mode != Mode.GUIDED:
            return Result(False, "takeoff needs GUIDED mode")
        if v.alt_m > 0.0:  # ArduCopter takes off only from the ground (FAILED while climbing too)
            return Result(False, "takeoff: already flying")
        v.target_alt_m = float(alt_m)
        v.target_xy = np.array(pos_xy, dtype=np.float64)
        v.climb_first = True
        return Result(True)

    def _check_target(self, v: Vehicle, alt_m: float | None) -> Result | None:
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if v.mode != Mode.GUIDED:
            return Result(False, f"targets need GUIDED mode (mode is {v.mode.name})")
        if not v.armed or (v.alt_m <= 0.0 and (v.target_alt_m or 0.0) <= 0.0):
            return Result(False, "not flying")
        if alt_m is not None and not (math.isfinite(alt_m) and alt_m > 0.0):
            return Result(False, f"target altitude {alt_m:.4g} m: must be above the ground")
        if alt_m is not None and alt_m > v.tuning.alt_max_m:
            return Result.fence(f"target {alt_m:.4g} m above FENCE_ALT_MAX {v.tuning.alt_max_m:.0f}")
        return None

    def goto(
        self,
        i: int,
        target_xy: np.ndarray,
        alt_m: float | None = None,
        yaw_deg: float | None = None,
        speed_mps: float | None = None,
    ) -> Result:
        """Guided position target (x east, y north; height above home, None = keep the altitude target);
        a target outside the flight area, an uploaded fence or above FENCE_ALT_MAX is refused (geofence).
        `yaw_deg`: hold that heading (None: face the direction of travel). `speed_mps`: the leg's speed
        (None: the scenario speed v; a ground station's targets fly at WPNAV_SPEED)."""
        v = self.vehicles[i]
        refused = self._check_target(v, alt_m)
        if refused is not None:
            return refused
        xy = np.asarray(target_xy, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            return Result(False, "target is not a finite position")
        if not self.inside(xy, i):
            return Result.fence(f"target {self.fence_reason(i, xy)}")
        v.target_xy = xy
        v.cruise_mps = speed_mps
        if alt_m is not None:
            v.target_alt_m = float(alt_m)
        v.velocity_cmd, v.paused = None, None
        v.yaw_target_deg = None if yaw_deg is None or not math.isfinite(yaw_deg) else float(yaw_deg) % 360.0
        v.yaw_rate_cmd_dps = None
        return Result(True)

    def velocity(
        self, i: int, vel_enu_mps: tuple[float, float, float], yaw_deg: float | None = None, yaw_rate_dps: float | None = None
    ) -> Result:
        """Guided velocity target (east, north, up m/s), flown for VELOCITY_TIMEOUT_S unless renewed; the
        vehicle stops at the edge of the flight area and below FENCE_ALT_MAX."""
        v = self.vehicles[i]
        refused = self._check_target(v, None)
        if refused is not None:
            return refused
        if not all(math.isfinite(c) for c in vel_enu_mps):
            return Result(False, "velocity target is not finite")
        ve, vn, vu = (float(c) for c in vel_enu_mps)
        v.velocity_cmd, v.velocity_left_s, v.paused = (ve, vn, vu), VELOCITY_TIMEOUT_S, None
        v.climb_first = False
        v.yaw_target_deg = None if yaw_deg is None or not math.isfinite(yaw_deg) else float(yaw_deg) % 360.0
        v.yaw_rate_cmd_dps = yaw_rate_dps if yaw_rate_dps is not None and math.isfinite(yaw_rate_dps) else None
        return Result(True)

    def set_yaw(self, i: int, heading_deg: float | None, rate_dps: float | None = None) -> Result:
        """CONDITION_YAW / a position target's yaw: turn to `heading_deg` (or at `rate_dps`) in GUIDED."""
        v = self.vehicles[i]
        if v.mode != Mode.GUIDED or v.alt_m <= 0.0:
            return Result(False, "yaw: needs GUIDED mode in flight")
        v.yaw_target_deg = None if heading_deg is None else float(heading_deg) % 360.0
        v.yaw_rate_cmd_dps = rate_dps
        return Result(True)

    def set_speed(self, i: int, kind: int, speed_mps: float) -> Result:
        """DO_CHANGE_SPEED: `kind` 0/1 horizontal (air = ground speed: no wind), 2 climb, 3 descent;
        -1 leaves it, -2 restores the default. Lasts until the next mode change, as in ArduCopter."""
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if not math.isfinite(speed_mps) or kind not in (0, 1, 2, 3):
            return Result(False, f"change speed: bad speed type {kind} or speed {speed_mps}")
        if speed_mps == -1.0:
            return Result(True)
        value = None if speed_mps == -2.0 else speed_mps
        if value is not None and not 0.0 < value <= MAX_SPEED_MPS:
            return Result(False, f"change speed: {speed_mps:.4g} m/s outside (0, {MAX_SPEED_MPS:.0f}]")
        if kind in (0, 1):
            v.speed_limit_mps = value
        else:
            v.climb_limit_mps = value
        return Result(True)

    def pause(self, i: int, pause: bool, pos_xy: np.ndarray) -> Result:
        """DO_PAUSE_CONTINUE in GUIDED: stop where it is / fly on to the target it had."""
        v = self.vehicles[i]
        if v.mode != Mode.GUIDED or v.alt_m <= 0.0:
            return Result(False, "pause/continue: needs GUIDED mode in flight")
        if pause and v.paused is None:
            v.paused = (v.target_xy, v.target_alt_m)
            v.velocity_cmd = None
            self._hold_here(v, pos_xy)
        elif not pause and v.paused is not None:
            (v.target_xy, v.target_alt_m), v.paused = v.paused, None
        return Result(True)

    def inside(self, xy: np.ndarray, i: int | None = None) -> bool:
        """Inside the flight area (FENCE_RADIUS of vehicle i) and, with FENCE_ENABLE, its uploaded fence."""
        return not self.fence_reason(i, xy)

    def fence_reason(self, i: int | None, xy: np.ndarray) -> str:
        """Why a point is outside vehicle i's fence ('' = inside); i None: the flight area alone."""
        p = np.asarray(xy, dtype=np.float64)
        radius = self.model.scenario.area.radius_m if i is None else self.vehicles[i].tuning.fence_radius_m
        if float(np.hypot(*(p - self.model.center_m))) > radius:
            return "outside the flight area"
        if i is not None and self.vehicles[i].tuning.fence_enable:
            why = self.vehicles[i].tuning.zones.violation(p)
            return why
        return ""

    def rtl(self, i: int, pos_xy: np.ndarray) -> Result:
        v = self.vehicles[i]
        if v.dead:
            return Result(False, "vehicle is out of energy")
        if v.mode != Mode.RTL:
            self._enter(v, Mode.RTL)
        self._return(v, pos_xy)
        return Result(True)

    def _return(self, v: Vehicle, pos_xy: np.ndarray) -> None:
        v.target_xy = self.rtl_point(pos_xy, v.index)
        v.target_alt_m = v.tuning.rtl_alt_m
        # like ArduCopter's RTL_ALT: climb to the return altitude before flying home
        v.climb_first = v.alt_m < v.tuning.rtl_alt_m - self.cfg.altitude_tolerance_m

    def rtl_point(self, pos_xy: np.ndarray, i: int | None = None) -> np.ndarray:
        """Nearest point at least rtl_margin_m inside a charging area; with rally points of vehicle i that
        lie that far inside one, the nearest of those (a rally point the beam does not reach is stored,
        never flown to: the battery failsafe needs the charge)."""
        p = np.asarray(pos_xy, dtype=np.float64)
        sites = self.model.site_pos_m[:, :2]
        inner_m = max(self.model.scenario.laser.charging_radius_m - self.cfg.rtl_margin_m, 0.0)
        if i is not None and self.vehicles[i].tuning.rally_xy:
            rally = np.array(self.vehicles[i].tuning.rally_xy, dtype=np.float64)
            near = np.min(np.linalg.norm(rally[:, None, :] - sites[None], axis=2), axis=1) <= inner_m
            if near.any():
                ok = rally[near]
                return ok[int(np.argmin(np.linalg.norm(ok - p, axis=1)))].copy()
        k = int(np.argmin(np.linalg.norm(sites - p, axis=1)))
        d = p - sites[k]
        r = float(np.hypot(*d))
        inner = max(self.model.scenario.laser.charging_radius_m - self.cfg.rtl_margin_m, 0.0)
        if r <= inner:
            return p.copy()
        return sites[k] + d / r * inner

    def _watch_fence(self, v: Vehicle, pos: np.ndarray) -> None:
        """A vehicle in flight that was inside its fence and is now outside (the fence shrank or was
        enabled round it, a leg crossed an uploaded zone) breaches: RTL with a STATUSTEXT, as
        ArduCopter's FENCE_ACTION 1 does. One that never was inside (a start outside) is left alone."""
        why = self.fence_reason(v.index, pos)
        if why and v.inside_fence is True and v.armed and not v.dead and v.alt_m > 0.0 and v.mode not in (Mode.RTL, Mode.LAND):
            self._enter(v, Mode.RTL)
            self._return(v, pos)
            v.notices.append(("text", f"geofence breached ({why}): RTL"))
        v.inside_fence = not why

    def at_altitude(self) -> np.ndarray:
        """(U,) bool: airborne at the mission altitude (these take part in the physics slot)."""
        tol = self.cfg.altitude_tolerance_m
        return np.array([(not v.dead) and v.armed and abs(v.alt_m - self.mission_alt_m) <= tol for v in self.vehicles])

    def _low_battery(self, i: int, energy_j: float | None = None) -> bool:
        e = self._energy[i] if energy_j is None else energy_j
        return e < self.vehicles[i].tuning.failsafe_fraction * self.model.scenario.uav.capacity_j

    def low_battery(self, i: int) -> bool:
        """Below the battery failsafe level (the last slot's energy)."""
        return self._low_battery(i)

    def companion_heard(self, i: int) -> None:
        """The companion computer spoke (heartbeat or command): the companion failsafe re-arms."""
        self.vehicles[i].companion_lost = False

    def after_slot(
        self,
        pos_xy: np.ndarray,
        energy_j: np.ndarray,
        alive: np.ndarray,
        now_s: float = 0.0,
        companion_s: list[float | None] | None = None,
        lost: np.ndarray | None = None,
    ) -> list[tuple[int, str]]:
        """Apply deaths and the failsafes after a physics slot; returns (vehicle, text) events.
        `companion_s`: simulated time each vehicle last heard its companion (None = never); `lost`:
        the vehicles the scenario's events took out (down as a dead battery is, named so)."""
        self._energy = np.asarray(energy_j, dtype=np.float64)
        events = []
        for v in self.vehicles:
            timeout_s = v.tuning.companion_timeout_s
            if v.dead:
                continue
            if not alive[v.index]:
                v.dead, v.armed, v.mode, v.speed_mps = True, False, Mode.STABILIZE, 0.0
                gone = lost is not None and lost[v.index]
                events.append((v.index, "vehicle lost (scenario event): down" if gone else "battery exhausted: vehicle down"))
                continue
            heard_s = companion_s[v.index] if companion_s is not None else None
            # like ArduPilot's GCS failsafe: armed only once the companion was heard, so a vehicle that
            # a ground station flies without a companion is left alone
            if (
                timeout_s
                and heard_s is not None
                and v.mode == Mode.GUIDED
                and v.alt_m > 0.0
                and not v.companion_lost
                and now_s - heard_s > timeout_s
            ):
                v.companion_lost = True
                self.rtl(v.index, pos_xy[v.index])
                v.companion_rtl = True  # until the next mode change: HEARTBEAT says CRITICAL
                events.append(
                    (v.index, f"companion failsafe: companion silent for {now_s - heard_s:.0f} s: RTL to the charging area")
                )
                continue
            if v.alt_m > 0.0 and not v.failsafe and v.mode not in (Mode.RTL, Mode.LAND) and self._low_battery(v.index):
                v.failsafe = True
                self.rtl(v.index, pos_xy[v.index])
                events.append((v.index, "battery failsafe: RTL to the charging area"))
        return events
