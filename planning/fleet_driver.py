"""The frame of the target-level fleet policy: who decides, what they see, where they fly.

`FleetDriver` turns a chooser (the learned network, or the tour teacher below) into a slot-level
controller of B envs x U UAVs: each slot it updates the targets (`planning.targets`), encodes the
deciding UAVs' entity tokens (`world_model.entities`), asks the chooser for their new targets and
returns the compass moves. The driver is torch-free, so the evaluation, the training rollouts
and the policy runtime (B = 1, one UAV's decisions) use the same code.

`TourTeacher` is the non-learned chooser used to warm-start the network by imitation: all UAVs
share one tour of the sensors, join it at their entries and take the next open sensor on it; one
they cannot afford sends them to charge first.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from world_model.entities import SENSOR_FEATURES, EntityInputs, encode_entities, tour_positions

from .respace import respace
from .targets import TargetConfig, TargetLayer
from .tspn import cycle_length_m, tspn_cycle

_RANK = SENSOR_FEATURES.index("tour_rank")

TEACHER_POLICY = "heuristic:tour-targets"
"""The tour teacher (`TourTeacher`) as a policy of its own: the fleet policy's non-learned twin,
the same driver, tour and rules for any fleet size (evaluation and runtime)."""
WAIT_ANYWHERE_FRACTION = 0.5
"""A re-spacing wait is spent where the UAV is if this much of its battery is left after it, else
inside the charging area (`FleetDriver._respace`)."""
TEACHER_TARGETS = TargetConfig(tour="best")
"""Its target settings: the shipped artifact's kind of tour."""


@dataclass(frozen=True)
class WorldRanges:
    """The worlds one artifact is trained for (and, in its manifest, supports)."""

    uavs: tuple[int, int] = (2, 8)
    """Fleet sizes, inclusive."""
    sensors: tuple[int, int] = (30, 100)
    """Sensor counts, inclusive."""
    area_radius_m: tuple[float, float] = (400.0, 700.0)
    """Flight-area radius (the charging radius keeps the scenario's ratio to it)."""
    eta_le: tuple[float, float] = (0.10, 0.25)
    """Laser efficiency."""
    spread_fraction: float = 0.5
    """Share of episodes whose UAVs start anywhere in the area (the rest near the LBD site)."""
    position_noise_m: tuple[float, float] = (0.0, 3.0)
    """Sigma of the position noise in the observations (the truth flies)."""
    log_uavs: bool = False
    """Draw the fleet size log-uniformly (as many worlds of 2-4 UAVs as of 16-32), so that a wide
    range is not all large fleets (whose episodes also cost the most)."""
    beams_per_uav: float = 0.0
    """A drawn fleet gets at least this many laser beams per UAV (the paper's 10 for 4 is 2.5), so
    that the physics can keep a large fleet charged; 0 = the base scenario's beam count."""

    def validate(self) -> WorldRanges:
        for name in ("uavs", "sensors", "area_radius_m", "eta_le", "position_noise_m"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi):
                raise ValueError(f"ranges.{name} = {(lo, hi)}: need 0 <= low <= high")
        if self.uavs[0] < 1 or self.sensors[0] < 1:
            raise ValueError("ranges: need at least one UAV and one sensor")
        if not 0 <= self.spread_fraction <= 1:
            raise ValueError(f"ranges.spread_fraction = {self.spread_fraction}: must lie in [0, 1]")
        if not (math.isfinite(self.beams_per_uav) and self.beams_per_uav >= 0):
            raise ValueError(f"ranges.beams_per_uav = {self.beams_per_uav}: must be a finite number >= 0")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WorldRanges:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ranges: unknown keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}).validate()

    def check(self, scenario, what: str = "policy") -> None:
        """Refuse a scenario outside the ranges, naming the field."""
        for field, value, (lo, hi) in (
            ("uav.count", scenario.uav.count, self.uavs),
            ("sensors.count", scenario.sensors.count, self.sensors),
            ("area.radius_m", scenario.area.radius_m, self.area_radius_m),
            ("laser.efficiency", scenario.laser.efficiency, self.eta_le),
        ):
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise ValueError(f"{field} = {value:g} is outside what the {what} was trained for ({lo:g}..{hi:g})")


