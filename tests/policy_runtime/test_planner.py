"""A runtime flying heuristic:cycle: the plan it computes is the evaluation's, and so are its moves."""

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from evaluation.heuristics import make_heuristic
from policy_runtime.planner import PlannerRuntime
from tests.conftest import make_scenario
from tests.policy_runtime.test_runtime import NOISE_FREE, feed_from_env
from world_model import BatchedEnv

SHORT = ("time.episode_slots=240",)


def test_planner_runtimes_fly_exactly_the_evaluated_plan():
    sc = make_scenario(*SHORT)
    rts = [PlannerRuntime("heuristic:cycle", sc, u, NOISE_FREE) for u in range(sc.uav.count)]
    env = BatchedEnv(sc, 1)
    env.reset(0)
    for slot in range(sc.time.episode_slots):
        feed_from_env(rts, env, float(slot))
        cmds = [rt.decide(float(slot), slot) for rt in rts]
        assert all(c.reason == "planner" and c.kind == "move" for c in cmds), cmds
        env.step(np.array([[c.action for c in cmds]]))
        for u, c in enumerate(cmds):        # the waypoint is where the env moved the UAV
            np.testing.assert_array_equal(c.target_m, env.world.uav_pos_m[0, u])
    report = evaluate(make_heuristic("heuristic:cycle"), sc, episodes=1)
    assert float(env.world.peak_aoi_s[0]) == report["peak_aoi_s"]["mean"]
    assert rts[0].status()["plan_peak_s"] == report["peak_aoi_s"]["mean"]


def test_planner_runtime_restarted_mid_mission_rejoins_its_schedule():
    sc = make_scenario(*SHORT)
    rt = PlannerRuntime("heuristic:cycle", sc, 1, NOISE_FREE)
    rt.on_fix(120.0, [-150.0, 200.0])
    rt.on_battery(120.0, 15000.0)
    first = rt.decide(120.0, 120)
    target = rt.controller.followers[1].b           # the scheduled point it heads for, on the cycle
    a, b = rt.plan.cycle_m, np.roll(rt.plan.cycle_m, -1, axis=0)
    f = np.clip(np.einsum("ij,ij->i", target - a, b - a) / np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-12), 0, 1)
    assert first.kind == "move" and np.hypot(*(a + f[:, None] * (b - a) - target).T).min() < 1e-6
    assert np.hypot(*(first.target_m - np.array([-150.0, 200.0]))) == pytest.approx(5.0)


def test_planner_runtime_refuses_unknown_planners():
    with pytest.raises(ValueError, match="heuristic:cycle"):
        PlannerRuntime("heuristic:greedy", make_scenario(*SHORT), 0, NOISE_FREE)
