"""The shared-cycle planner: every UAV flies one short cycle through all collection discs.

Plan (all of it a deterministic function of the scenario, the sensor layout and the start
positions, so a policy runtime computes the same plan as the evaluation):

1. A TSP-with-neighbourhoods cycle through every operational sensor's collection disc, shrunk
   by a tracking margin (`planning.tspn`), in the octagonal metric of compass moves.
2. Joining: UAV k flies straight from its start to entry arc a_k and then round the cycle. With
   t_k the join time, a UAV that joins at a_k behaves from then on as if it had started at the
   virtual arc b_k = a_k - v t_k; the sensor just behind a_{k+1} is first reached by UAV k at
   t_{k+1} + (b_{k+1} - b_k) / v, and thereafter every point is revisited every gap / v. So the
   peak is P = max_k (t_{k+1} + gap_k / v) and with gaps chosen so that every term equals P,
   P = (L / v + sum_k t_k) / U: the patrol period L / (U v) plus the *mean* join time. The
   entries are the fixed point a_{k+1} = a_k + v (P - t_k) for the best rotation a_1 and UAV order.
3. A few candidate plans (tracking margins, cycle variants) are flown in the deterministic model
   (`world_model.stepper.SlotStepper`: the physics without observations or rewards) and the one
   with the lowest peak AoI and no death is kept.
4. Energy: `fleet_brain.safety.EnergyGuard` watches each UAV; if the battery would not last to
   the next pass through the charging area, the UAV detours there, charges and rejoins its
   scheduled place on the cycle.

The plan, its settings and the controller that flies it live in `fleet_brain.cycle_flight`: a
runtime flies a plan without this search (given a plan file, it never loads it).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import numpy as np

from fleet_brain.cycle_flight import CycleConfig, FleetController, FleetPlan, arc_table
from world_model import Scenario, WorldModel
from world_model.disturbance import EventsConfig
from world_model.geometry import octagonal_length
from world_model.jit import njit, prange

from .kinematic import sample_route, score_paths, scoring_rules
from .tspn import optimise_cycle, tspn_cycle, tspn_path
from .workers import PlanWorkers, share


class InfeasiblePlan(ValueError):
    """No plan can serve this scenario; the message names the cause."""


def _operational_sensors(model: WorldModel) -> np.ndarray:
    T = model.scenario.time.episode_slots
    return np.flatnonzero(model.faulty_from_slot >= T // 2)


def check_feasible(model: WorldModel, sensor_pos_m: np.ndarray) -> None:
    """Raise InfeasiblePlan for sensors no UAV can ever collect."""
    sc = model.scenario
    rel = sensor_pos_m - model.center_m
    dist = np.hypot(rel[:, 0], rel[:, 1])
    out = np.flatnonzero(dist - sc.area.radius_m > model.comm_range_m)
    if len(out):
        s = int(out[0])
        raise InfeasiblePlan(
            f"sensor {s} at ({sensor_pos_m[s, 0]:.1f}, {sensor_pos_m[s, 1]:.1f}) m lies "
            f"{dist[s] - sc.area.radius_m:.1f} m outside the flight area (radius {sc.area.radius_m:g} m), beyond "
            f"the collection range {model.comm_range_m:.1f} m: no UAV can collect it"
        )
    if model.comm_range_m <= 0:
        raise InfeasiblePlan(
            "the collection range is 0 m (sensors.update_bits cannot be sent in one slot at any "
            "distance): no sensor can be collected"
        )


class _JoinTable(NamedTuple):
    """The cycle's arc table and the UAVs' join times, as the join walk reads them."""

    arc_m: np.ndarray  # (M,) ascending arc of the table's points
    join_s: np.ndarray  # (U, M) flight time of each UAV from its start to each point
    length_m: float  # the cycle's length
    speed_mps: float
    bucket_m: float  # width of the buckets of `bucket_start`
    bucket_start: np.ndarray  # (B,) points of the table before bucket b's start (b bucket_m)


def _join_table(arc, t, L, v) -> _JoinTable:
    arc = np.ascontiguousarray(arc, dtype=np.float64)
    h = float(L) / max(len(arc), 1)  # buckets as wide as the table's mean spacing: ~1 point each
    starts = np.searchsorted(arc, h * np.arange(len(arc) + 2), side="left").astype(np.int64)
    return _JoinTable(arc, np.ascontiguousarray(t, dtype=np.float64), float(L), float(v), h, starts)


@njit(cache=True, nogil=True, parallel=True)
def _join_walk(table, who, start_m, period_s, idx, join_s):  # pragma: no cover - compiled
    """One pass of the fixed point for every row: the k-th UAV of the row's order (`who`) joins at
    the table point at or before a_k (a_1 = `start_m`), a_{k+1} = a_k + v (P - t_k). Writes the
    points (`idx`) and join times (`join_s`) in place; the arithmetic is numpy's, element for
    element (`searchsorted(..., side="right") - 1`, the remainder by the length). Rows are
    independent: they are split over the cores in chunks of 8, each row computed as alone."""
    arc, t, L, v = table.arc_m, table.join_s, table.length_m, table.speed_mps
    h, bucket_start = table.bucket_m, table.bucket_start
    M, B = arc.shape[0], bucket_start.shape[0]
    R, U = who.shape
    W = 8  # rows walked side by side: their steps are independent, so the core overlaps them
    for c in prange((R + W - 1) // W):
        lo = c * W
        n = min(W, R - lo)
        a = np.empty(W)
        for j in range(n):
            a[j] = start_m[lo + j]
        for k in range(U):
            for j in range(n):
                r = lo + j
                # the last point at or before x, found from x's bucket: every point before the
                # start of the bucket below x's lies before x, so the scan on from there is exact
                # (a NaN lies beyond all points, as numpy sorts it); inline: a call per lookup
                # costs 2x. x = a % L, exact: a - L is exact for L <= a < 2 L (Sterbenz)
                aj = a[j]
                x = aj if 0.0 <= aj < L else (aj - L if L <= aj < 2.0 * L else aj % L)
                i = M
                if x == x:
                    i = bucket_start[min(int(x / h) - 1, B - 1)] if x >= h else 0
                    while i < M and not x < arc[i]:
                        i += 1
                ik = i - 1
                idx[r, k] = ik
                tk = t[who[r, k], ik]
                join_s[r, k] = tk
                a[j] = aj + v * (period_s[r] - tk)


def _fixed_point_entries(arc, t, L, v, orders, first):
    """For every UAV order in `orders` (O, U) and first-entry grid index in `first` (A,), the entries
    of the join formula's fixed point, all orders at once (each row's arithmetic is the one it has
    alone). Returns (idx (O, A, U) grid index of the k-th UAV of the order, predicted P (O, A))."""
    orders = np.asarray(orders)
    n_orders, U = orders.shape
    A = len(first)
    # (n_orders A, U): row o A + j is order o, first entry j
    who = np.ascontiguousarray(np.repeat(orders, A, axis=0), dtype=np.int64)
    start = np.tile(arc[first], n_orders)
    idx = np.ascontiguousarray(np.tile(np.repeat(first[:, None], U, axis=1), (n_orders, 1)), dtype=np.int64)
    P = np.full(n_orders * A, L / (U * v))
    ts = np.zeros((n_orders * A, U))
    table = _join_table(arc, t, L, v)
    for _ in range(40):
        _join_walk(table, who, start, P, idx, ts)
        P = 0.5 * P + 0.5 * (L / v + ts.sum(axis=1)) / U  # numpy's sum: its rounding is the plan's
    a_k = arc[idx]
    a_k = a_k + L * np.cumsum(np.diff(a_k, axis=1, prepend=a_k[:, :1]) < 0, axis=1)  # unwrap
    b = a_k - v * ts
    gaps = np.diff(np.concatenate([b, b[:, :1] + L], axis=1), axis=1)
    ok = (a_k[:, -1] - a_k[:, 0] < L) & (gaps >= 0).all(axis=1)
    P = np.where(ok, (np.roll(ts, -1, axis=1) + gaps / v).max(axis=1), np.inf)
    return idx.reshape(n_orders, A, U), P.reshape(n_orders, A)


def design_entries(
    cycle: np.ndarray,
    start_pos_m: np.ndarray,
    model: WorldModel,
    sensor_pos_m: np.ndarray,
    cfg: CycleConfig,
    top: int = 3,
    takeoff_slots: int | None = None,
):
    """Rank entry choices: the join formula's fixed point for every UAV order and first entry, then
    the best `top_formula` of those (and spacings P (1 + d) around them) scored on ideal kinematics.

    Returns (up to `top` (score, min battery J, entry grid index per UAV (U,)), best first; the
    arc table; the scoring function of an entry choice).
    """
    sc = model.scenario
    arc, pts, seg, L = arc_table(cycle)
    U, v = len(start_pos_m), sc.uav.speed_mps
    t = octagonal_length(pts[None, :, :] - start_pos_m[:, None, :]) / v  # (U, M) join time per arc
    M = len(arc)
    if U <= 4:
        orders = list(itertools.permutations(range(U)))
    else:
        ang = np.argsort(np.arctan2(*(start_pos_m - model.center_m).T[::-1]), kind="stable")
        orders = [tuple(np.roll(ang, k)) for k in range(U)] + [tuple(np.roll(ang[::-1], k)) for k in range(U)]
    first = np.arange(0, M, max(1, M // 300))
    cands = []
    idx_all, P_all = _fixed_point_entries(arc, t, L, v, orders, first)
    for o, order in enumerate(orders):
        order, idx, P = np.asarray(order), idx_all[o], P_all[o]
        for j in np.argsort(P)[: cfg.top_formula]:
            if np.isfinite(P[j]):
                per_uav = np.empty(U, dtype=np.int64)
                per_uav[order] = idx[j]
                cands.append((float(P[j]), per_uav))
    cands.sort(key=lambda c: c[0])
    score = entry_scorer((arc, pts, seg, L), start_pos_m, model, sensor_pos_m, cfg, takeoff_slots)
    scored = sorted(((*score(per_uav), per_uav) for _, per_uav in cands[: cfg.top_formula]), key=lambda c: (c[0], -c[1]))
    return scored[:top], (arc, pts, seg, L), score


def entry_scorer(
    table, start_pos_m: np.ndarray, model: WorldModel, sensor_pos_m: np.ndarray, cfg: CycleConfig, takeoff_slots=None
):
    """The kinematic score of an entry choice (U,) grid indices of the arc `table` on this cycle:
    (peak AoI s, plus 1e4 if a battery falls below the reserve; min battery J). Each UAV's flight
    to an entry and round the cycle is sampled once and kept."""
    arc, pts, _, L = table
    sc = model.scenario
    U = len(start_pos_m)
    T = sc.time.episode_slots
    e0 = sc.uav.capacity_j * sc.uav.initial_energy_fraction
    sens = np.ascontiguousarray(sensor_pos_m)
    rules = scoring_rules(model)
    reserve = cfg.guard.reserve_fraction * sc.uav.capacity_j
    age0, energy0 = np.zeros(len(sens)), np.full(U, float(e0))
    routes: dict[tuple[int, int], np.ndarray] = {}
    # a start from the ground: no part in the first k slots (NaN: nothing collected, no power
    # drawn, as in the env)
    k = min(sc.uav.takeoff_slots if takeoff_slots is None else takeoff_slots, T)

    def score(per_uav: np.ndarray) -> tuple[float, float]:
        for u in range(U):
            if (u, per_uav[u]) not in routes:
                i = int(per_uav[u])
                flown = sample_route(start_pos_m[u], pts[i], arc, pts, L, arc[i], model.step_m, T - k)
                routes[(u, i)] = np.concatenate([np.full((k, 2), np.nan), flown])
        pos = np.stack([routes[(u, int(per_uav[u]))] for u in range(U)])
        peak, e_min = score_paths(pos, sens, rules, age0, energy0)
        return float(peak) + (1e4 if e_min < reserve else 0.0), float(e_min)

    return score


def refine_entries(score, per_uav: np.ndarray, n_grid: int, sweeps: int = 4) -> tuple[float, float, np.ndarray]:
    """Coordinate descent on each UAV's entry (grid steps of the arc table) with the kinematic
    score: the join formula ignores what the approach flights collect on their way."""
    peak, e_min = score(per_uav)
    best = (peak, -e_min)
    per_uav = per_uav.copy()
    for _ in range(sweeps):
        improved = False
        for u in range(len(per_uav)):
            for d in (-16, -8, -4, -2, -1, 1, 2, 4, 8, 16):
                trial = per_uav.copy()
                trial[u] = (trial[u] + d) % n_grid
                p2, e2 = score(trial)
                if (p2, -e2) < best:
                    best, per_uav, improved = (p2, -e2), trial, True
        if not improved:
            break
    return best[0], -best[1], per_uav


def entries_plan(cycle, start_pos_m, per_uav, table, v, margin, variant="") -> FleetPlan:
    arc, pts, seg, L = table
    t = octagonal_length(pts[per_uav] - start_pos_m) / v
    virtual = (arc[per_uav] - v * t) % L
    U = len(start_pos_m)
    order = np.argsort(virtual)
    gaps = np.diff(np.concatenate([virtual[order], virtual[order][:1] + L]))
    P = float(np.max(t[np.roll(order, -1)] + gaps / v))
    return FleetPlan(cycle, pts[per_uav].copy(), (seg[per_uav] + 1) % len(cycle), virtual, L / (U * v), P, L, margin, variant)


def charging_gates(model: WorldModel, count: int, depth_m: float, radius_m: float) -> np.ndarray:
    """`count` waypoint discs (centres (count, 2)) evenly around the LBD site, each `depth_m` inside
    the charging boundary: a cycle that touches them all dips into the charging area `count`
    times per lap, at different bearings, so every stretch of it gets charged."""
    rc = model.scenario.laser.charging_radius_m
    rho = max(rc - depth_m - radius_m, 0.0)
    ang = 2.0 * np.pi * (np.arange(count) + 0.5) / max(count, 1)
    return model.site_pos_m[0, :2] + rho * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def build_cycle(model: WorldModel, sensor_pos_m: np.ndarray, margin_m: float, cfg: CycleConfig, gates: int = 0) -> np.ndarray:
    ids = _operational_sensors(model)
    R = model.scenario.area.radius_m
    centers = sensor_pos_m[ids]
    radius = np.full(len(ids), max(model.comm_range_m - margin_m, 0.5))
    if gates:
        centers = np.vstack([centers, charging_gates(model, gates, cfg.gate_depth_m, cfg.gate_radius_m)])
        radius = np.concatenate([radius, np.full(gates, cfg.gate_radius_m)])
    _, pts = tspn_cycle(centers - model.center_m, radius, R - cfg.area_margin_m, runs=cfg.tsp_runs)
    return pts + model.center_m


def rosette_cycle(
    model: WorldModel,
    sensor_pos_m: np.ndarray,
    n_petals: int,
    portal_radius_m: float,
    margin_m: float,
    cfg: CycleConfig,
    rotation: float = 0.0,
    max_moves: int = 40,
) -> np.ndarray:
    """A cycle made of `n_petals` open paths, petal k from portal k to portal k+1 through the discs
    of angular sector k; portals lie `portal_radius_m` from the LBD site on the sector borders.
    With one petal per UAV every UAV starts next to its portal (short joins) and each petal dips
    into the charging area at both ends. The sector borders then hill-climb (one sensor across
    one border per move) to balance the petals: the longest petal sets the patrol period."""
    ids = _operational_sensors(model)
    R = model.scenario.area.radius_m
    site = model.site_pos_m[0, :2]
    pos = sensor_pos_m[ids]
    rel = pos - site
    ang = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - rotation, 2 * np.pi)
    srt = np.argsort(ang, kind="stable")
    n = len(ids)
    if n < 2 * n_petals:
        raise InfeasiblePlan(f"a rosette of {n_petals} petals needs at least {2 * n_petals} sensors, got {n}")
    r_disc = max(model.comm_range_m - margin_m, 0.5)
    centers = np.vstack([pos, np.zeros((n_petals, 2))]) - model.center_m
    radii = np.concatenate([np.full(n, r_disc), np.full(n_petals, cfg.portal_radius_m)])

    def sectors(cuts):
        return [srt[np.arange(cuts[k], cuts[k + 1] if k + 1 < n_petals else cuts[0] + n) % n] for k in range(n_petals)]

    def build(cuts, rounds):
        borders = [0.5 * (ang[srt[(c - 1) % n]] + ang[srt[c % n]] + (2 * np.pi if c % n == 0 else 0.0)) for c in cuts]
        portals = site + portal_radius_m * np.stack(
            [np.cos(np.add(borders, rotation)), np.sin(np.add(borders, rotation))], axis=1
        )
        centers[n:] = portals - model.center_m
        where = pos
        best = ((np.inf, np.inf), None, None)
        for _ in range(rounds):  # order on centres, then on the touch points
            seqs = [m[tspn_path(portals[k], portals[(k + 1) % n_petals], where[m], runs=3)] for k, m in enumerate(sectors(cuts))]
            full = np.concatenate([np.concatenate([[n + k], sq]) for k, sq in enumerate(seqs)]).astype(np.int64)
            pts = optimise_cycle(full, centers, radii, R - cfg.area_margin_m)
            at = np.flatnonzero(full >= n)
            seglen = octagonal_length(np.roll(pts, -1, axis=0) - pts)
            lengths = np.add.reduceat(seglen, at)
            key = (lengths.max(), lengths.sum())
            if key < best[0]:
                best = (key, pts, lengths)
            where = np.empty((n, 2))
            where[full[full < n]] = pts[full < n] + model.center_m
        return best

    cuts = np.rint(np.linspace(0, n, n_petals + 1)[:-1]).astype(int)
    key, pts, lengths = build(cuts, 1)
    for _ in range(max_moves):
        k = int(np.argmax(lengths))  # shrink the longest petal from either end
        moved = False
        for border, d in ((k, 1), ((k + 1) % n_petals, -1)):
            c = cuts.copy()
            c[border] += d
            if np.diff(np.concatenate([c, [c[0] + n]])).min() < 1:
                continue
            k2, p2, l2 = build(c, 1)
            if k2 < key:
                key, pts, lengths, cuts, moved = k2, p2, l2, c, True
                break
        if not moved:
            break
    k2, p2, _ = build(cuts, 2)
    if k2 < key:
        pts = p2
    return pts + model.center_m


def plan_fleet(
    scenario: Scenario,
    sensor_pos_m: np.ndarray,
    start_pos_m: np.ndarray | None = None,
    cfg: CycleConfig = CycleConfig(),
    workers: PlanWorkers | None = None,
) -> FleetPlan:
    """The best candidate plan for one layout, chosen by flying each in the deterministic model.
    `workers`: processes that share the search (the plan is the same without them)."""
    plan = best_candidate(scenario, sensor_pos_m, start_pos_m, cfg, workers)
    if plan.simulated_deaths > 0:
        raise InfeasiblePlan(_energy_message(WorldModel.from_scenario(scenario), plan))
    return plan


def best_candidate(
    scenario: Scenario,
    sensor_pos_m: np.ndarray,
    start_pos_m: np.ndarray | None = None,
    cfg: CycleConfig = CycleConfig(),
    workers: PlanWorkers | None = None,
) -> FleetPlan:
    """The finalist (`plan_candidates`) with the fewest dead UAVs, then the lowest peak AoI, flown in
    the deterministic model (a tie keeps the better rank). Each is flown in rank order and given up
    once its deaths and peak so far reach the best one's final ones: both only grow, so a finalist
    given up could not have come first."""
    sensor_pos_m = np.asarray(sensor_pos_m, dtype=np.float64)
    start = WorldModel.from_scenario(scenario).start_pos_m if start_pos_m is None else np.asarray(start_pos_m, dtype=np.float64)
    best: FleetPlan | None = None
    for plan in plan_candidates(scenario, sensor_pos_m, start, cfg, workers):
        beat = None if best is None else (best.simulated_deaths, best.simulated_peak_s)
        flown = simulate_plan(plan, scenario, sensor_pos_m, start, cfg, give_up_at=beat)
        if flown is not None:
            best = dataclasses.replace(plan, simulated_peak_s=flown[0], simulated_deaths=flown[1])
    if best is None:
        raise InfeasiblePlan(f"no candidate plan: no cycle gave an entry choice to refine (cycle.refine_top = {cfg.refine_top})")
    return best


class CycleSpec(NamedTuple):
    """One candidate cycle: a free cycle through `gates` charging gates (`petals` 0) or a rosette
    of `petals` petals, portals `portal_m` from the site, sectors turned by `rotation` rad."""

    margin_m: float
    name: str
    gates: int = 0
    petals: int = 0
    portal_m: float = 0.0
    rotation: float = 0.0


def cycle_specs(scenario: Scenario, n_uav: int, cfg: CycleConfig) -> list[CycleSpec]:
    """The candidate cycles of a fleet of `n_uav`: free cycles (every margin and gate count), then
    rosettes of U petals (and U / 2 for an even fleet of 4 or more), every portal radius and rotation."""
    specs = [CycleSpec(m, f"free, {g} charging gates", gates=g) for m, g in itertools.product(cfg.margins_m, cfg.gates)]
    petals = [n_uav] + ([n_uav // 2] if n_uav % 2 == 0 and n_uav >= 4 else [])
    radii = [f * scenario.laser.charging_radius_m for f in cfg.portal_fractions]
    for margin, n_p, rho, rot in itertools.product(cfg.margins_m, petals, radii, range(cfg.rotations)):
        name = f"rosette, {n_p} petals, portals at {rho:.0f} m, rotation {rot}"
        specs.append(CycleSpec(margin, name, petals=n_p, portal_m=rho, rotation=2 * np.pi * rot / (n_p * cfg.rotations)))
    return specs


def build_spec(model: WorldModel, sensor_pos_m: np.ndarray, spec: CycleSpec, cfg: CycleConfig) -> np.ndarray:
    """The cycle `spec` names, through the layout's collection discs."""
    if spec.petals:
        return rosette_cycle(model, sensor_pos_m, spec.petals, spec.portal_m, spec.margin_m, cfg, rotation=spec.rotation)
    return build_cycle(model, sensor_pos_m, spec.margin_m, cfg, spec.gates)