class Chooser(Protocol):
    def reset(self, driver: FleetDriver) -> None:
        """Called at the start of an episode."""

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        """(B, U) targets in [0, S] for the deciding UAVs (others are ignored)."""


class FleetDriver:
    """Target-level control of B envs x U UAVs of one scenario."""

    def __init__(self, model, num_envs: int, cfg: TargetConfig = TargetConfig()):
        self.model, self.cfg = model, cfg
        self.layer = TargetLayer(model, num_envs, cfg)
        self.B, self.U, self.S = num_envs, model.n_uav, model.n_sensor
        self.confirm_served = False  # a runtime on estimates waits for the age table (`TargetLayer.decide_mask`)
        self.respaced = 0  # re-spacings in this episode (env copies x changes of the fleet)
        g = self.layer.guard
        self.geometry = dict(
            center_m=model.center_m,
            area_radius_m=model.scenario.area.radius_m,
            site_xy_m=g.site_xy,
            home_radius_m=g.home_r,
            capacity_j=model.scenario.uav.capacity_j,
            episode_slots=model.scenario.time.episode_slots,
        )

    def reset(self, sensor_pos_m: np.ndarray, chooser: Chooser, start_pos_m: np.ndarray) -> None:
        """New episode on these layouts (B, S, 2) from these start positions (B, U, 2): the shared
        tours, each UAV's entry sensor on its tour, fresh targets."""
        sensor_pos_m = np.asarray(sensor_pos_m, dtype=np.float64)
        start_pos_m = np.asarray(start_pos_m, dtype=np.float64)
        if sensor_pos_m.shape != (self.B, self.S, 2):
            raise ValueError(f"sensor_pos_m has shape {sensor_pos_m.shape}, expected ({self.B}, {self.S}, 2)")
        if start_pos_m.shape != (self.B, self.U, 2):
            raise ValueError(f"start_pos_m has shape {start_pos_m.shape}, expected ({self.B}, {self.U}, 2)")
        tours: dict[bytes, FleetTour] = {}  # the env copies of an evaluation share a layout
        for b in range(self.B):
            key = sensor_pos_m[b].tobytes() + start_pos_m[b].tobytes()
            if key not in tours:
                tours[key] = fleet_tour(self.model, sensor_pos_m[b], start_pos_m[b], self.cfg)
        self.reset_tours([tours[sensor_pos_m[b].tobytes() + start_pos_m[b].tobytes()] for b in range(self.B)], chooser)

    def reset_tours(self, tours: list[FleetTour], chooser: Chooser) -> None:
        """New episode with one given tour per env copy (the tour search flies candidates)."""
        if len(tours) != self.B:
            raise ValueError(f"{len(tours)} tours for {self.B} env copies")
        self.tour_pos = np.stack([t.tour_pos for t in tours])
        self.tour_len_m = np.array([t.length_m for t in tours])
        self.entry_sensor = np.stack([t.entries for t in tours]).astype(np.int64)
        S = self.S
        self.layer.reset(
            np.stack([t.goal_m for t in tours]),
            _stack_paths([t.via_m for t in tours], S),
            np.stack([np.full(S, -1) if t.via_from is None else t.via_from for t in tours]),
            _stack_paths([t.entry_via_m for t in tours], self.U),
        )
        self.layer.start_join(self.entry_sensor)
        self.alive_was: np.ndarray | None = None  # (B, U) the fleet at the last step
        self.gone = np.zeros((self.B, self.U), dtype=bool)  # left the fleet after the start
        self.respaced = 0
        self.chooser = chooser
        chooser.reset(self)

    def tokens(
        self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, allowed, rows: np.ndarray | None = None
    ) -> dict:
        """Entity tokens of every UAV (the runtime passes its estimates of the fleet); with `rows`,
        of those UAVs only (zeros elsewhere: `encode_entities`)."""
        L = self.layer
        t = L.target
        tgt_sensor = np.where((t >= 0) & (t < self.S), t, -1)
        tgt_pos = L.goals(pos_m, sensor_pos_m)
        tgt_pos = np.where((t >= 0)[..., None], tgt_pos, pos_m)
        inputs = EntityInputs(
            uav_pos_m=pos_m,
            uav_energy_j=energy_j,
            uav_alive=alive,
            slot=slot,
            sensor_pos_m=sensor_pos_m,
            sensor_age_s=sensor_age_s,
            sensor_ok=sensor_ok,
            tour_pos=self.tour_pos,
            tour_len_m=self.tour_len_m,
            last_sensor=L.last_sensor,
            target_pos_m=tgt_pos,
            target_sensor=tgt_sensor,
            charging=L.charging,
            spare_j=L.guard.spare_j(pos_m, energy_j),
            allowed=allowed[..., : self.S],
            entry_sensor=np.where(L.last_sensor < 0, self.entry_sensor, -1),
            open_mask=self.open_mask(pos_m, sensor_pos_m, sensor_ok, allowed),
            **self.geometry,
        )
        return encode_entities(inputs, rows=rows)

    def open_mask(self, pos_m, sensor_pos_m, sensor_ok, allowed) -> np.ndarray:
        """(B, U, S) sensors worth flying to, energy aside: operational and not yet in reach; while
        the guard holds a UAV, what it allows."""
        L = self.layer
        dist = np.linalg.norm(sensor_pos_m[:, None, :, :] - pos_m[:, :, None, :], axis=-1)
        free = sensor_ok[:, None, :] & (dist > L.reach_m)
        return np.where(L.charging[..., None], allowed[..., : self.S], free | allowed[..., : self.S])

    def step(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, seen_pos_m=None) -> np.ndarray:
        """(B, U) compass moves for this slot. `seen_pos_m` (B, U, 2): the positions the UAVs'
        observations are encoded from (noisy estimates); the truth flies the moves."""
        L = self.layer
        seen = pos_m if seen_pos_m is None else seen_pos_m
        self._follow_fleet(seen, energy_j, np.asarray(alive, dtype=bool), sensor_age_s, sensor_ok)
        decide, allowed = L.decide_mask(
            pos_m, energy_j, alive, sensor_pos_m, sensor_age_s, sensor_ok, confirm_served=self.confirm_served
        )
        self.last_decide, self.last_allowed = decide, allowed
        if decide.any():
            # the tokens of the UAVs deciding in some env copy: every chooser reads only theirs
            tok = self.tokens(
                seen,
                energy_j,
                alive,
                slot,
                sensor_pos_m,
                sensor_age_s,
                sensor_ok,
                allowed,
                rows=np.flatnonzero(decide.any(axis=0)),
            )
            self.last_tokens = tok
            chosen = self.chooser.choose(self, tok, allowed, decide)
            chosen = np.where(decide, chosen, 0)
            ok = np.take_along_axis(allowed, chosen[..., None], axis=-1)[..., 0]
            chosen = np.where(ok, chosen, L.charge)  # a forbidden choice becomes the charging area
            L.set_targets(decide, chosen)
        return L.moves(pos_m, sensor_pos_m, slot)

    def _follow_fleet(self, pos_m, energy_j, alive, sensor_age_s, sensor_ok) -> None:
        """Re-space the survivors (`planning.respace`) in every env copy whose fleet changed since
        the last step: a UAV lost, or one lost before back. (A teammate first heard from is no
        change: the runtime's replica begins with the teammates it has not heard yet.)"""
        if self.alive_was is not None:
            changed = (self.alive_was & ~alive) | (self.gone & alive)
            self.gone |= self.alive_was & ~alive
            self.gone &= ~alive
            for b in np.flatnonzero(changed.any(axis=1)):
                self._respace(int(b), pos_m[b], energy_j[b], alive[b], sensor_age_s[b], sensor_ok[b])
        self.alive_was = alive.copy()

    def _respace(self, b: int, pos_m, energy_j, alive, sensor_age_s, sensor_ok) -> None:
        """Even out the gaps between env copy b's survivors on the tour (`planning.respace`): each
        waits for its share, then flies on to the sensor it was heading for. It waits where it is
        if its battery stays at `WAIT_ANYWHERE_FRACTION` or more after the wait, else once it is
        inside the charging area. One the guard holds at home does not wait (its place is the
        sensor after its last one)."""
        L, S = self.layer, self.S
        surv = np.flatnonzero(alive)
        by_tour = np.argsort(self.tour_pos[b], kind="stable")
        at = np.empty(S, dtype=np.int64)
        at[by_tour] = np.arange(S)
        t, last = L.target[b, surv], L.last_sensor[b, surv]
        ref = np.where(last >= 0, last, self.entry_sensor[b, surv])
        place = np.where((t >= 0) & (t < S), t, by_tour[(at[ref] + 1) % S])
        wait_s = respace(
            self.tour_pos[b],
            float(self.tour_len_m[b]),
            L.goal_m[b],
            pos_m[surv],
            place,
            sensor_age_s,
            sensor_ok,
            self.model.scenario.uav.speed_mps,
        )
        slots = np.where(L.charging[b, surv], 0, np.rint(wait_s / L.slot_s).astype(np.int64))
        L.hold[b, surv] = slots
        after_j = energy_j[surv] - slots * L.guard.step_j
        L.hold_anywhere[b, surv] = after_j >= WAIT_ANYWHERE_FRACTION * self.model.scenario.uav.capacity_j
        self.respaced += 1


