"""Conformance cases of the mission, fence and rally lists: upload, download, clear, the current
item, AUTO with and without a mission (`sil.conformance`)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from wire.ardupilot import Mode

from .conformance_link import ALT_M, Client, Family

CASES = Family()


@CASES.case
def mission_clear_and_count(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    got = c.pump(1.0)
    ack = next((x for x in got if x.get_type() == "MISSION_ACK"), None)
    c.link.send(m.MAVLink_mission_request_list_message(1, 1, 0))
    got = c.pump(1.0)
    count = next((x for x in got if x.get_type() == "MISSION_COUNT"), None)
    return {"clear_ack": None if ack is None else int(ack.type), "count": None if count is None else int(count.count)}


@CASES.case
def mission_upload_asks_for_items(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, 2, 0))
    got = c.pump(1.0)
    req = next((x for x in got if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")), None)
    return {"request": None if req is None else req.get_type(), "seq": None if req is None else int(req.seq)}


@CASES.case
def auto_without_a_mission(c: Client) -> dict:
    """AUTO while disarmed on the ground, no mission: entered (it waits)."""
    ack = c.set_mode(Mode.AUTO)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@CASES.case
def mission_start_on_the_ground(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_MISSION_START, 0, 0)}


def _download_count(c: Client, kind: int) -> dict:
    c.link.send(c.m.MAVLink_mission_request_list_message(1, 1, kind))
    got = c.pump(1.0)
    count = next((x for x in got if x.get_type() == "MISSION_COUNT"), None)
    return {"answered": count is not None, "type": None if count is None else int(count.mission_type)}


for _kind, _what in ((1, "fence"), (2, "rally")):
    CASES.variant(
        f"{_what}_download_count",
        f"MISSION_REQUEST_LIST for the {_what} (type {_kind}): its MISSION_COUNT.",
        partial(_download_count, kind=_kind),
    )


def _upload(c: Client, items: list[tuple[int, int, float, float, float]], kind: int = 0) -> dict:
    """MISSION_COUNT, then each item as asked (MISSION_ITEM_INT, frame GLOBAL_RELATIVE_ALT_INT):
    (command, param1, lat deg, lon deg, alt); what was asked and the first MISSION_ACK's type. An
    upload that ends in an error is tried once more, as a ground station does (`_retried`, not
    compared): ArduCopter SITL on a loaded machine has answered a valid fence upload with ERROR."""
    first = _upload_once(c, items, kind)
    if first["ack"] in (None, 0):
        return first
    c.pump(1.0)
    return _upload_once(c, items, kind) | {"_retried": first}


def _upload_once(c: Client, items: list[tuple[int, int, float, float, float]], kind: int) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, len(items), kind))
    asked, ack = [], None
    for _ in range(4 * len(items) + 4):
        got = c.pump(0.2)
        for x in got:
            if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and x.seq < len(items):
                asked.append(int(x.seq))
                cmd, p1, lat, lon, alt = items[x.seq]
                c.link.send(
                    m.MAVLink_mission_item_int_message(
                        1,
                        1,
                        x.seq,
                        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        cmd,
                        0,
                        1,
                        p1,
                        0,
                        0,
                        0,
                        int(round(lat * 1e7)),
                        int(round(lon * 1e7)),
                        alt,
                        kind,
                    )
                )
            elif x.get_type() == "MISSION_ACK" and ack is None:
                # the first ack is the upload's: on a loaded machine ArduCopter re-asks for an item
                # (after 1 s of its time, 0.1 s at x10), the item then goes twice, and the second one,
                # arriving after the upload ended, gets an ERROR ack of its own
                ack = int(x.type)
        if ack is not None:
            break
    return {"asked": sorted(set(asked)), "ack": ack}


def _home(c: Client) -> tuple[float, float]:
    pos = c.latest("GLOBAL_POSITION_INT")
    return pos.lat / 1e7, pos.lon / 1e7


@CASES.case
def mission_upload_and_download(c: Client) -> dict:
    """Three items (takeoff, waypoint 30 m north, RTL) up, then the count and item commands back."""
    m = c.m
    lat, lon = _home(c)
    up = _upload(
        c,
        [
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0),
            (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M),
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat + 30.0 / 111_320.0, lon, ALT_M),
            (m.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0.0, 0.0, 0.0),
        ],
    )
    c.link.send(m.MAVLink_mission_request_list_message(1, 1, 0))
    count = next((x for x in c.pump(1.0) if x.get_type() == "MISSION_COUNT"), None)
    commands = []
    for seq in range(count.count if count is not None else 0):
        c.link.send(m.MAVLink_mission_request_int_message(1, 1, seq, 0))
        item = next((x for x in c.pump(0.5) if x.get_type() == "MISSION_ITEM_INT"), None)
        commands.append(None if item is None else int(item.command))
    c.link.send(m.MAVLink_mission_ack_message(1, 1, 0, 0))
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return up | {"count": None if count is None else int(count.count), "commands": commands}


@CASES.case
def mission_set_current(c: Client) -> dict:
    m = c.m
    lat, lon = _home(c)
    _upload(
        c,
        [
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0),
            (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M),
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat + 30.0 / 111_320.0, lon, ALT_M),
        ],
    )
    ack = c.command(m.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    current = c.latest("MISSION_CURRENT", c.pump(1.5))
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return {"ack": ack, "current": None if current is None else int(current.seq)}


@CASES.case
def mission_set_current_beyond_the_mission(c: Client) -> dict:
    m = c.m
    lat, lon = _home(c)
    _upload(c, [(m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0), (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M)])
    ack = c.command(m.MAV_CMD_DO_SET_MISSION_CURRENT, 9)
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return {"ack": ack}


def _upload_and_clear(c: Client, kind: int, item: Callable[[Client, float, float], tuple]) -> dict:
    lat, lon = _home(c)
    up = _upload(c, [item(c, lat, lon)], kind=kind)
    c.link.send(c.m.MAVLink_mission_clear_all_message(1, 1, kind))
    c.pump(0.5)
    return up


CASES.variant(
    "fence_upload",
    "An inclusion circle of 300 m round home as the fence (MISSION_TYPE_FENCE): asked and acknowledged, then cleared.",
    lambda c: _upload_and_clear(c, 1, lambda c, lat, lon: (c.m.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 300.0, lat, lon, 0.0)),
)


CASES.variant(
    "rally_upload",
    "A rally point 50 m north of home at 20 m (MISSION_TYPE_RALLY): asked and acknowledged, then cleared.",
    lambda c: _upload_and_clear(c, 2, lambda c, lat, lon: (c.m.MAV_CMD_NAV_RALLY_POINT, 0, lat + 50.0 / 111_320.0, lon, 20.0)),
)


@CASES.case
def mission_item_out_of_sequence(c: Client) -> dict:
    """During an upload of two items, item 1 sent before item 0 was asked for: the vehicle keeps asking for 0."""
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, 2, 0))
    c.pump(0.3)
    c.link.send(
        m.MAVLink_mission_item_int_message(
            1, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, ALT_M, 0
        )
    )
    got = c.pump(1.0)
    asked = sorted({int(x.seq) for x in got if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")})
    acks = [int(x.type) for x in got if x.get_type() == "MISSION_ACK"]
    c.pump(8.0)  # let the upload time out
    return {"still_asks_for_0": 0 in asked, "acks": acks}
