"""The MAVLink side of the mission / fence / rally microservice: MISSION_* frames in, the pure state
machine of `sil.mission` in between, its answers packed out, and a list that changed handed to the
autopilot (the mission AUTO flies, the uploaded fence, the rally points). Also ArduPilot's guided
waypoint, a MISSION_ITEM with current = 2 or 3."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from wire.ardupilot import Mode

from . import guided, telemetry
from . import mission as ms
from .autopilot_state import Refusal, Result
from .fleet_view import FleetView


def item_from(msg) -> ms.Item:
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


def mission_item(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """An upload's MISSION_ITEM(_INT), or ArduPilot's guided waypoint (MAVProxy `guided`, Mission Planner
    "fly to here"): current = 2 flies there in GUIDED, current = 3 changes the altitude only; answered
    with MISSION_ACK."""
    m = mf.m
    mission_type = getattr(msg, "mission_type", m.MAV_MISSION_TYPE_MISSION)
    if msg.current not in (2, 3) or mission_type != m.MAV_MISSION_TYPE_MISSION:  # an upload's item
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        outs = mf.missions[u].item(item_from(msg), partner, now_s, lambda it: check_height(mf, it))
        return mission_out(mf, u, outs) + apply_lists(mf, u, pos_xy)
    res = _guided_waypoint(mf, u, msg, pos_xy)

    def ack(result: int) -> bytes:
        return mf._pack(u, m.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    if res.ok:
        return [ack(m.MAV_MISSION_ACCEPTED)]
    mf.links[u].stats.rejected_commands += 1
    mf.links[u].stats.geofence_refusals += res.kind is Refusal.GEOFENCE
    return [ack(m.MAV_MISSION_ERROR), mf.statustext(u, res.reason)]


def _guided_waypoint(mf: FleetView, u: int, msg, pos_xy: np.ndarray) -> Result:
    m, v = mf.m, mf.fleet.vehicles[u]
    if msg.current == 3:  # change the altitude of the current target
        above_home_m, why = guided.height(mf, msg.frame, msg.z)
        if above_home_m is None and not why:
            why = "change altitude: no altitude given"
        if why:
            return Result(False, why)
        here_xy = v.target_xy if v.target_xy is not None else np.array(pos_xy, dtype=np.float64)
        return mf.fleet.goto(u, here_xy, above_home_m, speed_mps=mf._cruise(u))
    if msg.command != m.MAV_CMD_NAV_WAYPOINT:
        return Result(False, f"guided waypoint: command {msg.command} is not NAV_WAYPOINT")
    if v.mode != Mode.GUIDED:
        return Result(False, f"guided waypoint needs GUIDED (mode is {v.mode.name})")
    scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
    return guided.global_goto(mf, u, msg.frame, msg.x / scale, msg.y / scale, msg.z, pos_xy)


StoreCall = Callable[[ms.MissionStore, int, Any, tuple[int, int], float], list[ms.Out]]
_STORE_CALLS: dict[str, StoreCall] = {
    "MISSION_COUNT": lambda store, kind, msg, partner, now_s: store.count(kind, msg.count, partner, now_s),
    "MISSION_WRITE_PARTIAL_LIST": lambda store, kind, msg, partner, now_s: store.write_partial(
        kind, msg.start_index, msg.end_index, partner, now_s
    ),
    "MISSION_REQUEST_LIST": lambda store, kind, msg, partner, now_s: store.request_list(kind, partner),
    "MISSION_REQUEST_INT": lambda store, kind, msg, partner, now_s: store.request(kind, msg.seq, partner, as_int=True),
    "MISSION_REQUEST": lambda store, kind, msg, partner, now_s: store.request(kind, msg.seq, partner, as_int=False),
    "MISSION_REQUEST_PARTIAL_LIST": lambda store, kind, msg, partner, now_s: store.request_partial(
        kind, msg.start_index, msg.end_index, partner
    ),
    "MISSION_CLEAR_ALL": lambda store, kind, msg, partner, now_s: store.clear(kind, partner),
    "MISSION_ACK": lambda store, kind, msg, partner, now_s: store.ack(kind, msg.type, partner),
}
"""The list-protocol messages, each as its call on the vehicle's `MissionStore`."""


