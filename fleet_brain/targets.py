"""Target-level actions: a UAV picks where to go next, a move rule flies it there over several slots.

A target is one of the layout's sensors (index 0..S-1) or the charging area (index S). The move
rule is the compass move that heads most directly at the target (a straight line in the
octagonal metric, as an autopilot flying to a guided waypoint in compass steps); a sensor target
is reached on entering its collection disc (less a margin), the charging area on entering it.
A UAV decides again when it reaches its target (or serves it: the age table shows it served while
the UAV is near it), when the target is no longer allowed, or after `max_slots`. A teammate that
serves the target from afar does not count: on a shared tour that is the UAV ahead serving what the
one behind heads for next, and a follower that moved on there would close up on it until the two
fly as one (docs/results.md, "Design rules, measured"). On the way to a target it may fly a route
first (the bends of the tour it follows); a UAV joining the tour flies its entry route and then to
its entry sensor without deciding.

The energy guard (`fleet_brain.safety.EnergyGuard`) is part of the rule, not of the policy: a UAV
whose battery only covers the way home plus the reserve is sent home; at home it may pick among
the sensors inside the charging area (or stay), until recharged. With `afford = "trip"` sensors it
could not reach and still get home from are masked out as well. Everything here is numpy over (B, U) batches; the batched
env's wrapper, the evaluation and the policy runtime (with B = 1) run the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .safety import EnergyGuard, EnergyGuardConfig
from .track import MOVES

SERVED_NEAR_M = 10.0
"""A target sensor shown served counts as this UAV's own visit within the comm range plus this (a
runtime's position estimate is off by metres); beyond it a teammate served it."""
CONFIRM_SLOTS = 5
"""`decide_mask(confirm_served=True)`: slots in reach after which a sensor counts as reached even
without the age table's confirmation (a lost table must not keep a UAV there for good)."""


DECIDE_CAUSES = ("", "no target", "reached", "served", "charged", "not allowed", "timeout", "guard")
"""`TargetLayer.cause` codes: why a UAV decided in the last `decide_mask` ("" = it did not; the
first that holds, in this order)."""


TOURS = ("tspn", "cycle", "best")
"""The kinds of shared tour (`TargetConfig.tour`)."""