class _CycleJob(NamedTuple):
    """One candidate cycle (the fields of a `CycleSpec`, after the common ones) to build and rank
    entries on."""

    scenario: Scenario
    sensor_pos_m: np.ndarray
    start_pos_m: np.ndarray
    cfg: CycleConfig
    takeoffs: tuple[int, ...]  # takeoff slots the entries are scored for
    margin_m: float
    name: str
    gates: int = 0
    petals: int = 0
    portal_m: float = 0.0
    rotation: float = 0.0


class _Designed(NamedTuple):
    """A candidate cycle and, per takeoff, the best entry choices on it (`design_entries`)."""

    margin_m: float
    name: str
    cycle_m: np.ndarray
    table: tuple
    top: dict[int, list]


def _design_cycle(job: _CycleJob) -> list[_Designed]:
    """The job's cycle (and, with `cfg.reverse`, the same flown the other way round: it joins
    differently) with its entry choices. A pure function of the job: any process may run it."""
    model = WorldModel.from_scenario(job.scenario)
    cfg = job.cfg
    cycle = build_spec(model, job.sensor_pos_m, CycleSpec(*job[5:]), cfg)
    operational = job.sensor_pos_m[_operational_sensors(model)]
    out = []
    for name, c in ((job.name, cycle), (job.name + ", reversed", cycle[::-1].copy()))[: 2 if cfg.reverse else 1]:
        top, table = {}, None
        for k in job.takeoffs:
            top[k], table, _ = design_entries(c, job.start_pos_m, model, operational, cfg, top=2, takeoff_slots=k)
        out.append(_Designed(job.margin_m, name, c, table, top))
    return out


