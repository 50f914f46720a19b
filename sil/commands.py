"""The emulated vehicle's COMMAND_LONG / COMMAND_INT handlers, as a dispatch table keyed by MAV_CMD.

`command` decodes a command into a `Call` (the seven parameters, the frame a location is given in)
and looks its MAV_CMD up in `HANDLERS`. A handler returns a `Result` (the
vehicle's usual answer: ACCEPTED, or FAILED with the reason as STATUSTEXT, counted by kind) or the
frames of a complete answer of its own (a DENIED, a requested message). Commands not in the table
are UNSUPPORTED (those in `REFUSED` with the reason). Each answer is ArduCopter's (`lbdsil conformance`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from wire.ardupilot import Mode

from . import guided
from .autopilot_state import Refusal, Result
from .fleet_view import FleetView

MIN_INTERVAL_US = 10_000
"""Fastest telemetry interval a client may ask for (100 Hz)."""

REFUSED = {
    179: "home is fixed: the world's origin (--home-*)",  # DO_SET_HOME
    185: "flight termination is not emulated",  # DO_FLIGHTTERMINATION
    241: "calibration not emulated: sensors are simulated",  # PREFLIGHT_CALIBRATION
    246: "reboot/shutdown is not emulated: restart the world",  # PREFLIGHT_REBOOT_SHUTDOWN
}
"""Commands a ground station sends that the emulation answers UNSUPPORTED with the reason in a STATUSTEXT."""


@dataclass
class Call:
    """One decoded command to vehicle `u`."""

    u: int
    msg: Any
    """The COMMAND_LONG or COMMAND_INT (a dialect message)."""
    cmd: int
    p: list[float]
    """param1..param7 (COMMAND_INT: x and y in degrees for a global frame)."""
    frame: int
    """The frame of a location (a COMMAND_LONG's is GLOBAL_RELATIVE_ALT, as ArduPilot takes it)."""
    pos_xy: np.ndarray

    def ack(self, mf: FleetView, result: int) -> list[bytes]:
        return [mf._ack(self.u, self.cmd, result, self.msg.get_srcSystem(), self.msg.get_srcComponent())]

    def deny(self, mf: FleetView, reason: str, result: int | None = None) -> list[bytes]:
        """A refused command: COMMAND_ACK FAILED (ArduCopter's answer when it will not do what is asked:
        an unknown mode, a takeoff not armed, a disarm in the air; `lbdsil conformance`) and the reason."""
        mf.links[self.u].stats.rejected_commands += 1
        return self.ack(mf, mf.m.MAV_RESULT_FAILED if result is None else result) + [mf.statustext(self.u, reason)]


Answer = Result | list[bytes]
Handler = Callable[[FleetView, Call], Answer]


def yaw_param_deg(yaw: float) -> float | None:
    """DO_REPOSITION's param 4: a heading in radians (as MAVSDK sends it), NaN = keep the yaw behaviour."""
    return math.degrees(yaw) if math.isfinite(yaw) else None


def _arm(mf: FleetView, c: Call) -> Answer:
    if not math.isfinite(c.p[0]):
        return c.deny(mf, "arm/disarm: param1 is not a number")
    return mf.fleet.arm(c.u, c.p[0] > 0.5, c.pos_xy)


def _takeoff(mf: FleetView, c: Call) -> Answer:
    alt = c.p[6]
    if math.isnan(alt) or alt < 0:  # never "some altitude": NaN and below-ground are refused
        return c.deny(mf, f"takeoff: altitude {alt:.4g} m is not above the ground")
    return mf.fleet.takeoff(c.u, alt if alt > 0 else mf.fleet.mission_alt_m, c.pos_xy)  # 0: the mission altitude


def _set_mode(mf: FleetView, c: Call) -> Answer:
    if not (math.isfinite(c.p[0]) and math.isfinite(c.p[1])):
        return c.deny(mf, "set mode: mode is not a finite number")
    if not int(c.p[0]) & mf.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return c.ack(mf, mf.m.MAV_RESULT_UNSUPPORTED)
    return mf.fleet.set_mode(c.u, int(c.p[1]), c.pos_xy)


def _mode(mode: Mode) -> Handler:
    """RTL, LAND, LOITER_UNLIM (ArduCopter: LOITER where it is): the mode's command."""
    return lambda mf, c: mf.fleet.set_mode(c.u, mode, c.pos_xy)


def _reposition(mf: FleetView, c: Call) -> Answer:
    f, v, p = mf.fleet, mf.fleet.vehicles[c.u], c.p
    change_mode = math.isfinite(p[1]) and int(p[1]) & mf.m.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    if v.mode != Mode.GUIDED and not change_mode:
        return c.deny(mf, "reposition needs GUIDED or the change-mode flag")
    if v.mode == Mode.GUIDED:
        return guided.global_goto(mf, c.u, c.frame, p[4], p[5], p[6], c.pos_xy, yaw_param_deg(p[3]))
    # ArduCopter checks the target before it changes the mode: a refused target leaves the mode alone
    if v.dead or not v.armed or v.alt_m <= 0.0:
        return c.deny(mf, "reposition: not flying")
    before = v.mode, v.target_xy, v.target_alt_m
    f.set_mode(c.u, Mode.GUIDED, c.pos_xy)
    res = guided.global_goto(mf, c.u, c.frame, p[4], p[5], p[6], c.pos_xy, yaw_param_deg(p[3]))
    if not res.ok:
        f.set_mode(c.u, before[0], c.pos_xy)
        v.target_xy, v.target_alt_m = before[1], before[2]
    return res


def _change_speed(mf: FleetView, c: Call) -> Answer:
    if not (math.isfinite(c.p[0]) and math.isfinite(c.p[1])):
        return c.deny(mf, "change speed: speed type and speed must be numbers")
    return mf.fleet.set_speed(c.u, int(c.p[0]), c.p[1])


def _yaw(mf: FleetView, c: Call) -> Answer:
    p, v = c.p, mf.fleet.vehicles[c.u]
    if not math.isfinite(p[0]):
        return c.deny(mf, "yaw: angle is not a number")
    direction = -1.0 if math.isfinite(p[2]) and p[2] < 0 else 1.0
    heading = v.heading_deg + direction * p[0] if math.isfinite(p[3]) and p[3] > 0 else p[0]
    return mf.fleet.set_yaw(c.u, heading % 360.0)


def _pause(mf: FleetView, c: Call) -> Answer:
    return mf.fleet.pause(c.u, not (math.isfinite(c.p[0]) and c.p[0] > 0.5), c.pos_xy)


def _fence_enable(mf: FleetView, c: Call) -> Answer:
    """FENCE_ENABLE: the uploaded fence on/off; the flight area stays (the physics' constraint (f))."""
    m, p = mf.m, c.p
    if not (math.isfinite(p[0]) and p[0] in (0.0, 1.0)):
        return c.deny(mf, "fence enable: param1 must be 0 or 1", m.MAV_RESULT_UNSUPPORTED)
    mf.fleet.vehicles[c.u].tuning.fence_enable = p[0] == 1.0
    if p[0] == 0.0:
        return c.ack(mf, m.MAV_RESULT_ACCEPTED) + [
            mf.statustext(c.u, "uploaded fence off; the flight area stays", m.MAV_SEVERITY_INFO)
        ]
    return c.ack(mf, m.MAV_RESULT_ACCEPTED)


def _mission_start(mf: FleetView, c: Call) -> Answer:
    """ArduPilot: start (or resume) the mission in AUTO; param1 = first item (0: from the current one).
    Disarmed it only switches to AUTO, which waits (ArduCopter accepts it there, mission or not)."""
    first = int(c.p[0]) if math.isfinite(c.p[0]) else 0
    if first > 0:
        res = mf.fleet.set_mission_current(c.u, first, c.pos_xy)
        if not res.ok:
            return c.deny(mf, res.reason)
    return mf.fleet.set_mode(c.u, Mode.AUTO, c.pos_xy)


def _set_mission_current(mf: FleetView, c: Call) -> Answer:
    if not math.isfinite(c.p[0]):
        return c.deny(mf, "set current: seq is not a number")
    res = mf.fleet.set_mission_current(c.u, int(c.p[0]), c.pos_xy)
    if not res.ok:  # an item the mission does not have is a bad parameter: DENIED, as in ArduCopter
        return c.deny(mf, res.reason, mf.m.MAV_RESULT_DENIED)
    return res


def _message_name(mf: FleetView, value: float) -> str | None:
    m = mf.m
    return m.mavlink_map[int(value)].msgname if math.isfinite(value) and int(value) in m.mavlink_map else None


def _set_message_interval(mf: FleetView, c: Call) -> Answer:
    m, intervals = mf.m, mf.links[c.u].intervals_s
    name = _message_name(mf, c.p[0])
    if name is None or (name not in intervals and name != "AUTOPILOT_VERSION"):
        return c.ack(mf, m.MAV_RESULT_DENIED)  # ArduCopter's answer for a message it does not stream
    us = c.p[1]
    if not math.isfinite(us) or 0 < us < MIN_INTERVAL_US:
        return c.deny(mf, f"interval {us:.4g} us: at least {MIN_INTERVAL_US} us")
    if us < 0 and name == "HEARTBEAT":  # a vehicle without heartbeats is lost to every client
        return c.deny(mf, "HEARTBEAT cannot be turned off")
    intervals[name] = mf.default_intervals_s.get(name, 0.0) if us == 0 else 0.0 if us < 0 else us / 1e6
    return c.ack(mf, m.MAV_RESULT_ACCEPTED)


def _get_message_interval(mf: FleetView, c: Call) -> Answer:
    m = mf.m
    interval = mf.links[c.u].intervals_s.get(_message_name(mf, c.p[0]) or "", None)
    us = 0 if interval is None else (-1 if interval <= 0 else int(round(interval * 1e6)))
    return c.ack(mf, m.MAV_RESULT_ACCEPTED) + [mf._pack(c.u, m.MAVLink_message_interval_message(int(c.p[0]), us))]


def _request_message(mf: FleetView, c: Call) -> Answer:
    """REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES and GET_HOME_POSITION: the message once, soon."""
    m = mf.m
    if c.cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        name: str | None = "AUTOPILOT_VERSION"
    elif c.cmd == m.MAV_CMD_GET_HOME_POSITION:
        name = "HOME_POSITION"
    else:
        name = _message_name(mf, c.p[0])
    if name not in set(mf.default_intervals_s) | {"AUTOPILOT_VERSION"}:
        return c.ack(mf, m.MAV_RESULT_FAILED)  # ArduCopter's answer for a message it cannot send
    mf._pending_requests.add((c.u, name))
    return c.ack(mf, m.MAV_RESULT_ACCEPTED)


HANDLERS: dict[str, Handler] = {
    "MAV_CMD_COMPONENT_ARM_DISARM": _arm,
    "MAV_CMD_NAV_TAKEOFF": _takeoff,
    "MAV_CMD_DO_SET_MODE": _set_mode,
    "MAV_CMD_NAV_RETURN_TO_LAUNCH": _mode(Mode.RTL),
    "MAV_CMD_NAV_LAND": _mode(Mode.LAND),
    "MAV_CMD_NAV_LOITER_UNLIM": _mode(Mode.LOITER),
    "MAV_CMD_DO_REPOSITION": _reposition,
    "MAV_CMD_DO_CHANGE_SPEED": _change_speed,
    "MAV_CMD_CONDITION_YAW": _yaw,
    "MAV_CMD_DO_PAUSE_CONTINUE": _pause,
    "MAV_CMD_DO_FENCE_ENABLE": _fence_enable,
    "MAV_CMD_MISSION_START": _mission_start,
    "MAV_CMD_DO_SET_MISSION_CURRENT": _set_mission_current,
    "MAV_CMD_SET_MESSAGE_INTERVAL": _set_message_interval,
    "MAV_CMD_GET_MESSAGE_INTERVAL": _get_message_interval,
    "MAV_CMD_REQUEST_MESSAGE": _request_message,
    "MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES": _request_message,
    "MAV_CMD_GET_HOME_POSITION": _request_message,
}
"""MAV_CMD name -> handler (`handlers_by_id` resolves the names in a dialect)."""


def handlers_by_id(m) -> dict[int, Handler]:
    return {int(getattr(m, name)): handler for name, handler in HANDLERS.items()}


def command(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """Every COMMAND_LONG/INT gets a COMMAND_ACK, also one whose fields no check foresaw."""
    try:
        return _command_checked(mf, u, msg, pos_xy)
    except (ValueError, OverflowError, TypeError, KeyError, IndexError) as exc:
        mf.links[u].stats.rejected_commands += 1
        return [
            mf._ack(u, msg.command, mf.m.MAV_RESULT_DENIED, msg.get_srcSystem(), msg.get_srcComponent()),
            mf.statustext(u, f"command {msg.command}: bad field ({type(exc).__name__})"),
        ]


def _command_checked(mf: FleetView, u: int, msg, pos_xy: np.ndarray) -> list[bytes]:
    """Decode the command and answer it through the dispatch table."""
    m = mf.m
    p = [msg.param1, msg.param2, msg.param3, msg.param4]
    if msg.get_type() == "COMMAND_LONG":
        # ArduPilot takes a COMMAND_LONG's location as GLOBAL_RELATIVE_ALT (try_command_long_as_command_int)
        frame = m.MAV_FRAME_GLOBAL_RELATIVE_ALT
        p += [msg.param5, msg.param6, msg.param7]
    else:
        frame = msg.frame
        geodetic = frame in guided.global_frames(m)
        p += [msg.x / 1e7 if geodetic else float(msg.x), msg.y / 1e7 if geodetic else float(msg.y), msg.z]
    call = Call(u, msg, msg.command, p, frame, pos_xy)
    handler = mf.command_handlers.get(call.cmd)
    if handler is None:
        mf.links[u].stats.unknown_commands += 1
        if call.cmd in REFUSED:
            return call.deny(mf, REFUSED[call.cmd], m.MAV_RESULT_UNSUPPORTED)
        return call.ack(mf, m.MAV_RESULT_UNSUPPORTED)
    res = handler(mf, call)
    if not isinstance(res, Result):  # the handler's own answer
        return res
    if not res.ok:
        mf.links[u].stats.rejected_commands += 1
        mf.links[u].stats.geofence_refusals += res.kind is Refusal.GEOFENCE
        return call.ack(mf, m.MAV_RESULT_FAILED) + [mf.statustext(u, res.reason)]
    return call.ack(mf, m.MAV_RESULT_ACCEPTED)
