"""The fleet's shared tour of a layout: the search that plans it (seconds; cached).

`fleet_tour` is a deterministic function of the scenario, the layout and the start positions, so
every runtime that plans at its start computes the tour the evaluation flies; `lbdsil plan` writes
it to a plan file (`fleet_brain.plan_file`) so that a runtime need not. Candidates: the TSPN tour
through the collection discs (`planning.tspn`) and the tours of the cycle planner's plans
(`planning.cycle`), each with the join formula's entries; `tour="best"` keeps the one on which the
tour teacher, flown in the deterministic model, loses no UAV and has the lowest peak AoI.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from fleet_brain.cycle_flight import arc_table
from fleet_brain.driver import FleetDriver, FleetTour
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from world_model import Scenario
from world_model.entities import tour_positions
from world_model.geometry import cycle_length_m

from .cycle import CycleConfig, InfeasiblePlan, best_candidate, design_entries, pinned_scenario, plan_candidates
from .tspn import tspn_cycle
from .workers import PlanWorkers, share

_TOUR_CACHE: dict[bytes, FleetTour] = {}
_TOUR_CACHE_SIZE = 256  # planned tours kept (a runtime needs one; an evaluation one per layout)


def mission_tour(model, cfg: TargetConfig, workers: PlanWorkers | None = None) -> FleetTour:
    """The tour of a mission: the scenario's own layout, flown from its start positions. What each
    fleet runtime plans at its start and what `lbdsil plan` writes (`fleet_brain.plan_file`) instead."""
    layout, start = np.asarray(model.sensor_layout(), dtype=np.float64), np.asarray(model.start_pos_m, dtype=np.float64)
    return fleet_tour(model, layout, start, cfg, workers)


def fleet_tour(
    model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, cfg: TargetConfig, workers: PlanWorkers | None = None
) -> FleetTour:
    """The shared tour `cfg.tour` names, a deterministic function of the scenario, the layout and
    the start positions, so every runtime computes the one the evaluation flies. Cached. The
    search is shared with `workers` if given (the same tour either way)."""
    if cfg.tour == "tspn":  # milliseconds; training draws new layouts all the time
        return _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=1)[0]
    key = repr(model.scenario.to_dict()).encode() + sensor_pos_m.tobytes() + start_pos_m.tobytes() + repr(cfg).encode()
    if key not in _TOUR_CACHE:
        if cfg.tour == "cycle":
            tour = (
                _plan_tours(model, sensor_pos_m, start_pos_m, cfg, workers=workers)  # no feasible plan: TSPN
                or _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=1)
            )[0]
        else:
            tour = _best_tour(model, sensor_pos_m, start_pos_m, cfg, workers)
        if len(_TOUR_CACHE) >= _TOUR_CACHE_SIZE:
            del _TOUR_CACHE[next(iter(_TOUR_CACHE))]
        _TOUR_CACHE[key] = tour
    return _TOUR_CACHE[key]


def layout_tours(model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, cfg: TargetConfig) -> list[FleetTour]:
    """One tour per env copy (`FleetDriver.reset_tours`) of these layouts (B, S, 2) flown from these
    start positions (B, U, 2); copies of one layout and start (an evaluation's) share it."""
    sensor_pos_m = np.asarray(sensor_pos_m, dtype=np.float64)
    start_pos_m = np.asarray(start_pos_m, dtype=np.float64)
    S, U = model.n_sensor, model.n_uav
    if sensor_pos_m.ndim != 3 or sensor_pos_m.shape[1:] != (S, 2):
        raise ValueError(f"sensor_pos_m has shape {sensor_pos_m.shape}, expected (B, {S}, 2)")
    if start_pos_m.shape != (len(sensor_pos_m), U, 2):
        raise ValueError(f"start_pos_m has shape {start_pos_m.shape}, expected ({len(sensor_pos_m)}, {U}, 2)")
    tours: dict[bytes, FleetTour] = {}
    keys = [sensor_pos_m[b].tobytes() + start_pos_m[b].tobytes() for b in range(len(sensor_pos_m))]
    for b, key in enumerate(keys):
        if key not in tours:
            tours[key] = fleet_tour(model, sensor_pos_m[b], start_pos_m[b], cfg)
    return [tours[key] for key in keys]


def _entry_sensors(
    model, order: np.ndarray, touch_m: np.ndarray, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, top: int
) -> list[np.ndarray]:
    """Up to `top` choices of (U,) entry sensors on the tour visiting `order` through `touch_m`
    (S, 2): the cycle planner's join formula (`planning.cycle.design_entries`), best first."""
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


def _plan_tours(
    model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, cfg: TargetConfig, top: int = 0, workers: PlanWorkers | None = None
) -> list[FleetTour]:
    """The tour of `heuristic:cycle`'s plan: each sensor at the first point of the plan's cycle
    inside its disc (shrunk by the margin), in that order; each UAV's entry is the first sensor
    after its entry point. With `top`, the tours of every plan the planner flew, each also with
    the join formula's `top` entry choices. Empty if no plan is feasible."""
    try:
        if top:  # the candidates are flown by the teacher in `_best_tour`: no need to fly them here
            plans = plan_candidates(
                model.scenario,
                sensor_pos_m,
                start_pos_m,
                CycleConfig(simulate_top=cfg.tour_plans, refine_top=max(8, cfg.tour_plans)),
                workers,
            )
        else:
            plans = [best_candidate(model.scenario, sensor_pos_m, start_pos_m, workers=workers)]
    except InfeasiblePlan:
        return []
    tours = []
    for plan in plans:  # a plan that loses a UAV in the planner's own flight is no tour
        if plan.simulated_deaths > 0:
            continue
        tour, order = tour_of_plan(model, plan, sensor_pos_m, start_pos_m, cfg)
        tours.append(tour)
        for k, e in enumerate(_entry_sensors(model, order, tour.goal_m, sensor_pos_m, start_pos_m, top) if top else []):
            tours.append(dataclasses.replace(tour, entries=e, entry_via_m=None, source=f"{tour.source}, entries {k}"))
    return tours


def tour_of_plan(model, plan, sensor_pos_m, start_pos_m, cfg: TargetConfig) -> tuple[FleetTour, np.ndarray]:
    """One plan's tour (see `_plan_tours`) and its visiting order. The legs between touch points
    follow the plan's cycle (its bends, the rosettes' dips into the charging area) and every UAV
    joins through its plan entry point, so the fleet keeps the plan's spacing and charging."""
    arc, pts, seg, L = arc_table(plan.cycle_m, 1.0)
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


def _best_tour(model, sensor_pos_m, start_pos_m, cfg: TargetConfig, workers: PlanWorkers | None = None) -> FleetTour:
    """The candidate tour (the cycle plan's and the TSPN tour both ways, each with the join
    formula's best entries) on which the tour teacher, flown in the deterministic model, loses
    no UAV and has the lowest peak AoI: the network imitates that teacher, so the tour that suits
    the teacher suits it. The candidates fly at once, one env copy each (in as many batches as
    `workers` has processes: each copy flies as it would alone, in the wind of its place in the whole)."""
    cands = _plan_tours(model, sensor_pos_m, start_pos_m, cfg, top=cfg.tour_entries, workers=workers)
    cands += _tspn_tours(model, sensor_pos_m, start_pos_m, cfg, top=cfg.tour_entries, both_ways=True)
    pinned = pinned_scenario(model.scenario, sensor_pos_m, start_pos_m)
    batches = min(workers.processes if workers is not None and workers.active else 1, len(cands))
    parts = np.array_split(np.arange(len(cands)), batches)
    jobs = [_TourFlight(pinned, [cands[i] for i in p], cfg, int(p[0])) for p in parts]
    flown = [r for rows in share(_fly_tours, jobs, workers) for r in rows]
    return cands[min((*r, k) for k, r in enumerate(flown))[3]]


class _TourFlight(NamedTuple):
    """Candidate tours to fly with the tour teacher in the world of `scenario` (layout and starts
    pinned), as env copies `first`, `first` + 1, ... of the whole batch (their gusts)."""

    scenario: Scenario
    tours: list[FleetTour]
    cfg: TargetConfig
    first: int = 0


def _fly_tours(job: _TourFlight) -> list[tuple[int, float, float]]:
    """(dead UAVs, peak AoI s, mean AoI s) of each tour flown by the tour teacher, one env copy each."""
    from world_model import WorldModel
    from world_model.stepper import SlotStepper

    pinned = WorldModel.from_scenario(job.scenario)
    stepper = SlotStepper(pinned)
    w = stepper.reset(stepper.layouts_for(len(job.tours), 0), seed=0, first_episode=job.first)
    driver = FleetDriver(pinned, len(job.tours), dataclasses.replace(job.cfg, tour="tspn"))
    driver.reset_tours(job.tours, TourTeacher())
    while not stepper.done:
        ok = pinned.sensor_operational(w)
        stepper.step(driver.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    dead = (~w.uav_alive & ~w.uav_lost).sum(axis=1)
    return [(int(d), float(p), float(m)) for d, p, m in zip(dead, w.peak_aoi_s, w.mean_aoi_s(), strict=True)]
