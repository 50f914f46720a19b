"""Re-planning a shared-tour fleet when it loses a UAV mid-mission, from the state it is in.

Survivors that keep flying the old tour cannot do better than twice the old spacing in the round
after a loss (docs/bounds.md "After a loss"): the sensors ahead of the lost UAV are as old as the
spacing and nobody is near them. `replan_tour` leaves the old tour: it plans the cycles a fleet
of the survivors' size would fly (`planning.cycle`: free cycles through the collection discs,
with charging gates, and rosettes; each both ways) and chooses where each survivor joins one, by
flying every choice on ideal kinematics (`planning.kinematic`: each survivor's path checked against
the sensors once, `route_hits`, and a fleet's choice of paths scored from those tables,
`score_hits`) from the sensors' ages and the batteries now, to the end of the episode. A choice
is scored by its peak AoI over that rest, and by its lowest battery (one below the guard's reserve
loses to every choice that keeps it). The cycles depend on the layout and the fleet's size only, so they are built once per
(scenario, layout, size) and kept; the entries are searched at each change (random choices on a
coarse grid of the cycle, then steepest descents from the best few), from a fixed seed, so every
runtime that knows the same state computes the same tour. The best few cycles, each with its
entries, are then flown in the deterministic model from the state (`fly_from_state`): the fleet
flies a tour of targets, not the cycle itself (a target counts as reached at its disc's edge, a
route point a little early), and the cycle that flies best is kept.

The plan's tour is flown like any other (`planning.tours.tour_of_plan`): the fleet driver
(`fleet_brain.driver.FleetDriver`) takes it through the `replanner` it is given.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fleet_brain.cycle_flight import CycleConfig, arc_table
from fleet_brain.driver import FleetDriver, FleetTour
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from world_model import WorldModel

from .cycle import InfeasiblePlan, build_spec, cycle_specs, entries_plan, pinned_scenario
from .kinematic import route_hits, sample_route, score_hits, score_paths, scoring_rules
from .tours import tour_of_plan

STEPS = (-64, -32, -16, -8, -4, -2, -1, 1, 2, 4, 8, 16, 32, 64)
"""Moves of one survivor's entry along the cycle in the descent (points of the arc table, ~2.5 m)."""
TRIAL_CHUNK = 250
"""Random choices scored per call: the cut-off of the next chunk is the best kept so far."""


@dataclass(frozen=True)
class ReplanConfig:
    rotations: int = 8
    """Rosettes: sector rotations tried (the planner's default is 4: a re-plan starts from
    survivors spread over the area, and more rosettes gave it 11 s of peak on the 24 yardstick layouts)."""
    portal_fractions: tuple[float, ...] = (0.5, 0.72, 0.9)
    """Rosettes: portal distances from the LBD site, as fractions of the charging radius."""
    trials: int = 2000
    """Random entry choices scored per cycle before the descent."""
    descents: int = 8
    """The best random choices per cycle refined by steepest descent."""
    grid: int = 60
    """Entry points per cycle the random choices are drawn from (evenly along it)."""
    descent_steps: int = 40
    """Steps of each descent at most (each scores every survivor's every move and takes the best)."""
    refined: int = 64
    """The cycles with the best random choices whose entries are refined by the descents (64: all
    of them for fleets up to 16; 16 saved 2.6 s of the 12 s a re-plan took beside another process,
    and lost 2.3 s of peak on the 24 yardstick layouts)."""
    flown: int = 12
    """The best cycles (each with its best entries by ideal kinematics) flown in the model from the state."""
    seed: int = 0
    """Seed of the random entry choices (the same state gives the same tour in every runtime)."""

    def validate(self) -> ReplanConfig:
        if self.rotations < 1 or not self.portal_fractions or any(not 0 <= f <= 1 for f in self.portal_fractions):
            raise ValueError(
                f"replan.rotations = {self.rotations}, portal_fractions = {self.portal_fractions}: "
                "need rotations >= 1 and fractions of the charging radius in [0, 1]"
            )
        for name in ("trials", "descents", "grid", "descent_steps", "refined", "flown"):
            if getattr(self, name) < 1:
                raise ValueError(f"replan.{name} = {getattr(self, name)}: must be >= 1")
        return self

    def cycles(self) -> CycleConfig:
        """The cycle planner's settings the candidate cycles are built with."""
        return dataclasses.replace(CycleConfig(), rotations=self.rotations, portal_fractions=self.portal_fractions)


