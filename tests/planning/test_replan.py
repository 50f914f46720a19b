"""Re-planning after a loss (`planning.replan`): the kinematic score from a state, the layer taking a
new tour, and the survivors flying in the env what the re-plan predicted for them."""

import dataclasses

import numpy as np
import pytest

from evaluation.fleet_policy import FleetPolicy
from fleet_brain.driver import FleetDriver
from fleet_brain.replan_frames import Ahead
from fleet_brain.targets import TargetConfig, TargetLayer
from fleet_brain.teacher import TourTeacher
from planning.kinematic import ScoringRules, route_hits, score_hits, score_paths
from planning.replan import fly_ahead, replan_tour
from planning.tours import layout_tours
from tests.conftest import make_scenario
from world_model import BatchedEnv, WorldModel

LOST_SLOT = 100


def _small(**extra):
    over = [
        "uav.count=3",
        "uav.start_positions_m=[[2,0],[-2,0],[0,2]]",
        "sensors.count=20",
        "time.episode_slots=300",
        f"events.uav_lost=[[1,{LOST_SLOT}]]",
    ]
    return make_scenario(*over, *[f"{k}={v}" for k, v in extra.items()])


def test_the_kinematic_score_starts_from_the_given_ages_and_batteries():
    """One UAV parked on sensor 1 (collected every slot), sensor 0 out of reach: sensor 0's age
    grows from its 50 s, so the peak after 3 slots is 53 s; the UAV sits 3 m from the site inside
    its 5 m charging radius: 1000 J - 3 x (10 J drawn - 4 J received) = 982 J at the lowest."""
    sensors = np.array([[0.0, 0.0], [100.0, 0.0]])
    path = np.tile([[100.0, 3.0]], (1, 3, 1))
    rules = ScoringRules(10.0, 100.0, 0.0, 5.0, 2000.0, 10.0, 4.0, 1.0)
    peak, e_min = score_paths(path, sensors, rules, np.array([50.0, 7.0]), np.array([1000.0]))
    assert (peak, e_min) == (53.0, 982.0)
    # a second UAV still on the ground (NaN) collects nothing and draws nothing
    two = np.concatenate([path, np.full((1, 3, 2), np.nan)])
    assert score_paths(two, sensors, rules, np.array([50.0, 7.0]), np.array([1000.0, 500.0])) == (53.0, 500.0)


def test_scoring_each_path_once_gives_the_fleets_peak():
    """`score_hits` over per-path hit tables (`route_hits`) equals `score_paths` of the paths
    flown together, for every choice of paths; with a cap it stops above the cap, never below."""
    rng = np.random.default_rng(7)
    sensors = rng.uniform(-200, 200, (15, 2))
    paths = rng.uniform(-220, 220, (6, 80, 2))
    paths[2, :10] = np.nan  # on the ground for 10 slots
    ages = rng.uniform(0, 60, 15)
    rules = ScoringRules(45.0, 0.0, 0.0, 100.0, 2e4, 50.0, 80.0, 1.0)
    hits = np.stack([route_hits(p, sensors, 45.0) for p in paths])
    assert not hits[2, :, :10].any() and hits.any()
    choices = np.array([[0, 1, 2], [3, 4, 5], [2, 2, 5], [5, 0, 1]])
    whole = [score_paths(paths[c], sensors, rules, ages, np.full(3, 1e4))[0] for c in choices]
    np.testing.assert_array_equal(score_hits(hits, choices, ages, 1.0, np.inf), whole)
    cap = float(np.median(whole))
    capped = score_hits(hits, choices, ages, 1.0, cap)
    for got, full in zip(capped, whole, strict=True):
        assert got == full if full <= cap else cap < got <= full


def test_the_layer_puts_the_survivors_of_one_copy_on_a_new_tour():
    model = WorldModel.from_scenario(make_scenario("uav.count=3", "sensors.count=10"))
    layer = TargetLayer(model, 2)
    goal = np.broadcast_to(model.sensor_layout(), (2, 10, 2)).copy()
    layer.reset(goal)
    layer.target[:] = 3
    layer.last_sensor[:] = 2
    layer.charging[0, 1] = True
    layer.target[0, 1] = layer.charge
    new_goal = goal[0] + 1.0
    entry_via = np.array([[[10.0, 0.0], [20.0, 0.0], [30.0, 5.0]], [[0.0, 10.0], [np.nan, np.nan], [np.nan, np.nan]]])
    layer.retour(0, np.array([0, 1]), new_goal, None, None, entry_via, np.array([4, 7]))
    np.testing.assert_array_equal(layer.goal_m[0], new_goal)
    np.testing.assert_array_equal(layer.goal_m[1], goal[1])  # the other copy keeps its tour
    assert layer.target[0].tolist() == [4, layer.charge, 3]  # the charging one keeps its target
    assert layer.joining[0].tolist() == [True, False, False] and layer.route.shape[2] == 3
    np.testing.assert_array_equal(layer.route[0, 0], entry_via[0])
    assert layer.last_sensor[0].tolist() == [-1, -1, 2] and layer.last_sensor[1].tolist() == [2, 2, 2]
    with pytest.raises(ValueError, match="entry_sensor"):
        layer.retour(0, np.array([0, 1]), new_goal, None, None, None, np.array([4]))


def _fly(sc, policy):
    """(window peak from the slot of the re-plan or re-spacing on, that slot, the env, the policy)."""
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy.reset(env)
    peaks, changed = [], None
    while not res.done.all():
        w = env.world
        slot, ok, before = int(w.slot[0]), env.model.sensor_operational(w)[0], w.sensor_age_s[0] + sc.time.slot_s
        moves = policy.act(env, res)
        if changed is None and policy.driver.replanned + policy.driver.respaced:
            changed = slot
        res = env.step(moves)
        peaks.append(float(np.where(ok, before, 0.0).max()))
    return max(peaks[changed:]), changed, env, policy


