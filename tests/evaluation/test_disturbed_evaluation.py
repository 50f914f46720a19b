"""Evaluation under disturbances: a lost UAV is reported as lost, the windowed peak is the largest
operational age over the slots asked for (computed here from the env's own state, slot by slot)."""

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from evaluation.heuristics import GreedyPlanner
from tests.conftest import make_scenario
from world_model import BatchedEnv


def test_a_lost_uav_and_the_peak_after_it():
    sc = make_scenario("time.episode_slots=80", "events.uav_lost=[[1, 30]]")
    report = evaluate(GreedyPlanner(), sc, episodes=2, seeds=(0,), bound=False, peak_from_slot=30)
    assert report["lost_uavs"] == 2 and report["dead_uavs"] == 0
    # the same episodes by hand: the largest operational age at the end of any slot from 30 on
    env, policy = BatchedEnv(sc, 2), GreedyPlanner()
    res = env.reset(0)
    policy.reset(env)
    late = np.zeros(2)
    while not res.done.all():
        slot = int(env.world.slot[0])
        ok = env.model.sensor_operational(env.world)
        before_s = env.world.sensor_age_s + sc.time.slot_s  # every age grows by t_d before collection
        res = env.step(policy.act(env, res))
        if slot >= 30:
            late = np.maximum(late, np.where(ok, before_s, 0.0).max(axis=1))
    assert report["peak_aoi_window_s"]["per_episode"] == pytest.approx(late.tolist())
    assert all(
        w <= p for w, p in zip(report["peak_aoi_window_s"]["per_episode"], report["peak_aoi_s"]["per_episode"], strict=True)
    )


def test_a_window_outside_the_episode_is_refused():
    with pytest.raises(ValueError, match="peak_from_slot = 80"):
        evaluate(GreedyPlanner(), make_scenario("time.episode_slots=80"), episodes=1, bound=False, peak_from_slot=80)


def test_a_sensor_no_uav_reaches_is_reported():
    # one UAV shuttling north and south at the centre; a sensor 400 m east is never in range
    sc = make_scenario(
        "uav.count=1",
        "uav.start_positions_m=[[0.0, 0.0]]",
        "sensors.count=2",
        "sensors.positions_m=[[0.0, 20.0], [400.0, 0.0]]",
        "time.episode_slots=40",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    for t in range(40):
        env.step(np.array([[0 if t % 2 == 0 else 4]]))
    st = env.metrics.stats(env.world, sc.uav.capacity_j)
    assert st.sensors_never_collected == 1 and st.peak_aoi_s == pytest.approx(40.0)