_CYCLES: dict[bytes, list[tuple[str, float, np.ndarray]]] = {}
_CYCLES_SIZE = 64


def forget_cycles() -> None:
    """Drop the kept candidate cycles (a benchmark times a re-plan that builds them)."""
    _CYCLES.clear()


class Replanned(NamedTuple):
    """The survivors' new tour and what the re-plan predicted for it."""

    tour: FleetTour  # entries: one per survivor, in the order given
    flown_peak_s: float  # peak AoI over the rest of the episode, the tour flown in the model (`fly_from_state`)
    kinematic_peak_s: float  # the same on ideal kinematics (plus 1e4 if a battery falls below the reserve)
    kinematic_min_battery_j: float
    variant: str  # the cycle it is on


def survivor_scenario(model: WorldModel, sensor_pos_m: np.ndarray, pos_m: np.ndarray):
    """The mission's scenario for a fleet of the survivors (their count and positions), the layout
    pinned and without events (a plan is made for the world known now)."""
    sc = model.scenario
    sc = dataclasses.replace(sc, uav=dataclasses.replace(sc.uav, count=len(pos_m), takeoff_slots=0))
    return pinned_scenario(sc, sensor_pos_m, pos_m)


def survivor_cycles(model: WorldModel, cfg: CycleConfig) -> list[tuple[str, float, np.ndarray]]:
    """(name, margin m, cycle (k, 2)) of every candidate cycle for a fleet of `model`'s size on its
    layout, each also reversed. Cached."""
    sc = model.scenario
    sensors = np.asarray(model.sensor_layout(), dtype=np.float64)
    key = repr(dataclasses.replace(sc, uav=dataclasses.replace(sc.uav, start_positions_m=()))).encode() + repr(cfg).encode()
    key += sensors.tobytes()
    if key in _CYCLES:
        return _CYCLES[key]
    out = []
    for spec in cycle_specs(sc, model.n_uav, cfg):
        if spec.petals == 1:  # (one survivor: its free cycles)
            continue
        try:
            out.append((spec.name, spec.margin_m, build_spec(model, sensors, spec, cfg)))
        except InfeasiblePlan:
            continue
    if cfg.reverse:
        out += [(name + ", reversed", m, c[::-1].copy()) for name, m, c in out]
    if len(_CYCLES) >= _CYCLES_SIZE:
        del _CYCLES[next(iter(_CYCLES))]
    _CYCLES[key] = out
    return out


def replan_tour(
    model: WorldModel,
    sensor_pos_m: np.ndarray,
    pos_m: np.ndarray,
    energy_j: np.ndarray,
    age_s: np.ndarray,
    sensor_ok: np.ndarray,
    slots_left: int,
    targets: TargetConfig,
    cfg: ReplanConfig = ReplanConfig(),
) -> Replanned:
    """The tour of the layout `sensor_pos_m` (S, 2) for the survivors at `pos_m` (n, 2) with
    batteries `energy_j` (n,), the sensors' ages `age_s` (S,) now (`sensor_ok` (S,): those that
    count), `slots_left` slots to fly: each candidate cycle's best entries by ideal kinematics, the
    `cfg.flown` best of them flown in the model from this state (`fly_from_state`), the one with the
    fewest deaths, then the lowest peak AoI over those slots."""
    # the state as the wire carries it (MAVLink float32 positions, batteries and ages): a runtime's
    # replica and the env then plan from the same numbers, and in lockstep fly the same tour
    pos_m, energy_j = _as_sent(pos_m), _as_sent(energy_j)
    age_s = _as_sent(age_s)
    n, S = len(pos_m), model.n_sensor
    if n < 1 or pos_m.shape != (n, 2) or energy_j.shape != (n,):
        raise ValueError(f"replan_tour: pos_m {pos_m.shape} and energy_j {energy_j.shape} must be (n, 2) and (n,), n >= 1")
    if np.shape(age_s) != (S,) or np.shape(sensor_ok) != (S,):
        raise ValueError(f"replan_tour: age_s and sensor_ok must have shape ({S},)")
    if slots_left < 1:
        raise ValueError(f"replan_tour: slots_left = {slots_left}, must be >= 1")
    sensors = np.asarray(sensor_pos_m, dtype=np.float64)
    if sensors.shape != (S, 2):
        raise ValueError(f"replan_tour: sensor_pos_m has shape {sensors.shape}, expected ({S}, 2)")
    model_n = WorldModel.from_scenario(survivor_scenario(model, sensors, pos_m))
    sc = model_n.scenario
    ok = np.asarray(sensor_ok, dtype=bool)
    counted = np.ascontiguousarray(sensors[ok])
    ages = np.ascontiguousarray(np.asarray(age_s, dtype=np.float64)[ok])
    rules = scoring_rules(model_n)
    reserve_j = targets.guard.reserve_fraction * sc.uav.capacity_j
    cfg.validate()
    rng = np.random.default_rng(cfg.seed)
    sampled = []  # per cycle: (its best random choice's key, name, margin, cycle, table, search)
    for name, margin, cycle in survivor_cycles(model_n, cfg.cycles()):
        table = arc_table(cycle)
        search = _EntrySearch(table, model_n.step_m, pos_m, energy_j, counted, ages, rules, reserve_j, slots_left, cfg)
        sampled.append((search.sample(rng), name, margin, cycle, table, search))
    if not sampled:
        raise InfeasiblePlan("replan_tour: no candidate cycle for the survivors")
    sampled.sort(key=lambda f: f[0])
    finalists = []  # the refined cycles' best entries: (kinematic key, name, margin, cycle, table, entries)
    for _, _, _, _, _, search in sampled[cfg.refined :]:
        search.release()
    for _, name, margin, cycle, table, search in sampled[: cfg.refined]:
        key, per = search.descend()
        search.release()  # the peak is then the sampled searches' tables plus one descent's
        finalists.append((key, name, margin, cycle, table, per))
    finalists.sort(key=lambda f: f[0])
    finalists = finalists[: cfg.flown]
    tours = []
    for _, name, margin, cycle, table, per in finalists:
        plan = entries_plan(cycle, pos_m, per, table, sc.uav.speed_mps, margin, name)
        tours.append(tour_of_plan(model_n, plan, sensors, pos_m, targets)[0])
    flown = fly_from_state(model_n, tours, pos_m, energy_j, age_s, sensor_ok, slots_left, targets)
    k = min(range(len(tours)), key=lambda i: (*flown[i], finalists[i][0]))
    (peak, neg_e), name = finalists[k][0], finalists[k][1]
    return Replanned(tours[k], flown[k][1], peak, -neg_e, name)


