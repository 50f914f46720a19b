"""The emulated autopilot's state: each vehicle's `Vehicle` record and writable `Tuning`, and the
`Result` every command returns (`sil.autopilot.Fleet` changes them; the MAVLink side reads them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from wire.ardupilot import Landed, Mode

from .mission import Step, Zones


@dataclass
class Tuning:
    """One autopilot's writable parameters (sil.params maps them to ArduPilot's names). The defaults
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
