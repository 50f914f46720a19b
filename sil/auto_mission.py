"""AUTO: the uploaded mission flown item by item (`AutoMission`, a part of `sil.autopilot.Fleet`).

NAV_TAKEOFF, NAV_WAYPOINT (with its hold time), NAV_LAND (here or at a location), NAV_RETURN_TO_LAUNCH
and DO_CHANGE_SPEED, as ArduCopter flies them; an item that would leave the fence stops the mission
in LOITER. What happened is told through `Vehicle.notices` (MISSION_CURRENT, MISSION_ITEM_REACHED,
STATUSTEXT on the MAVLink side).
"""

from __future__ import annotations

import numpy as np

from wire.ardupilot import Mode

from .autopilot_state import Result, Vehicle
from .mission import DO_CHANGE_SPEED, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_TAKEOFF, NAV_WAYPOINT, Step


class AutoMission:
    """The AUTO half of `sil.autopilot.Fleet`, which supplies the vehicles, the mission altitude and the
    mode changes and fences AUTO uses (`_enter`, `_hold_here`, `_return`, `fence_reason`)."""

    def set_mission(self, i: int, steps: list[Step], total: int, pos_xy: np.ndarray) -> None:
        """A new mission (its steps by seq, item 0 = home left out; `total` items in the list). In AUTO the
        current item starts again from the new list; an empty list ends the mission (hold)."""
        v = self.vehicles[i]
        v.mission, v.mission_total = {s.seq: s for s in steps}, total
        first = min(v.mission, default=0)
        v.mission_seq = v.mission_seq if v.mission_seq in v.mission else first
        v.mission_done = False
        if v.mode == Mode.AUTO:
            self._start_step(v, pos_xy)

    def set_mission_current(self, i: int, seq: int, pos_xy: np.ndarray) -> Result:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: fly item `seq` next (0 = the first, as ArduPilot)."""
        v = self.vehicles[i]
        if not v.mission:
            return Result(False, "set current: no mission")
        seq = min(v.mission) if seq == 0 else seq
        if seq not in v.mission:
            return Result(False, f"set current: no item {seq} (mission has {v.mission_total})")
        v.mission_seq, v.mission_done = seq, False
        v.notices.append(("current", seq))
        if v.mode == Mode.AUTO:
            self._start_step(v, pos_xy)
        return Result(True)

    def _auto(self, i: int, pos_xy: np.ndarray) -> Result:
        """AUTO as ArduCopter enters it: armed, a mission is needed, and on the ground it must start with
        NAV_TAKEOFF ("Missing Takeoff Cmd"); it starts at once (no RC throttle: AUTO_OPTIONS' take off
        without raising the throttle). Disarmed it is entered with or without a mission and waits
        (arming is refused in AUTO, as in ArduCopter, which skips AUTO's checks while disarmed)."""
        v = self.vehicles[i]
        if not v.mission:
            if v.armed:
                return Result(False, "AUTO: no mission uploaded")
            self._enter(v, Mode.AUTO)
            return Result(True)
        if v.mission_done or v.mission_seq not in v.mission:
            v.mission_seq, v.mission_done = min(v.mission), False
        if v.armed and v.alt_m <= 0.0 and v.mission[v.mission_seq].command != NAV_TAKEOFF:
            return Result(False, "AUTO: missing takeoff command")
        self._enter(v, Mode.AUTO)
        v.notices.append(("current", v.mission_seq))
        if v.armed:
            self._start_step(v, pos_xy)
        return Result(True)

    def _start_step(self, v: Vehicle, pos_xy: np.ndarray) -> None:
        """Begin the current item; DO_CHANGE_SPEED items take effect and are passed at once."""
        here = np.array(pos_xy, dtype=np.float64)
        v.hold_left_s, v.land_after, v.climb_first = 0.0, False, False
        v.cruise_mps = v.tuning.wpnav_speed_mps
        step: Step | None = None
        for _ in range(len(v.mission) + 1):  # bounded: every pass moves one item on or returns
            step = v.mission.get(v.mission_seq)
            if step is None:
                self._mission_complete(v, here)
                return
            if step.command != DO_CHANGE_SPEED:
                break
            if step.speed_mps is not None:
                v.speed_limit_mps = None if step.speed_mps < 0 else step.speed_mps
            self._next_item(v)
        if step is None or step.command == DO_CHANGE_SPEED:
            return
        if step.command == NAV_TAKEOFF:
            climb_m = step.alt_m if step.alt_m else self.mission_alt_m
            if climb_m > v.tuning.alt_max_m:
                self._fence_stop(v, here, f"item {step.seq} above FENCE_ALT_MAX")
                return
            v.target_xy, v.target_alt_m = here, max(climb_m, v.alt_m)
            v.climb_first = v.alt_m < climb_m
        elif step.command in (NAV_WAYPOINT, NAV_LAND):
            xy = here if step.xy is None else np.array(step.xy, dtype=np.float64)
            alt = step.alt_m if step.alt_m is not None and step.command == NAV_WAYPOINT else None
            why = self.fence_reason(v.index, xy) or (
                "above FENCE_ALT_MAX" if alt is not None and alt > v.tuning.alt_max_m else ""
            )
            if why:
                self._fence_stop(v, here, f"item {step.seq} {why}")
                return
            v.target_xy = xy
            if alt is not None:
                v.target_alt_m = alt
            if step.command == NAV_LAND:
                v.land_after = True
                if step.xy is None:
                    v.target_alt_m = 0.0
        elif step.command == NAV_RETURN_TO_LAUNCH:
            self._return(v, here)
            v.cruise_mps = None  # RTL flies at v, as a failsafe RTL does

    def _auto_progress(self, v: Vehicle, pos: np.ndarray, dt_s: float) -> None:
        step = v.mission.get(v.mission_seq)
        if step is None or v.mission_done or (not v.armed and step.command != NAV_LAND):
            return
        there = v.target_xy is not None and bool(np.array_equal(pos, v.target_xy)) and v.alt_m == v.target_alt_m
        if step.command == NAV_TAKEOFF:
            done = not v.climb_first and v.alt_m == v.target_alt_m
        elif step.command == NAV_LAND:
            if v.land_after and there and v.target_alt_m != 0.0:
                v.target_alt_m = 0.0  # over the landing point: descend
            done = not v.armed
        elif step.command == NAV_WAYPOINT:
            if not there:
                return
            if v.hold_left_s == 0.0 and step.hold_s > 0:
                v.hold_left_s = step.hold_s
            v.hold_left_s -= dt_s
            done = v.hold_left_s <= 1e-9
        else:
            done = there
        if done:
            v.notices.append(("reached", step.seq))
            self._next_item(v)
            if v.armed:
                self._start_step(v, pos)
            elif v.mission_seq not in v.mission:  # landed by the last item
                self._mission_complete(v, pos)

    def _next_item(self, v: Vehicle) -> None:
        later = [s for s in v.mission if s > v.mission_seq]
        v.mission_seq = min(later) if later else v.mission_total
        if later:
            v.notices.append(("current", v.mission_seq))

    def _mission_complete(self, v: Vehicle, pos: np.ndarray) -> None:
        """Past the last item: hold where it is, in AUTO (ArduCopter's mission-complete loiter)."""
        v.mission_done = True
        v.mission_seq = max(v.mission, default=0)
        if v.armed and v.alt_m > 0.0:
            self._hold_here(v, pos)
        v.notices += [("current", v.mission_seq), ("text", "mission complete")]

    def _fence_stop(self, v: Vehicle, pos: np.ndarray, why: str) -> None:
        """AUTO would leave the fence: the mission stops and the vehicle holds in LOITER."""
        self._enter(v, Mode.LOITER)
        self._hold_here(v, pos)
        v.notices.append(("text", f"geofence: {why}: LOITER"))
