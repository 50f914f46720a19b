"""The shared-cycle planner: TSPN geometry, compass tracking, plans and their errors."""

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from evaluation.heuristics import make_heuristic
from fleet_brain.cycle_flight import CycleConfig, FleetController
from fleet_brain.track import MOVES, PolylineFollower
from planning.cycle import InfeasiblePlan, check_feasible, plan_fleet
from planning.tspn import tspn_cycle
from tests.conftest import make_scenario
from world_model import ACTION_DIRECTIONS, WorldModel
from world_model.geometry import cycle_length_m, octagonal_length


def test_octagonal_length_is_the_compass_move_flight_length():
    assert octagonal_length(np.array([10.0, 0.0])) == pytest.approx(10.0)
    assert octagonal_length(np.array([3.0, 3.0])) == pytest.approx(3.0 * np.sqrt(2.0))
    # 22.5 deg off a compass direction: |d| (sin 22.5 + sin 22.5) / sin 45 = 1.0824 |d|
    d = np.array([np.cos(np.pi / 8), np.sin(np.pi / 8)]) * 100.0
    assert octagonal_length(d) == pytest.approx(100.0 * 2 * np.sin(np.pi / 8) / np.sin(np.pi / 4))
    np.testing.assert_allclose(MOVES, ACTION_DIRECTIONS[:8])


def test_tspn_of_collinear_discs_is_the_gap_between_the_outer_discs():
    # discs of radius 10 on a line every 30 m: the shortest closed path touching all goes from the
    # first disc's inner edge to the last one's and back: 2 * (90 - 2 * 10) = 140 m
    centers = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0], [90.0, 0.0]])
    order, pts = tspn_cycle(centers, np.full(4, 10.0), area_radius_m=1000.0)
    assert sorted(order.tolist()) == [0, 1, 2, 3]
    assert cycle_length_m(pts) == pytest.approx(140.0, abs=0.5)
    assert np.all(np.hypot(*(pts - centers[order]).T) <= 10.0 + 1e-6)


def test_tspn_touch_points_stay_in_their_discs_and_the_area():
    rng = np.random.default_rng(3)
    centers = rng.uniform(-400, 400, size=(30, 2))
    centers = centers[np.hypot(*centers.T) < 480]
    order, pts = tspn_cycle(centers, np.full(len(centers), 50.0), area_radius_m=470.0)
    assert np.all(np.hypot(*(pts - centers[order]).T) <= 50.0 + 1e-6)
    assert np.all(np.hypot(*pts.T) <= 470.0 + 1e-6)
    assert cycle_length_m(pts) < cycle_length_m(centers[order])


def test_follower_tracks_a_segment_within_two_metres_and_at_octagonal_speed():
    a, b = np.array([0.0, 0.0]), np.array([300.0, 120.0])
    f = PolylineFollower(np.stack([a, b]), 5.0, np.zeros(2), 1000.0)
    pos, n = a.copy(), 0
    u = (b - a) / np.linalg.norm(b - a)
    while (act := f.act(pos)) is not None and n < 500:
        pos = pos + 5.0 * MOVES[act]
        r = pos - a
        assert abs(u[0] * r[1] - u[1] * r[0]) <= 2.0
        n += 1
    assert np.linalg.norm(pos - b) <= 2.5
    assert n == pytest.approx(octagonal_length(b - a) / 5.0, abs=1.0)


@pytest.fixture(scope="module")
def paper_cycle():
    sc = make_scenario()
    planner = make_heuristic("heuristic:cycle")
    report = evaluate(planner, sc, episodes=1)
    return sc, report, planner.plans[0]


def test_cycle_planner_beats_the_tour_planner_with_no_death(paper_cycle):
    sc, cyc, _ = paper_cycle
    tour = evaluate(make_heuristic("heuristic:tour"), sc, episodes=1)
    assert cyc["dead_uavs"] == 0 and cyc["collisions"] == 0
    assert cyc["peak_aoi_s"]["mean"] < 0.85 * tour["peak_aoi_s"]["mean"]


def test_plan_is_deterministic_and_its_simulation_is_what_the_env_measures(paper_cycle):
    sc, cyc, a = paper_cycle  # a: the plan the evaluation flew
    m = WorldModel.from_scenario(sc)
    b = plan_fleet(sc, m.sensor_layout(), m.start_pos_m)
    np.testing.assert_array_equal(a.cycle_m, b.cycle_m)
    np.testing.assert_array_equal(a.entries_m, b.entries_m)
    assert a.simulated_peak_s == cyc["peak_aoi_s"]["mean"] and a.simulated_deaths == 0
    # the patrol period is the cycle's flight time shared by the fleet
    assert a.period_s == pytest.approx(a.length_m / (sc.uav.count * sc.uav.speed_mps))
    assert a.period_s <= a.simulated_peak_s


