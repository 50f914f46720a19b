"""The MAVLink mission microservice of one emulated autopilot: mission, fence and rally lists.

Pure: no MAVLink encoder and no clock. `sil.vehicle.MavlinkFleet` decodes the frames, calls a
`MissionStore` (one per vehicle) with the simulated time, and encodes what it returns (`Request`,
`Ack`, `Count`, `ItemOut`). Each mission type (MISSION 0, FENCE 1, RALLY 2) has its own list and its
own transfer, as ArduPilot keeps them (one `MissionItemProtocol` per type).

Upload (the spec's, https://mavlink.io/en/services/mission.html): MISSION_COUNT -> MISSION_REQUEST_INT
for seq 0..n-1 (each item validated on arrival) -> MISSION_ACK; a request not answered within
`RETRY_S` of simulated time is sent again, up to `MAX_RETRIES` times, then the upload is cancelled
(MISSION_ACK OPERATION_CANCELLED), the list as it was. The new list replaces the old one only when
the last item arrived (an upload that fails leaves the old list in force). Download: MISSION_COUNT
then MISSION_ITEM_INT for each request, answered without state (a GCS may re-request any item).
Partial write (MISSION_WRITE_PARTIAL_LIST) replaces items start..end of the list in force.

Item numbers are the spec's (`MAV_MISSION_RESULT`, `MAV_CMD`, `MAV_FRAME`), copied here so that the
module needs no dialect.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np


class MissionType(IntEnum):
    MISSION = 0
    FENCE = 1
    RALLY = 2


class Result(IntEnum):
    """MAV_MISSION_RESULT."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


# MAV_CMD numbers of the items the emulation takes
NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF = 16, 20, 21, 22
DO_CHANGE_SPEED = 178
FENCE_RETURN_POINT, FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION = 5000, 5001, 5002
FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION = 5003, 5004
RALLY_POINT = 5100
NAV_COMMANDS = (NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF)
"""What AUTO flies (DO_CHANGE_SPEED changes the speed of the legs after it)."""
COMMANDS = {
    MissionType.MISSION: (*NAV_COMMANDS, DO_CHANGE_SPEED),
    MissionType.FENCE: (
        FENCE_RETURN_POINT,
        FENCE_POLYGON_INCLUSION,
        FENCE_POLYGON_EXCLUSION,
        FENCE_CIRCLE_INCLUSION,
        FENCE_CIRCLE_EXCLUSION,
    ),
    MissionType.RALLY: (RALLY_POINT,),
}
LOCATION_FREE = (NAV_RETURN_TO_LAUNCH, DO_CHANGE_SPEED)
"""Commands without a location: any frame (QGC sends them in MAV_FRAME_MISSION)."""
# MAV_FRAME: GLOBAL, GLOBAL_RELATIVE_ALT, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT, _INT
GLOBAL_FRAMES = (0, 3, 5, 6, 10, 11)
AMSL_FRAMES = (0, 5)
CAPACITY = {MissionType.MISSION: 700, MissionType.FENCE: 100, MissionType.RALLY: 20}
"""Items each list holds (ArduCopter's storage holds about as many); more is MAV_MISSION_NO_SPACE."""
RETRY_S = 1.5
"""Simulated seconds the vehicle waits for an item before it requests it again (the spec's 1500 ms)."""
MAX_RETRIES = 5
"""Requests sent again before the upload is given up (MISSION_ACK OPERATION_CANCELLED)."""

Partner = tuple[int, int]
"""(system id, component id) of the ground station in a transfer."""


@dataclass(frozen=True)
class Item:
    """A stored item in MISSION_ITEM_INT form: x/y in degE7 for global frames (m x 1e4 otherwise)."""

    seq: int
    frame: int
    command: int
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MissionType.MISSION
    current: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7


@dataclass(frozen=True)
class Request:
    mission_type: int
    seq: int
    to: Partner


@dataclass(frozen=True)
class Ack:
    mission_type: int
    result: Result
    to: Partner
    reason: str = ""
    """Told by STATUSTEXT too when not empty."""


@dataclass(frozen=True)
class Count:
    mission_type: int
    count: int
    to: Partner


@dataclass(frozen=True)
class ItemOut:
    item: Item
    to: Partner
    as_int: bool = True
    """False: answer a legacy MISSION_REQUEST with a MISSION_ITEM (float lat/lon)."""