@dataclass(frozen=True)
class FleetTour:
    """The fleet's shared tour of one layout and where each UAV joins it."""

    tour_pos: np.ndarray  # (S,) arc fraction in [0, 1) of each sensor along the tour
    length_m: float  # tour length
    goal_m: np.ndarray  # (S, 2) the point each sensor is flown at (inside its disc)
    entries: np.ndarray  # (U,) the sensor each UAV joins the tour at
    source: str = ""  # which candidate it is
    via_m: np.ndarray | None = None  # (S, K, 2) points flown through to reach a sensor, NaN-padded
    via_from: np.ndarray | None = None  # (S,) the predecessor sensor the via points apply after
    entry_via_m: np.ndarray | None = None  # (U, K, 2) each UAV's way onto the tour, NaN-padded


def entry_progress(
    tour: FleetTour, start_pos_m: np.ndarray, pos_m: np.ndarray, tol_m: float, max_arc_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which UAVs are still on their way onto the tour, and how far along it they are.

    UAV u's way is the polyline from its start position through its entry route (`entry_via_m[u]`,
    if any) to its entry sensor's touch point. A UAV within `tol_m` of that polyline, at most
    `max_arc_m` along it (the distance it can have flown since the mission began), is on its way:
    it has not begun (at its start: a late or ground start) or is flying its join. Returns
    (on_way (U,) bool, next_via (U,) int: the first point of its entry route not yet passed; the
    number of route points once it is on the last leg, to the entry sensor)."""
    start_pos_m, pos_m = np.asarray(start_pos_m, dtype=np.float64), np.asarray(pos_m, dtype=np.float64)
    U = len(start_pos_m)
    on_way = np.zeros(U, dtype=bool)
    next_via = np.zeros(U, dtype=np.int64)
    for u in range(U):
        via = np.empty((0, 2)) if tour.entry_via_m is None else np.asarray(tour.entry_via_m[u], dtype=np.float64)
        via = via[np.isfinite(via).all(axis=1)]
        pts = np.vstack([start_pos_m[u][None], via, tour.goal_m[int(tour.entries[u])][None]])
        a, b = pts[:-1], pts[1:]
        ab = b - a
        seg_len = np.hypot(ab[:, 0], ab[:, 1])
        f = np.clip(np.einsum("ij,ij->i", pos_m[u] - a, ab) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        d = np.hypot(*(a + f[:, None] * ab - pos_m[u]).T)
        i = int(np.argmin(d))  # the first of equally near legs: at the start, the first leg
        arc = float(seg_len[:i].sum() + f[i] * seg_len[i])
        on_way[u] = d[i] <= tol_m and arc <= max_arc_m + tol_m
        next_via[u] = i
    return on_way, next_via


def _stack_paths(paths: list, n: int) -> np.ndarray:
    """Per-tour (n, K_i, 2) paths (or None) as one (B, n, max K, 2) NaN-padded array."""
    paths = [np.full((n, 1, 2), np.nan) if p is None else np.asarray(p, dtype=np.float64).reshape(n, -1, 2) for p in paths]
    K = max(p.shape[1] for p in paths)
    out = np.full((len(paths), n, K, 2), np.nan)
    for b, p in enumerate(paths):
        out[b, :, : p.shape[1]] = p
    return out


_TOUR_CACHE: dict[bytes, FleetTour] = {}
_TOUR_CACHE_SIZE = 256  # planned tours kept (a runtime needs one; an evaluation one per layout)


def mission_tour(model, cfg: TargetConfig) -> FleetTour:
    """The tour of a mission: the scenario's own layout, flown from its start positions. What each
    fleet runtime plans at its start and what `lbdsil plan` writes (`planning.plan_file`) instead."""
    return fleet_tour(
        model, np.asarray(model.sensor_layout(), dtype=np.float64), np.asarray(model.start_pos_m, dtype=np.float64), cfg
    )


def fleet_tour(model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, cfg: TargetConfig) -> FleetTour:
    """The shared tour `cfg.tour` names, a deterministic function of the scenario, the layout and
    the start positions, so every runtime computes the one the evaluation flies. Cached."""
    if cfg.tour == "tspn":  # milliseconds; training draws new layouts all the time
        return _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=1)[0]
    key = repr(model.scenario.to_dict()).encode() + sensor_pos_m.tobytes() + start_pos_m.tobytes() + repr(cfg).encode()
    if key not in _TOUR_CACHE:
        if cfg.tour == "cycle":
            tour = (
                _plan_tours(model, sensor_pos_m, start_pos_m, cfg)  # no feasible plan: TSPN
                or _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=1)
            )[0]
        else:
            tour = _best_tour(model, sensor_pos_m, start_pos_m, cfg)
        if len(_TOUR_CACHE) >= _TOUR_CACHE_SIZE:
            del _TOUR_CACHE[next(iter(_TOUR_CACHE))]
        _TOUR_CACHE[key] = tour
    return _TOUR_CACHE[key]


def _entry_sensors(
    model, order: np.ndarray, touch_m: np.ndarray, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, top: int
) -> list[np.ndarray]:
    """Up to `top` choices of (U,) entry sensors on the tour visiting `order` through `touch_m`
    (S, 2): the cycle planner's join formula (`planning.cycle.design_entries`), best first."""
    from .cycle import CycleConfig, design_entries

    U = len(start_pos_m)
    best, (_, _, seg, _), _ = design_entries(
        touch_m[order], start_pos_m, model, sensor_pos_m, CycleConfig(top_formula=8), top=top
    )
    if not best:  # no finite fixed point (tiny tours): spread the UAVs evenly along the tour
        return [order[(np.arange(U) * len(order)) // U]]
    return [order[(seg[c[2]] + 1) % len(order)] for c in best]


def _tspn_tours(model, sensor_pos_m, start_pos_m, cfg: TargetConfig, top: int, both_ways: bool = False):
    """The TSP-with-neighbourhoods tour through the collection discs (shrunk by the touch margin),
    with the join formula's `top` entry choices; `both_ways` adds it flown the other way round."""
    radius = np.full(len(sensor_pos_m), max(model.comm_range_m - cfg.touch_margin_m, 0.5))
    area_r = model.scenario.area.radius_m - cfg.area_margin_m
    order, pts = tspn_cycle(sensor_pos_m - model.center_m, radius, area_r, rounds=cfg.tour_rounds, runs=cfg.tour_runs)
    touch = np.empty((len(sensor_pos_m), 2))
    touch[order] = pts + model.center_m
    out = []
    for name, o in (("tspn", order), ("tspn reversed", order[::-1].copy()))[: 2 if both_ways else 1]:
        pos = tour_positions(o, touch)
        for k, e in enumerate(_entry_sensors(model, o, touch, sensor_pos_m, start_pos_m, top)):
            out.append(FleetTour(pos, cycle_length_m(pts), touch, e, f"{name}, entries {k}"))
    return out


def _plan_tours(model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, cfg: TargetConfig, top: int = 0) -> list[FleetTour]:
    """The tour of `heuristic:cycle`'s plan: each sensor at the first point of the plan's cycle
    inside its disc (shrunk by the margin), in that order; each UAV's entry is the first sensor
    after its entry point. With `top`, the tours of every plan the planner flew, each also with
    the join formula's `top` entry choices. Empty if no plan is feasible."""
    from .cycle import CycleConfig, InfeasiblePlan, plan_candidates

    try:
        if top:  # the candidates are flown by the teacher in `_best_tour`: no need to fly them here
            plans = plan_candidates(
                model.scenario,
                sensor_pos_m,
                start_pos_m,
                CycleConfig(simulate_top=cfg.tour_plans, refine_top=max(8, cfg.tour_plans)),
                simulate=False,
            )
        else:
            plans = plan_candidates(model.scenario, sensor_pos_m, start_pos_m)[:1]
    except InfeasiblePlan:
        return []
    tours = []
    for plan in plans:  # a plan that loses a UAV in the planner's own flight is no tour
        if plan.simulated_deaths > 0:
            continue
        tour, order = _tour_of_plan(model, plan, sensor_pos_m, start_pos_m, cfg)
        tours.append(tour)
        for k, e in enumerate(_entry_sensors(model, order, tour.goal_m, sensor_pos_m, start_pos_m, top) if top else []):
            tours.append(dataclasses.replace(tour, entries=e, entry_via_m=None, source=f"{tour.source}, entries {k}"))
    return tours


def _tour_of_plan(model, plan, sensor_pos_m, start_pos_m, cfg: TargetConfig) -> tuple[FleetTour, np.ndarray]:
    """One plan's tour (see `_plan_tours`) and its visiting order. The legs between touch points
    follow the plan's cycle (its bends, the rosettes' dips into the charging area) and every UAV
    joins through its plan entry point, so the fleet keeps the plan's spacing and charging."""
    from .cycle import _arc_table

    arc, pts, seg, L = _arc_table(plan.cycle_m, 1.0)
    reach = max(model.comm_range_m - cfg.touch_margin_m + 0.5, 0.5)
    inside = np.linalg.norm(pts[:, None, :] - sensor_pos_m[None], axis=-1) <= reach  # (M, S)
    missing = ~inside.any(axis=0)
    first = np.argmax(inside, axis=0)
    # a sensor the plan does not pass (a faulty one): at its nearest point of the cycle
    near = np.argmin(np.linalg.norm(pts[:, None, :] - sensor_pos_m[None], axis=-1), axis=0)
    first = np.where(missing, near, first)
    S = len(sensor_pos_m)
    order = np.lexsort((np.arange(S), arc[first]))
    frac = np.empty(S)
    frac[order] = (arc[first][order] + 0.01 * np.arange(S)) / (L + 0.01 * S)
    goal = np.where(missing[:, None], sensor_pos_m, pts[first])
    entry_idx = [int(np.argmin(np.linalg.norm(pts - e, axis=1))) for e in plan.entries_m]
    entries = np.array([int(np.argmin((frac - arc[i] / L) % 1.0)) for i in entry_idx], dtype=np.int64)
    cyc = np.asarray(plan.cycle_m, dtype=np.float64)
    paths: list = [None] * S
    via_from = np.full(S, -1, dtype=np.int64)
    for k in range(S):
        p, s = order[k - 1], order[k]
        paths[s] = _bends(cyc, seg, int(first[p]), int(first[s]))
        if len(paths[s]):
            via_from[s] = p
    joins = [
        np.vstack([np.asarray(e, dtype=np.float64)[None], _bends(cyc, seg, i, int(first[s]))])
        for e, i, s in zip(plan.entries_m, entry_idx, entries, strict=True)
    ]
    return FleetTour(frac, float(L), goal, entries, f"cycle plan ({plan.variant})", _rows(paths), via_from, _rows(joins)), order


def _bends(cycle_m: np.ndarray, seg: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """(k, 2) the cycle's vertices passed between arc-table points `lo` and `hi` (in flight
    direction): where the plan's path bends between those points."""
    n = len(cycle_m)
    a, b = int(seg[lo]), int(seg[hi])
    count = (b - a) % n
    if count == 0 and hi < lo:
        count = n
    idx = (a + 1 + np.arange(count)) % n
    return cycle_m[idx]


def _rows(paths: list) -> np.ndarray:
    """N paths of (k_i, 2) points -> (N, max(k_i, 1), 2), NaN-padded."""
    out = np.full((len(paths), max([len(p) for p in paths] + [1]), 2), np.nan)
    for i, p in enumerate(paths):
        out[i, : len(p)] = p
    return out


def _best_tour(model, sensor_pos_m, start_pos_m, cfg: TargetConfig) -> FleetTour:
    """The candidate tour (the cycle plan's and the TSPN tour both ways, each with the join
    formula's best entries) on which the tour teacher, flown in the deterministic model, loses
    no UAV and has the lowest peak AoI: the network imitates that teacher, so the tour that suits
    the teacher suits it. All candidates fly at once, one env copy each."""
    from world_model import WorldModel
    from world_model.stepper import SlotStepper

    from .cycle import pinned_scenario

    cands = _plan_tours(model, sensor_pos_m, start_pos_m, cfg, top=cfg.tour_entries)
    cands += _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=cfg.tour_entries, both_ways=True)
    pinned = WorldModel.from_scenario(pinned_scenario(model.scenario, sensor_pos_m, start_pos_m))
    stepper = SlotStepper(pinned)
    w = stepper.reset(stepper.layouts_for(len(cands), 0), seed=0)
    driver = FleetDriver(pinned, len(cands), dataclasses.replace(cfg, tour="tspn"))
    driver.reset_tours(cands, TourTeacher())
    while not stepper.done:
        ok = pinned.sensor_operational(w)
        stepper.step(driver.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    dead = (~w.uav_alive & ~w.uav_lost).sum(axis=1)
    score = [(int(d), float(p), float(m), k) for k, (d, p, m) in enumerate(zip(dead, w.peak_aoi_s, w.mean_aoi_s(), strict=True))]
    return cands[min(score)[3]]


class TourTeacher:
    """Shared-tour chooser: the next open sensor on the tour, whoever else is heading there.

    Every UAV keeps its place on the tour, as `heuristic:cycle`'s UAVs do. A rule that skips the
    sensor a teammate ahead is heading to lets a UAV that closed up on a teammate overtake it, and
    the two leapfrog on as a pair, the gap behind them growing (docs/results.md, "Design rules,
    measured")."""

    def reset(self, driver: FleetDriver) -> None:
        pass

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        S = driver.S
        rank = tokens["sensors"][..., _RANK]
        # the next open sensor on the tour (rank 0); if the battery cannot afford it, charge first
        # (the UAV keeps its place on the tour instead of skipping ahead of its teammates)
        pick = np.where(rank.min(-1) < 1.0, np.argmin(rank, -1), S)
        # two UAVs deciding in the same slot take different sensors, the later its next open one
        B, U = decide.shape
        rows = np.flatnonzero(decide.reshape(-1))
        scores = np.full((len(rows), S + 1), -np.inf)
        r = rank.reshape(B * U, S)[rows].astype(np.float64)
        scores[:, :S] = np.where(r < 1.0, -r, -np.inf)
        flat = pick.reshape(-1).copy()
        flat[rows] = distinct_picks(flat[rows], scores, rows // U, S)
        pick = flat.reshape(B, U)
        chosen_ok = np.take_along_axis(allowed[..., :S], np.minimum(pick, S - 1)[..., None], -1)[..., 0]
        return np.where((pick < S) & ~chosen_ok, S, pick)


def distinct_picks(act: np.ndarray, scores: np.ndarray, env: np.ndarray, S: int) -> np.ndarray:
    """Two UAVs of one env deciding in the same slot never take the same sensor (they would fly on
    as a pair: at 16 UAVs the same peaks, but 226 separation violations without it, none with): in
    index order, a UAV whose pick a lower index already took takes its best remaining sensor by
    its scores (the charging area if none is left). `act`, `env`: per deciding row, in index
    order; scores (rows, S + 1), higher is better, forbidden targets at -inf: the network's
    logits, or the teacher's ranks negated."""
    act = act.copy()
    taken: dict[int, set[int]] = {}
    for i in range(len(act)):
        mine = taken.setdefault(int(env[i]), set())
        a = int(act[i])
        if a < S and a in mine:
            lg = scores[i].astype(np.float64).copy()
            lg[list(mine)] = -np.inf
            a = int(np.argmax(lg)) if np.isfinite(lg.max()) else S
            act[i] = a
        if a < S:
            mine.add(a)
    return act
