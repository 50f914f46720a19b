"""Wind and events in the world model: the wind triangle against hand-computed numbers, the gust
process's statistics, the events' effect on the state, per-episode draws independent of the batch."""

import math

import numpy as np
import pytest

from tests.conftest import make_scenario
from world_model import BatchedEnv, WorldModel
from world_model.disturbance import NEVER, draw, gust_series, wind_moves, wind_vector_mps
from world_model.dynamics import ACTION_DIRECTIONS
from world_model.physics import propulsion_power_w

EAST, NORTH, HOLD = 2, 0, 8


def test_wind_vector_is_meteorological():
    # from the north blows southward; from the east blows westward
    assert wind_vector_mps(6.0, 0.0) == pytest.approx((0.0, -6.0))
    assert wind_vector_mps(6.0, 90.0) == pytest.approx((-6.0, 0.0))
    assert wind_vector_mps(2.0, 225.0) == pytest.approx((math.sqrt(2), math.sqrt(2)))


@pytest.mark.parametrize(
    "wind, ground, air",
    [
        ((-6.0, 0.0), 5.0, 11.0),  # headwind: the ground speed held, airspeed v + w
        ((6.0, 0.0), 5.0, 1.0),  # tailwind: v - w
        ((0.0, -6.0), 5.0, math.hypot(5, 6)),  # crosswind from the north: the UAV crabs
        ((-9.0, 0.0), 3.0, 12.0),  # headwind beyond the 12 m/s limit: |g + 9| = 12
        ((0.0, 13.0), 0.0, 12.0),  # a crosswind above the limit: the track cannot be held
    ],
)
def test_a_move_east_in_wind(wind, ground, air):
    d = ACTION_DIRECTIONS[[[EAST]]]
    g, a = wind_moves(d, np.array([[True]]), np.array([wind]), 5.0, 12.0)
    assert g[0, 0] == pytest.approx(ground)
    assert a[0, 0] == pytest.approx(air)


def test_ground_speed_never_exceeds_v_so_the_lower_bound_stays_sound():
    rng = np.random.default_rng(1)
    wind = rng.normal(0.0, 6.0, (500, 2))
    d = ACTION_DIRECTIONS[rng.integers(0, 8, (500, 3))]
    g, a = wind_moves(d, np.ones((500, 3), dtype=bool), wind, 5.0, 12.0)
    assert (g <= 5.0 + 1e-12).all() and (g >= 0).all() and (a <= 12.0 + 1e-12).all()
    held = np.linalg.norm(5.0 * d - wind[:, None, :], axis=-1) <= 12.0
    assert np.allclose(g[held], 5.0)  # where the limit allows, v is held exactly


