"""Conformance cases of modes, arming, takeoff and landing, the COMMAND_LONG/INT answers and guided
targets (`sil.conformance`)."""

from __future__ import annotations

import math
from functools import partial

from wire.ardupilot import Mode

from .conformance_link import ALT_M, Client, Family

CASES = Family()


@CASES.case
def heartbeat_on_the_ground(c: Client) -> dict:
    """The vehicle's HEARTBEAT before anything is asked: type, autopilot, mode, armed, state."""
    c.pump(2.0)
    hb = c.latest("HEARTBEAT")
    m = c.m
    return {
        "type": int(hb.type),
        "autopilot": int(hb.autopilot),
        "mode": c.mode(),
        "armed": c.armed(),
        "custom_mode_flag": bool(hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        "system_status": int(hb.system_status),
    }


@CASES.case
def guided_by_do_set_mode(c: Client) -> dict:
    ack = c.set_mode(Mode.GUIDED)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@CASES.case
def unknown_mode_number(c: Client) -> dict:
    ack = c.command(c.m.MAV_CMD_DO_SET_MODE, c.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 42)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@CASES.case
def arm_and_disarm_on_the_ground(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    arm = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.pump(1.0)
    armed = c.armed()
    disarm = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    c.pump(1.0)
    return {"arm": arm, "armed": armed, "disarm": disarm, "armed_after": c.armed()}


@CASES.case
def takeoff_in_guided(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M)
    reached = c.wait_for(lambda: c.alt_m() >= ALT_M - 0.5, 40.0)
    return {"ack": ack, "reached": reached, "mode": c.mode(), "armed": c.armed()}


@CASES.case
def takeoff_not_armed(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    return {"ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M)}


@CASES.case
def disarm_in_the_air(c: Client) -> dict:
    flying = c.take_off()
    ack = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    c.pump(1.0)
    return {"flying": flying, "ack": ack, "armed": c.armed()}


@CASES.case
def unknown_command(c: Client) -> dict:
    return {"ack": c.command(31999)}


@CASES.case
def command_to_another_system(c: Client) -> dict:
    """A COMMAND_LONG addressed to system 42: not this vehicle's, so no answer."""
    return {"ack": c.command(c.m.MAV_CMD_DO_SET_MODE, 1, int(Mode.LOITER), target=42, wait_s=1.0), "mode": c.mode()}


@CASES.case
def rtl_and_land_from_the_air(c: Client) -> dict:
    flying = c.take_off()
    rtl = c.set_mode(Mode.RTL)
    c.pump(1.0)
    mode_rtl = c.mode()
    land = c.set_mode(Mode.LAND)
    c.pump(1.0)
    mode_land = c.mode()
    landed = c.wait_for(lambda: not c.armed(), 60.0, 0.5)
    return {
        "flying": flying,
        "rtl": rtl,
        "mode_rtl": mode_rtl,
        "land": land,
        "mode_land": mode_land,
        "disarmed_on_landing": landed,
    }


def _mode_from_the_air(c: Client, mode: Mode) -> dict:
    flying = c.take_off()
    ack = c.set_mode(mode)
    c.pump(1.0)
    return {"flying": flying, "ack": ack, "mode": c.mode()}


CASES.variant(
    "brake_from_the_air", "BRAKE once flying: accepted, and the vehicle holds.", partial(_mode_from_the_air, mode=Mode.BRAKE)
)


@CASES.case
def guided_local_ned_target(c: Client) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED (position only), 20 m north: the vehicle moves most of the way."""
    flying = c.take_off()
    start = c.latest("LOCAL_POSITION_NED")
    m = c.m
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, start.x + 20.0, start.y, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_north_m": round(end.x - start.x) // 5 * 5, "mode": c.mode()}


@CASES.case
def guided_target_outside_guided(c: Client) -> dict:
    """A position target in LOITER/BRAKE is ignored."""
    c.take_off()
    c.set_mode(Mode.BRAKE)
    start = c.latest("LOCAL_POSITION_NED")
    m = c.m
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, start.x + 20.0, start.y, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(5.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"mode": c.mode(), "moved_m": round(math.hypot(end.x - start.x, end.y - start.y))}


@CASES.case
def change_speed(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)}


@CASES.case
def change_altitude(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_ALTITUDE, ALT_M + 5.0, c.m.MAV_FRAME_GLOBAL_RELATIVE_ALT)}


@CASES.case
def takeoff_altitude_nan(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan)
    c.pump(3.0)
    return {"ack": ack, "climbing": c.alt_m() > 0.5}


@CASES.case
def mode_by_set_mode_message(c: Client) -> dict:
    """The deprecated SET_MODE message (QGroundControl's older path)."""
    m = c.m
    c.link.send(m.MAVLink_set_mode_message(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED)))
    c.pump(1.0)
    return {"mode": c.mode()}


@CASES.case
def mode_by_command_int(c: Client) -> dict:
    ack = c.command_int(c.m.MAV_CMD_DO_SET_MODE, 0, c.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED))
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


CASES.variant(
    "loiter_from_the_air",
    "LOITER once flying (no RC: ArduCopter descends with the throttle at rest).",
    partial(_mode_from_the_air, mode=Mode.LOITER),
)


@CASES.case
def takeoff_outside_guided(c: Client) -> dict:
    """NAV_TAKEOFF in STABILIZE (disarmed): refused."""
    return {"ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M), "mode": c.mode()}


@CASES.case
def takeoff_when_flying(c: Client) -> dict:
    flying = c.take_off()
    return {"flying": flying, "ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M + 10.0)}


@CASES.case
def reposition_by_command_int(c: Client) -> dict:
    """COMMAND_INT DO_REPOSITION 20 m north of where it hovers (GLOBAL_RELATIVE_ALT_INT)."""
    m = c.m
    flying = c.take_off()
    pos = c.latest("GLOBAL_POSITION_INT")
    start = c.latest("LOCAL_POSITION_NED")
    lat = pos.lat + round(20.0 / 111_320.0 * 1e7)
    ack = c.command_int(
        m.MAV_CMD_DO_REPOSITION, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, math.nan, x=lat, y=pos.lon, z=ALT_M
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "ack": ack, "moved_north_m": round(end.x - start.x) // 5 * 5}


@CASES.case
def guided_global_int_target(c: Client) -> dict:
    """SET_POSITION_TARGET_GLOBAL_INT (position only), 20 m east."""
    m = c.m
    flying = c.take_off()
    pos = c.latest("GLOBAL_POSITION_INT")
    start = c.latest("LOCAL_POSITION_NED")
    lon = pos.lon + int(round(20.0 / (111_320.0 * math.cos(math.radians(pos.lat / 1e7))) * 1e7))
    c.link.send(
        m.MAVLink_set_position_target_global_int_message(
            0, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, pos.lat, lon, ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_east_m": round(end.y - start.y) // 5 * 5}


@CASES.case
def velocity_target_local_ned(c: Client) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED with a velocity only, 2 m/s north for 3 s."""
    m = c.m
    flying = c.take_off()
    start = c.latest("LOCAL_POSITION_NED")
    for _ in range(6):
        c.link.send(
            m.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
            )
        )
        c.pump(0.5)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_north_m": round((end.x - start.x) / 5.0) * 5}


@CASES.case
def condition_yaw_in_the_air(c: Client) -> dict:
    flying = c.take_off()
    return {"flying": flying, "ack": c.command(c.m.MAV_CMD_CONDITION_YAW, 90, 30, 1, 0)}


@CASES.case
def land_on_the_ground(c: Client) -> dict:
    """LAND mode while disarmed on the ground."""
    ack = c.set_mode(Mode.LAND)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode(), "armed": c.armed()}


@CASES.case
def change_speed_not_a_number(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_SPEED, 1, math.nan, -1)}


@CASES.case
def command_resent_with_confirmation(c: Client) -> dict:
    """The same DO_SET_MODE sent again with confirmation 1 (a GCS's retry): acknowledged again."""
    m = c.m
    first = c.set_mode(Mode.GUIDED)
    c.link.send(
        m.MAVLink_command_long_message(
            1, 1, m.MAV_CMD_DO_SET_MODE, 1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED), 0, 0, 0, 0, 0
        )
    )
    again = c._ack(m.MAV_CMD_DO_SET_MODE, 2.0)
    c.pump(1.0)
    return {"first": first, "again": again, "mode": c.mode()}


@CASES.case
def arm_in_stabilize_without_rc(c: Client) -> dict:
    """Arming in STABILIZE with no RC: what the vehicle says."""
    ack = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.pump(1.0)
    armed = c.armed()
    if armed:
        c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    return {"ack": ack, "armed": armed}
