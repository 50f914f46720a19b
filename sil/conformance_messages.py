"""Conformance cases of parameters, requested messages, message intervals and the streams a vehicle
sends unasked (`sil.conformance`)."""

from __future__ import annotations

from functools import partial

from .conformance_link import Client, Family

CASES = Family()


@CASES.case
def param_read_by_name(c: Client) -> dict:
    p = c.param("WPNAV_SPEED")
    return {
        "answered": p is not None,
        "type": None if p is None else int(p.param_type),
        "value": None if p is None else round(p.param_value),
    }


@CASES.case
def param_read_rtl_alt(c: Client) -> dict:
    """RTL_ALT (cm, an ArduCopter name MAVSDK and QGC read)."""
    p = c.param("RTL_ALT")
    return {"answered": p is not None, "type": None if p is None else int(p.param_type)}


@CASES.case
def param_read_sysid(c: Client) -> dict:
    p = c.param("MAV_SYSID")
    return {"answered": p is not None, "value": None if p is None else round(p.param_value)}


@CASES.case
def param_read_unknown(c: Client) -> dict:
    return {"answered": c.param("NO_SUCH_PARAM", wait_s=1.5) is not None}


@CASES.case
def param_set_and_echo(c: Client) -> dict:
    before = c.param("WPNAV_SPEED")
    p = c.param_set("WPNAV_SPEED", 600.0)
    back = c.param("WPNAV_SPEED")
    if before is not None:
        c.param_set("WPNAV_SPEED", before.param_value)  # as it was, for the next case
    return {"echo": None if p is None else round(p.param_value), "read_back": None if back is None else round(back.param_value)}


@CASES.case
def param_set_unknown(c: Client) -> dict:
    return {"answered": c.param_set("NO_SUCH_PARAM", 1.0, wait_s=1.5) is not None}


@CASES.case
def param_list_count(c: Client) -> dict:
    c.link.send(c.m.MAVLink_param_request_list_message(1, 1))
    got = c.pump(3.0)
    values = [x for x in got if x.get_type() == "PARAM_VALUE"]
    return {"answered": bool(values), "count_consistent": len({int(x.param_count) for x in values}) == 1}


@CASES.case
def request_autopilot_version(c: Client) -> dict:
    m = c.m
    ack = c.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.pump(1.0)
    v = c.latest("AUTOPILOT_VERSION")
    return {
        "ack": ack,
        "sent": v is not None,
        "mission_int": v is not None and bool(v.capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT),
    }


@CASES.case
def message_interval_attitude(c: Client) -> dict:
    """SET_MESSAGE_INTERVAL ATTITUDE at 4 Hz: the rate then measured over 5 s (rounded to 1 Hz)."""
    m = c.m
    ack = c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 250_000)
    c.pump(1.0)
    got = c.pump(5.0)
    n = sum(1 for x in got if x.get_type() == "ATTITUDE")
    c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 0)  # its default again
    return {"ack": ack, "rate_hz": round(n / 5.0)}


@CASES.case
def timesync_is_answered(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_timesync_message(0, 123456789))
    got = c.pump(1.0)
    reply = next((x for x in got if x.get_type() == "TIMESYNC" and x.ts1 == 123456789), None)
    return {"answered": reply is not None}


@CASES.case
def streams_on_the_ground(c: Client) -> dict:
    """Which common messages arrive within 3 s without asking."""
    got = c.pump(3.0)
    kinds = {x.get_type() for x in got}
    wanted = (
        "HEARTBEAT",
        "SYS_STATUS",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "ATTITUDE",
        "GPS_RAW_INT",
        "BATTERY_STATUS",
        "EXTENDED_SYS_STATE",
        "SYSTEM_TIME",
        "HOME_POSITION",
        "VFR_HUD",
        "ALTITUDE",
        "POSITION_TARGET_GLOBAL_INT",
        "MISSION_CURRENT",
    )
    return {k: k in kinds for k in wanted}