Out = Request | Ack | Count | ItemOut


@dataclass
class Upload:
    partner: Partner
    start: int  # first seq requested (0, or a partial write's start)
    end: int  # last seq requested
    items: list[Item]  # the list being built (a copy of the one in force for a partial write)
    next_seq: int
    asked_s: float
    retries: int = 0


def check_item(item: Item) -> tuple[Result, str]:
    """An item as it arrives: the command and frame this emulation flies, a location that is one."""
    t = MissionType(item.mission_type)
    if t == MissionType.MISSION and item.seq == 0:
        return Result.ACCEPTED, ""  # ArduPilot's item 0 is home: stored, never flown
    if item.command not in COMMANDS[t]:
        return Result.UNSUPPORTED, f"{t.name.lower()} item {item.seq}: command {item.command} not emulated"
    speed_ok = (math.isfinite(item.param2) and 0 < item.param2 <= 20) or item.param2 in (-1, -2)
    if item.command == DO_CHANGE_SPEED and not speed_ok:
        return Result.INVALID, f"item {item.seq}: speed {item.param2:.4g} m/s outside (0, 20]"
    if item.command in LOCATION_FREE:
        return Result.ACCEPTED, ""
    if item.frame not in GLOBAL_FRAMES:
        return Result.UNSUPPORTED_FRAME, f"item {item.seq}: frame {item.frame} is not a global frame"
    if abs(item.x) > 900_000_000:
        return Result.INVALID_PARAM5_X, f"item {item.seq}: latitude {item.lat_deg:.7g} out of range"
    if abs(item.y) > 1_800_000_000:
        return Result.INVALID_PARAM6_Y, f"item {item.seq}: longitude {item.lon_deg:.7g} out of range"
    if not math.isfinite(item.z):
        return Result.INVALID_PARAM7, f"item {item.seq}: altitude is not a number"
    if item.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION) and not item.param1 >= 3:
        return Result.INVALID_PARAM1, f"fence item {item.seq}: a polygon needs >= 3 vertices"
    if item.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION) and not item.param1 > 0:
        return Result.INVALID_PARAM1, f"fence item {item.seq}: circle radius must be > 0 m"
    return Result.ACCEPTED, ""


def check_list(mission_type: int, items: list[Item]) -> tuple[Result, str]:
    """A whole list: a fence's polygons are runs of vertices, as many as each vertex's param1 says."""
    if mission_type != MissionType.FENCE:
        return Result.ACCEPTED, ""
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
            n = int(it.param1)
            run = items[i : i + n]
            if len(run) < n or any(r.command != it.command or int(r.param1) != n for r in run):
                return Result.INVALID, f"fence item {it.seq}: polygon of {n} vertices is incomplete"
            i += n
        else:
            i += 1
    return Result.ACCEPTED, ""