def test_a_start_from_the_ground_delays_the_schedule_by_the_takeoff(paper_cycle):
    """With uav.takeoff_slots = K the plan's schedule begins at slot K: a UAV that rejoins after a charge
    goes where its schedule is at slot K + s, which is where it is at slot s for an airborne start."""
    sc, _, plan = paper_cycle

    def rejoin(scenario, slot):
        m = WorldModel.from_scenario(scenario)
        f = FleetController(plan, m, m.start_pos_m, CycleConfig()).rejoin(1, np.array([120.0, -80.0]), slot)
        return f.route.tolist(), f.cycle_start

    late = make_scenario("uav.takeoff_slots=36")
    for s in (0, 50, 217):
        assert rejoin(late, 36 + s) == rejoin(sc, s)
    assert rejoin(late, 36) != rejoin(sc, 36)


def test_the_cycle_planner_flies_a_start_from_the_ground_with_no_death(paper_cycle):
    """Planned for a start at slot 36 (the entries scored with the takeoff), the fleet flies it with
    no death, its peak at most the airborne plan's peak plus the 36 s on the ground."""
    _, airborne, _ = paper_cycle
    rep = evaluate(make_heuristic("heuristic:cycle"), make_scenario("uav.takeoff_slots=36"), episodes=1)
    assert rep["dead_uavs"] == 0
    assert rep["peak_aoi_s"]["mean"] <= airborne["peak_aoi_s"]["mean"] + 36.0


def test_cycle_planner_takes_any_start_positions():
    sc = make_scenario(
        "uav.start_positions_m=[[300.0, 0.0], [-200.0, 100.0], [0.0, -350.0], [50.0, 50.0]]", "time.episode_slots=300"
    )
    rep = evaluate(make_heuristic("heuristic:cycle"), sc, episodes=1)
    assert rep["dead_uavs"] == 0 and rep["peak_aoi_s"]["mean"] < 300


def test_unreachable_sensor_and_hopeless_energy_are_named():
    sc = make_scenario("area.radius_m=200.0", "sensors.count=2", "sensors.positions_m=[[0.0, 0.0], [150.0, 0.0]]")
    m = WorldModel.from_scenario(sc)
    with pytest.raises(InfeasiblePlan, match="sensor 1 .* outside the flight area"):
        check_feasible(m, np.array([[0.0, 0.0], [300.0, 0.0]]))
    weak = make_scenario("laser.efficiency=0.001", "uav.initial_energy_fraction=0.1")
    with pytest.raises(InfeasiblePlan, match="laser.efficiency = 0.001"):
        plan_fleet(weak, WorldModel.from_scenario(weak).sensor_layout(), cfg=CycleConfig(gates=(0,), portal_fractions=()))


@pytest.mark.parametrize("efficiency,finalists", [(0.04, "deaths differ"), (0.05, "all tied"), (0.08, "peaks differ")])
def test_the_best_candidate_is_the_first_of_all_candidates_flown_whole(efficiency, finalists):
    """best_candidate gives up on a finalist once it cannot come first; the plan it returns, and its
    figures, are those of flying every finalist whole. The three worlds: finalists with 1, 1 and 2
    dead UAVs; three tied at (0 dead, 600 s), where the first keeps its rank; and distinct peaks."""
    import dataclasses

    from planning.cycle import best_candidate, plan_candidates, simulate_plan

    sc = make_scenario(f"laser.efficiency={efficiency}", "uav.initial_energy_fraction=0.5", "uav.count=2", "sensors.count=30")
    model = WorldModel.from_scenario(sc)
    layout = model.sensor_layout()
    every = []
    for plan in plan_candidates(sc, layout):  # each flown whole
        peak, dead = simulate_plan(plan, sc, layout, model.start_pos_m, CycleConfig())
        every.append(dataclasses.replace(plan, simulated_peak_s=peak, simulated_deaths=dead))
    every.sort(key=lambda p: (p.simulated_deaths, p.simulated_peak_s))  # stable: a tie keeps the rank
    best = best_candidate(sc, layout)
    deaths, peaks = [p.simulated_deaths for p in every], [p.simulated_peak_s for p in every]
    assert len(every) == 3
    assert {
        "deaths differ": len(set(deaths)) > 1,
        "all tied": len(set(zip(deaths, peaks, strict=True))) == 1,
        "peaks differ": len(set(peaks)) == 3 and set(deaths) == {0},
    }[finalists], (deaths, peaks)
    for f in dataclasses.fields(best):
        np.testing.assert_array_equal(np.asarray(getattr(best, f.name)), np.asarray(getattr(every[0], f.name)), err_msg=f.name)
    with pytest.raises(InfeasiblePlan, match="cycle.refine_top = 0"):
        best_candidate(sc, layout, cfg=CycleConfig(refine_top=0))


def test_bad_planner_config_is_named():
    with pytest.raises(ValueError, match="cycle.margins_m"):
        CycleConfig(margins_m=()).validate()
    with pytest.raises(ValueError, match="guard.resume_fraction"):
        CycleConfig(guard=__import__("fleet_brain.safety", fromlist=["x"]).EnergyGuardConfig(resume_fraction=0.01)).validate()