def test_the_survivors_fly_in_the_env_what_the_re_plan_flew_for_them_and_beat_re_spacing():
    sc = _small()
    replanned, slot, env, policy = _fly(sc, FleetPolicy(TourTeacher()))
    d, last = policy.driver, policy.driver.replanner.last
    assert (d.replanned, d.respaced, slot) == (1, 0, LOST_SLOT + 1)  # the first state without UAV 1
    assert last is not None and replanned == last.flown_peak_s  # the model's flight is the env's
    assert len(last.tour.entries) == 2 and env.world.uav_lost[0].tolist() == [False, True, False]
    assert int((~env.world.uav_alive[0] & ~env.world.uav_lost[0]).sum()) == 0
    kept = FleetPolicy(TourTeacher(), cfg=dataclasses.replace(TargetConfig(), replan_after_loss=False))
    respaced, _, _, kept = _fly(sc, kept)
    assert (kept.driver.replanned, kept.driver.respaced) == (0, 1)
    assert replanned < respaced
    # re-spaced on the new tour as well: the model's flight from the state holds the waits too
    both = FleetPolicy(TourTeacher(), cfg=dataclasses.replace(TargetConfig(), respace_after_replan=True))
    peak, _, _, both = _fly(sc, both)
    assert (both.driver.replanned, both.driver.respaced) == (1, 1)
    assert peak == both.driver.replanner.last.flown_peak_s


def test_flying_ahead_from_a_state_gives_the_state_the_env_reaches():
    """`fly_ahead` (what a free-running runtime's re-plan helper flies before it plans): the
    driver's replica flown on from the state at a slot after the loss reaches, 25 slots later, the
    positions, batteries and ages the env reaches with the driver itself."""
    sc = _small()
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy = FleetPolicy(TourTeacher(), cfg=dataclasses.replace(TargetConfig(), replan_after_loss=False))
    policy.reset(env)
    start, k = LOST_SLOT + 20, 25
    while int(env.world.slot[0]) < start:
        res = env.step(policy.act(env, res))
    w = env.world
    ahead = Ahead(
        policy.driver.replica(TourTeacher()), w.uav_pos_m[0].copy(), w.uav_energy_j[0].copy(), w.uav_alive[0].copy(), start, k
    )
    age0, ok0 = w.sensor_age_s[0].copy(), env.model.sensor_operational(w)[0].copy()
    for _ in range(k):
        res = env.step(policy.act(env, res))
    pos, energy, age, alive, _ = fly_ahead(env.model, ahead, age0, ok0)
    assert not ahead.alive[1] and np.array_equal(alive, ahead.alive)
    np.testing.assert_allclose(pos, env.world.uav_pos_m[0], atol=1e-9)
    np.testing.assert_allclose(energy, env.world.uav_energy_j[0], atol=1e-6)
    np.testing.assert_allclose(age, env.world.sensor_age_s[0], atol=1e-9)
    assert np.abs(pos - ahead.pos_m).max() > 50.0  # (they did fly)


class _Refuses:
    def __init__(self):
        self.calls = 0

    def __call__(self, *args):
        self.calls += 1
        return None


@pytest.mark.parametrize("enabled", [True, False])
def test_without_a_re_plan_the_survivors_re_space(enabled):
    """A replanner that gives no tour, or one switched off by the config: the old re-spacing."""
    sc = _small()
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    planner = _Refuses()
    d = FleetDriver(env.model, 1, dataclasses.replace(TargetConfig(), replan_after_loss=enabled), replanner=planner)
    d.reset_tours(layout_tours(d.model, env.world.sensor_pos_m, env.world.uav_pos_m, d.cfg), TourTeacher())
    while not res.done.all():
        w = env.world
        ok = env.model.sensor_operational(w)
        res = env.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    assert (d.replanned, d.respaced, planner.calls) == (0, 1, int(enabled))


def test_bad_states_are_refused_by_name():
    model = WorldModel.from_scenario(_small())
    S, sensors = model.n_sensor, model.sensor_layout()
    ages, ok, t = np.zeros(S), np.ones(S, dtype=bool), TargetConfig()
    with pytest.raises(ValueError, match="pos_m"):
        replan_tour(model, sensors, np.zeros((2, 3)), np.ones(2), ages, ok, 100, t)
    with pytest.raises(ValueError, match="age_s and sensor_ok"):
        replan_tour(model, sensors, np.zeros((2, 2)), np.ones(2), ages[:-1], ok, 100, t)
    with pytest.raises(ValueError, match="slots_left = 0"):
        replan_tour(model, sensors, np.zeros((2, 2)), np.ones(2), ages, ok, 0, t)
    with pytest.raises(ValueError, match="sensor_pos_m"):
        replan_tour(model, sensors[:-1], np.zeros((2, 2)), np.ones(2), ages, ok, 100, t)


def test_the_replan_benchmark_refuses_a_uav_or_slot_outside_the_mission():
    from lbdsil.bench import ReplanBench

    with pytest.raises(ValueError, match="--lost-uav 4"):
        ReplanBench(lost_uav=4).validate()
    with pytest.raises(ValueError, match="--lost-slot 600"):
        ReplanBench(lost_slot=600).validate()
    assert ReplanBench(lost_uav=3, lost_slot=599).validate().lost_uav == 3
