"""The peak-AoI lower bound: never above the true optimum (exhaustive search in the same model),
tight where it can be worked out by hand, below every planner, deterministic."""

import itertools
import math

import numpy as np
import pytest

from planning.bound import BoundResult, counted_sensors, lower_bounds, peak_aoi_lower_bound
from planning.octagon import Disc, oct_disc_dist, triple_lb
from tests.conftest import make_scenario
from world_model import WorldModel, WorldState, advance_slot
from world_model.dynamics import compass_moves

# a small world: 5 m moves, a collection range of about 8.26 m (altitude 5 m, 16 Mbit updates)
TINY = ("uav.altitude_m=5", "sensors.update_bits=1.6e7", "area.radius_m=100")


def tiny(uavs, sensors, slots):
    starts = ", ".join(f"[{x:.1f}, {y:.1f}]" for x, y in uavs)
    pos = ", ".join(f"[{x:.1f}, {y:.1f}]" for x, y in sensors)
    return make_scenario(
        *TINY,
        f"uav.count={len(uavs)}",
        f"uav.start_positions_m=[{starts}]",
        f"sensors.count={len(sensors)}",
        f"sensors.positions_m=[{pos}]",
        f"time.episode_slots={slots}",
    )


def _select(st: WorldState, idx: np.ndarray, layout: np.ndarray) -> WorldState:
    return WorldState(
        slot=st.slot[idx],
        uav_pos_m=st.uav_pos_m[idx],
        uav_energy_j=st.uav_energy_j[idx],
        uav_alive=st.uav_alive[idx],
        sensor_pos_m=np.broadcast_to(layout, (len(idx),) + layout.shape),
        sensor_age_s=st.sensor_age_s[idx],
        sensor_energy_j=st.sensor_energy_j[idx],
        peak_aoi_s=st.peak_aoi_s[idx],
        aoi_sum_s=st.aoi_sum_s[idx],
        aoi_count=st.aoi_count[idx],
        uav_lost=st.uav_lost[idx],
        disturbances=st.disturbances.take(idx),
    )


def reachable(sc, peak_slots: int, beam: int | None = None, ages_s=None) -> bool:
    """Does some sequence of joint compass actions keep the episode's peak AoI <= peak_slots?
    (`ages_s` (S,): the sensors' ages at the start instead of 0, a state mid-episode.)

    Breadth-first over every joint action of every UAV, stepped with the real `compass_moves` and
    `advance_slot`; states with equal UAV positions and ages are merged (the future depends on
    nothing else here: no UAV comes near running out of energy). A state is dropped once its peak
    passes the target, or once some sensor can no longer be reached before its age passes it
    (a move displaces a UAV by 5 m). Exhaustive unless `beam` caps the states kept per slot; with
    a beam, True is still a proof (a schedule was flown), False proves nothing.
    """
    model = WorldModel.from_scenario(sc)
    U, T, t_d = model.n_uav, sc.time.episode_slots, sc.time.slot_s
    layout = model.sensor_layout()
    joint = np.array(list(itertools.product(range(model.n_actions), repeat=U)), dtype=np.int64)
    st = WorldState.initial(model, layout[None])
    if ages_s is not None:
        st.sensor_age_s[:] = ages_s
    for t in range(T):
        F = len(st.slot)
        st = _select(st, np.repeat(np.arange(F), len(joint)), layout)
        pos, speed, _ = compass_moves(model, st.uav_pos_m, st.uav_alive, np.tile(joint, (F, 1)))
        ev = advance_slot(model, st, pos, speed)
        assert not ev.died.any()
        age = st.sensor_age_s / t_d
        dist = np.linalg.norm(st.uav_pos_m[:, :, None] - layout[None, None], axis=-1).min(axis=1)
        need = np.maximum(1.0, np.ceil((dist - model.comm_range_m) / model.step_m - 1e-9))
        ok = st.peak_aoi_s <= peak_slots * t_d + 1e-9
        ok &= np.all((age + need <= peak_slots + 1e-9) | (age + (T - t - 1) <= peak_slots + 1e-9), axis=1)
        keys = np.round(st.uav_pos_m, 6)
        order = np.lexsort((keys[..., 1], keys[..., 0]), axis=-1) if U > 1 else None
        if U > 1:  # the UAVs are interchangeable for the ages to come
            keys = np.take_along_axis(keys, order[..., None], axis=1)
        keys = np.concatenate([keys.reshape(len(keys), -1), st.sensor_age_s], axis=1)
        idx = np.flatnonzero(ok)
        _, first = np.unique(keys[idx], axis=0, return_index=True)
        idx = idx[np.sort(first)]
        if len(idx) == 0:
            return False
        if beam is not None and len(idx) > beam:  # keep the least urgent states
            slack = np.min(peak_slots - (age + need), axis=1)[idx]
            idx = idx[np.argsort(-slack, kind="stable")[:beam]]
        st = _select(st, idx, layout)
    return True


