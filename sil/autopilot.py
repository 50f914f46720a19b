"""Emulated multicopter autopilots: arming, modes, guided targets, AUTO missions, geofence (the flight area and
uploaded zones), battery and companion failsafes, each vehicle's writable parameters (`Tuning`).

Pure logic, no MAVLink and no clock: the world process feeds commands in, calls `move` for each
sub-step of simulated time and `after_slot` after each physics slot, and turns the results into
MAVLink. Mode numbers follow ArduCopter (STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9,
POSHOLD 16, BRAKE 17) so that ground stations and SDKs that know ArduPilot name them correctly.

Motion: horizontal flight toward the target at the scenario speed v (or a DO_CHANGE_SPEED), vertical
at a climb rate, both at once (a takeoff, and RTL from below, climb first); a vehicle arrives exactly
on its target (no overshoot), which makes a lockstep session with one waypoint of v t_d per slot
reproduce the batched env's moves. With the scenario's `dynamics.model = "arducopter"` a
position target is flown as ArduCopter's position controller flies it instead
(`world_model.motion.ShapedMotion`: jerk-limited, accelerating out of each turn and braking at
each target; velocity commands and the vertical stay as above). A guided velocity is flown for 3 s unless renewed. The nose
follows the direction of travel, or a commanded heading, turning at 60 deg/s. RTL flies to the nearest point
inside a charging area (margin inside R_c) and holds there while the beam charges it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from wire.ardupilot import HOLD_MODES, Landed, Mode
from world_model.disturbance import wind_moves
from world_model.dynamics import WorldModel
from world_model.motion import ShapedMotion

from .mission import DO_CHANGE_SPEED, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_TAKEOFF, NAV_WAYPOINT, Step, Zones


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


YAW_SLEW_DPS = 60.0
"""How fast the emulated multicopter turns toward a commanded heading (ArduCopter's ATC_SLEW_YAW: 60 deg/s)."""
VELOCITY_TIMEOUT_S = 3.0
"""A guided velocity target is flown this long, then the vehicle stops (ArduCopter's GUID_TIMEOUT)."""
MAX_SPEED_MPS = 20.0
"""Fastest horizontal speed DO_CHANGE_SPEED may ask for (ArduCopter's WPNAV_SPEED upper bound)."""
MIN_VELOCITY_ALT_M = 1.0
"""Under velocity control the vehicle does not descend below this height (it never lands by a velocity)."""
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
class Tuning:
    """One autopilot's writable parameters (sil.vehicle maps them to ArduPilot's names). The defaults
    leave everything as the scenario and `AutopilotConfig` say: a session that sets none flies as before."""

    rtl_alt_m: float  # RTL_ALT: the return altitude (default H: the beam charges at H only)
    failsafe_fraction: float  # BATT_LOW_PCT / 100
    companion_timeout_s: float  # FS_COMP_TIMEOUT, 0 = off
    fence_radius_m: float  # FENCE_RADIUS: circle around the area centre, at most the area's
    alt_max_m: float  # FENCE_ALT_MAX
    wpnav_speed_mps: float | None = None  # WPNAV_SPEED; None = the scenario speed v. Ground-station targets and
    # AUTO legs only: the companion's per-slot targets keep v (the env's moves of v t_d)
    fence_enable: bool = True  # FENCE_ENABLE: the uploaded zones (the flight area is always on)
    zones: Zones = field(default_factory=Zones)
    rally_xy: tuple[tuple[float, float], ...] = ()


@dataclass
class Vehicle:
    index: int
    tuning: Tuning
    armed: bool = False
    mode: Mode = Mode.STABILIZE
    alt_m: float = 0.0  # height above ground (= above home: flat terrain), up positive
    target_xy: np.ndarray | None = None  # horizontal target (x east, y north), metres
    target_alt_m: float | None = None
    failsafe: bool = False  # battery failsafe active
    companion_lost: bool = False  # companion failsafe active (cleared when the companion is heard)
    companion_rtl: bool = False  # the current RTL is the companion failsafe's (cleared by the next mode change)
    inside_fence: bool | None = None  # inside its fence at the last sub-step (None: not yet looked at)
    dead: bool = False
    speed_mps: float = 0.0  # horizontal speed in the last sub-step
    climb_mps: float = 0.0  # vertical speed in the last sub-step (up positive)
    vel_en_mps: tuple[float, float] = (0.0, 0.0)  # horizontal velocity (east, north) in the last sub-step
    airspeed_mps: float = 0.0  # |velocity - wind| in the last sub-step (eq. 4 is evaluated at it)
    heading_deg: float = 0.0  # where the nose points: 0 north, 90 east
    yaw_rate_dps: float = 0.0  # turn rate in the last sub-step (clockwise positive)
    yaw_target_deg: float | None = None  # commanded heading (None: face the direction of travel)
    yaw_rate_cmd_dps: float | None = None  # commanded turn rate (SET_POSITION_TARGET_* yaw_rate)
    climb_first: bool = False  # takeoff / RTL: reach the target altitude before moving sideways
    speed_limit_mps: float | None = None  # DO_CHANGE_SPEED (None: the scenario speed v); reset by a mode change
    climb_limit_mps: float | None = None  # DO_CHANGE_SPEED climb / descent rate (None: AutopilotConfig's)
    velocity_cmd: tuple[float, float, float] | None = None  # guided velocity target (east, north, up), m/s
    velocity_left_s: float = 0.0  # ... flown for this much longer
    paused: tuple[np.ndarray | None, float | None] | None = None  # DO_PAUSE_CONTINUE: the target to resume
    cruise_mps: float | None = None  # WPNAV_SPEED of the leg being flown (None: the scenario speed v)
    mission: dict[int, Step] = field(default_factory=dict)  # the uploaded mission by seq (item 0, home, left out)
    mission_total: int = 0  # items in the uploaded list (home included), MISSION_CURRENT's total
    mission_seq: int = 0  # the current item
    mission_done: bool = False  # AUTO flew past the last item
    hold_left_s: float = 0.0  # a waypoint's hold time still to wait
    land_after: bool = False  # NAV_LAND with a location: descend once there
    notices: list[tuple[str, int | str]] = field(default_factory=list)
    """What the MAVLink side tells: ("reached", seq), ("current", seq), ("text", why); drained by it."""

    @property
    def landed(self) -> Landed:
        if self.armed and self.climb_first and self.mode == Mode.GUIDED:
            return Landed.TAKEOFF
        if self.alt_m <= 0.0:
            return Landed.ON_GROUND
        if self.mode == Mode.LAND:
            return Landed.LANDING
        return Landed.IN_AIR

    @property
    def in_failsafe(self) -> bool:
        """A failsafe put the vehicle where it is: HEARTBEAT says MAV_STATE_CRITICAL (as ArduPilot does)."""
        return self.failsafe or self.companion_rtl


class Refusal(Enum):
    """What kind of refusal a `Result` is: counters and replies read the kind, never the text."""

    NONE = "none"
    GEOFENCE = "geofence"
    """A target outside the flight area or an uploaded fence, or above FENCE_ALT_MAX."""
    OTHER = "other"


@dataclass(frozen=True)
class Result:
    ok: bool
    reason: str = ""
    """What STATUSTEXT tells the ground station."""
    kind: Refusal = Refusal.NONE

    def __post_init__(self) -> None:
        if not self.ok and self.kind is Refusal.NONE:
            object.__setattr__(self, "kind", Refusal.OTHER)

    @classmethod
    def fence(cls, why: str) -> Result:
        return cls(False, f"geofence: {why}", Refusal.GEOFENCE)


@dataclass
class Fleet:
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

    # --- commands -------------------------------------------------------------------------------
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

    # --- AUTO: the uploaded mission --------------------------------------------------------------
    def set_mission(self, i: int, steps: list[Step], total: int, pos_xy: np.ndarray) -> None:
        """A new mission (its steps by seq, item 0 = home left out; `total` items in the list). In AUTO the
        current item starts again from the new list; an empty list ends the mission (hold)."""
        v = self.vehicles[i]
        v.mission, v.mission_total = {s.seq: s for s in steps}, total
        first = min(v.mission, default=0)
        v.mission_seq = v.mission_seq if v.mission_seq in v.mission else first
        v.mission_done = False
        if v.mode == Mode.AUTO:
            self._start_step(v, pos_xy)

    def set_mission_current(self, i: int, seq: int, pos_xy: np.ndarray) -> Result:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: fly item `seq` next (0 = the first, as ArduPilot)."""
        v = self.vehicles[i]
        if not v.mission:
            return Result(False, "set current: no mission")
        seq = min(v.mission) if seq == 0 else seq
        if seq not in v.mission:
            return Result(False, f"set current: no item {seq} (mission has {v.mission_total})")
        v.mission_seq, v.mission_done = seq, False
        v.notices.append(("current", seq))
        if v.mode == Mode.AUTO:
            self._start_step(v, pos_xy)
        return Result(True)

    def _auto(self, i: int, pos_xy: np.ndarray) -> Result:
        """AUTO as ArduCopter enters it: armed, a mission is needed, and on the ground it must start with
        NAV_TAKEOFF ("Missing Takeoff Cmd"); it starts at once (no RC throttle: AUTO_OPTIONS' take off
        without raising the throttle). Disarmed it is entered with or without a mission and waits
        (arming is refused in AUTO, as in ArduCopter, which skips AUTO's checks while disarmed)."""
        v = self.vehicles[i]
        if not v.mission:
            if v.armed:
                return Result(False, "AUTO: no mission uploaded")
            self._enter(v, Mode.AUTO)
            return Result(True)
        if v.mission_done or v.mission_seq not in v.mission:
            v.mission_seq, v.mission_done = min(v.mission), False
        if v.armed and v.alt_m <= 0.0 and v.mission[v.mission_seq].command != NAV_TAKEOFF:
            return Result(False, "AUTO: missing takeoff command")
        self._enter(v, Mode.AUTO)
        v.notices.append(("current", v.mission_seq))
        if v.armed:
            self._start_step(v, pos_xy)
        return Result(True)

    def _start_step(self, v: Vehicle, pos_xy: np.ndarray) -> None:
        """Begin the current item; DO_CHANGE_SPEED items take effect and are passed at once."""
        here = np.array(pos_xy, dtype=np.float64)
        v.hold_left_s, v.land_after, v.climb_first = 0.0, False, False
        v.cruise_mps = v.tuning.wpnav_speed_mps
        step: Step | None = None
        for _ in range(len(v.mission) + 1):  # bounded: every pass moves one item on or returns
            step = v.mission.get(v.mission_seq)
            if step is None:
                self._mission_complete(v, here)
                return
            if step.command != DO_CHANGE_SPEED:
                break
            if step.speed_mps is not None:
                v.speed_limit_mps = None if step.speed_mps < 0 else step.speed_mps
            self._next_item(v)
        if step is None or step.command == DO_CHANGE_SPEED:
            return
        if step.command == NAV_TAKEOFF:
            climb_m = step.alt_m if step.alt_m else self.mission_alt_m
            if climb_m > v.tuning.alt_max_m:
                self._fence_stop(v, here, f"item {step.seq} above FENCE_ALT_MAX")
                return
            v.target_xy, v.target_alt_m = here, max(climb_m, v.alt_m)
            v.climb_first = v.alt_m < climb_m
        elif step.command in (NAV_WAYPOINT, NAV_LAND):
            xy = here if step.xy is None else np.array(step.xy, dtype=np.float64)
            alt = step.alt_m if step.alt_m is not None and step.command == NAV_WAYPOINT else None
            why = self.fence_reason(v.index, xy) or (
                "above FENCE_ALT_MAX" if alt is not None and alt > v.tuning.alt_max_m else ""
            )
            if why:
                self._fence_stop(v, here, f"item {step.seq} {why}")
                return
            v.target_xy = xy
            if alt is not None:
                v.target_alt_m = alt
            if step.command == NAV_LAND:
                v.land_after = True
                if step.xy is None:
                    v.target_alt_m = 0.0
        elif step.command == NAV_RETURN_TO_LAUNCH:
            self._return(v, here)
            v.cruise_mps = None  # RTL flies at v, as a failsafe RTL does

    def _auto_progress(self, v: Vehicle, pos: np.ndarray, dt_s: float) -> None:
        step = v.mission.get(v.mission_seq)
        if step is None or v.mission_done or (not v.armed and step.command != NAV_LAND):
            return
        there = v.target_xy is not None and bool(np.array_equal(pos, v.target_xy)) and v.alt_m == v.target_alt_m
        if step.command == NAV_TAKEOFF:
            done = not v.climb_first and v.alt_m == v.target_alt_m
        elif step.command == NAV_LAND:
            if v.land_after and there and v.target_alt_m != 0.0:
                v.target_alt_m = 0.0  # over the landing point: descend
            done = not v.armed
        elif step.command == NAV_WAYPOINT:
            if not there:
                return
            if v.hold_left_s == 0.0 and step.hold_s > 0:
                v.hold_left_s = step.hold_s
            v.hold_left_s -= dt_s
            done = v.hold_left_s <= 1e-9
        else:
            done = there
        if done:
            v.notices.append(("reached", step.seq))
            self._next_item(v)
            if v.armed:
                self._start_step(v, pos)
            elif v.mission_seq not in v.mission:  # landed by the last item
                self._mission_complete(v, pos)

    def _next_item(self, v: Vehicle) -> None:
        later = [s for s in v.mission if s > v.mission_seq]
        v.mission_seq = min(later) if later else v.mission_total
        if later:
            v.notices.append(("current", v.mission_seq))

    def _mission_complete(self, v: Vehicle, pos: np.ndarray) -> None:
        """Past the last item: hold where it is, in AUTO (ArduCopter's mission-complete loiter)."""
        v.mission_done = True
        v.mission_seq = max(v.mission, default=0)
        if v.armed and v.alt_m > 0.0:
            self._hold_here(v, pos)
        v.notices += [("current", v.mission_seq), ("text", "mission complete")]

    def _fence_stop(self, v: Vehicle, pos: np.ndarray, why: str) -> None:
        """AUTO would leave the fence: the mission stops and the vehicle holds in LOITER."""
        self._enter(v, Mode.LOITER)
        self._hold_here(v, pos)
        v.notices.append(("text", f"geofence: {why}: LOITER"))

    # --- time -----------------------------------------------------------------------------------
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