def _as_sent(values) -> np.ndarray:
    """float64 values rounded to float32 (what a MAVLink float field holds)."""
    return np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64)


class _Routes:
    """Each survivor's flight to one entry point and round the cycle, scored once (`route_hits`, its
    lowest battery), and kept in one array for `score_hits`."""

    def __init__(self, table, step_m, pos_m, energy_j, counted, rules, slots_left):
        self.table, self.step_m, self.pos_m, self.energy_j = table, step_m, pos_m, energy_j
        self.counted, self.rules, self.slots_left = counted, rules, slots_left
        self.M = len(table[0])
        self.row = np.full(len(pos_m) * self.M, -1, dtype=np.int64)  # (survivor, entry) -> row, -1: not yet
        self.count = 0
        self.hits = np.zeros((64, len(counted), slots_left), dtype=np.bool_)
        self.e_min = np.zeros(64)

    def rows(self, choices: np.ndarray) -> np.ndarray:
        """(C, n) entry points (arc-table indices) -> (C, n) rows of `hits`."""
        flat = np.arange(choices.shape[1])[None, :] * self.M + choices
        for key in np.unique(flat[self.row[flat] < 0]):
            self._add(int(key) // self.M, int(key) % self.M, int(key))
        return self.row[flat]

    def _add(self, u: int, i: int, key: int) -> None:
        arc, pts, _, L = self.table
        path = sample_route(self.pos_m[u], pts[i], arc, pts, L, arc[i], self.step_m, self.slots_left)
        k = self.count
        if k == len(self.e_min):  # grow both by half
            extra = k // 2
            self.hits = np.concatenate([self.hits, np.zeros((extra,) + self.hits.shape[1:], dtype=np.bool_)])
            self.e_min = np.concatenate([self.e_min, np.zeros(extra)])
        self.hits[k] = route_hits(path, self.counted, self.rules.range_m)
        self.e_min[k] = score_paths(path[None], np.empty((0, 2)), self.rules, np.empty(0), self.energy_j[u : u + 1])[1]
        self.row[key] = k
        self.count += 1


class _EntrySearch:
    """The entries (n,) on one cycle by ideal kinematics, keyed (peak s, -min battery J): `sample`
    scores `cfg.trials` random choices on a grid of `cfg.grid` points and keeps the best
    `cfg.descents`; `descend` runs a steepest descent from each (a step scores every survivor's
    every move in `STEPS` and takes the best)."""

    def __init__(self, table, step_m, pos_m, energy_j, counted, ages, rules, reserve_j, slots_left, cfg: ReplanConfig):
        self.M, self.n, self.cfg, self.reserve_j, self.slot_s = len(table[0]), len(pos_m), cfg, reserve_j, rules.slot_s
        oldest = np.argsort(-ages, kind="stable")  # scored first: a losing choice is cut short sooner
        self.ages = ages[oldest]
        self.routes = _Routes(table, step_m, pos_m, energy_j, counted[oldest], rules, slots_left)
        self.top: list[tuple[tuple[float, float], np.ndarray]] = []

    def keys(self, choices: np.ndarray, cap_s: float) -> list[tuple[float, float]]:
        rows = self.routes.rows(choices)
        peaks = score_hits(self.routes.hits, rows, self.ages, self.slot_s, cap_s)
        e_min = self.routes.e_min[rows].min(axis=1)
        return [(float(p) + (1e4 if e < self.reserve_j else 0.0), -float(e)) for p, e in zip(peaks, e_min, strict=True)]

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        """The best random choice's key."""
        cfg = self.cfg
        trials = rng.choice(np.arange(0, self.M, max(1, self.M // cfg.grid)), (cfg.trials, self.n))
        # in chunks: a choice whose peak passes the worst of those kept so far is cut short (a peak
        # only grows), which keeps the same choices as scoring each whole
        top: list[tuple[tuple[float, float], int]] = []
        for lo in range(0, len(trials), TRIAL_CHUNK):
            cap = top[-1][0][0] if len(top) == cfg.descents else np.inf
            top = sorted([*top, *((k, lo + j) for j, k in enumerate(self.keys(trials[lo : lo + TRIAL_CHUNK], cap)))])
            top = top[: cfg.descents]
        self.top = [(k, trials[i]) for k, i in top]
        return self.top[0][0]

    def release(self) -> None:
        """Free the hit tables (S x slots bytes per route scored, ~10 MB a cycle): the search is done."""
        r = self.routes
        r.hits, r.e_min, r.row, r.count = r.hits[:0].copy(), r.e_min[:0].copy(), np.full_like(r.row, -1), 0

    def descend(self) -> tuple[tuple[float, float], np.ndarray]:
        """The best key and entries after the descents."""
        moves = list(itertools.product(range(self.n), STEPS))
        best = None
        for k, per in self.top:
            for _ in range(self.cfg.descent_steps):
                cand = np.repeat(per[None], len(moves), axis=0)
                for j, (u, d) in enumerate(moves):
                    cand[j, u] = (cand[j, u] + d) % self.M
                ks = self.keys(cand, k[0])
                j = min(range(len(ks)), key=lambda j: (ks[j], j))
                if not ks[j] < k:
                    break
                per, k = cand[j], ks[j]
            if best is None or k < best[0]:
                best = (k, per)
        assert best is not None  # (`sample` keeps at least one choice)
        return best


def fly_from_state(model_n: WorldModel, tours, pos_m, energy_j, age_s, sensor_ok, slots_left, targets: TargetConfig):
    """(dead UAVs, peak AoI s over the rest) of each tour flown by the tour teacher in the
    deterministic model from this state (the survivors' positions and batteries, the ages), one
    env copy each: the kinematic score flies the cycle itself, the fleet flies its tour (targets
    reached at the disc's edge, route points retired a little early), and the two can differ."""
    from world_model.stepper import SlotStepper

    K, n = len(tours), len(pos_m)
    stepper = SlotStepper(model_n)
    sensors = np.broadcast_to(np.asarray(model_n.sensor_layout()), (K, model_n.n_sensor, 2))
    w = stepper.reset(sensors, np.broadcast_to(pos_m, (K, n, 2)).copy(), seed=0)
    w.uav_energy_j[:] = energy_j
    w.sensor_age_s[:] = np.where(np.asarray(sensor_ok, dtype=bool), np.asarray(age_s, dtype=np.float64), 0.0)
    w.slot[:] = model_n.scenario.time.episode_slots - slots_left
    driver = FleetDriver(model_n, K, targets)
    driver.reset_tours(tours, TourTeacher())
    if targets.respace_after_replan:  # as the fleet's driver does right after it takes the tour
        ok = model_n.sensor_operational(w)
        for b in range(K):
            driver.respace(b, w.uav_pos_m[b], w.uav_energy_j[b], w.uav_alive[b], w.sensor_age_s[b], ok[b])
    while not stepper.done:
        ok = model_n.sensor_operational(w)
        stepper.step(driver.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    dead = (~w.uav_alive & ~w.uav_lost).sum(axis=1)
    return [(int(d), float(p)) for d, p in zip(dead, w.peak_aoi_s, strict=True)]


def fly_ahead(model: WorldModel, ahead, age_s, sensor_ok) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The fleet's state `ahead.slots` slots after `ahead`'s (`fleet_brain.replan_frames.Ahead`): its
    driver flown on in the deterministic model without the scenario's events (nobody foresees the
    next loss), from the UAVs' positions and batteries, the ages and the operational sensors given.
    (positions (U, 2), batteries (U,), ages (S,), alive (U,): a UAV that dies on the way is no
    longer alive; the peak AoI of that flight, s.)"""
    from world_model.stepper import SlotStepper

    sc = dataclasses.replace(model.scenario, events=type(model.scenario.events)())
    model_f = WorldModel.from_scenario(sc) if sc != model.scenario else model
    stepper = SlotStepper(model_f)
    sensors = np.asarray(model.sensor_layout(), dtype=np.float64)[None]
    w = stepper.reset(sensors, np.asarray(ahead.pos_m, dtype=np.float64)[None].copy(), seed=0)
    alive = np.asarray(ahead.alive, dtype=bool)
    w.uav_energy_j[0] = ahead.energy_j
    w.uav_alive[0], w.uav_lost[0] = alive, ~alive
    ok = np.asarray(sensor_ok, dtype=bool)
    w.sensor_age_s[0] = np.where(ok, np.asarray(age_s, dtype=np.float64), 0.0)
    w.slot[:] = ahead.slot
    for _ in range(min(ahead.slots, sc.time.episode_slots - ahead.slot)):
        ops = model_f.sensor_operational(w)
        stepper.step(ahead.driver.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ops))
    return (
        w.uav_pos_m[0].copy(),
        w.uav_energy_j[0].copy(),
        w.sensor_age_s[0].copy(),
        w.uav_alive[0].copy(),
        float(w.peak_aoi_s[0]),
    )


def switch_or_stay(model: WorldModel, ahead, tour: FleetTour, state, sensor_ok, targets: TargetConfig) -> tuple[bool, str]:
    """Whether the survivors should leave the tour they were re-spaced on for the re-plan's `tour`
    at the slot `ahead` was flown to: both flown to the end in the model from the state the flight
    ahead reached (`state`: `fly_ahead`'s positions, batteries, ages, alive; its driver, re-spaced,
    flies on). (switch, why): the tour must fly fewer deaths, or as few and a lower peak. A re-plan
    that comes late can cost more than the re-spacing it ends (paper layout 202, 40 slots late: 332 s
    against 326 s re-spaced)."""
    pos, energy, age, alive, _ = state
    slot = ahead.slot + ahead.slots
    left = model.scenario.time.episode_slots - slot
    ok = np.asarray(sensor_ok, dtype=bool)
    keep = dataclasses.replace(ahead, pos_m=pos, energy_j=energy, alive=alive, slot=slot, slots=left)
    *_, kept_alive, kept_peak = fly_ahead(model, keep, age, ok)
    kept = (int((alive & ~kept_alive).sum()), kept_peak)
    sensors = model.sensor_layout()
    model_n = WorldModel.from_scenario(survivor_scenario(model, sensors, pos[alive]))
    new = fly_from_state(model_n, [tour], pos[alive], energy[alive], age, ok, left, targets)[0]
    why = f"from slot {slot}: re-planned {new[1]:.0f} s ({new[0]} dead), re-spaced {kept[1]:.0f} s ({kept[0]} dead)"
    return new < kept, why


class TourReplanner:
    """`replan_tour` as the fleet driver's `Replanner` (`fleet_brain.driver`); `last` keeps the
    latest `Replanned` (what it predicted)."""

    def __init__(self, targets: TargetConfig, cfg: ReplanConfig = ReplanConfig()):
        self.targets, self.cfg = targets, cfg.validate()
        self.last: Replanned | None = None

    def __call__(self, model, sensor_pos_m, pos_m, energy_j, age_s, sensor_ok, slots_left) -> FleetTour | None:
        try:
            self.last = replan_tour(model, sensor_pos_m, pos_m, energy_j, age_s, sensor_ok, slots_left, self.targets, self.cfg)
        except InfeasiblePlan:
            return None  # (the driver re-spaces on the old tour)
        return self.last.tour