def test_the_env_charges_eq4_at_the_airspeed_and_moves_at_the_ground_speed():
    # one UAV far from the LBD (no beam), wind from the east at 6 m/s: east costs P(11), hold P(6)
    sc = make_scenario(
        "uav.count=1",
        "uav.start_positions_m=[[300.0, 0.0]]",
        "wind.speed_mps=6.0",
        "wind.from_deg=90.0",
        "uav.rx_energy_per_update_j=0.0",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    e0 = env.world.uav_energy_j.copy()
    res = env.step(np.array([[EAST]]))
    assert env.world.uav_pos_m[0, 0] == pytest.approx([305.0, 0.0])
    assert (e0 - env.world.uav_energy_j)[0, 0] == pytest.approx(float(propulsion_power_w(11.0, sc.rotor)))
    assert res.info["energy_delta_j"][0, 0] == pytest.approx(-float(propulsion_power_w(11.0, sc.rotor)))


def test_hold_in_wind_flies_the_wind_speed():
    sc = make_scenario(
        "uav.count=1",
        "uav.start_positions_m=[[300.0, 0.0]]",
        "wind.speed_mps=4.0",
        "actions.allow_hold=true",
        "uav.rx_energy_per_update_j=0.0",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    res = env.step(np.array([[HOLD]]))
    assert res.info["energy_delta_j"][0, 0] == pytest.approx(-float(propulsion_power_w(4.0, sc.rotor)))


def test_gusts_are_a_stationary_gauss_markov_process():
    g = gust_series(np.random.default_rng(3), 200_000, 1.0, 2.0, 10.0)
    assert g.std(axis=0) == pytest.approx([2.0, 2.0], rel=0.05)
    assert abs(g.mean()) < 0.1
    lag1 = np.mean(g[1:] * g[:-1]) / g.var()
    assert lag1 == pytest.approx(math.exp(-0.1), abs=0.01)


def test_draws_are_per_episode_and_independent_of_the_batch_size():
    sc = make_scenario(
        "wind.speed_mps=6.0",
        "wind.random_direction=true",
        "wind.gust_std_mps=1.5",
        "events.uav_losses=1",
        "events.sensor_failures=3",
        "events.sensor_arrivals=2",
        "events.site_outages=1",
    )
    m = WorldModel.from_scenario(sc)
    four, two, last_two = draw(m, 4, seed=9), draw(m, 2, seed=9), draw(m, 2, seed=9, first_episode=2)
    for f in ("wind_mps", "uav_lost_slot", "sensor_from_slot", "sensor_until_slot", "lbd_down_from"):
        np.testing.assert_array_equal(getattr(four, f)[:2], getattr(two, f), err_msg=f)
        np.testing.assert_array_equal(getattr(four, f)[2:], getattr(last_two, f), err_msg=f)  # a batch in parts
    assert not np.array_equal(four.wind_mps[0], four.wind_mps[1])  # another episode, another wind
    assert not np.array_equal(draw(m, 1, seed=10).wind_mps[0], four.wind_mps[0])
    assert ((four.uav_lost_slot < NEVER).sum(axis=1) == 1).all()
    lost = four.uav_lost_slot[four.uav_lost_slot < NEVER]
    assert ((lost >= 100) & (lost < 500)).all()
    assert ((four.sensor_until_slot < NEVER).sum(axis=1) == 3).all()
    assert ((four.sensor_from_slot > 0).sum(axis=1) == 2).all()
    # one site (the paper's 10 co-located LBDs): all out together for 60 slots
    assert (four.lbd_down_until - four.lbd_down_from == 60).all()
    mean_speed = np.linalg.norm(four.wind_mps.mean(axis=1), axis=-1)
    assert mean_speed == pytest.approx(np.full(4, 6.0), abs=1.5)


def test_a_lost_uav_leaves_at_its_slot_and_is_counted_as_lost_not_dead():
    sc = make_scenario("events.uav_lost=[[2, 5]]", "time.episode_slots=20")
    env = BatchedEnv(sc, 2)
    env.reset(0)
    for t in range(20):
        res = env.step(np.zeros((2, 4), dtype=np.int64))
        if t == 4:
            assert res.alive[:, 2].all()
            frozen = env.world.uav_energy_j[:, 2].copy()
            pos = env.world.uav_pos_m[:, 2].copy()
    assert not res.alive[:, 2].any() and res.alive[:, [0, 1, 3]].all()
    np.testing.assert_array_equal(env.world.uav_energy_j[:, 2], frozen)  # no flight, no beam
    np.testing.assert_array_equal(env.world.uav_pos_m[:, 2], pos)
    st = env.metrics.stats(env.world, sc.uav.capacity_j, 0)
    assert (st.lost_uavs, st.dead_uavs) == (1, 0)


def test_a_sensor_that_appears_has_no_age_before_and_counts_after():
    sc = make_scenario(
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=2",
        "sensors.positions_m=[[400.0, 0.0], [0.0, 400.0]]",
        "time.episode_slots=30",
        "events.sensor_arrivals=1",
        "events.window_slots=[10, 11]",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    late = int(np.flatnonzero(env.world.disturbances.sensor_from_slot[0] == 10)[0])
    for t in range(30):
        res = env.step(np.array([[4]]))  # south, away from both sensors (never collected)
        if t < 10:  # (the age table after slot t; sensor_ok is for the next slot, t + 1)
            assert env.world.sensor_age_s[0, late] == 0.0
            assert res.info["sensor_ok"][0, late] == (t + 1 >= 10)
    assert env.world.sensor_age_s[0, late] == pytest.approx(20.0)  # slots 10..29
    assert env.world.sensor_age_s[0, 1 - late] == pytest.approx(30.0)
    assert env.world.peak_aoi_s[0] == pytest.approx(30.0)


def test_no_beam_while_the_lbds_are_out():
    sc = make_scenario(
        "uav.count=1", "uav.start_positions_m=[[10.0, 0.0]]", "time.episode_slots=12", "events.lbd_outages=[[-1, 3, 8]]"
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    got = [bool(env.step(np.array([[t % 2 * 4]])).info["charging"][0, 0]) for t in range(12)]
    assert got == [True] * 3 + [False] * 5 + [True] * 4


def test_one_lbd_out_leaves_the_others_serving():
    sc = make_scenario(
        "laser.count=2",
        "uav.count=2",
        "uav.start_positions_m=[[10.0, 0.0], [-10.0, 0.0]]",
        "time.episode_slots=4",
        "events.lbd_outages=[[0, 0, 4]]",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    res = env.step(np.array([[0, 4]]))
    assert res.info["charging"][0].tolist() == [True, False]  # one beam left: the first UAV's


@pytest.mark.parametrize(
    "override, message",
    [
        ("wind.speed_mps=-1.0", "wind.speed_mps"),
        ("wind.speed_mps=12.0", "wind.speed_mps = 12.0: plus wind.gust_std_mps"),
        (("wind.speed_mps=10.0", "wind.gust_std_mps=2.0"), "must stay below uav.max_airspeed_mps"),
        ("wind.gust_tau_s=0.0", "wind.gust_tau_s"),
        ("uav.max_airspeed_mps=4.0", "uav.max_airspeed_mps"),
        ("events.uav_lost=[[7, 10]]", "events.uav_lost\\[0\\]"),
        ("events.uav_lost=[[1, 10], [1, 20]]", "names a UAV twice"),
        ("events.uav_losses=5", "events.uav_losses"),
        ("events.sensor_arrivals=60", "events.sensor_arrivals"),
        ("events.lbd_outages=[[10, 0, 5]]", "events.lbd_outages\\[0\\]"),
        ("events.lbd_outages=[[0, 5, 5]]", "events.lbd_outages\\[0\\]"),
        ("events.window_slots=[500, 700]", "events.window_slots"),
        ("events.wind=3", "events.wind: unknown key"),
    ],
)
def test_bad_disturbance_settings_name_the_field(override, message):
    overrides = override if isinstance(override, tuple) else (override,)
    extra = ["events.uav_losses=1"] if overrides[0].startswith("events.window") else []
    with pytest.raises(ValueError, match=message):
        make_scenario(*overrides, *extra)


def test_the_worst_energy_per_metre_in_wind_is_the_worst_direction():
    from world_model.physics import worst_wind_j_per_m, worst_wind_power_w
    from world_model.scenario import RotorConfig

    rotor = RotorConfig()
    # within the airspeed limit: the highest power over [|v - w|, v + w], per metre at v
    assert worst_wind_j_per_m(5.0, 6.0, rotor, 12.0) == pytest.approx(worst_wind_power_w(5.0, 6.0, rotor) / 5.0)
    # beyond it, a direct search over track directions with the wind triangle solved by hand
    best = 0.0
    for k in range(3600):
        t = 2 * math.pi * k / 3600
        wx, wy = 9.0 * math.cos(t), 9.0 * math.sin(t)  # the wind seen from a track due east
        g = min(5.0, wx + math.sqrt(12.0**2 - wy**2))  # |g e_x - w| = 12 solved for g
        air = math.hypot(g - wx, -wy)
        best = max(best, float(propulsion_power_w(air, rotor)) / g)
    assert worst_wind_j_per_m(5.0, 9.0, rotor, 12.0) == pytest.approx(best, rel=2e-3)
    assert best > float(propulsion_power_w(12.0, rotor)) / 5.0  # the slowed headwind leg costs most


def test_the_cycle_planner_plans_round_a_scheduled_loss():
    """A UAV the scenario takes out is not a death the planner's own simulations must avoid."""
    from evaluation.evaluate import evaluate
    from evaluation.heuristics import CyclePlanner

    sc = make_scenario("events.uav_lost=[[3, 100]]", "time.episode_slots=200")
    report = evaluate(CyclePlanner(), sc, episodes=1, bound=False)
    assert report["lost_uavs"] == 1 and report["dead_uavs"] == 0
