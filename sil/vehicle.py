"""The MAVLink face of the emulated autopilots: telemetry out, commands in, for one world.

No I/O: the world process passes the simulated time and the bytes it received for a vehicle, and
publishes the frames returned (the one clock reading is the UNIX time at construction, the epoch
SYSTEM_TIME adds the simulated time to, as the .tlog's timestamps do). Speaks the common dialect the
way ArduCopter does (mode numbers, HEARTBEAT flags, SYS_STATUS sensor bits, COMMAND_ACK, guided
targets in every frame a ground station sends, the mission / fence / rally microservice of
`sil.mission`, per-vehicle parameters), plus the lbdsil dialect's sensor beacons and charging status.
Bad input never raises: malformed frames, bad CRCs and messages for another system are counted
and dropped; invalid commands get a COMMAND_ACK with a failure result and a STATUSTEXT saying why.
"""

from __future__ import annotations

import hashlib
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wire import dialect
from wire.ardupilot import COMPANION_SYSID_BASE
from wire.frames import Intake, new_parser, parse_sample
from wire.signing import Rejections, ReplayWindow, Speaker, Verifier, keep_time, sign_outgoing
from world_model.physics import propulsion_power_w

from . import mission as ms
from .autopilot import MAX_SPEED_MPS, Fleet, Mode, Refusal, Result
from .commands import REFUSED, Call, handlers_by_id

EARTH_RADIUS_M = 6378137.0
COMPONENT = 1
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "BATTERY_STATUS": 1.0,
    "GLOBAL_POSITION_INT": 0.1,
    "LOCAL_POSITION_NED": 0.1,
    "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 5.0,
    "LBDSIL_CHARGING_STATUS": 1.0,
    "POSITION_TARGET_LOCAL_NED": 1.0,
    # what a ground station shows (ArduCopter's SR0 groups EXT_STAT, EXTRA1, EXTRA2, EXTRA3, at modest rates)
    "GPS_RAW_INT": 1.0,
    "ATTITUDE": 0.25,
    "VFR_HUD": 0.5,
    "SYSTEM_TIME": 1.0,
    "MISSION_CURRENT": 1.0,  # ArduCopter streams it (and sends it when the item changes)
}
# POSITION_TARGET_LOCAL_NED reports the guided target as ArduCopter does: position only
_TARGET_POSITION_ONLY = 0b0000110111111000
GPS_SATELLITES = 12
GPS_HDOP, GPS_VDOP = 0.8, 1.2
"""The emulated receiver's constellation: a 3D fix, 12 satellites, open-sky dilution of precision."""
MIN_ACCURACY_M = 0.01
"""GPS_RAW_INT accuracies never read 0 (a receiver reports some uncertainty)."""
TEXT_REPEAT_S = 1.0
"""A refusal repeated by a stream of targets (MAVSDK's offboard sends 20 a second) is told once per second."""
UINT16_UNKNOWN = 65535
EMULATOR_HASH = hashlib.sha256(b"lbdsil emulated ArduCopter").hexdigest()[:8].encode()
"""AUTOPILOT_VERSION.flight_custom_version: 8 ASCII hex digits, as ArduPilot sends its git hash."""

PARAM_NAMES = (
    "WPNAV_SPEED",
    "RTL_ALT",
    "FENCE_RADIUS",
    "BATT_LOW_PCT",
    "BATT_CAPACITY_J",
    "LBD_RADIUS",
    "FENCE_ALT_MAX",
    "FS_COMP_TIMEOUT",
    "FENCE_ENABLE",
    "MAV_SYSID",
)
"""Each vehicle's parameters, in PARAM_VALUE's index order."""
INT_PARAMS = {"RTL_ALT": "INT32", "FENCE_ENABLE": "INT8", "MAV_SYSID": "INT16"}
"""Parameters ArduCopter keeps as integers, with its type (PARAM_VALUE's param_type; the value still
travels as a float, ArduPilot's cast encoding); the others are REAL32, as in ArduCopter."""
READ_ONLY_PARAMS = {
    "BATT_CAPACITY_J": "the battery capacity is physics",
    "LBD_RADIUS": "R_c is physics",
    "MAV_SYSID": "the vehicle's system id is its place in the fleet (uav index + 1)",
}
"""Parameters of the paper's physics: a PARAM_SET is answered with the value in force, unchanged, and a
STATUSTEXT saying why (ArduPilot's answer to a refused set; MAVSDK and MAVProxy read the echo)."""
MAX_FENCE_ALT_M = 10000.0

# SET_POSITION_TARGET_* type_mask bits
_IGNORE_POS, _IGNORE_Z, _IGNORE_VEL, _IGNORE_ACC = 0b111, 0b100, 0b111000, 0b111000000
_IGNORE_YAW, _IGNORE_YAW_RATE = 1 << 10, 1 << 11