@dataclass(frozen=True)
class TargetConfig:
    max_slots: int = 150
    """A UAV decides again after at most this many slots on one target."""
    arrive_margin_m: float = 2.0
    """A sensor counts as reached this far inside its collection disc."""
    touch_margin_m: float = 3.0
    """Each sensor is flown at through its touch point on the shared tour, this far inside its
    collection disc (the compass path strays a little from the straight line)."""
    area_margin_m: float = 4.0
    """Touch points stay this far inside the flight area."""
    tour: str = "tspn"
    """The fleet's shared tour: "tspn" (a TSP-with-neighbourhoods cycle through the collection
    discs; milliseconds), "cycle" (the order in which `heuristic:cycle`'s plan reaches the discs,
    its bends and its entry routes; seconds per layout) or "best" (the tours of the planner's
    `tour_plans` best plans and the TSPN tour both ways, each also with `tour_entries` entry
    choices, the one on which the tour teacher flies best in the model; ~10 s per layout)."""
    tour_entries: int = 3
    """"best": entry choices (the join formula's best) tried on each candidate tour."""
    tour_plans: int = 12
    """"best": the cycle planner's best plans (by its join formula) whose tours are candidates."""
    afford: str = "guard"
    """Which sensors a UAV with energy to spare may choose: "guard" (any; the guard cuts in when
    the spare is gone, mid-leg if need be, as it does for `heuristic:cycle`) or "trip" (only those
    it can fly to and still get home from: fewer aborted legs, but UAVs go home early, which
    costs more than it saves at eta_le = 0.10)."""
    tour_runs: int = 2
    """LKH runs per ordering of the shared tour (more: a few metres shorter, slower resets)."""
    tour_rounds: int = 2
    """Re-orderings of the tour's touch points."""
    stay_slots: int = 6
    """Choosing the charging area while inside it shuttles there this many slots, then decides."""
    replan_after_loss: bool = True
    """After a loss, the survivors take a new tour planned from the state they are in (positions,
    batteries, ages; `planning.replan`) when the driver has a replanner; else, and without one,
    they re-space on the old tour (`fleet_brain.respace`)."""
    respace_after_replan: bool = False
    """After a re-plan, also give the survivors the waits that even out their gaps on the new tour
    (`fleet_brain.respace`), where they do not raise the first round's peak."""
    guard: EnergyGuardConfig = EnergyGuardConfig()
    """The energy safety rule."""

    @classmethod
    def from_dict(cls, d: dict) -> TargetConfig:
        """From `dataclasses.asdict` output (checkpoints, manifests), validated."""
        d = dict(d)
        return cls(**{**d, "guard": EnergyGuardConfig(**d.get("guard", {}))}).validate()

    def validate(self) -> TargetConfig:
        if not 1 <= self.max_slots <= 1000:
            raise ValueError(f"targets.max_slots = {self.max_slots}: must lie in [1, 1000]")
        if not 0 <= self.arrive_margin_m < 30:
            raise ValueError(f"targets.arrive_margin_m = {self.arrive_margin_m}: must lie in [0, 30) m")
        if self.tour not in TOURS:
            raise ValueError(f"targets.tour = {self.tour!r}: choose {', '.join(TOURS)}")
        if self.afford not in ("guard", "trip"):
            raise ValueError(f"targets.afford = {self.afford!r}: choose guard or trip")
        if not 1 <= self.tour_plans <= 20:
            raise ValueError(f"targets.tour_plans = {self.tour_plans}: must lie in [1, 20]")
        if not 1 <= self.tour_entries <= 20:
            raise ValueError(f"targets.tour_entries = {self.tour_entries}: must lie in [1, 20]")
        if not (1 <= self.tour_runs <= 50 and 1 <= self.tour_rounds <= 10):
            raise ValueError(f"targets.tour_runs = {self.tour_runs}, tour_rounds = {self.tour_rounds}: need 1..50 and 1..10")
        if not 1 <= self.stay_slots <= 100:
            raise ValueError(f"targets.stay_slots = {self.stay_slots}: must lie in [1, 100]")
        self.guard.validate()
        return self


def _as_path(arr, name: str, lead: tuple[int, int]) -> np.ndarray | None:
    """(B, N, 2) one point or (B, N, K, 2) points per row, as (B, N, K, 2) float (None stays None)."""
    if arr is None:
        return None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 3:
        arr = arr[:, :, None, :]
    if arr.ndim != 4 or arr.shape[:2] != lead or arr.shape[3] != 2 or arr.shape[2] < 1:
        raise ValueError(f"{name} has shape {arr.shape}, expected {lead + (2,)} or {lead + ('K', 2)}")
    return arr


def _pad_points(arr: np.ndarray, K: int) -> np.ndarray:
    """(B, N, k, 2) NaN-padded points -> (B, N, K, 2), K >= k."""
    if arr.shape[2] >= K:
        return arr
    out = np.full(arr.shape[:2] + (K, 2), np.nan)
    out[:, :, : arr.shape[2]] = arr
    return out


def steer(pos_m: np.ndarray, goal_m: np.ndarray, step_m: float, center_m: np.ndarray, area_radius_m: float) -> np.ndarray:
    """(..., 2) positions and goals -> (...) compass move 0-7 heading most directly at the goal
    among the moves that stay inside the flight area (ties to the lower index)."""
    d = goal_m - pos_m
    score = d @ MOVES.T  # (..., 8)
    nxt = pos_m[..., None, :] + step_m * MOVES
    inside = np.sum((nxt - center_m) ** 2, axis=-1) <= area_radius_m**2
    score = np.where(inside, score, -np.inf)
    return np.argmax(score, axis=-1)


