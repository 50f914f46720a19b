"""What the emulated autopilot does with each message a client sends: a dispatch table keyed by
message name (`HANDLERS`), with the small services that need no module of their own (SET_MODE,
TIMESYNC, MAVLink FTP, the control streams it cannot fly). A message not in the table gets no
answer (a ground station's HEARTBEAT, say)."""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from . import commands, guided, mission_link, params
from .fleet_view import FleetView

Handler = Callable[[FleetView, int, Any, float, np.ndarray], list[bytes]]
"""(fleet, vehicle index, message, simulated time s, reported position) -> the reply frames."""

_FTP_ACK, _FTP_NAK = 128, 129

_NO_CONTROL = {
    "SET_ATTITUDE_TARGET": "attitude targets are not emulated",
    "MANUAL_CONTROL": "manual control is not emulated (no RC)",
    "RC_CHANNELS_OVERRIDE": "RC override is not emulated (no RC)",
}
"""Control streams (MAVSDK's offboard attitude, a joystick) the motion model has no input for."""


def _set_mode(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """The legacy message MAVProxy and QGroundControl send; ACKed like ArduPilot does."""
    m = mf.m
    if not msg.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return [mf._ack(u, m.MAVLINK_MSG_ID_SET_MODE, m.MAV_RESULT_UNSUPPORTED, msg.get_srcSystem())]
    res = mf.fleet.set_mode(u, int(msg.custom_mode), pos_xy)
    ack = mf._ack(
        u,
        m.MAVLINK_MSG_ID_SET_MODE,
        m.MAV_RESULT_ACCEPTED if res.ok else m.MAV_RESULT_FAILED,
        msg.get_srcSystem(),
        msg.get_srcComponent(),
    )
    return [ack] if res.ok else [ack, mf.statustext(u, res.reason)]


def _timesync(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """A request (tc1 = 0) is answered with the vehicle's boot time in ns, as ArduPilot does."""
    if msg.tc1 != 0:
        return []
    return [mf._pack(u, mf.m.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))]


def _no_control(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """Setpoint streams the emulation cannot fly: told once a second."""
    return mf._reject(u, _NO_CONTROL[msg.get_type()], now_s)


def _request_data_stream(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """The world's rates are per message and shared by every link (the runtimes' too): said once."""
    if mf._told_data_stream[u]:
        return []
    mf._told_data_stream[u] = True
    return [mf.statustext(u, "REQUEST_DATA_STREAM ignored: SET_MESSAGE_INTERVAL", mf.m.MAV_SEVERITY_INFO)]


def _ftp(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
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
        mf._pack(
            u,
            mf.m.MAVLink_file_transfer_protocol_message(
                msg.target_network, msg.get_srcSystem(), msg.get_srcComponent(), list(payload.ljust(251, b"\0"))
            ),
        )
    ]


HANDLERS: dict[str, Handler] = {
    "COMMAND_LONG": commands.command,
    "COMMAND_INT": commands.command,
    "SET_POSITION_TARGET_LOCAL_NED": guided.position_target,
    "SET_POSITION_TARGET_GLOBAL_INT": guided.position_target,
    **mission_link.HANDLERS,
    "SET_MODE": _set_mode,
    "TIMESYNC": _timesync,
    **dict.fromkeys(_NO_CONTROL, _no_control),
    "REQUEST_DATA_STREAM": _request_data_stream,
    "FILE_TRANSFER_PROTOCOL": _ftp,
    "PARAM_REQUEST_LIST": params.request_list,
    "PARAM_REQUEST_READ": params.request_read,
    "PARAM_SET": params.param_set,
}
"""Message name -> handler, for every message the emulated autopilot answers or acts on."""