@dataclass(frozen=True)
class Home:
    """Geodetic origin of the local frame (x east / y north in the world, NED on the wire)."""

    lat_deg: float = field(default=47.397742, metadata={"flag": "--home-lat"})
    """Latitude of the local frame's origin, degrees."""
    lon_deg: float = field(default=8.545594, metadata={"flag": "--home-lon"})
    """Longitude of the local frame's origin, degrees."""
    alt_m: float = field(default=488.0, metadata={"flag": "--home-alt"})
    """Ground altitude above mean sea level at the origin, m."""

    def to_geodetic(self, x_east_m: float, y_north_m: float) -> tuple[float, float]:
        lat = self.lat_deg + math.degrees(y_north_m / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(x_east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        y = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        x = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return x, y


def battery_voltage_v(fraction: float, cells: int = 4) -> float:
    """Linear LiPo model: 3.5 V per cell empty, 4.2 V full."""
    return cells * (3.5 + 0.7 * min(max(fraction, 0.0), 1.0))


@dataclass
class LinkStats:
    received: int = 0
    bad_frames: int = 0  # CRC errors, truncated or unparseable bytes
    foreign: int = 0  # valid frames addressed to another system
    other_component: int = 0  # addressed to another component of this system (a camera, a gimbal): not ours
    mavlink1: int = 0  # MAVLink1 frames accepted (unsigned links only), answered in MAVLink2
    unknown_commands: int = 0
    rejected_commands: int = 0
    ignored_targets: int = 0  # position targets outside GUIDED: ignored, as ArduCopter does
    geofence_refusals: int = 0  # position targets outside the flight area (also in rejected_commands)
    rejected_unsigned: int = 0  # signing on: frames without a signature
    rejected_bad_signature: int = 0
    rejected_replay: int = 0  # signed with the key, but a timestamp already seen (or too old)
    rejected_foreign: int = 0  # signed with the key under another vehicle's link (moved from its key)

    def take_rejections(self, r: Rejections) -> None:
        self.rejected_unsigned, self.rejected_bad_signature = r.unsigned, r.bad_signature
        self.rejected_replay, self.rejected_foreign = r.replay, r.foreign


@dataclass
class VehicleLink:
    """Per-vehicle MAVLink encoder/parser state and message schedule."""

    sysid: int
    mav: Any
    parser: Any
    intervals_s: dict[str, float]
    last_sent_s: dict[str, float] = field(default_factory=dict)
    stats: LinkStats = field(default_factory=LinkStats)
    verifier: Verifier | None = None
    """Signing on: checks what the vehicle receives (None = unsigned input accepted)."""
    speaker: Speaker | None = None
    """Signing on: the one signing link whose frames this vehicle's key may carry."""


class MavlinkFleet:
    """MAVLink encoding/decoding for every vehicle of a `Fleet` (system ids 1..U, component 1).
    `gps_noise_m`: the std of the noise the world puts on reported positions (GPS_RAW_INT's accuracy);
    `epoch_unix_us`: UNIX time of simulated t = 0 (None: now)."""

    def __init__(
        self,
        fleet: Fleet,
        home: Home = Home(),
        intervals_s: dict[str, float] | None = None,
        gps_noise_m: float = 0.0,
        epoch_unix_us: int | None = None,
    ):
        self.m = dialect.load()
        self.fleet, self.home = fleet, home
        self.gps_noise_m = gps_noise_m
        self.epoch_unix_us = int(time.time() * 1e6) if epoch_unix_us is None else int(epoch_unix_us)
        self.links = []
        for u in range(len(fleet.vehicles)):
            mav = self.m.MAVLink(None, srcSystem=u + 1, srcComponent=COMPONENT)
            parser = new_parser(self.m)
            self.links.append(VehicleLink(u + 1, mav, parser, dict(DEFAULT_INTERVALS_S | (intervals_s or {}))))
        sc = fleet.model.scenario
        self.missions = [ms.MissionStore() for _ in fleet.vehicles]
        self._from_companion = False  # the frame being handled comes from the vehicle's companion
        self._pending_requests: set[tuple[int, str]] = set()
        self._handlers = handlers_by_id(self.m)  # MAV_CMD -> its handler (sil/commands.py)
        self.default_intervals_s = DEFAULT_INTERVALS_S
        # time_boot_ms stamp of the latest position target per vehicle, accepted or not (lockstep)
        self.last_target_ms = [-1] * len(fleet.vehicles)
        # simulated time each vehicle last heard its companion computer (None = never): the companion failsafe
        self.companion_s: list[float | None] = [None] * len(fleet.vehicles)
        self._last_text: list[tuple[str, float]] = [("", -math.inf)] * len(fleet.vehicles)
        self._told_data_stream = [False] * len(fleet.vehicles)
        m = self.m
        self._sensors = (
            m.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | m.MAV_SYS_STATUS_SENSOR_3D_MAG
            | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | m.MAV_SYS_STATUS_SENSOR_GPS
            | m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | m.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | m.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | m.MAV_SYS_STATUS_GEOFENCE
            | m.MAV_SYS_STATUS_AHRS
            | m.MAV_SYS_STATUS_SENSOR_BATTERY
            | m.MAV_SYS_STATUS_PREARM_CHECK
        )
        self._hover_w = float(propulsion_power_w(0.0, sc.rotor))

    @property
    def params(self) -> dict[str, float]:
        """Vehicle 1's parameters (every vehicle starts with the same values; each keeps its own)."""
        return self.param_values(0)

    def param_values(self, u: int) -> dict[str, float]:
        """Vehicle u's parameters as PARAM_VALUE reports them (ArduPilot's units: cm, cm/s, %)."""
        t, sc = self.fleet.vehicles[u].tuning, self.fleet.model.scenario
        return {
            "WPNAV_SPEED": (t.wpnav_speed_mps or sc.uav.speed_mps) * 100.0,
            "RTL_ALT": t.rtl_alt_m * 100.0,
            "FENCE_RADIUS": t.fence_radius_m,
            "BATT_LOW_PCT": t.failsafe_fraction * 100.0,
            "BATT_CAPACITY_J": sc.uav.capacity_j,
            "LBD_RADIUS": sc.laser.charging_radius_m,
            "FENCE_ALT_MAX": t.alt_max_m,
            "FS_COMP_TIMEOUT": t.companion_timeout_s,
            "FENCE_ENABLE": 1.0 if t.fence_enable else 0.0,
            "MAV_SYSID": float(u + 1),
        }

    def set_param(self, u: int, name: str, value: float) -> str:
        """Write one of vehicle u's parameters; '' = done, else why it was refused (the value stays)."""
        v, sc = self.fleet.vehicles[u], self.fleet.model.scenario
        t = v.tuning
        if name in READ_ONLY_PARAMS:
            return f"{name} is read-only: {READ_ONLY_PARAMS[name]}"
        if not math.isfinite(value):
            return f"{name}: {value} is not a number"
        if name == "WPNAV_SPEED":
            if not 0 < value <= MAX_SPEED_MPS * 100:
                return f"WPNAV_SPEED {value:.6g} cm/s outside (0, {MAX_SPEED_MPS * 100:.0f}]"
            t.wpnav_speed_mps = value / 100.0
            step = v.mission.get(v.mission_seq)
            if v.mode == Mode.AUTO and step is not None and step.command != ms.NAV_RETURN_TO_LAUNCH:
                v.cruise_mps = t.wpnav_speed_mps  # the leg being flown speeds up too, as in ArduCopter
        elif name == "RTL_ALT":
            if not 100 <= value <= t.alt_max_m * 100:
                return f"RTL_ALT {value:.6g} cm outside [100, FENCE_ALT_MAX]"
            t.rtl_alt_m = value / 100.0
        elif name == "FENCE_RADIUS":
            if not 1 <= value <= sc.area.radius_m:
                return f"FENCE_RADIUS {value:.6g} m outside [1, {sc.area.radius_m:.6g}] (the area)"
            t.fence_radius_m = value
        elif name == "BATT_LOW_PCT":
            if not 0 <= value < 100:
                return f"BATT_LOW_PCT {value:.6g} outside [0, 100)"
            t.failsafe_fraction = value / 100.0
        elif name == "FENCE_ALT_MAX":
            if not self.fleet.mission_alt_m <= value <= MAX_FENCE_ALT_M:
                return f"FENCE_ALT_MAX {value:.6g} m outside [H = {self.fleet.mission_alt_m:.6g}, {MAX_FENCE_ALT_M:.0f}]"
            t.alt_max_m = value
        elif name == "FS_COMP_TIMEOUT":
            if not 0 <= value <= 3600:
                return f"FS_COMP_TIMEOUT {value:.6g} s outside [0, 3600]"
            t.companion_timeout_s = value
        elif name == "FENCE_ENABLE":
            if value not in (0.0, 1.0):
                return f"FENCE_ENABLE {value:.6g}: 0 or 1"
            t.fence_enable = value == 1.0
        else:
            return f"unknown parameter {name}"
        return ""

    def enable_signing(self, key: bytes) -> None:
        """Sign every frame the vehicles send and accept only frames signed with `key`. Each
        vehicle signs as link id = its system id, so its stream is its own on a shared network;
        what comes in on a vehicle's key must be signed under that link too (its runtime signs so),
        and one replay window spans all vehicles' keys."""
        window = ReplayWindow()
        for link in self.links:
            sign_outgoing(link.mav, key, link_id=link.sysid)
            link.verifier = Verifier(key, window)
            link.speaker = Speaker(link_id=link.sysid)

    @property
    def signing(self) -> bool:
        return any(link.verifier is not None for link in self.links)

    def rejections(self) -> Rejections:
        """Frames refused by the signature check, summed over the vehicles."""
        total = Rejections()
        for link in self.links:
            if link.verifier is not None:
                total.add(link.verifier.rejected)
        return total

    # --- helpers --------------------------------------------------------------------------------
    def _pack(self, u: int, msg) -> bytes:
        mav = self.links[u].mav
        keep_time(mav)
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256  # pymavlink counts only in send(): each frame of a vehicle gets the next number
        return frame

    def _ack(self, u: int, command: int, result: int, target_system: int = 0, target_component: int = 0) -> bytes:
        return self._pack(u, self.m.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component))

    def statustext(self, u: int, text: str, severity: int | None = None) -> bytes:
        sev = self.m.MAV_SEVERITY_WARNING if severity is None else severity
        return self._pack(u, self.m.MAVLink_statustext_message(sev, text.encode()[:50], 0, 0))

    # --- telemetry ------------------------------------------------------------------------------
    def telemetry(
        self,
        u: int,
        now_s: float,
        pos_xy: np.ndarray,
        energy_j: float,
        received_w: float,
        lbd: int,
        lbd_distance_m: float,
        force: tuple[str, ...] = (),
    ) -> list[bytes]:
        """Frames due for vehicle u at simulated time now_s (plus any in `force`). `pos_xy` is the
        reported (noisy) position: GLOBAL_POSITION_INT, LOCAL_POSITION_NED and GPS_RAW_INT agree."""
        link = self.links[u]
        sc = self.fleet.model.scenario
        out = []
        frac = energy_j / sc.uav.capacity_j
        for name in list(link.intervals_s) + [n for n in force if n not in link.intervals_s]:
            interval = link.intervals_s.get(name, 0.0)
            last = link.last_sent_s.get(name)
            due = interval > 0 and (last is None or now_s - last >= interval - 1e-9)
            if not (due or name in force):
                continue
            # a due frame keeps the stream's phase: at 4 Hz on 0.1 s sub-steps 0.3 s + 0.2 s + ..., 4 a
            # second, not one every 0.3 s (3.3 Hz); after a gap, or when sent on request, it counts from now
            keep_phase = due and last is not None and now_s - last < 2 * interval
            link.last_sent_s[name] = last + interval if keep_phase else now_s
            out.append(self._pack(u, self._message(u, name, now_s, pos_xy, frac, received_w, lbd, lbd_distance_m)))
        return out

    def sensor_bits(self, u: int, pos_xy: np.ndarray) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) as ArduCopter fills them: every sensor healthy but the
        battery below the failsafe level, the geofence when breached, the pre-arm check while arming would
        be refused for the battery; nothing healthy once the vehicle is down."""
        m, v = self.m, self.fleet.vehicles[u]
        present = self._sensors
        enabled = present if v.armed else present & ~m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if v.dead:
            return present, enabled, 0
        health = present
        if self.fleet.low_battery(u):
            health &= ~(m.MAV_SYS_STATUS_SENSOR_BATTERY | m.MAV_SYS_STATUS_PREARM_CHECK)
        if not self.fleet.inside(pos_xy, u) or v.alt_m > self.fleet.alt_max(u):
            health &= ~m.MAV_SYS_STATUS_GEOFENCE
        return present, enabled, health

    def _message(self, u, name, now_s, pos_xy, frac, received_w, lbd, lbd_distance_m):
        m, sc, v = self.m, self.fleet.model.scenario, self.fleet.vehicles[u]
        ms = int(now_s * 1000) & 0xFFFFFFFF
        x_east, y_north = float(pos_xy[0]), float(pos_xy[1])
        ve, vn = v.vel_en_mps
        if name == "HEARTBEAT":
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
            # CRITICAL while a failsafe put the vehicle where it is (ArduPilot's any_failsafe_triggered)
            state = (
                m.MAV_STATE_POWEROFF
                if v.dead
                else (m.MAV_STATE_CRITICAL if v.in_failsafe else (m.MAV_STATE_ACTIVE if v.armed else m.MAV_STATE_STANDBY))
            )
            return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, base, int(v.mode), state, 3)
        if name == "SYS_STATUS":
            volt_mv = int(battery_voltage_v(frac) * 1000)
            present, enabled, health = self.sensor_bits(u, pos_xy)
            return m.MAVLink_sys_status_message(
                present, enabled, health, 0, volt_mv, -1, int(round(frac * 100)), 0, 0, 0, 0, 0, 0
            )
        if name == "BATTERY_STATUS":
            volt_mv = int(battery_voltage_v(frac) * 1000)
            charge = (
                m.MAV_BATTERY_CHARGE_STATE_CHARGING
                if received_w > 0
                else m.MAV_BATTERY_CHARGE_STATE_CRITICAL
                if frac < v.tuning.failsafe_fraction
                else m.MAV_BATTERY_CHARGE_STATE_OK
            )
            used_hj = int((1.0 - frac) * sc.uav.capacity_j / 100.0)  # hJ, as the message defines
            return m.MAVLink_battery_status_message(
                0,
                m.MAV_BATTERY_FUNCTION_ALL,
                m.MAV_BATTERY_TYPE_LIPO,
                32767,
                [volt_mv] + [65535] * 9,
                -1,
                -1,
                used_hj,
                int(round(frac * 100)),
                0,
                charge,
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon = self.home.to_geodetic(x_east, y_north)
            return m.MAVLink_global_position_int_message(
                ms,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(round((self.home.alt_m + v.alt_m) * 1000)),
                int(round(v.alt_m * 1000)),
                int(round(vn * 100)),
                int(round(ve * 100)),
                int(round(-v.climb_mps * 100)),
                int(round(v.heading_deg * 100)) % 36000,
            )
        if name == "LOCAL_POSITION_NED":
            return m.MAVLink_local_position_ned_message(ms, y_north, x_east, -v.alt_m, vn, ve, -v.climb_mps)
        if name == "GPS_RAW_INT":
            lat, lon = self.home.to_geodetic(x_east, y_north)
            h_acc_m = max(self.gps_noise_m * math.sqrt(2.0), MIN_ACCURACY_M)  # radial 1-sigma of the fix noise
            alt_mm = int(round((self.home.alt_m + v.alt_m) * 1000))
            cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if v.speed_mps > 0.1 else UINT16_UNKNOWN
            return m.MAVLink_gps_raw_int_message(
                int(now_s * 1e6),
                m.GPS_FIX_TYPE_3D_FIX,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                alt_mm,
                int(GPS_HDOP * 100),
                int(GPS_VDOP * 100),
                int(round(v.speed_mps * 100)),
                cog,
                GPS_SATELLITES,
                alt_mm,
                int(round(h_acc_m * 1000)),
                int(MIN_ACCURACY_M * 1000),
                int(MIN_ACCURACY_M * 1000),
                0,
                0,
            )
        if name == "ATTITUDE":  # level flight (the motion model has no tilt); yaw = the heading
            yaw = math.radians((v.heading_deg + 180.0) % 360.0 - 180.0)
            return m.MAVLink_attitude_message(ms, 0.0, 0.0, yaw, 0.0, 0.0, math.radians(v.yaw_rate_dps))
        if name == "VFR_HUD":  # air speed (= ground speed in still air); throttle 50 % in a hover, eq. (4) scaled
            flying = v.armed and v.alt_m > 0.0
            throttle = (
                int(min(100.0, 50.0 * float(propulsion_power_w(v.airspeed_mps, sc.rotor)) / self._hover_w)) if flying else 0
            )
            return m.MAVLink_vfr_hud_message(
                v.airspeed_mps, v.speed_mps, int(round(v.heading_deg)) % 360, throttle, self.home.alt_m + v.alt_m, v.climb_mps
            )
        if name == "SYSTEM_TIME":
            return m.MAVLink_system_time_message(self.epoch_unix_us + int(now_s * 1e6), ms)
        if name == "POSITION_TARGET_LOCAL_NED":
            t = v.target_xy if v.target_xy is not None else pos_xy
            return m.MAVLink_position_target_local_ned_message(
                ms,
                m.MAV_FRAME_LOCAL_NED,
                _TARGET_POSITION_ONLY,
                float(t[1]),
                float(t[0]),
                -float(v.target_alt_m if v.target_alt_m is not None else v.alt_m),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if name == "EXTENDED_SYS_STATE":
            return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, int(v.landed))
        if name == "HOME_POSITION":
            return m.MAVLink_home_position_message(
                int(round(self.home.lat_deg * 1e7)),
                int(round(self.home.lon_deg * 1e7)),
                int(round(self.home.alt_m * 1000)),
                0,
                0,
                0,
                [1, 0, 0, 0],
                0,
                0,
                0,
                0,
            )
        if name == "LBDSIL_CHARGING_STATUS":
            inside = bool(np.min(np.hypot(*(self.fleet.model.site_pos_m[:, :2] - pos_xy).T)) <= sc.laser.charging_radius_m)
            return m.MAVLink_lbdsil_charging_status_message(ms, int(lbd), float(received_w), float(lbd_distance_m), int(inside))
        if name == "MISSION_CURRENT":
            state = (
                m.MISSION_STATE_NO_MISSION
                if not v.mission
                else m.MISSION_STATE_COMPLETE
                if v.mission_done
                else m.MISSION_STATE_ACTIVE
                if v.mode == Mode.AUTO
                else m.MISSION_STATE_NOT_STARTED
            )
            return m.MAVLink_mission_current_message(v.mission_seq, v.mission_total, state, 1 if v.mode == Mode.AUTO else 2)
        if name == "AUTOPILOT_VERSION":
            caps = (
                m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            # identities a ground station shows and tells vehicles apart by (ArduPilot fills them from its
            # git hash and the board's MCU id): the emulator's own hash, a uid per vehicle
            ident = hashlib.sha256(f"lbdsil emulated autopilot {v.index + 1}".encode()).digest()
            return m.MAVLink_autopilot_version_message(
                caps,
                (4 << 24) | (5 << 16),
                0,
                0,
                0,
                list(EMULATOR_HASH),
                [0] * 8,
                [0] * 8,
                0,
                0,
                int.from_bytes(ident[:8], "little"),
                list(ident[8:26]),
            )
        raise ValueError(f"no telemetry message {name!r}")

    def beacon(self, u: int, now_s: float, sensor_id: int, pos_xy: np.ndarray, age_s: float, status: int, source: int) -> bytes:
        ms = int(now_s * 1000) & 0xFFFFFFFF
        return self._pack(
            u,
            self.m.MAVLink_lbdsil_sensor_beacon_message(
                ms, sensor_id, float(pos_xy[1]), float(pos_xy[0]), float(age_s), status, source
            ),
        )

    # --- input --------------------------------------------------------------------------------------
    def handle(
        self, u: int, data: bytes, now_s: float, pos_xy: np.ndarray, verified: bool = False, intake: Intake | None = None
    ) -> list[bytes]:
        """Parse bytes sent to vehicle u and act on them; returns the reply frames. `verified`: the
        signatures were checked by whoever handed the bytes on (the GCS bridge with its own key).
        `intake`, if given, receives the raw bytes of the frames that parsed and passed the signature
        check, and the refused pieces with their cause (what the world process records where).

        Each call is one transport sample holding whole frames: the parser starts clean, so a
        corrupt or truncated sample cannot swallow the frames of the next one.
        """
        link = self.links[u]
        msgs, bad = parse_sample(
            link.parser, self.m, data, None if verified else link.verifier, intake, known_only=True, speaker=link.speaker
        )
        link.stats.bad_frames += bad
        if link.verifier is not None:
            link.stats.take_rejections(link.verifier.rejected)
        replies = []
        for msg in msgs:
            link.stats.received += 1
            target = getattr(msg, "target_system", None)
            if target not in (None, 0, link.sysid):
                link.stats.foreign += 1
                continue
            replies += self._dispatch(u, msg, now_s, pos_xy)
        return replies

    def _dispatch(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        m, t = self.m, msg.get_type()
        self._from_companion = msg.get_srcComponent() == m.MAV_COMP_ID_ONBOARD_COMPUTER and msg.get_srcSystem() in (
            u + 1,
            COMPANION_SYSID_BASE + u + 1,
        )  # this vehicle's companion
        if self._from_companion:
            self.companion_s[u] = now_s
            self.fleet.companion_heard(u)
        stats = self.links[u].stats
        if msg.get_msgbuf()[:1] == b"\xfe":
            # ArduPilot on a MAVLink2 link takes MAVLink1 too (never signed: refused when signing is on) and
            # answers in MAVLink2; the GCS bridge answers a MAVLink1-only ground station in MAVLink1
            stats.mavlink1 += 1
        if getattr(msg, "target_component", 0) not in (0, COMPONENT):
            stats.other_component += 1  # for a camera or gimbal of this system: the autopilot stays quiet
            return []
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(u, msg, now_s, pos_xy)
        if t.startswith("SET_POSITION_TARGET_"):
            self.last_target_ms[u] = msg.time_boot_ms
            return self._position_target(u, msg, now_s, pos_xy)
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._mission_item(u, msg, now_s, pos_xy)
        if t in _MISSION_MESSAGES:
            return self._mission(u, msg, now_s, pos_xy)
        if t == "SET_MODE":  # the legacy message MAVProxy and QGroundControl send; ACKed like ArduPilot does
            if not msg.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return [self._ack(u, m.MAVLINK_MSG_ID_SET_MODE, m.MAV_RESULT_UNSUPPORTED, msg.get_srcSystem())]
            res = self.fleet.set_mode(u, int(msg.custom_mode), pos_xy)
            ack = self._ack(
                u,
                m.MAVLINK_MSG_ID_SET_MODE,
                m.MAV_RESULT_ACCEPTED if res.ok else m.MAV_RESULT_FAILED,
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
            return [ack] if res.ok else [ack, self.statustext(u, res.reason)]
        if t == "TIMESYNC":  # a request (tc1 = 0) is answered with the vehicle's boot time in ns, as ArduPilot does
            if msg.tc1 != 0:
                return []
            return [self._pack(u, m.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))]
        if t in _NO_CONTROL:  # setpoint streams the emulation cannot fly: told once a second
            return self._reject(u, _NO_CONTROL[t], now_s)
        if t == "REQUEST_DATA_STREAM":
            # the world's rates are per message and shared by every link (the runtimes' too): said once
            if self._told_data_stream[u]:
                return []
            self._told_data_stream[u] = True
            return [self.statustext(u, "REQUEST_DATA_STREAM ignored: SET_MESSAGE_INTERVAL", m.MAV_SEVERITY_INFO)]
        if t == "FILE_TRANSFER_PROTOCOL":
            return self._ftp(u, msg)
        if t == "PARAM_REQUEST_LIST":
            return [self._param(u, name) for name in PARAM_NAMES]
        if t == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            name = PARAM_NAMES[msg.param_index] if 0 <= msg.param_index < len(PARAM_NAMES) else name
            if name not in PARAM_NAMES:  # ArduPilot stays silent; a STATUSTEXT says why nothing comes
                return self._reject(u, f"unknown parameter {name[:30]}", now_s)
            return [self._param(u, name)]
        if t == "PARAM_SET":
            name = _param_name(msg.param_id)
            why = self.set_param(u, name, float(msg.param_value))
            if name not in PARAM_NAMES:
                return self._reject(u, why[:50], now_s)
            # the value in force, changed or not (ArduPilot's answer; a refusal also says why)
            out = [self._param(u, name)]
            return out + [self.statustext(u, why[:50])] if why else out
        return []

    def _ftp(self, u: int, msg) -> list[bytes]:
        """MAVLink FTP is not emulated (there are no files): a session reset or end is ACKed, a read or write
        without a session is NAKed InvalidSession, anything else (opening @PARAM/param.pck, listing) NAKed
        FileNotFound, so that MAVProxy's parameter fetch falls back to PARAM_REQUEST_LIST at once."""
        req = bytes(msg.payload)
        seq, session, opcode = int.from_bytes(req[0:2], "little"), req[2], req[3]
        if opcode in (_FTP_ACK, _FTP_NAK):
            return []
        if opcode in (1, 2):  # TerminateSession, ResetSessions
            reply, data = _FTP_ACK, b""
        else:  # ReadFile, WriteFile, BurstReadFile: no session is open
            reply, data = _FTP_NAK, bytes([4 if opcode in (5, 7, 15) else 10])
        payload = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, reply, len(data), opcode, 0, 0, 0) + data
        return [
            self._pack(
                u,
                self.m.MAVLink_file_transfer_protocol_message(
                    msg.target_network, msg.get_srcSystem(), msg.get_srcComponent(), list(payload.ljust(251, b"\0"))
                ),
            )
        ]

    def _reject(self, u: int, reason: str, now_s: float | None = None, kind: Refusal = Refusal.OTHER) -> list[bytes]:
        """A refused guided target: counted, and told by STATUSTEXT (once per TEXT_REPEAT_S for a repeat)."""
        self.links[u].stats.rejected_commands += 1
        self.links[u].stats.geofence_refusals += kind is Refusal.GEOFENCE
        if now_s is not None:
            text, when = self._last_text[u]
            if text == reason and now_s - when < TEXT_REPEAT_S:
                return []
            self._last_text[u] = (reason, now_s)
        return [self.statustext(u, reason)]

    def _param(self, u: int, name: str) -> bytes:
        kind = getattr(self.m, f"MAV_PARAM_TYPE_{INT_PARAMS.get(name, 'REAL32')}")
        return self._pack(
            u,
            self.m.MAVLink_param_value_message(
                name.encode(), float(self.param_values(u)[name]), kind, len(PARAM_NAMES), PARAM_NAMES.index(name)
            ),
        )

    # --- guided targets -------------------------------------------------------------------------
    def _height(self, frame: int, alt: float, v) -> tuple[float | None, str]:
        """A global frame's altitude as height above home (None = keep the altitude), or a refusal.
        The terrain is flat at the home's altitude: terrain-relative = home-relative. 0 means "no
        altitude given" (ArduPilot's Location::sanitize); NaN likewise."""
        m = self.m
        if not math.isfinite(alt) or alt == 0.0:
            return None, ""
        if frame in (m.MAV_FRAME_GLOBAL, m.MAV_FRAME_GLOBAL_INT):
            height = alt - self.home.alt_m
            if height <= 0.0:
                return None, f"target {alt:.6g} m AMSL: at or below the ground"
            return height, ""
        if frame in (
            m.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            m.MAV_FRAME_GLOBAL_TERRAIN_ALT,
            m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
        ):
            if alt < 0.0:
                return None, f"target altitude {alt:.6g} m below home"
            return alt, ""
        return None, f"frame {frame} is not a global frame"

    def _global_frames(self) -> tuple[int, ...]:
        m = self.m
        return (
            m.MAV_FRAME_GLOBAL,
            m.MAV_FRAME_GLOBAL_INT,
            m.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            m.MAV_FRAME_GLOBAL_TERRAIN_ALT,
            m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
        )

    def _global_goto(
        self, u: int, frame: int, lat_deg: float, lon_deg: float, alt: float, pos_xy: np.ndarray, yaw_deg: float | None = None
    ) -> Result:
        """Fly to a geodetic point (lat = lon = 0: stay where it is, as ArduPilot's Location::sanitize)."""
        if frame not in self._global_frames():
            return Result(False, f"target frame {frame}: not a GLOBAL* frame")
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)) or abs(lat_deg) > 90 or abs(lon_deg) > 180:
            return Result(False, "target is not a latitude/longitude")
        v = self.fleet.vehicles[u]
        height, why = self._height(frame, alt, v)
        if why:
            return Result(False, why)
        xy = (
            np.array(pos_xy, dtype=np.float64)
            if lat_deg == 0.0 and lon_deg == 0.0
            else np.array(self.home.to_local(lat_deg, lon_deg))
        )
        return self.fleet.goto(u, xy, height, yaw_deg, self._cruise(u))

    def _position_target(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        """SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as ArduCopter takes them: outside GUIDED they are
        ignored; a position (with or without a velocity) is flown to, a velocity alone is flown for
        VELOCITY_TIMEOUT_S, an acceleration alone is refused; yaw and yaw rate when not masked."""
        m, v = self.m, self.fleet.vehicles[u]
        if v.mode != Mode.GUIDED:
            self.links[u].stats.ignored_targets += 1
            return []
        mask = msg.type_mask
        yaw = math.degrees(msg.yaw) if not mask & _IGNORE_YAW and math.isfinite(msg.yaw) else None
        yaw_rate = math.degrees(msg.yaw_rate) if not mask & _IGNORE_YAW_RATE and math.isfinite(msg.yaw_rate) else None
        frame = msg.coordinate_frame
        use_pos, use_vel = mask & _IGNORE_POS != _IGNORE_POS, mask & _IGNORE_VEL != _IGNORE_VEL
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            local = (
                m.MAV_FRAME_LOCAL_NED,
                m.MAV_FRAME_LOCAL_OFFSET_NED,
                m.MAV_FRAME_BODY_NED,
                m.MAV_FRAME_BODY_OFFSET_NED,
                m.MAV_FRAME_BODY_FRD,
            )
            if frame not in local:
                return self._reject(u, f"position target: frame {frame} not supported", now_s)
            body = frame in (m.MAV_FRAME_BODY_NED, m.MAV_FRAME_BODY_OFFSET_NED, m.MAV_FRAME_BODY_FRD)
            offset = frame != m.MAV_FRAME_LOCAL_NED

            def north_east(x: float, y: float) -> tuple[float, float]:
                if not body:  # BODY_*: forward/right turned by the heading (ArduCopter's rotate_body_frame_to_NE)
                    return x, y
                c, s = math.cos(math.radians(v.heading_deg)), math.sin(math.radians(v.heading_deg))
                return x * c - y * s, x * s + y * c

            if use_pos:
                if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                    return self._reject(u, "position target: x/y are not finite", now_s)
                n, e = north_east(msg.x, msg.y)
                if offset:
                    n, e = n + float(pos_xy[1]), e + float(pos_xy[0])
                alt: float | None = None
                if not mask & _IGNORE_Z and math.isfinite(msg.z) and (offset or msg.z != 0.0):
                    alt = (v.alt_m if offset else 0.0) - msg.z
                    if alt <= 0.0:
                        return self._reject(u, f"position target: z {msg.z:.4g} m is at or below the ground", now_s)
                res = self.fleet.goto(u, np.array([e, n]), alt, yaw, self._cruise(u))
            elif use_vel:
                vn, ve = north_east(msg.vx, msg.vy)
                res = self.fleet.velocity(u, (ve, vn, -msg.vz), yaw, yaw_rate)
            elif mask & _IGNORE_ACC != _IGNORE_ACC:
                return self._reject(u, "acceleration targets are not emulated", now_s)
            else:
                res = self.fleet.set_yaw(u, yaw, yaw_rate) if yaw is not None or yaw_rate is not None else Result(True)
        else:  # SET_POSITION_TARGET_GLOBAL_INT
            if use_pos:
                res = self._global_goto(
                    u, frame, msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt if not mask & _IGNORE_Z else math.nan, pos_xy, yaw
                )
            elif use_vel:
                res = self.fleet.velocity(u, (msg.vy, msg.vx, -msg.vz), yaw, yaw_rate)
            elif mask & _IGNORE_ACC != _IGNORE_ACC:
                return self._reject(u, "acceleration targets are not emulated", now_s)
            else:
                res = self.fleet.set_yaw(u, yaw, yaw_rate) if yaw is not None or yaw_rate is not None else Result(True)
        return [] if res.ok else self._reject(u, res.reason, now_s, res.kind)

    def _mission_item(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        """ArduPilot's guided waypoint (MAVProxy `guided`, Mission Planner "fly to here"): a MISSION_ITEM(_INT)
        with current = 2 flies there in GUIDED, current = 3 changes the altitude only; answered with MISSION_ACK."""
        m = self.m
        mission_type = getattr(msg, "mission_type", m.MAV_MISSION_TYPE_MISSION)

        def ack(result: int) -> bytes:
            return self._pack(u, m.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

        if msg.current not in (2, 3) or mission_type != m.MAV_MISSION_TYPE_MISSION:  # an upload's item
            item = _item_from(msg)
            partner = (msg.get_srcSystem(), msg.get_srcComponent())
            return self._mission_out(u, self.missions[u].item(item, partner, now_s, self._check_height)) + self._apply_lists(
                u, pos_xy
            )
        v = self.fleet.vehicles[u]
        scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
        if msg.current == 3:  # change the altitude of the current target
            height, why = self._height(msg.frame, msg.z, v)
            if height is None and not why:
                why = "change altitude: no altitude given"
            res = (
                Result(False, why)
                if why
                else self.fleet.goto(
                    u,
                    v.target_xy if v.target_xy is not None else np.array(pos_xy, dtype=np.float64),
                    height,
                    speed_mps=self._cruise(u),
                )
            )
        elif msg.command != m.MAV_CMD_NAV_WAYPOINT:
            res = Result(False, f"guided waypoint: command {msg.command} is not NAV_WAYPOINT")
        elif v.mode != Mode.GUIDED:
            res = Result(False, f"guided waypoint needs GUIDED (mode is {v.mode.name})")
        else:
            res = self._global_goto(u, msg.frame, msg.x / scale, msg.y / scale, msg.z, pos_xy)
        if res.ok:
            return [ack(m.MAV_MISSION_ACCEPTED)]
        self.links[u].stats.rejected_commands += 1
        self.links[u].stats.geofence_refusals += res.kind is Refusal.GEOFENCE
        return [ack(m.MAV_MISSION_ERROR), self.statustext(u, res.reason)]

    # --- mission, fence and rally lists (sil.mission) -----------------------------------------
    def _mission(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        t, store = msg.get_type(), self.missions[u]
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = getattr(msg, "mission_type", ms.MissionType.MISSION)
        if t == "MISSION_COUNT":
            out = store.count(kind, msg.count, partner, now_s)
        elif t == "MISSION_WRITE_PARTIAL_LIST":
            out = store.write_partial(kind, msg.start_index, msg.end_index, partner, now_s)
        elif t == "MISSION_REQUEST_LIST":
            out = store.request_list(kind, partner)
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            out = store.request(kind, msg.seq, partner, as_int=t == "MISSION_REQUEST_INT")
        elif t == "MISSION_REQUEST_PARTIAL_LIST":
            out = store.request_partial(kind, msg.start_index, msg.end_index, partner)
        elif t == "MISSION_CLEAR_ALL":
            out = store.clear(kind, partner)
        elif t == "MISSION_ACK":
            out = store.ack(kind, msg.type, partner)
        else:  # MISSION_SET_CURRENT: answered with MISSION_CURRENT, as ArduPilot does
            res = self.fleet.set_mission_current(u, msg.seq, pos_xy)
            if not res.ok:
                return self._reject(u, res.reason)
            self.fleet.vehicles[u].notices[:] = [n for n in self.fleet.vehicles[u].notices if n[0] != "current"]
            return [self._pack(u, self._message(u, "MISSION_CURRENT", now_s, pos_xy, 0.0, 0.0, -1, math.nan))]
        return self._mission_out(u, out) + self._apply_lists(u, pos_xy)

    def _mission_out(self, u: int, outs: list[ms.Out]) -> list[bytes]:
        m, frames = self.m, []
        for o in outs:
            if isinstance(o, ms.Request):
                frames.append(self._pack(u, m.MAVLink_mission_request_int_message(*o.to, o.seq, o.mission_type)))
            elif isinstance(o, ms.Count):
                frames.append(self._pack(u, m.MAVLink_mission_count_message(*o.to, o.count, o.mission_type)))
            elif isinstance(o, ms.Ack):
                frames.append(self._pack(u, m.MAVLink_mission_ack_message(*o.to, int(o.result), o.mission_type)))
                if o.reason:
                    self.links[u].stats.rejected_commands += 1
                    frames.append(self.statustext(u, o.reason[:50]))
            else:
                it = o.item
                if o.as_int:
                    frames.append(
                        self._pack(
                            u,
                            m.MAVLink_mission_item_int_message(
                                *o.to,
                                it.seq,
                                it.frame,
                                it.command,
                                it.current,
                                it.autocontinue,
                                it.param1,
                                it.param2,
                                it.param3,
                                it.param4,
                                it.x,
                                it.y,
                                it.z,
                                it.mission_type,
                            ),
                        )
                    )
                else:
                    scale = 1e7 if it.frame in ms.GLOBAL_FRAMES else 1e4
                    frames.append(
                        self._pack(
                            u,
                            m.MAVLink_mission_item_message(
                                *o.to,
                                it.seq,
                                it.frame,
                                it.command,
                                it.current,
                                it.autocontinue,
                                it.param1,
                                it.param2,
                                it.param3,
                                it.param4,
                                it.x / scale,
                                it.y / scale,
                                it.z,
                                it.mission_type,
                            ),
                        )
                    )
        return frames

    def _check_height(self, item: ms.Item) -> tuple[ms.Result, str]:
        """A mission location's altitude against home's (at or below the ground is refused)."""
        if (
            item.mission_type != ms.MissionType.MISSION
            or item.seq == 0
            or item.command in ms.LOCATION_FREE
            or item.command == ms.NAV_LAND
        ):
            return ms.Result.ACCEPTED, ""
        _height, why = self._height(item.frame, item.z, self.fleet.vehicles[0])
        return (ms.Result.INVALID_PARAM7, f"item {item.seq}: {why}") if why else (ms.Result.ACCEPTED, "")

    def _apply_lists(self, u: int, pos_xy: np.ndarray) -> list[bytes]:
        """A list that changed takes effect: the mission AUTO flies, the fence, the rally points."""
        store, v = self.missions[u], self.fleet.vehicles[u]
        for kind in sorted(store.changed):
            items = store.lists[kind]
            if kind == ms.MissionType.MISSION:
                self.fleet.set_mission(u, [self._step(it) for it in items[1:]], len(items), pos_xy)
            elif kind == ms.MissionType.FENCE:
                v.tuning.zones = ms.Zones.from_items(items, self.home.to_local)
            else:
                v.tuning.rally_xy = tuple(self.home.to_local(it.lat_deg, it.lon_deg) for it in items)
        store.changed.clear()
        return []

    def _step(self, it: ms.Item) -> ms.Step:
        if it.command in ms.LOCATION_FREE:
            return ms.Step(it.seq, it.command, speed_mps=it.param2 if it.command == ms.DO_CHANGE_SPEED else None)
        xy = None if it.x == 0 and it.y == 0 else self.home.to_local(it.lat_deg, it.lon_deg)
        height, _ = self._height(it.frame, it.z, self.fleet.vehicles[0])
        hold = it.param1 if it.command == ms.NAV_WAYPOINT and math.isfinite(it.param1) and it.param1 > 0 else 0.0
        return ms.Step(it.seq, it.command, xy, height, hold)

    def tick(self, u: int, now_s: float) -> list[bytes]:
        """Once per sub-step: an upload's re-requests and time-outs, and what AUTO did (MISSION_CURRENT,
        MISSION_ITEM_REACHED, STATUSTEXT)."""
        out = self._mission_out(u, self.missions[u].tick(now_s))
        v = self.fleet.vehicles[u]
        notices, v.notices = v.notices, []
        for kind, value in notices:
            if kind == "reached":
                out.append(self._pack(u, self.m.MAVLink_mission_item_reached_message(int(value))))
            elif kind == "current":
                out.append(self._pack(u, self._message(u, "MISSION_CURRENT", now_s, np.zeros(2), 0.0, 0.0, -1, math.nan)))
            else:
                text = str(value)
                out.append(
                    self.statustext(
                        u, text[:50], self.m.MAV_SEVERITY_WARNING if text.startswith("geofence") else self.m.MAV_SEVERITY_INFO
                    )
                )
        return out

    def _cruise(self, u: int) -> float | None:
        """The speed of a guided target: WPNAV_SPEED for a ground station's, the scenario speed (None) for the
        companion's, whose per-slot targets are the env's moves of v t_d (lockstep parity)."""
        return None if self._from_companion else self.fleet.vehicles[u].tuning.wpnav_speed_mps

    # --- commands -------------------------------------------------------------------------------
    def _command(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        """Every COMMAND_LONG/INT gets a COMMAND_ACK, also one whose fields no check foresaw."""
        try:
            return self._command_checked(u, msg, now_s, pos_xy)
        except (ValueError, OverflowError, TypeError, KeyError, IndexError) as exc:
            self.links[u].stats.rejected_commands += 1
            return [
                self._ack(u, msg.command, self.m.MAV_RESULT_DENIED, msg.get_srcSystem(), msg.get_srcComponent()),
                self.statustext(u, f"command {msg.command}: bad field ({type(exc).__name__})"),
            ]

    def _deny(self, u: int, cmd: int, msg, reason: str, result: int | None = None) -> list[bytes]:
        """A refused command: COMMAND_ACK FAILED (ArduCopter's answer when it will not do what is asked:
        an unknown mode, a takeoff not armed, a disarm in the air; `lbdsil conformance`) and the reason."""
        self.links[u].stats.rejected_commands += 1
        result = self.m.MAV_RESULT_FAILED if result is None else result
        return [self._ack(u, cmd, result, msg.get_srcSystem(), msg.get_srcComponent()), self.statustext(u, reason)]

    def _command_checked(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        """Decode the command and answer it through the dispatch table (sil/commands.py)."""
        m = self.m
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_LONG":
            # ArduPilot takes a COMMAND_LONG's location as GLOBAL_RELATIVE_ALT (try_command_long_as_command_int)
            frame = m.MAV_FRAME_GLOBAL_RELATIVE_ALT
            p += [msg.param5, msg.param6, msg.param7]
        else:
            frame = msg.frame
            geodetic = frame in self._global_frames()
            p += [msg.x / 1e7 if geodetic else float(msg.x), msg.y / 1e7 if geodetic else float(msg.y), msg.z]
        call = Call(u, msg, msg.command, p, frame, pos_xy)
        handler = self._handlers.get(call.cmd)
        if handler is None:
            self.links[u].stats.unknown_commands += 1
            if call.cmd in REFUSED:
                return call.deny(self, REFUSED[call.cmd], m.MAV_RESULT_UNSUPPORTED)
            return call.ack(self, m.MAV_RESULT_UNSUPPORTED)
        res = handler(self, call)
        if not isinstance(res, Result):  # the handler's own answer
            return res
        if not res.ok:
            self.links[u].stats.rejected_commands += 1
            self.links[u].stats.geofence_refusals += res.kind is Refusal.GEOFENCE
            return call.ack(self, m.MAV_RESULT_FAILED) + [self.statustext(u, res.reason)]
        return call.ack(self, m.MAV_RESULT_ACCEPTED)

    def take_requests(self, u: int) -> tuple[str, ...]:
        """Messages requested with REQUEST_MESSAGE since the last call, to send once now."""
        mine = tuple(sorted(n for v, n in self._pending_requests if v == u))
        self._pending_requests = {(v, n) for v, n in self._pending_requests if v != u}
        return mine


def _param_name(param_id) -> str:
    return (param_id if isinstance(param_id, str) else param_id.decode(errors="replace")).rstrip("\x00")


def _item_from(msg) -> ms.Item:
    """A MISSION_ITEM(_INT) as the store keeps it (MISSION_ITEM's float lat/lon in degE7; a non-finite one
    is out of range, so that the check refuses it)."""
    if msg.get_type() == "MISSION_ITEM_INT":
        x, y = int(msg.x), int(msg.y)
    else:
        scale = 1e7 if msg.frame in ms.GLOBAL_FRAMES else 1e4
        x, y = (int(round(c * scale)) if math.isfinite(c) and abs(c * scale) < 2**31 else 2**31 - 1 for c in (msg.x, msg.y))
    return ms.Item(
        msg.seq,
        msg.frame,
        msg.command,
        msg.autocontinue,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        x,
        y,
        msg.z,
        getattr(msg, "mission_type", 0),
        msg.current,
    )


_FTP_ACK, _FTP_NAK = 128, 129
_MISSION_MESSAGES = (
    "MISSION_COUNT",
    "MISSION_WRITE_PARTIAL_LIST",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_REQUEST_PARTIAL_LIST",
    "MISSION_CLEAR_ALL",
    "MISSION_ACK",
    "MISSION_SET_CURRENT",
)


_NO_CONTROL = {
    "SET_ATTITUDE_TARGET": "attitude targets are not emulated",
    "MANUAL_CONTROL": "manual control is not emulated (no RC)",
    "RC_CHANNELS_OVERRIDE": "RC override is not emulated (no RC)",
}
"""Control streams (MAVSDK's offboard attitude, a joystick) the motion model has no input for."""