def plan_candidates(
    scenario: Scenario,
    sensor_pos_m: np.ndarray,
    start_pos_m: np.ndarray | None = None,
    cfg: CycleConfig = CycleConfig(),
    workers: PlanWorkers | None = None,
) -> list[FleetPlan]:
    """The finalists, best ranked first: each ranking's (airborne start, start from the ground)
    `simulate_top` best after refinement, not flown (their `simulated_*` fields stay unset):
    `best_candidate` flies them, `planning.tours` flies their tours. The candidate cycles are
    built and ranked by `workers` if given (the same finalists either way)."""
    cfg.validate()
    model = WorldModel.from_scenario(scenario)
    sensor_pos_m = np.asarray(sensor_pos_m, dtype=np.float64)
    start = model.start_pos_m if start_pos_m is None else np.asarray(start_pos_m, dtype=np.float64)
    check_feasible(model, sensor_pos_m)
    # a start from the ground: entries scored for it and for an airborne start, each ranking's best
    # flown (the simulation, which models the takeoff, decides): the score with the takeoff alone
    # ranked 8 UAVs' plans badly (192 s flown against 180 s for the airborne plan flown late)
    takeoffs = tuple(sorted({0, scenario.uav.takeoff_slots}))
    common = (scenario, sensor_pos_m, start, cfg, takeoffs)
    jobs = [_CycleJob(*common, *spec) for spec in cycle_specs(scenario, len(start), cfg)]
    # shared from both ends: the free cycles (LKH on every disc, the longest jobs) half at each,
    # so that the jobs left when the ends meet are short rosettes
    n_free = len(cfg.margins_m) * len(cfg.gates)
    order = [*range(n_free // 2), *range(n_free, len(jobs)), *range(n_free // 2, n_free)]
    designed: list[list[_Designed]] = [[] for _ in jobs]
    for i, d in zip(order, share(_design_cycle, [jobs[i] for i in order], workers), strict=True):
        designed[i] = d
    # every cycle, then every reversed one: the order ties are ranked in
    cycles = [d[0] for d in designed] + [d[1] for d in designed if len(d) > 1]
    operational = sensor_pos_m[_operational_sensors(model)]
    chosen = []
    for k in takeoffs:
        ranked = [(s, -e, d, per_uav) for d in cycles for s, e, per_uav in d.top[k]]
        ranked.sort(key=lambda r: r[:2])
        refined = []
        for _, _, d, per_uav in ranked[: cfg.refine_top]:
            score = entry_scorer(d.table, start, model, operational, cfg, takeoff_slots=k)
            s, e, per_uav = refine_entries(score, per_uav, len(d.table[0]))
            refined.append((s, -e, d, per_uav))
        refined.sort(key=lambda r: r[:2])
        chosen += [
            r
            for r in refined[: cfg.simulate_top]
            if not any(r[2].name == c[2].name and np.array_equal(r[3], c[3]) for c in chosen)
        ]
    v = scenario.uav.speed_mps
    return [entries_plan(d.cycle_m, start, per_uav, d.table, v, d.margin_m, d.name) for _, _, d, per_uav in chosen]


def _same_entries(a, b) -> bool:
    """Two refined candidates (score, -battery, designed cycle, entries) are one plan."""
    return a[2].name == b[2].name and np.array_equal(a[3], b[3])


def _energy_message(model: WorldModel, plan: FleetPlan) -> str:
    sc = model.scenario
    gain = sc.laser.power_w * sc.laser.efficiency
    return (
        f"no plan keeps the fleet alive: {plan.simulated_deaths} UAV(s) run out of energy even with the "
        f"charging detours (laser.efficiency = {sc.laser.efficiency:g} gives {gain:.1f} W in the charging "
        f"area of radius {sc.laser.charging_radius_m:g} m against {model.move_power_w:.1f} W cruise power, "
        f"battery {sc.uav.capacity_j:g} J starting at {sc.uav.initial_energy_fraction:.0%})"
    )


def pinned_scenario(scenario: Scenario, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray) -> Scenario:
    """`scenario` with this sensor layout and these start positions fixed (to fly a plan on them),
    and without its events: a plan is made for the world known in advance (its wind included),
    not for a loss or an outage nobody can foresee."""
    return dataclasses.replace(
        scenario,
        events=EventsConfig(),
        sensors=dataclasses.replace(
            scenario.sensors, positions_m=tuple(map(tuple, np.asarray(sensor_pos_m).tolist())), layout="fixed"
        ),
        uav=dataclasses.replace(scenario.uav, start_positions_m=tuple(map(tuple, np.asarray(start_pos_m).tolist()))),
    )


def simulate_plan(
    plan: FleetPlan,
    scenario: Scenario,
    sensor_pos_m: np.ndarray,
    start_pos_m: np.ndarray,
    cfg: CycleConfig,
    give_up_at: tuple[int, float] | None = None,
) -> tuple[float, int] | None:
    """Fly the plan for one episode in the deterministic model: (peak AoI s, dead UAVs). With
    `give_up_at` (deaths, peak): None as soon as the flight's (dead UAVs, peak) so far reach it."""
    # the physics only: a plan's score is its peak and its deaths, no observation or reward
    from world_model.stepper import SlotStepper

    model = WorldModel.from_scenario(pinned_scenario(scenario, sensor_pos_m, start_pos_m))
    stepper = SlotStepper(model)
    w = stepper.reset(stepper.layouts_for(1, 0), seed=0)
    ctl = FleetController(plan, model, start_pos_m, cfg)
    U = model.n_uav
    while not stepper.done:
        acts = np.array(
            [[ctl.act_one(u, w.uav_pos_m[0, u], float(w.uav_energy_j[0, u]), int(w.slot[0])) for u in range(U)]], dtype=np.int64
        )
        stepper.step(acts)
        if give_up_at is not None and (int((~w.uav_alive[0] & ~w.uav_lost[0]).sum()), float(w.peak_aoi_s[0])) >= give_up_at:
            return None
    return float(w.peak_aoi_s[0]), int((~w.uav_alive[0] & ~w.uav_lost[0]).sum())