def list_message(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    partner = (msg.get_srcSystem(), msg.get_srcComponent())
    kind = getattr(msg, "mission_type", ms.MissionType.MISSION)
    outs = _STORE_CALLS[msg.get_type()](mf.missions[u], kind, msg, partner, now_s)
    return mission_out(mf, u, outs) + apply_lists(mf, u, pos_xy)


def set_current(mf: FleetView, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
    """MISSION_SET_CURRENT: answered with MISSION_CURRENT, as ArduPilot does."""
    res = mf.fleet.set_mission_current(u, msg.seq, pos_xy)
    if not res.ok:
        return mf._reject(u, res.reason)
    v = mf.fleet.vehicles[u]
    v.notices[:] = [n for n in v.notices if n[0] != "current"]
    return [mf._pack(u, telemetry.message(mf, u, "MISSION_CURRENT", now_s, pos_xy, 0.0, 0.0, -1, math.nan))]


def mission_out(mf: FleetView, u: int, outs: list[ms.Out]) -> list[bytes]:
    """The store's answers as frames (a refused upload's reason also as STATUSTEXT)."""
    m, frames = mf.m, []
    for o in outs:
        if isinstance(o, ms.Request):
            frames.append(mf._pack(u, m.MAVLink_mission_request_int_message(*o.to, o.seq, o.mission_type)))
        elif isinstance(o, ms.Count):
            frames.append(mf._pack(u, m.MAVLink_mission_count_message(*o.to, o.count, o.mission_type)))
        elif isinstance(o, ms.Ack):
            frames.append(mf._pack(u, m.MAVLink_mission_ack_message(*o.to, int(o.result), o.mission_type)))
            if o.reason:
                mf.links[u].stats.rejected_commands += 1
                frames.append(mf.statustext(u, o.reason[:50]))
        else:
            it = o.item
            x: float  # degE7 (int) for MISSION_ITEM_INT, degrees or m for MISSION_ITEM
            y: float
            if o.as_int:
                make, x, y = m.MAVLink_mission_item_int_message, it.x, it.y
            else:
                scale = 1e7 if it.frame in ms.GLOBAL_FRAMES else 1e4
                make, x, y = m.MAVLink_mission_item_message, it.x / scale, it.y / scale
            fields = (it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4)
            frames.append(mf._pack(u, make(*o.to, *fields, x, y, it.z, it.mission_type)))
    return frames


def check_height(mf: FleetView, item: ms.Item) -> tuple[ms.Result, str]:
    """A mission location's altitude against home's (at or below the ground is refused)."""
    if (
        item.mission_type != ms.MissionType.MISSION
        or item.seq == 0
        or item.command in ms.LOCATION_FREE
        or item.command == ms.NAV_LAND
    ):
        return ms.Result.ACCEPTED, ""
    _height, why = guided.height(mf, item.frame, item.z)
    return (ms.Result.INVALID_PARAM7, f"item {item.seq}: {why}") if why else (ms.Result.ACCEPTED, "")


def apply_lists(mf: FleetView, u: int, pos_xy: np.ndarray) -> list[bytes]:
    """A list that changed takes effect: the mission AUTO flies, the fence, the rally points."""
    store, v = mf.missions[u], mf.fleet.vehicles[u]
    for kind in sorted(store.changed):
        items = store.lists[kind]
        if kind == ms.MissionType.MISSION:
            mf.fleet.set_mission(u, [_step(mf, it) for it in items[1:]], len(items), pos_xy)
        elif kind == ms.MissionType.FENCE:
            v.tuning.zones = ms.Zones.from_items(items, mf.home.to_local)
        else:
            v.tuning.rally_xy = tuple(mf.home.to_local(it.lat_deg, it.lon_deg) for it in items)
    store.changed.clear()
    return []


def _step(mf: FleetView, it: ms.Item) -> ms.Step:
    if it.command in ms.LOCATION_FREE:
        return ms.Step(it.seq, it.command, speed_mps=it.param2 if it.command == ms.DO_CHANGE_SPEED else None)
    xy = None if it.x == 0 and it.y == 0 else mf.home.to_local(it.lat_deg, it.lon_deg)
    above_home_m, _ = guided.height(mf, it.frame, it.z)
    hold = it.param1 if it.command == ms.NAV_WAYPOINT and math.isfinite(it.param1) and it.param1 > 0 else 0.0
    return ms.Step(it.seq, it.command, xy, above_home_m, hold)


HANDLERS = {name: list_message for name in _STORE_CALLS} | {
    "MISSION_SET_CURRENT": set_current,
    "MISSION_ITEM": mission_item,
    "MISSION_ITEM_INT": mission_item,
}
"""Message name -> handler for the mission microservice's messages."""