@dataclass
class MissionStore:
    """The three lists of one vehicle and their transfers (at most one upload per type)."""

    lists: dict[int, list[Item]] = field(default_factory=lambda: {t: [] for t in MissionType})
    uploads: dict[int, Upload] = field(default_factory=dict)
    changed: set[int] = field(default_factory=set)
    """Types whose list changed since the caller last looked (the caller clears it)."""

    # --- upload -----------------------------------------------------------------------------------
    def count(self, mission_type: int, n: int, partner: Partner, now_s: float) -> list[Out]:
        t = _type(mission_type)
        if t is None:
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        up = self.uploads.get(t)
        if up is not None and up.partner != partner:
            # ArduPilot: one ground station at a time; the other one's upload goes on
            return [Ack(t, Result.DENIED, partner, f"{t.name.lower()} upload from another station in progress")]
        if n > CAPACITY[t]:
            self.uploads.pop(t, None)
            return [Ack(t, Result.NO_SPACE, partner, f"{t.name.lower()}: {n} items, room for {CAPACITY[t]}")]
        if n <= 0:  # an empty upload clears the list
            self.uploads.pop(t, None)
            self._replace(t, [])
            return [Ack(t, Result.ACCEPTED, partner)]
        self.uploads[t] = Upload(partner, 0, n - 1, [], 0, now_s)  # a repeated COUNT restarts
        return [Request(t, 0, partner)]

    def write_partial(self, mission_type: int, start: int, end: int, partner: Partner, now_s: float) -> list[Out]:
        t = _type(mission_type)
        if t is None:
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        have = self.lists[t]
        end = len(have) - 1 if end == -1 else end
        if not 0 <= start <= end < len(have):
            return [Ack(t, Result.INVALID_SEQUENCE, partner, f"partial write {start}..{end}: the list has {len(have)} items")]
        if t in self.uploads and self.uploads[t].partner != partner:
            return [Ack(t, Result.DENIED, partner, f"{t.name.lower()} upload from another station in progress")]
        self.uploads[t] = Upload(partner, start, end, list(have), start, now_s)
        return [Request(t, start, partner)]

    def item(
        self, item: Item, partner: Partner, now_s: float, extra: Callable[[Item], tuple[Result, str]] | None = None
    ) -> list[Out]:
        """An uploaded item; `extra` checks what this module cannot (an altitude against home's)."""
        t = _type(item.mission_type)
        if t is None:
            return [Ack(item.mission_type, Result.UNSUPPORTED, partner, f"mission type {item.mission_type} not emulated")]
        up = self.uploads.get(t)
        if up is None or up.partner != partner:
            return [Ack(t, Result.ERROR, partner, f"{t.name.lower()} item {item.seq}: no upload in progress")]
        if item.seq == up.next_seq - 1 and item.seq >= up.start:
            return []  # a copy of the last one (its answer crossed our request): nothing to do
        if item.seq != up.next_seq:  # refused, and the upload goes on: asked again at once, as ArduCopter does
            return [
                Ack(t, Result.INVALID_SEQUENCE, partner, f"{t.name.lower()} item {item.seq}: expected {up.next_seq}"),
                Request(t, up.next_seq, partner),
            ]
        result, why = check_item(item)
        if result == Result.ACCEPTED and extra is not None:
            result, why = extra(item)
        if result != Result.ACCEPTED:
            del self.uploads[t]  # the upload ends on the first bad item; the list in force stays
            return [Ack(t, result, partner, why)]
        item = replace(item, current=0)
        if item.seq < len(up.items):  # a partial write replaces the item
            up.items[item.seq] = item
        else:
            up.items.append(item)
        up.next_seq, up.asked_s, up.retries = item.seq + 1, now_s, 0
        if up.next_seq <= up.end:
            return [Request(t, up.next_seq, partner)]
        del self.uploads[t]
        result, why = check_list(t, up.items)
        if result != Result.ACCEPTED:
            return [Ack(t, result, partner, why)]
        self._replace(t, up.items)
        return [Ack(t, Result.ACCEPTED, partner)]

    def ack(self, mission_type: int, result: int, partner: Partner) -> list[Out]:
        """A MISSION_ACK from the ground station: during an upload it ends it (a cancel); otherwise it
        closes a download, which needs no state."""
        t = _type(mission_type)
        up = self.uploads.get(t) if t is not None else None
        if up is not None and up.partner == partner:
            del self.uploads[t]  # type: ignore[arg-type]
        return []

    def tick(self, now_s: float) -> list[Out]:
        """Re-requests of items that did not come, and the uploads given up."""
        out: list[Out] = []
        for t, up in list(self.uploads.items()):
            if now_s - up.asked_s < RETRY_S - 1e-9:
                continue
            if up.retries >= MAX_RETRIES:
                del self.uploads[t]
                out.append(
                    Ack(
                        t,
                        Result.OPERATION_CANCELLED,
                        up.partner,
                        f"{MissionType(t).name.lower()} upload: no item {up.next_seq}, cancelled",
                    )
                )
                continue
            up.retries += 1
            up.asked_s = now_s
            out.append(Request(t, up.next_seq, up.partner))
        return out

    # --- download and the rest --------------------------------------------------------------------
    def request_list(self, mission_type: int, partner: Partner) -> list[Out]:
        t = _type(mission_type)
        if t is None:
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        return [Count(t, len(self.lists[t]), partner)]

    def request(self, mission_type: int, seq: int, partner: Partner, as_int: bool = True) -> list[Out]:
        t = _type(mission_type)
        if t is None:
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        items = self.lists[t]
        if not 0 <= seq < len(items):
            return [Ack(t, Result.INVALID_SEQUENCE, partner, f"{t.name.lower()} item {seq}: list has {len(items)}")]
        return [ItemOut(items[seq], partner, as_int)]

    def request_partial(self, mission_type: int, start: int, end: int, partner: Partner) -> list[Out]:
        """MISSION_REQUEST_PARTIAL_LIST: the items start..end (end -1: to the last) sent at once."""
        t = _type(mission_type)
        if t is None:
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        items = self.lists[t]
        end = len(items) - 1 if end == -1 else end
        if not 0 <= start <= end < len(items):
            return [Ack(t, Result.INVALID_SEQUENCE, partner, f"partial list {start}..{end}: list has {len(items)}")]
        return [ItemOut(it, partner) for it in items[start : end + 1]]

    def clear(self, mission_type: int, partner: Partner) -> list[Out]:
        t = _type(mission_type)
        if t is None:
            if mission_type == 255:  # MAV_MISSION_TYPE_ALL
                for k in MissionType:
                    self.uploads.pop(k, None)
                    self._replace(k, [])
                return [Ack(mission_type, Result.ACCEPTED, partner)]
            return [Ack(mission_type, Result.UNSUPPORTED, partner, f"mission type {mission_type} not emulated")]
        self.uploads.pop(t, None)
        self._replace(t, [])
        return [Ack(t, Result.ACCEPTED, partner)]

    def _replace(self, t: int, items: list[Item]) -> None:
        self.lists[t] = [replace(it, seq=k) for k, it in enumerate(items)]
        self.changed.add(t)


