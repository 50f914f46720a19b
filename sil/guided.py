"""Guided targets as ArduCopter takes them: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, and the
geodetic points of DO_REPOSITION and the guided waypoint, turned into the autopilot's local targets.

The terrain is flat at the home's altitude, so terrain-relative altitudes are home-relative.
"""

from __future__ import annotations

import math

import numpy as np

from wire.ardupilot import Mode

from .autopilot_state import Result
from .fleet_view import FleetView

# SET_POSITION_TARGET_* type_mask bits
_IGNORE_POS, _IGNORE_Z, _IGNORE_VEL, _IGNORE_ACC = 0b111, 0b100, 0b111000, 0b111000000
_IGNORE_YAW, _IGNORE_YAW_RATE = 1 << 10, 1 << 11


def global_frames(m) -> tuple[int, ...]:
    return (
        m.MAV_FRAME_GLOBAL,
        m.MAV_FRAME_GLOBAL_INT,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        m.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    )


def height(mf: FleetView, frame: int, alt: float) -> tuple[float | None, str]:
    """A global frame's altitude as height above home (None = keep the altitude), or a refusal.
    0 means "no altitude given" (ArduPilot's Location::sanitize); NaN likewise."""
    m = mf.m
    if not math.isfinite(alt) or alt == 0.0:
        return None, ""
    if frame in (m.MAV_FRAME_GLOBAL, m.MAV_FRAME_GLOBAL_INT):
        above_home_m = alt - mf.home.alt_m
        if above_home_m <= 0.0:
            return None, f"target {alt:.6g} m AMSL: at or below the ground"
        return above_home_m, ""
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


def global_goto(
    mf: FleetView,
    u: int,
    frame: int,
    lat_deg: float,
    lon_deg: float,
    alt: float,
    pos_xy: np.ndarray,
    yaw_deg: float | None = None,
) -> Result:
    """Fly to a geodetic point (lat = lon = 0: stay where it is, as ArduPilot's Location::sanitize)."""
    if frame not in global_frames(mf.m):
        return Result(False, f"target frame {frame}: not a GLOBAL* frame")
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)) or abs(lat_deg) > 90 or abs(lon_deg) > 180:
        return Result(False, "target is not a latitude/longitude")
    above_home_m, why = height(mf, frame, alt)
    if why:
        return Result(False, why)
    xy = np.array(pos_xy, dtype=np.float64) if lat_deg == 0.0 and lon_deg == 0.0 else np.array(mf.home.to_local(lat_deg, lon_deg))
    return mf.fleet.goto(u, xy, above_home_m, yaw_deg, mf._cruise(u))


def position_target(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT: outside GUIDED they are ignored; a position (with or
    without a velocity) is flown to, a velocity alone is flown for VELOCITY_TIMEOUT_S, an acceleration
    alone is refused; yaw and yaw rate when not masked."""
    mf.last_target_ms[u] = msg.time_boot_ms  # stamped accepted or not (lockstep)
    if mf.fleet.vehicles[u].mode != Mode.GUIDED:
        mf.links[u].stats.ignored_targets += 1
        return []
    mask = msg.type_mask
    yaw = math.degrees(msg.yaw) if not mask & _IGNORE_YAW and math.isfinite(msg.yaw) else None
    yaw_rate = math.degrees(msg.yaw_rate) if not mask & _IGNORE_YAW_RATE and math.isfinite(msg.yaw_rate) else None
    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
        res = _local_target(mf, u, msg, now_s, pos_xy, yaw, yaw_rate)
    else:
        res = _global_target(mf, u, msg, now_s, pos_xy, yaw, yaw_rate)
    if not isinstance(res, Result):  # refused with its own STATUSTEXT
        return res
    return [] if res.ok else mf._reject(u, res.reason, now_s, res.kind)


def _local_target(
    mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray, yaw: float | None, yaw_rate: float | None
) -> Result | list[bytes]:
    m, v, frame, mask = mf.m, mf.fleet.vehicles[u], msg.coordinate_frame, msg.type_mask
    local = (
        m.MAV_FRAME_LOCAL_NED,
        m.MAV_FRAME_LOCAL_OFFSET_NED,
        m.MAV_FRAME_BODY_NED,
        m.MAV_FRAME_BODY_OFFSET_NED,
        m.MAV_FRAME_BODY_FRD,
    )
    if frame not in local:
        return mf._reject(u, f"position target: frame {frame} not supported", now_s)
    body = frame in (m.MAV_FRAME_BODY_NED, m.MAV_FRAME_BODY_OFFSET_NED, m.MAV_FRAME_BODY_FRD)
    offset = frame != m.MAV_FRAME_LOCAL_NED

    def north_east(x: float, y: float) -> tuple[float, float]:
        if not body:  # BODY_*: forward/right turned by the heading (ArduCopter's rotate_body_frame_to_NE)
            return x, y
        c, s = math.cos(math.radians(v.heading_deg)), math.sin(math.radians(v.heading_deg))
        return x * c - y * s, x * s + y * c

    if mask & _IGNORE_POS != _IGNORE_POS:
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
            return mf._reject(u, "position target: x/y are not finite", now_s)
        n, e = north_east(msg.x, msg.y)
        if offset:
            n, e = n + float(pos_xy[1]), e + float(pos_xy[0])
        alt: float | None = None
        if not mask & _IGNORE_Z and math.isfinite(msg.z) and (offset or msg.z != 0.0):
            alt = (v.alt_m if offset else 0.0) - msg.z
            if alt <= 0.0:
                return mf._reject(u, f"position target: z {msg.z:.4g} m is at or below the ground", now_s)
        return mf.fleet.goto(u, np.array([e, n]), alt, yaw, mf._cruise(u))
    if mask & _IGNORE_VEL != _IGNORE_VEL:
        vn, ve = north_east(msg.vx, msg.vy)
        return mf.fleet.velocity(u, (ve, vn, -msg.vz), yaw, yaw_rate)
    return _yaw_only(mf, u, mask, now_s, yaw, yaw_rate)


def _global_target(
    mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray, yaw: float | None, yaw_rate: float | None
) -> Result | list[bytes]:
    mask = msg.type_mask
    if mask & _IGNORE_POS != _IGNORE_POS:
        alt = msg.alt if not mask & _IGNORE_Z else math.nan
        return global_goto(mf, u, msg.coordinate_frame, msg.lat_int / 1e7, msg.lon_int / 1e7, alt, pos_xy, yaw)
    if mask & _IGNORE_VEL != _IGNORE_VEL:
        return mf.fleet.velocity(u, (msg.vy, msg.vx, -msg.vz), yaw, yaw_rate)
    return _yaw_only(mf, u, mask, now_s, yaw, yaw_rate)


def _yaw_only(mf: FleetView, u: int, mask: int, now_s: float, yaw: float | None, yaw_rate: float | None) -> Result | list[bytes]:
    """A target with neither position nor velocity: an acceleration is refused, a yaw is turned to."""
    if mask & _IGNORE_ACC != _IGNORE_ACC:
        return mf._reject(u, "acceleration targets are not emulated", now_s)
    return mf.fleet.set_yaw(u, yaw, yaw_rate) if yaw is not None or yaw_rate is not None else Result(True)
