"""The emulated autopilot's parameters: ArduCopter's names and units over each vehicle's `Tuning`,
and the PARAM_* messages that read and write them (PARAM_VALUE answers, a STATUSTEXT for a refusal)."""

from __future__ import annotations

import math

import numpy as np

from wire.ardupilot import Mode

from . import mission as ms
from .autopilot import MAX_SPEED_MPS, Fleet
from .fleet_view import FleetView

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


def param_values(fleet: Fleet, u: int) -> dict[str, float]:
    """Vehicle u's parameters as PARAM_VALUE reports them (ArduPilot's units: cm, cm/s, %)."""
    t, sc = fleet.vehicles[u].tuning, fleet.model.scenario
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


def set_param(fleet: Fleet, u: int, name: str, value: float) -> str:
    """Write one of vehicle u's parameters; '' = done, else why it was refused (the value stays)."""
    v, sc = fleet.vehicles[u], fleet.model.scenario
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
        if not fleet.mission_alt_m <= value <= MAX_FENCE_ALT_M:
            return f"FENCE_ALT_MAX {value:.6g} m outside [H = {fleet.mission_alt_m:.6g}, {MAX_FENCE_ALT_M:.0f}]"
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


def _param_name(param_id) -> str:
    return (param_id if isinstance(param_id, str) else param_id.decode(errors="replace")).rstrip("\x00")


def param_value(mf: FleetView, u: int, name: str) -> bytes:
    """PARAM_VALUE of one of vehicle u's parameters."""
    kind = getattr(mf.m, f"MAV_PARAM_TYPE_{INT_PARAMS.get(name, 'REAL32')}")
    return mf._pack(
        u,
        mf.m.MAVLink_param_value_message(
            name.encode(), float(param_values(mf.fleet, u)[name]), kind, len(PARAM_NAMES), PARAM_NAMES.index(name)
        ),
    )


def request_list(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    return [param_value(mf, u, name) for name in PARAM_NAMES]


def request_read(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    name = _param_name(msg.param_id)
    name = PARAM_NAMES[msg.param_index] if 0 <= msg.param_index < len(PARAM_NAMES) else name
    if name not in PARAM_NAMES:  # ArduPilot stays silent; a STATUSTEXT says why nothing comes
        return mf._reject(u, f"unknown parameter {name[:30]}", now_s)
    return [param_value(mf, u, name)]


def param_set(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    name = _param_name(msg.param_id)
    why = set_param(mf.fleet, u, name, float(msg.param_value))
    if name not in PARAM_NAMES:
        return mf._reject(u, why[:50], now_s)
    # the value in force, changed or not (ArduPilot's answer; a refusal also says why)
    out = [param_value(mf, u, name)]
    return out + [mf.statustext(u, why[:50])] if why else out