def _type(mission_type: int) -> MissionType | None:
    try:
        return MissionType(mission_type)
    except ValueError:
        return None


# --- what the lists mean, in the local frame (x east, y north, metres) --------------------------------
ToLocal = Callable[[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Zones:
    """An uploaded fence in the local frame, ArduPilot's semantics: a point must lie inside every
    inclusion zone and outside every exclusion zone."""

    include_polygons: tuple[np.ndarray, ...] = ()
    exclude_polygons: tuple[np.ndarray, ...] = ()
    include_circles: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius) m
    exclude_circles: tuple[tuple[float, float, float], ...] = ()

    @classmethod
    def from_items(cls, items: list[Item], to_local: ToLocal) -> Zones:
        inc_p: list[np.ndarray] = []
        exc_p: list[np.ndarray] = []
        inc_c: list[tuple[float, float, float]] = []
        exc_c: list[tuple[float, float, float]] = []
        i = 0
        while i < len(items):
            it = items[i]
            if it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
                n = int(it.param1)
                poly = np.array([to_local(v.lat_deg, v.lon_deg) for v in items[i : i + n]], dtype=np.float64)
                (inc_p if it.command == FENCE_POLYGON_INCLUSION else exc_p).append(poly)
                i += n
                continue
            if it.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION):
                x, y = to_local(it.lat_deg, it.lon_deg)
                (inc_c if it.command == FENCE_CIRCLE_INCLUSION else exc_c).append((x, y, float(it.param1)))
            i += 1
        return cls(tuple(inc_p), tuple(exc_p), tuple(inc_c), tuple(exc_c))

    @property
    def empty(self) -> bool:
        return not (self.include_polygons or self.exclude_polygons or self.include_circles or self.exclude_circles)

    def violation(self, xy: np.ndarray) -> str:
        """Why the point lies outside the fence ('' = inside)."""
        x, y = float(xy[0]), float(xy[1])
        for k, poly in enumerate(self.include_polygons):
            if not _in_polygon(x, y, poly):
                return f"outside inclusion polygon {k}"
        for k, (cx, cy, r) in enumerate(self.include_circles):
            if math.hypot(x - cx, y - cy) > r:
                return f"outside inclusion circle {k}"
        for k, poly in enumerate(self.exclude_polygons):
            if _in_polygon(x, y, poly):
                return f"in exclusion polygon {k}"
        for k, (cx, cy, r) in enumerate(self.exclude_circles):
            if math.hypot(x - cx, y - cy) < r:
                return f"in exclusion circle {k}"
        return ""


def _in_polygon(x: float, y: float, poly: np.ndarray) -> bool:
    """Even-odd ray casting (a point on an edge may fall either way)."""
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


@dataclass(frozen=True)
class Step:
    """A mission item as AUTO flies it: target in the local frame (None = where the vehicle is), height
    above home (None = keep), the hold at a waypoint, the speed a DO_CHANGE_SPEED sets."""

    seq: int
    command: int
    xy: tuple[float, float] | None = None
    alt_m: float | None = None
    hold_s: float = 0.0
    speed_mps: float | None = None