def bound_slots(sc, **kw) -> int:
    res = peak_aoi_lower_bound(sc, time_budget_s=0.2, **kw)
    return round(res.lower_bound_s / sc.time.slot_s)


# --- (1) never above the optimum, tight where it can be worked out ------------------------------------

CASES = {
    # (UAV starts, sensors, T)
    "line-1uav": ([(0, 0)], [(20, 0), (40, 0)], 12),
    "arc-1uav": ([(0, 0)], [(30, 0), (21, 21), (0, 30)], 14),
    "diagonal-1uav": ([(0, 0)], [(21, 19), (-12, 25), (30, -8)], 20),
    "spread-1uav": ([(0, 0)], [(22, 5), (-18, 14), (8, -30), (35, 20)], 20),
    "cross-2uav": ([(1, 0), (-1, 0)], [(25, 5), (-22, 10), (10, -22), (-12, 24)], 9),
    "five-2uav": ([(0, 6), (0, -6)], [(24, 12), (22, -14), (-18, 17), (-20, -13), (6, 3)], 8),
    "diag-2uav": ([(0, 6), (0, -6)], [(28, 20), (-20, -26), (16, -2), (-9, 6)], 9),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bound_never_exceeds_the_exhaustive_optimum(name):
    uavs, sensors, T = CASES[name]
    sc = tiny(uavs, sensors, T)
    b = bound_slots(sc)
    assert 1 <= b <= T
    assert not reachable(sc, b - 1), f"a schedule beats the bound {b}"


@pytest.mark.parametrize("name, optimum", [("line-1uav", 7), ("arc-1uav", 11), ("five-2uav", 7)])
def test_bound_equals_the_optimum_on_small_cases(name, optimum):
    uavs, sensors, T = CASES[name]
    sc = tiny(uavs, sensors, T)
    assert bound_slots(sc) == optimum
    assert reachable(sc, optimum, beam=3000)  # a flown schedule reaches the bound


def test_bound_is_within_a_slot_of_the_optimum():
    uavs, sensors, T = CASES["diagonal-1uav"]
    sc = tiny(uavs, sensors, T)
    b = bound_slots(sc)
    assert not reachable(sc, b) and reachable(sc, b + 1)  # the optimum is b + 1 = 15
    assert b == 14


def test_straight_line_is_worked_out_by_hand():
    # East along the x axis the octagonal and Euclidean metrics agree: the far disc (r = 8.26 m) is
    # entered at x >= 40 - r, so in slot ceil((40 - r) / 5) = 7, and the near one on the way.
    sc = tiny([(0, 0)], [(20, 0), (40, 0)], 12)
    r = WorldModel.from_scenario(sc).comm_range_m
    assert bound_slots(sc) == math.ceil((40 - r) / 5) == 7


# --- (3) hand-computed values --------------------------------------------------------------------------


def test_two_sensors_on_opposite_sides_follow_the_ceil_formula():
    # One UAV, A 50 m east and B 50 m west: whichever comes first, the UAV reaches the first disc
    # after ceil((50 - r) / 5) slots and then crosses to the other, ceil((100 - 2 r) / 5) more;
    # the three-disc and chain terms give (50 - r + 100 - r) / 5 overall, the same after ceil.
    sc = tiny([(0, 0)], [(50, 0), (-50, 0)], 60)
    r = WorldModel.from_scenario(sc).comm_range_m
    first = max(1, math.ceil((50 - r) / 5))
    cross = math.ceil((100 - 2 * r) / 5)
    assert bound_slots(sc) == first + cross == 26


def test_three_disc_bound_is_between_the_leg_bounds_and_the_shortest_path():
    """`triple_lb` (three `Disc`s, metres): on a straight line it is the line's length; on random
    triples never above a path A -> p -> C through sampled points p of B (so it is sound) and on
    most of them well above the sum of the two leg bounds (so it earns its cost)."""
    line = triple_lb(Disc(0.0, 0.0, 0.0), Disc(100.0, 0.0, 10.0), Disc(200.0, 0.0, 0.0))
    assert line == pytest.approx(200.0, abs=1e-9)
    rng = np.random.default_rng(2)
    angles = np.linspace(0.0, 2.0 * np.pi, 361)
    tighter = 0
    for _ in range(40):
        a, b, c = (Disc(*rng.uniform(-300.0, 300.0, 2), 40.0) for _ in range(3))
        lb = triple_lb(a, b, c)
        path = min(
            oct_disc_dist(a.x_m - px, a.y_m - py, a.r_m) + oct_disc_dist(c.x_m - px, c.y_m - py, c.r_m)
            for px, py in zip(b.x_m + b.r_m * np.cos(angles), b.y_m + b.r_m * np.sin(angles), strict=True)
        )
        legs = oct_disc_dist(b.x_m - a.x_m, b.y_m - a.y_m, 80.0) + oct_disc_dist(c.x_m - b.x_m, c.y_m - b.y_m, 80.0)
        assert lb <= path + 1e-9
        tighter += lb > legs + 1.0
    assert tighter >= 20


def test_single_sensor_within_range_counts_one_slot():
    sc = tiny([(0, 0)], [(3, 4)], 10)
    assert bound_slots(sc) == 1  # collected in slot 1 at the earliest (after the first move)


def test_never_above_the_horizon():
    sc = tiny([(0, 0)], [(90, 0), (-90, 0)], 30)
    res = peak_aoi_lower_bound(sc, time_budget_s=0.2)
    assert res.lower_bound_s == 30.0 and "capped" in res.method


# --- (2) below every planner on the paper scenario --------------------------------------------------


@pytest.fixture(scope="module")
def paper_bound():
    sc = make_scenario()
    return sc, peak_aoi_lower_bound(sc)


@pytest.mark.parametrize("heuristic", ["heuristic:tour", "heuristic:greedy", "heuristic:cycle"])
def test_paper_layout_bound_is_below_the_heuristics(paper_bound, heuristic):
    from evaluation.evaluate import evaluate
    from evaluation.heuristics import make_heuristic

    sc, res = paper_bound
    try:
        policy = make_heuristic(heuristic)
    except ValueError:
        pytest.skip(f"{heuristic} is not available")
    peak = evaluate(policy, sc, episodes=1)["peak_aoi_s"]["mean"]
    assert 100.0 < res.lower_bound_s <= peak


def test_paper_layout_bound_shape(paper_bound):
    sc, res = paper_bound
    assert isinstance(res, BoundResult)
    assert res.lower_bound_s > 140.0
    assert len(res.subset) >= 4 and len(set(res.subset)) == len(res.subset)
    assert all(0 <= i < sc.sensors.count for i in res.subset)
    assert f"of {sc.sensors.count} sensors" in res.method


# --- (4) determinism and the API -------------------------------------------------------------------------


def test_deterministic():
    sc = make_scenario("sensors.layout_seed=101")
    a = peak_aoi_lower_bound(sc, time_budget_s=0.3)
    b = peak_aoi_lower_bound(sc, time_budget_s=0.3)
    assert a == b


def test_lower_bounds_per_layout_seed():
    sc = make_scenario("sensors.count=20", "uav.count=2", "uav.start_positions_m=[[1.0, 0.0], [-1.0, 0.0]]")
    rows = lower_bounds(sc, [0, 101], time_budget_s=0.3)
    assert [r["layout_seed"] for r in rows] == [0, 101]
    for row in rows:
        direct = peak_aoi_lower_bound(
            make_scenario(
                "sensors.count=20",
                "uav.count=2",
                "uav.start_positions_m=[[1.0, 0.0], [-1.0, 0.0]]",
                f"sensors.layout_seed={row['layout_seed']}",
            ),
            time_budget_s=0.3,
        )
        assert row["lower_bound_s"] == direct.lower_bound_s and row["method"] == direct.method


def test_explicit_positions_and_starts():
    sc = tiny([(0, 0)], [(20, 0), (40, 0)], 12)
    moved = peak_aoi_lower_bound(sc, sensor_pos_m=np.array([[20.0, 0.0], [60.0, 0.0]]), time_budget_s=0.2)
    assert moved.lower_bound_s == math.ceil((60 - WorldModel.from_scenario(sc).comm_range_m) / 5)
    near = peak_aoi_lower_bound(sc, start_pos_m=np.array([[35.0, 0.0]]), time_budget_s=0.2)
    assert near.lower_bound_s < bound_slots(sc)
    with pytest.raises(ValueError, match="sensor_pos_m"):
        peak_aoi_lower_bound(sc, sensor_pos_m=np.zeros((3, 2)))


def test_slot_length_scales_the_bound():
    # 0.5 s slots at 10 m/s: still 5 m per move, ages in steps of 0.5 s (a shorter slot also
    # shortens the collection range: rate * t_d >= V)
    sc = make_scenario(
        *TINY,
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=2",
        "sensors.positions_m=[[20.0, 0.0], [40.0, 0.0]]",
        "time.episode_slots=24",
        "time.slot_s=0.5",
        "uav.speed_mps=10.0",
    )
    r = WorldModel.from_scenario(sc).comm_range_m
    assert peak_aoi_lower_bound(sc, time_budget_s=0.2).lower_bound_s == 0.5 * math.ceil((40 - r) / 5)


# --- (5) faulty sensors do not count ---------------------------------------------------------------------


def test_faulty_sensors_are_left_out():
    base = (
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=2",
        "sensors.positions_m=[[20.0, 0.0], [60.0, 0.0]]",
        "time.episode_slots=30",
    )
    healthy = peak_aoi_lower_bound(make_scenario(*TINY, *base), time_budget_s=0.2)
    assert healthy.subset == (1,)
    for slot in (0, 10, 29):
        sc = make_scenario(*TINY, *base, "sensors.faulty_ids=[1]", f"sensors.faulty_from_slot=[{slot}]")
        assert list(counted_sensors(WorldModel.from_scenario(sc))) == [0]
        res = peak_aoi_lower_bound(sc, time_budget_s=0.2)
        assert res.subset == (0,) and res.lower_bound_s < healthy.lower_bound_s
        assert "1 faulty/depleted left out" in res.method
    # failing only at the very end of the episode (slot T) changes nothing
    sc = make_scenario(*TINY, *base, "sensors.faulty_ids=[1]", "sensors.faulty_from_slot=[30]")
    assert peak_aoi_lower_bound(sc, time_budget_s=0.2) == healthy


def test_sensors_depleted_at_the_start_are_left_out():
    # 1.05 J left, a worst-case transmission costs 0.1 J: below the 1 J reserve from the start
    sc = make_scenario(
        *TINY,
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=2",
        "sensors.positions_m=[[20.0, 0.0], [60.0, 0.0]]",
        "sensors.initial_energy_j=1.05",
    )
    assert len(counted_sensors(WorldModel.from_scenario(sc))) == 0
    assert peak_aoi_lower_bound(sc).lower_bound_s == 0.0


def test_no_counted_sensor_gives_zero():
    sc = make_scenario(
        *TINY,
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=1",
        "sensors.positions_m=[[20.0, 0.0]]",
        "sensors.faulty_ids=[0]",
        "sensors.faulty_from_slot=[0]",
    )
    res = peak_aoi_lower_bound(sc)
    assert res.lower_bound_s == 0.0 and res.subset == ()


def test_the_bound_under_disturbances():
    sc = make_scenario("sensors.count=20")
    plain = peak_aoi_lower_bound(sc, time_budget_s=0.2).lower_bound_s
    assert plain > 60
    # wind, a UAV lost and an LBD outage only take capability away: the same bound
    windy = make_scenario(
        "sensors.count=20",
        "wind.speed_mps=6.0",
        "wind.gust_std_mps=1.0",
        "events.uav_lost=[[0, 50]]",
        "events.lbd_outages=[[-1, 10, 90]]",
    )
    assert peak_aoi_lower_bound(windy, time_budget_s=0.2).lower_bound_s == plain
    # random failures from slot 40 on: every sensor is operational before, so the bound caps there
    failing = make_scenario("sensors.count=20", "events.sensor_failures=3", "events.window_slots=[40, 300]")
    res = peak_aoi_lower_bound(failing, time_budget_s=0.2)
    assert res.lower_bound_s == pytest.approx(40.0) and "capped at slot 40" in res.method
    with pytest.raises(ValueError, match="events.sensor_arrivals"):
        peak_aoi_lower_bound(make_scenario("events.sensor_arrivals=2"))


def test_continuous_flight_never_outruns_the_bounds_reach_per_slot():
    """dynamics.model = "arducopter": random moves flown by the env's shaped motion cover at most
    `slot_reach_m` per slot in the octagonal norm, and the bound shrinks accordingly."""
    from planning.bound import slot_reach_m
    from world_model import BatchedEnv

    sc = make_scenario("dynamics.model=arducopter", "time.episode_slots=200", "wind.speed_mps=4.0", "wind.gust_std_mps=2.0")
    env = BatchedEnv(sc, 8)
    env.reset(3)
    rng = np.random.default_rng(0)
    reach = slot_reach_m(sc)
    worst = 0.0
    for t in range(200):
        before = env.world.uav_pos_m.copy()
        env.step(rng.integers(0, 8, (8, 4)) if t % 7 else np.full((8, 4), t % 8))
        d = np.abs(env.world.uav_pos_m - before)
        worst = max(worst, float((np.max(d, -1) + (math.sqrt(2) - 1) * np.min(d, -1)).max()))
    assert 5.0 < worst <= reach
    kinematic = peak_aoi_lower_bound(make_scenario("sensors.count=20"), time_budget_s=0.2).lower_bound_s
    shaped = peak_aoi_lower_bound(make_scenario("sensors.count=20", "dynamics.model=arducopter"), time_budget_s=0.2).lower_bound_s
    assert kinematic / 1.09 <= shaped < kinematic