class TargetLayer:
    """Per-UAV targets of B envs x U UAVs; `decide_mask` says who decides, `moves` flies the rest."""

    def __init__(self, model, num_envs: int, cfg: TargetConfig = TargetConfig()):
        self.cfg = cfg.validate()
        self.model = model
        sc = model.scenario
        self.guard = EnergyGuard(cfg.guard, model)
        self.reach_m = max(model.comm_range_m - cfg.arrive_margin_m, 0.5)
        self.B, self.U, self.S = num_envs, model.n_uav, model.n_sensor
        self.charge = self.S  # action index of the charging area
        self.step_m, self.R = model.step_m, sc.area.radius_m
        self.center = model.center_m
        self.slot_s = sc.time.slot_s
        self.reset()

    def reset(
        self,
        goal_m: np.ndarray | None = None,
        via_m: np.ndarray | None = None,
        via_from: np.ndarray | None = None,
        entry_via_m: np.ndarray | None = None,
    ) -> None:
        """New episode. `goal_m` (B, S, 2): the point flown at for each sensor target (a touch point
        inside its collection disc); default the sensor itself. `via_m` (B, S, K, 2) (or (B, S, 2)
        for one point each), NaN-padded: the points flown through, in order, on the way to that
        sensor when coming from sensor `via_from` (B, S) (its predecessor on a tour whose path bends
        between the two, e.g. a dip into the charging area). `entry_via_m` (B, U, K, 2) (or (B, U, 2)),
        NaN-padded: each UAV's way onto the tour (a plan's entry point and the path from it to the
        entry sensor), flown whole before it decides again: the join's timing sets the fleet's
        spacing, and cutting it short would leave the UAVs unevenly spaced for the whole mission."""
        B, U, S = self.B, self.U, self.S
        via_m, entry_via_m = _as_path(via_m, "via_m", (B, S)), _as_path(entry_via_m, "entry_via_m", (B, U))
        for name, arr, shape in (("goal_m", goal_m, (B, S, 2)), ("via_from", via_from, (B, S))):
            if arr is not None and np.shape(arr) != shape:
                raise ValueError(f"{name} has shape {np.shape(arr)}, expected {shape}")
        self.goal_m = None if goal_m is None else np.asarray(goal_m, dtype=np.float64)
        self.via_m = np.full((B, S, 1, 2), np.nan) if via_m is None else via_m
        self.via_from = np.full((B, S), -1, dtype=np.int64) if via_from is None else np.asarray(via_from)
        entry = np.full((B, U, 1, 2), np.nan) if entry_via_m is None else entry_via_m
        K = max(self.via_m.shape[2], entry.shape[2])
        self.route = np.full((B, U, K, 2), np.nan)  # the points still to fly through, in order
        self.route[:, :, : entry.shape[2]] = entry
        self.route_k = np.zeros((B, U), dtype=np.int64)  # the next one
        self.joining = np.isfinite(entry[:, :, 0, 0])  # flying the entry route
        self.target = np.full((B, U), -1, dtype=np.int64)  # -1: none yet
        self.since = np.zeros((B, U), dtype=np.int64)  # slots on the current target
        self.charging = np.zeros((B, U), dtype=bool)  # the guard holds the UAV
        self.last_sensor = np.full((B, U), -1, dtype=np.int64)
        self.in_reach = np.zeros((B, U), dtype=np.int64)  # slots in reach of the target sensor
        self.cause = np.zeros((B, U), dtype=np.int64)  # DECIDE_CAUSES of the last decide_mask
        self.hold = np.zeros((B, U), dtype=np.int64)  # slots to wait (re-spacing) ...
        self.hold_anywhere = np.zeros((B, U), dtype=bool)  # ... where it is, else once inside the charging area
        self.decisions = 0

    @property
    def via_active(self) -> np.ndarray:
        """(B, U) bool: flying through a route point before the target itself."""
        k = np.minimum(self.route_k, self.route.shape[2] - 1)[..., None, None]
        nxt = np.take_along_axis(self.route[..., 0:1], k, axis=2)[..., 0, 0]
        return (self.route_k < self.route.shape[2]) & np.isfinite(nxt)

    def start_join(self, entry_sensor: np.ndarray) -> None:
        """The joining UAVs' target is their entry sensor (B, U): they fly the entry route and then
        to it without deciding, as the plan they follow has them."""
        self.target = np.where(self.joining, np.asarray(entry_sensor, dtype=np.int64), self.target)

    def end_join(self, mask: np.ndarray) -> None:
        """Drop the entry route of these (B, U) UAVs (the guard sends them home; a runtime takes up
        the tour mid-mission): they decide again."""
        mask = np.asarray(mask, dtype=bool) & self.joining
        self.joining &= ~mask
        self.route[mask] = np.nan
        self.target = np.where(mask, -1, self.target)

    def retour(
        self,
        b: int,
        rows: np.ndarray,
        goal_m: np.ndarray,
        via_m: np.ndarray | None,
        via_from: np.ndarray | None,
        entry_via_m: np.ndarray | None,
        entry_sensor: np.ndarray,
    ) -> None:
        """Env copy b's fleet takes a new tour mid-mission (a re-plan after a loss): its goals and
        bends (as in `reset`, for this copy), and the UAVs `rows` (n,) join it at `entry_sensor`
        (n,) through `entry_via_m` (n, K, 2), as at a start. One the guard holds keeps its charging
        target and decides on the new tour once recharged."""
        rows = np.asarray(rows, dtype=np.int64)
        S, n = self.S, len(rows)
        if np.shape(goal_m) != (S, 2) or np.shape(entry_sensor) != (n,):
            raise ValueError(
                f"retour: goal_m {np.shape(goal_m)} and entry_sensor {np.shape(entry_sensor)} must be ({S}, 2) and ({n},)"
            )
        if self.goal_m is None:
            raise RuntimeError("retour needs the tour's goal points: reset with goal_m first")
        via = _as_path(None if via_m is None else np.asarray(via_m)[None], "via_m", (1, S))
        via = np.full((1, S, 1, 2), np.nan) if via is None else via
        entry = _as_path(None if entry_via_m is None else np.asarray(entry_via_m)[None], "entry_via_m", (1, n))
        entry = np.full((1, n, 1, 2), np.nan) if entry is None else entry
        K = max(self.via_m.shape[2], self.route.shape[2], via.shape[2], entry.shape[2])
        self.via_m, self.route = _pad_points(self.via_m, K), _pad_points(self.route, K)
        self.goal_m[b] = goal_m
        self.via_m[b] = np.nan
        self.via_m[b, :, : via.shape[2]] = via[0]
        self.via_from[b] = -1 if via_from is None else np.asarray(via_from, dtype=np.int64)
        free = ~self.charging[b, rows]
        joins = rows[free]
        self.route[b, rows] = np.nan
        self.route[b, joins, : entry.shape[2]] = entry[0, free]
        self.route_k[b, rows] = 0
        self.joining[b, rows] = False
        self.joining[b, joins] = np.isfinite(self.route[b, joins, 0, 0])
        self.target[b, joins] = np.where(self.joining[b, joins], np.asarray(entry_sensor, dtype=np.int64)[free], -1)
        self.since[b, rows] = 0
        self.last_sensor[b, rows] = -1
        self.in_reach[b, rows] = 0
        self.hold[b, rows] = 0
        self.hold_anywhere[b, rows] = False

    def home_point(self, pos_m: np.ndarray) -> np.ndarray:
        """(..., 2) the nearest site of each position (the goal of the charging target)."""
        site = self.guard.site_xy
        k = np.argmin(np.linalg.norm(pos_m[..., None, :] - site, axis=-1), axis=-1)
        return site[k]

    def allowed(self, pos_m: np.ndarray, energy_j: np.ndarray, sensor_pos_m: np.ndarray, sensor_ok: np.ndarray) -> np.ndarray:
        """(B, U, S + 1) bool: the targets each UAV may choose now (the guard's mask).

        Normal: operational sensors out of reach (with `afford = "trip"`: that it can fly to and
        still get home from), and the charging area.
        Charging (guard engaged): operational sensors inside the charging area, and the area."""
        g = self.guard
        dist_m = np.linalg.norm(sensor_pos_m[:, None, :, :] - pos_m[:, :, None, :], axis=-1)
        ok = sensor_ok[:, None, :] & (dist_m > self.reach_m)  # a sensor in reach is served anyway
        if self.cfg.afford == "trip":
            trip_j = np.maximum(dist_m - self.reach_m, 0.0) * g.j_per_m * 1.082
            home_j = g.home_cost_j(sensor_pos_m)[:, None, :]  # (B, 1, S)
            normal = ok & (trip_j + home_j <= (energy_j[..., None] - 2 * g.step_j - g.reserve_j))
        else:
            normal = ok & (g.spare_j(pos_m, energy_j) > 0.0)[..., None]
        inside = ok & g.inside_home(sensor_pos_m)[:, None, :]
        sensors = np.where(self.charging[..., None], inside, normal)
        return np.concatenate([sensors, np.ones(sensors.shape[:2] + (1,), dtype=bool)], axis=-1)

    def decide_mask(
        self,
        pos_m: np.ndarray,
        energy_j: np.ndarray,
        alive: np.ndarray,
        sensor_pos_m: np.ndarray,
        sensor_age_s: np.ndarray,
        sensor_ok: np.ndarray,
        confirm_served: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Update the guard and return (decide (B, U) bool, allowed (B, U, S + 1) bool).

        A UAV decides when it has no target, reached it, its target sensor was just served (age 0)
        with the UAV near it (`SERVED_NEAR_M`) or is no longer allowed, it timed out, or the guard
        just switched. A UAV the guard sends home from outside the charging area does not decide:
        its target is the charging area.

        `confirm_served`: a sensor counts as reached only once the age table shows it served since
        it was chosen (or after `CONFIRM_SLOTS` slots in reach). In the model a sensor in reach is
        served in that slot, so this changes nothing there; a runtime flying on an estimate (a
        metre of error at the disc's edge, a late fix) must not leave before the data is in."""
        was = self.charging
        self.charging = self.guard.update(was, pos_m, energy_j)
        allowed = self.allowed(pos_m, energy_j, sensor_pos_m, sensor_ok)
        t = self.target
        has = t >= 0
        is_sensor = has & (t < self.S)
        ti = np.where(is_sensor, t, 0)
        tpos = np.take_along_axis(sensor_pos_m, ti[..., None].repeat(2, -1), axis=1)
        reached_s = is_sensor & (np.linalg.norm(tpos - pos_m, axis=-1) <= self.reach_m)
        t_age = np.take_along_axis(sensor_age_s, ti, axis=1)
        # served by this UAV (in the model: in range this slot), not by a teammate passing by
        served = is_sensor & (t_age <= 0.0) & (np.linalg.norm(tpos - pos_m, axis=-1) <= self.model.comm_range_m + SERVED_NEAR_M)
        self.in_reach = np.where(reached_s, self.in_reach + 1, 0)
        waiting = np.zeros_like(reached_s)
        if confirm_served:
            since_chosen = t_age < self.since * self.slot_s
            confirmed = since_chosen | (self.in_reach >= CONFIRM_SLOTS)
            waiting = reached_s & ~confirmed  # in reach, data not in yet: keep the target
            reached_s = reached_s & confirmed
        home = self.guard.inside_home(pos_m)
        at_charge = (t == self.charge) & home & (self.since >= np.where(was, 1, self.cfg.stay_slots))
        # (a sensor in reach is not allowed as a new target; the one being waited for stays)
        not_allowed = has & ~waiting & ~np.take_along_axis(allowed, np.where(has, t, 0)[..., None], axis=-1)[..., 0]
        timeout, switched = self.since >= self.cfg.max_slots, self.charging != was
        self.hold = np.where(switched | ~alive, 0, self.hold)  # the guard ends a wait
        decide = ~has | reached_s | served | at_charge | not_allowed | timeout | switched
        cause = np.zeros_like(self.cause)
        for code, why in reversed(list(enumerate((~has, reached_s, served, at_charge, not_allowed, timeout, switched), start=1))):
            cause = np.where(why, code, cause)
        sent_home = self.charging & ~home
        self.end_join(self.charging & ~was)  # the guard cuts a join short, inside the area too
        # and the route to the old target: the way home is budgeted straight (a route's next point
        # may lie further out: a UAV flew 10 slots away from home first and reached 2.7 %)
        self.route[sent_home & ~was] = np.nan
        # a joining UAV flies its entry leg whole: sensors it serves on the way are passed again
        decide &= ~self.joining | ~has
        self.target = np.where(sent_home, self.charge, self.target)
        self.last_sensor = np.where((reached_s | served) & ~self.joining, np.where(is_sensor, t, -1), self.last_sensor)
        decide = decide & ~sent_home & alive & ~((self.hold > 0) & (home | self.hold_anywhere))
        self.cause = np.where(decide, cause, 0)
        return decide, allowed

    def set_targets(self, decide: np.ndarray, chosen: np.ndarray) -> None:
        """Give the deciding UAVs their chosen target (B, U) ints in [0, S]."""
        chosen = np.asarray(chosen, dtype=np.int64)
        if chosen.shape != (self.B, self.U):
            raise ValueError(f"chosen targets have shape {chosen.shape}, expected ({self.B}, {self.U})")
        if np.any(decide & ((chosen < 0) | (chosen > self.S))):
            raise ValueError(f"targets must lie in [0, {self.S}] (S sensors, then the charging area)")
        self.target = np.where(decide, chosen, self.target)
        self.since = np.where(decide, 0, self.since)
        self.decisions += int(decide.sum())
        ci = np.clip(chosen, 0, self.S - 1)
        from_pred = np.take_along_axis(self.via_from, ci, axis=1) == self.last_sensor
        new = decide & (chosen < self.S) & from_pred & (self.last_sensor >= 0) & ~self.joining
        path = np.take_along_axis(self.via_m, ci[..., None, None], axis=1)  # (B, U, K, 2)
        K = path.shape[2]
        renew = decide & ~self.joining
        self.route[renew] = np.nan
        self.route[..., :K, :] = np.where(new[..., None, None], path, self.route[..., :K, :])
        self.route_k = np.where(renew, 0, self.route_k)

    def goals(self, pos_m: np.ndarray, sensor_pos_m: np.ndarray) -> np.ndarray:
        """(B, U, 2) the point each UAV flies at: its target sensor, or the nearest site."""
        t = self.target
        ti = np.clip(t, 0, self.S - 1)
        pts = sensor_pos_m if self.goal_m is None else self.goal_m
        tpos = np.take_along_axis(pts, ti[..., None].repeat(2, -1), axis=1)
        return np.where(((t >= 0) & (t < self.S))[..., None], tpos, self.home_point(pos_m))

    def flight_goals(self, pos_m: np.ndarray, sensor_pos_m: np.ndarray) -> np.ndarray:
        """(B, U, 2) the point each UAV flies at now: the next point of its route until it is there,
        then `goals`. Call once per slot (it retires the route points reached)."""
        goal = self.goals(pos_m, sensor_pos_m)
        K = self.route.shape[2]
        for _ in range(K):  # retire every point reached (several in one slot)
            active = self.via_active
            if not active.any():
                break
            k = np.minimum(self.route_k, K - 1)[..., None, None]
            nxt = np.take_along_axis(self.route, k.repeat(2, -1), axis=2)[..., 0, :]
            near = active & (np.linalg.norm(np.nan_to_num(nxt) - pos_m, axis=-1) <= 2.0 * self.step_m)
            if not near.any():
                break
            self.route_k = self.route_k + near
        self.joining &= self.via_active
        active = self.via_active
        if not active.any():
            return goal
        k = np.minimum(self.route_k, K - 1)[..., None, None]
        nxt = np.take_along_axis(self.route, k.repeat(2, -1), axis=2)[..., 0, :]
        return np.where(active[..., None], nxt, goal)

    def moves(self, pos_m: np.ndarray, sensor_pos_m: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """(B, U) compass moves of this slot; every UAV's target is set (call after set_targets)."""
        # a re-spacing wait the battery cannot spare is spent inside the charging area, where it
        # costs nothing (a 2-minute wait out on the tour cost a survivor a quarter of its battery
        # and a 250-slot recharge later)
        waiting = (self.hold > 0) & (self.hold_anywhere | self.guard.inside_home(pos_m))
        goal = self.flight_goals(pos_m, sensor_pos_m)
        goal = np.where(waiting[..., None], pos_m, goal)
        self.flight_goal = goal  # what a runtime sends as its guided waypoint
        act = steer(pos_m, goal, self.step_m, self.center, self.R)
        # inside the charging area with the area as target, or waiting: shuttle N / S (cruise draws
        # less than hover)
        stay = ((self.target == self.charge) & self.guard.inside_home(pos_m)) | waiting
        shuttle = np.where((np.asarray(slot)[:, None] % 2) == 0, 0, 4)
        act = np.where(stay, shuttle, act)
        self.since = np.where(waiting, self.since, self.since + 1)
        self.hold = np.where(waiting, self.hold - 1, self.hold)
        return act