@CASES.case
def param_read_rtl_alt_m(c: Client) -> dict:
    """RTL_ALT_M: the name MAVSDK-Python 4.1's get_return_to_launch_altitude asks for."""
    return {"answered": c.param("RTL_ALT_M", wait_s=1.5) is not None}


@CASES.case
def param_types_of_integers(c: Client) -> dict:
    out = {}
    for name in ("FENCE_ENABLE", "MAV_SYSID", "RTL_ALT"):
        p = c.param(name)
        out[name] = None if p is None else int(p.param_type)
    return out


@CASES.case
def param_set_out_of_range(c: Client) -> dict:
    """WPNAV_SPEED 9000 cm/s, above its documented range: what the echo says."""
    before = c.param("WPNAV_SPEED")
    p = c.param_set("WPNAV_SPEED", 9000.0)
    if before is not None:
        c.param_set("WPNAV_SPEED", before.param_value)
    return {"answered": p is not None, "echo_is_the_request": p is not None and round(p.param_value) == 9000}


@CASES.case
def param_set_integer_typed(c: Client) -> dict:
    before = c.param("RTL_ALT")
    p = c.param_set("RTL_ALT", 3000.0)
    if before is not None:
        c.param_set("RTL_ALT", before.param_value)
    return {"echo": None if p is None else round(p.param_value), "type": None if p is None else int(p.param_type)}


def _home_position(c: Client, cmd: str, params: tuple[str, ...] = ()) -> dict:
    """`cmd`, `params`: names in the dialect (the client's module is not known at import)."""
    before = len(c.heard)
    ack = c.command(getattr(c.m, cmd), *(float(getattr(c.m, p)) for p in params))
    c.pump(1.0)
    return {"ack": ack, "sent": any(x.get_type() == "HOME_POSITION" for x in c.heard[before:])}


CASES.variant(
    "request_home_position",
    "REQUEST_MESSAGE HOME_POSITION: acknowledged and sent.",
    partial(_home_position, cmd="MAV_CMD_REQUEST_MESSAGE", params=("MAVLINK_MSG_ID_HOME_POSITION",)),
)


CASES.variant(
    "get_home_position_command",
    "The older MAV_CMD_GET_HOME_POSITION: acknowledged and sent.",
    partial(_home_position, cmd="MAV_CMD_GET_HOME_POSITION"),
)


@CASES.case
def request_unknown_message(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_REQUEST_MESSAGE, 60000)}


@CASES.case
def message_interval_off(c: Client) -> dict:
    """SET_MESSAGE_INTERVAL -1 (off) for GLOBAL_POSITION_INT: none in the next 3 s."""
    m = c.m
    ack = c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1)
    c.pump(1.0)
    got = c.pump(3.0)
    c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0)  # its default again
    return {"ack": ack, "streaming": any(x.get_type() == "GLOBAL_POSITION_INT" for x in got)}


@CASES.case
def param_read_by_index(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_param_request_read_message(1, 1, b"", 0))
    got = c.pump(1.5)
    p = next((x for x in got if x.get_type() == "PARAM_VALUE"), None)
    return {"answered": p is not None, "index": None if p is None else int(p.param_index)}


@CASES.case
def message_interval_unknown_message(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_SET_MESSAGE_INTERVAL, 60000, 1_000_000)}


@CASES.case
def request_autopilot_capabilities(c: Client) -> dict:
    m = c.m
    before = len(c.heard)
    ack = c.command(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    c.pump(1.0)
    return {"ack": ack, "sent": any(x.get_type() == "AUTOPILOT_VERSION" for x in c.heard[before:])}


@CASES.case
def a_gcs_heartbeat_gets_no_reply(c: Client) -> dict:
    m = c.m
    c.pump(0.5)
    c.link.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3))
    got = c.pump(1.0)
    return {"acks": sum(1 for x in got if x.get_type() == "COMMAND_ACK"), "mode": c.mode()}
