"""The telemetry the emulated autopilot streams, as a table of message builders keyed by message name.

`sil.vehicle.MavlinkFleet.telemetry` decides what is due; `message` builds one frame from a vehicle's
state the way ArduCopter fills it (HEARTBEAT flags, SYS_STATUS sensor bits, GPS_RAW_INT accuracies,
the lbdsil dialect's charging status). Builders read the fleet; none changes anything.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from wire.ardupilot import Mode
from world_model.physics import propulsion_power_w

from .autopilot_state import Vehicle
from .fleet_view import FleetView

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
UINT16_UNKNOWN = 65535
EMULATOR_HASH = hashlib.sha256(b"lbdsil emulated ArduCopter").hexdigest()[:8].encode()
"""AUTOPILOT_VERSION.flight_custom_version: 8 ASCII hex digits, as ArduPilot sends its git hash."""


def battery_voltage_v(fraction: float, cells: int = 4) -> float:
    """Linear LiPo model: 3.5 V per cell empty, 4.2 V full."""
    return cells * (3.5 + 0.7 * min(max(fraction, 0.0), 1.0))


def sensor_mask(m) -> int:
    """The SYS_STATUS sensors ArduCopter reports present on a quadrotor with GPS, fence and battery."""
    return (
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


def sensor_bits(mf: FleetView, u: int, pos_xy: np.ndarray) -> tuple[int, int, int]:
    """SYS_STATUS (present, enabled, health) as ArduCopter fills them: every sensor healthy but the
    battery below the failsafe level, the geofence when breached, the pre-arm check while arming would
    be refused for the battery; nothing healthy once the vehicle is down."""
    m, v = mf.m, mf.fleet.vehicles[u]
    present = mf.sensors
    enabled = present if v.armed else present & ~m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    if v.dead:
        return present, enabled, 0
    health = present
    if mf.fleet.low_battery(u):
        health &= ~(m.MAV_SYS_STATUS_SENSOR_BATTERY | m.MAV_SYS_STATUS_PREARM_CHECK)
    if not mf.fleet.inside(pos_xy, u) or v.alt_m > mf.fleet.alt_max(u):
        health &= ~m.MAV_SYS_STATUS_GEOFENCE
    return present, enabled, health


@dataclass(frozen=True)
class Sample:
    """What one telemetry frame of vehicle `u` reports."""

    u: int
    v: Vehicle
    now_s: float
    pos_xy: np.ndarray
    """The reported (noisy) position, x east / y north, m."""
    frac: float
    """Battery energy as a fraction of capacity."""
    received_w: float
    """Laser power the vehicle receives, W."""
    lbd: int
    """Index of the charging station in range (-1: none)."""
    lbd_distance_m: float

    @property
    def time_ms(self) -> int:
        return int(self.now_s * 1000) & 0xFFFFFFFF

    @property
    def east_north_m(self) -> tuple[float, float]:
        return float(self.pos_xy[0]), float(self.pos_xy[1])


Builder = Callable[[FleetView, Sample], Any]


def message(mf: FleetView, u: int, name: str, now_s: float, pos_xy, frac, received_w, lbd, lbd_distance_m):
    """The message `name` of vehicle u, unpacked."""
    builder = MESSAGES.get(name)
    if builder is None:
        raise ValueError(f"no telemetry message {name!r}")
    return builder(mf, Sample(u, mf.fleet.vehicles[u], now_s, pos_xy, frac, received_w, lbd, lbd_distance_m))


def _heartbeat(mf: FleetView, s: Sample):
    m, v = mf.m, s.v
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
    # CRITICAL while a failsafe put the vehicle where it is (ArduPilot's any_failsafe_triggered)
    state = (
        m.MAV_STATE_POWEROFF
        if v.dead
        else (m.MAV_STATE_CRITICAL if v.in_failsafe else (m.MAV_STATE_ACTIVE if v.armed else m.MAV_STATE_STANDBY))
    )
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, base, int(v.mode), state, 3)


def _sys_status(mf: FleetView, s: Sample):
    volt_mv = int(battery_voltage_v(s.frac) * 1000)
    present, enabled, health = sensor_bits(mf, s.u, s.pos_xy)
    return mf.m.MAVLink_sys_status_message(present, enabled, health, 0, volt_mv, -1, int(round(s.frac * 100)), 0, 0, 0, 0, 0, 0)


def _battery_status(mf: FleetView, s: Sample):
    m, frac = mf.m, s.frac
    volt_mv = int(battery_voltage_v(frac) * 1000)
    charge = (
        m.MAV_BATTERY_CHARGE_STATE_CHARGING
        if s.received_w > 0
        else m.MAV_BATTERY_CHARGE_STATE_CRITICAL
        if frac < s.v.tuning.failsafe_fraction
        else m.MAV_BATTERY_CHARGE_STATE_OK
    )
    used_hj = int((1.0 - frac) * mf.fleet.model.scenario.uav.capacity_j / 100.0)  # hJ, as the message defines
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


def _global_position_int(mf: FleetView, s: Sample):
    v = s.v
    ve, vn = v.vel_en_mps
    lat, lon = mf.home.to_geodetic(*s.east_north_m)
    return mf.m.MAVLink_global_position_int_message(
        s.time_ms,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round((mf.home.alt_m + v.alt_m) * 1000)),
        int(round(v.alt_m * 1000)),
        int(round(vn * 100)),
        int(round(ve * 100)),
        int(round(-v.climb_mps * 100)),
        int(round(v.heading_deg * 100)) % 36000,
    )


def _local_position_ned(mf: FleetView, s: Sample):
    v = s.v
    ve, vn = v.vel_en_mps
    x_east, y_north = s.east_north_m
    return mf.m.MAVLink_local_position_ned_message(s.time_ms, y_north, x_east, -v.alt_m, vn, ve, -v.climb_mps)


def _gps_raw_int(mf: FleetView, s: Sample):
    m, v = mf.m, s.v
    ve, vn = v.vel_en_mps
    lat, lon = mf.home.to_geodetic(*s.east_north_m)
    h_acc_m = max(mf.gps_noise_m * math.sqrt(2.0), MIN_ACCURACY_M)  # radial 1-sigma of the fix noise
    alt_mm = int(round((mf.home.alt_m + v.alt_m) * 1000))
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if v.speed_mps > 0.1 else UINT16_UNKNOWN
    return m.MAVLink_gps_raw_int_message(
        int(s.now_s * 1e6),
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


def _attitude(mf: FleetView, s: Sample):
    """Level flight (the motion model has no tilt); yaw = the heading."""
    v = s.v
    yaw = math.radians((v.heading_deg + 180.0) % 360.0 - 180.0)
    return mf.m.MAVLink_attitude_message(s.time_ms, 0.0, 0.0, yaw, 0.0, 0.0, math.radians(v.yaw_rate_dps))


def _vfr_hud(mf: FleetView, s: Sample):
    """Air speed (= ground speed in still air); throttle 50 % in a hover, eq. (4) scaled."""
    v = s.v
    flying = v.armed and v.alt_m > 0.0
    rotor = mf.fleet.model.scenario.rotor
    throttle = int(min(100.0, 50.0 * float(propulsion_power_w(v.airspeed_mps, rotor)) / mf.hover_w)) if flying else 0
    return mf.m.MAVLink_vfr_hud_message(
        v.airspeed_mps, v.speed_mps, int(round(v.heading_deg)) % 360, throttle, mf.home.alt_m + v.alt_m, v.climb_mps
    )


def _system_time(mf: FleetView, s: Sample):
    return mf.m.MAVLink_system_time_message(mf.epoch_unix_us + int(s.now_s * 1e6), s.time_ms)


def _position_target_local_ned(mf: FleetView, s: Sample):
    m, v = mf.m, s.v
    t = v.target_xy if v.target_xy is not None else s.pos_xy
    return m.MAVLink_position_target_local_ned_message(
        s.time_ms,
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


def _extended_sys_state(mf: FleetView, s: Sample):
    return mf.m.MAVLink_extended_sys_state_message(mf.m.MAV_VTOL_STATE_UNDEFINED, int(s.v.landed))


def _home_position(mf: FleetView, s: Sample):
    home = mf.home
    return mf.m.MAVLink_home_position_message(
        int(round(home.lat_deg * 1e7)),
        int(round(home.lon_deg * 1e7)),
        int(round(home.alt_m * 1000)),
        0,
        0,
        0,
        [1, 0, 0, 0],
        0,
        0,
        0,
        0,
    )


def _charging_status(mf: FleetView, s: Sample):
    model = mf.fleet.model
    radius_m = model.scenario.laser.charging_radius_m
    inside = bool(np.min(np.hypot(*(model.site_pos_m[:, :2] - s.pos_xy).T)) <= radius_m)
    return mf.m.MAVLink_lbdsil_charging_status_message(
        s.time_ms, int(s.lbd), float(s.received_w), float(s.lbd_distance_m), int(inside)
    )


def _mission_current(mf: FleetView, s: Sample):
    m, v = mf.m, s.v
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


def _autopilot_version(mf: FleetView, s: Sample):
    m = mf.m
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
    ident = hashlib.sha256(f"lbdsil emulated autopilot {s.v.index + 1}".encode()).digest()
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


MESSAGES: dict[str, Builder] = {
    "HEARTBEAT": _heartbeat,
    "SYS_STATUS": _sys_status,
    "BATTERY_STATUS": _battery_status,
    "GLOBAL_POSITION_INT": _global_position_int,
    "LOCAL_POSITION_NED": _local_position_ned,
    "GPS_RAW_INT": _gps_raw_int,
    "ATTITUDE": _attitude,
    "VFR_HUD": _vfr_hud,
    "SYSTEM_TIME": _system_time,
    "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "HOME_POSITION": _home_position,
    "LBDSIL_CHARGING_STATUS": _charging_status,
    "MISSION_CURRENT": _mission_current,
    "AUTOPILOT_VERSION": _autopilot_version,
}
"""Message name -> its builder: every message the vehicle streams or sends on request."""
