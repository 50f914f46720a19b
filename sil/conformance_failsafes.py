"""Conformance cases of the failsafes (companion loss, battery) and the uploaded fence; each leaves
what only a reboot clears or restores what it changed (`sil.conformance`)."""

from __future__ import annotations

from .conformance_link import ALT_M, Client, Family

CASES = Family()


def _after_failsafe(c: Client, within_s: float, since: int) -> dict:
    """Watch for `within_s`: the first mode the vehicle left GUIDED for, whether a STATUSTEXT came
    since the failsafe's cause (`since`: the length of `c.heard` then), and what the HEARTBEAT then
    says of its state."""
    m, t, left = c.m, 0.0, None
    before = since
    while t < within_s and left is None:
        c.pump(0.5)
        t += 0.5
        if c.mode() != "GUIDED":
            left = c.mode()
    c.pump(2.0)
    hb = c.latest("HEARTBEAT")
    return {
        "mode": left or c.mode(),
        "armed": c.armed(),
        "critical": hb is not None and hb.system_status == m.MAV_STATE_CRITICAL,
        "said_why": any(x.get_type() == "STATUSTEXT" for x in c.heard[before:]),
    }


@CASES.case
def companion_never_heard_is_no_failsafe(c: Client) -> dict:
    """The companion-loss failsafe armed, but no companion ever heard: the vehicle stays in GUIDED.
    (Before `companion_loss_in_guided`: once ArduCopter has heard the companion, its failsafe is live.)"""
    c.link.companion_failsafe(5.0)
    c.pump(0.5)
    if not c.take_off():
        return {"took_off": False}
    out = _after_failsafe(c, 8.0, len(c.heard))
    c.link.companion_failsafe(0.0)
    return out


@CASES.case
def companion_loss_in_guided(c: Client) -> dict:
    """Hovering in GUIDED with the companion-loss failsafe armed (5 s), the companion computer's
    heartbeats stop after 3 s: the vehicle returns home within the timeout and a second or two."""
    m = c.m

    def companion_speaks(beats: int) -> None:
        for _ in range(beats):
            c.link.send_as_companion(
                m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3)
            )
            c.pump(0.5)

    c.link.companion_failsafe(5.0)
    c.pump(0.5)
    if not c.take_off():
        return {"took_off": False}
    companion_speaks(6)
    silent = _after_failsafe(c, 12.0, len(c.heard))
    companion_speaks(4)  # it comes back: ArduCopter clears its failsafe only then (or arms no more)
    c.link.companion_failsafe(0.0)
    return silent


def _fence_circle(c: Client, radius_m: float, enable: bool) -> None:
    c.param_set("FENCE_RADIUS", radius_m)
    c.param_set("FENCE_ENABLE", 1.0 if enable else 0.0)


@CASES.case
def guided_target_beyond_the_fence(c: Client) -> dict:
    """The circular fence at 50 m round home enabled, a GUIDED target 100 m north: how far north the
    vehicle is after 20 s (to 10 m) and the mode."""
    m = c.m
    if not c.take_off():
        return {"took_off": False}
    _fence_circle(c, 50.0, True)
    c.pump(1.0)
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 100.0, 0.0, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(20.0)
    pos = c.latest("LOCAL_POSITION_NED")
    out = {"mode": c.mode(), "north_m": None if pos is None else round(pos.x / 10.0) * 10}
    _fence_circle(c, 300.0, False)
    return out


@CASES.case
def fence_enabled_while_outside(c: Client) -> dict:
    """Flown 80 m north with the fence off, then the 50 m circle enabled: the breach's action."""
    m = c.m
    if not c.take_off():
        return {"took_off": False}
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 80.0, 0.0, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.wait_for(lambda: (p := c.latest("LOCAL_POSITION_NED")) is not None and p.x > 78.0, 40.0)
    since = len(c.heard)
    _fence_circle(c, 50.0, True)
    out = _after_failsafe(c, 10.0, since)
    _fence_circle(c, 300.0, False)
    return out


# the last case: ArduCopter latches a battery failsafe until it reboots
@CASES.failsafe
def battery_failsafe_in_guided(c: Client) -> dict:
    """Hovering in GUIDED, the battery falls to 10 % (below the 15 % failsafe level, above the
    critical 5 %): the vehicle returns home (RTL), says why, and its HEARTBEAT says CRITICAL."""
    if not c.take_off():
        return {"took_off": False}
    since = len(c.heard)
    c.link.set_battery(0.10)
    return _after_failsafe(c, 10.0, since)