def test_eight_uavs_from_the_ground_fly_at_most_the_airborne_plan_flown_late():
    """The entries are ranked for the takeoff and for an airborne start, and the simulation picks:
    ranked with the takeoff alone, 8 UAVs flew 192 s where the airborne plan flown 36 slots late
    gives 180 s."""
    from planning.cycle import simulate_plan

    air, late = make_scenario("uav.count=8"), make_scenario("uav.count=8", "uav.takeoff_slots=36")
    m = WorldModel.from_scenario(air)
    airborne = plan_fleet(air, m.sensor_layout(), m.start_pos_m)
    flown_late, deaths = simulate_plan(airborne, late, m.sensor_layout(), m.start_pos_m, CycleConfig())
    planned = plan_fleet(late, m.sensor_layout(), m.start_pos_m)
    assert deaths == 0 == planned.simulated_deaths
    assert planned.simulated_peak_s <= flown_late


def _fixed_point_in_numpy(arc, t, L, v, orders, first):
    """The join formula's fixed-point passes as numpy array operations (the form the compiled walk
    replaced): the reference its results must equal bit for bit."""
    n_orders, U = orders.shape
    A = len(first)
    who = np.repeat(orders, A, axis=0)
    start = np.tile(arc[first], n_orders)
    idx = np.tile(np.repeat(first[:, None], U, axis=1), (n_orders, 1))
    P = np.full(n_orders * A, L / (U * v))
    ts = np.zeros((n_orders * A, U))
    seen = [np.inf, -np.inf]  # the range of a the passes reach
    for _ in range(40):
        a = start.copy()
        for k in range(U):
            seen = [min(seen[0], a.min()), max(seen[1], a.max())]
            ik = np.searchsorted(arc, a % L, side="right") - 1
            idx[:, k] = ik
            ts[:, k] = t[who[:, k], ik]
            a = a + v * (P - ts[:, k])
        P = 0.5 * P + 0.5 * (L / v + ts.sum(axis=1)) / U
    return idx, ts, P, seen


@pytest.mark.parametrize("mode", ["numba", "python"])
@pytest.mark.parametrize(
    "uavs,short_legs,far", [(2, False, False), (4, False, False), (9, False, False), (4, True, False), (3, False, True)]
)
def test_the_compiled_join_walk_is_the_numpy_fixed_point_bit_for_bit(mode, uavs, short_legs, far):
    import itertools

    from fleet_brain.cycle_flight import arc_table
    from planning.cycle import _fixed_point_entries
    from world_model import jit

    rng = np.random.default_rng(uavs)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 40))
    cycle = np.stack([300 * np.cos(ang), 260 * np.sin(ang)], axis=1)
    if short_legs:  # legs of centimetres: several table points share one bucket of the lookup
        cycle = np.repeat(cycle, 3, axis=0) + rng.uniform(-0.02, 0.02, (3 * len(cycle), 2))
    arc, pts, _, L = arc_table(cycle)
    starts = rng.uniform(-50, 50, (uavs, 2))
    if far:  # joins longer than a lap: the walk's arc a leaves [0, 2 L) (both ways)
        starts[0] += 2500.0
    v = 10.0
    t = octagonal_length(pts[None, :, :] - starts[:, None, :]) / v
    orders = np.array(list(itertools.islice(itertools.permutations(range(uavs)), 12)), dtype=np.int64)
    first = np.arange(0, len(arc), 7)
    if len(orders) * len(first) % 8 == 0:
        first = first[:-1]  # rows the walk does not step eight at a time
    previous = jit.use(mode)
    try:
        idx, P = _fixed_point_entries(arc, t, L, v, orders, first)
    finally:
        jit.use(previous)
    ref_idx, ref_ts, ref_P, (a_lo, a_hi) = _fixed_point_in_numpy(arc, t, L, v, orders, first)
    if far:
        assert a_lo < 0 and a_hi >= 2 * L  # the walk's exact shortcut for a % L does not apply there
    np.testing.assert_array_equal(idx.reshape(-1, uavs), ref_idx)
    assert far or np.isfinite(P).any()  # some rows are feasible plans: the check compares real entries
    # the final P is computed from the walk's join times by the same numpy code: equal entries and
    # the reference's P through that code give the same P
    a_k = arc[ref_idx]
    a_k = a_k + L * np.cumsum(np.diff(a_k, axis=1, prepend=a_k[:, :1]) < 0, axis=1)
    b = a_k - v * ref_ts
    gaps = np.diff(np.concatenate([b, b[:, :1] + L], axis=1), axis=1)
    ok = (a_k[:, -1] - a_k[:, 0] < L) & (gaps >= 0).all(axis=1)
    np.testing.assert_array_equal(P.reshape(-1), np.where(ok, (np.roll(ref_ts, -1, axis=1) + gaps / v).max(axis=1), np.inf))
    assert not np.array_equal(ref_P, np.full_like(ref_P, L / (uavs * v)))  # the passes moved P
