"""The PettingZoo Parallel env: PettingZoo's own API and seed tests, and exact parity with BatchedEnv."""

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from tests.conftest import ROOT, make_scenario
from world_model import BatchedEnv
from world_model.pettingzoo import RENDER_PX, env, parallel_env

SCENARIO = ROOT / "scenarios" / "paper.toml"
SHORT = {"time.episode_slots": 60, "uav.count": 3, "events.uav_lost": [[1, 20]]}


def test_pettingzoos_parallel_api_and_seed_tests_pass():
    parallel_api_test(parallel_env(SCENARIO, **SHORT), num_cycles=100)  # to the end: a loss, then truncation
    parallel_seed_test(lambda: parallel_env(SCENARIO, **SHORT), num_cycles=100)


def test_the_aec_form_passes_pettingzoos_api_test():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # it finds unbounded observation boxes "probably too wide"
        api_test(env(SCENARIO, **SHORT), num_cycles=100)


def test_it_is_the_batched_env_step_for_step():
    sc = make_scenario("time.episode_slots=60", "uav.count=3", "events.uav_lost=[[1, 20]]")
    pz = parallel_env(sc)
    ref = BatchedEnv(sc, 1)
    obs, _ = pz.reset(seed=7)
    res = ref.reset(7)
    rng = np.random.default_rng(0)
    for slot in range(60):
        for u, a in enumerate(pz.possible_agents):
            if a in pz.agents:
                np.testing.assert_array_equal(obs[a], res.obs[0, u])
        np.testing.assert_array_equal(pz.state(), res.state[0])
        moves = rng.integers(0, ref.n_actions, size=(1, 3))
        obs, rew, term, trunc, info = pz.step({a: int(moves[0, pz.possible_agents.index(a)]) for a in pz.agents})
        res = ref.step(moves)
        for a, r in rew.items():
            assert r == res.reward[0, pz.possible_agents.index(a)]
        # UAV 1 leaves at the start of slot 20: its last step is that slot's
        assert term.get("uav_1", False) == (slot == 20)
        assert all(trunc.values()) == (slot == 59)
    assert pz.agents == [] and info["uav_0"]["peak_aoi_s"] == res.info["peak_aoi_s"][0]


def test_keyword_overrides_reach_the_scenario_and_bad_input_is_named():
    pz = parallel_env(SCENARIO, uav__count=2, **{"laser.efficiency": 0.2})
    assert pz.possible_agents == ["uav_0", "uav_1"] and pz.scenario.laser.efficiency == 0.2
    with pytest.raises(RuntimeError, match="call reset"):
        pz.step({"uav_0": 0, "uav_1": 0})
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="not acting"):
        pz.step({"uav_0": 0, "uav_1": 0, "uav_7": 0})
    with pytest.raises(ValueError, match="uav_1: action 99"):
        pz.step({"uav_0": 0, "uav_1": 99})
    with pytest.raises(ValueError, match=r"no action for \['uav_1'\]"):
        pz.step({"uav_0": 0})
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(SCENARIO, render_mode="human")
    with pytest.raises(ValueError, match="uav.count"):
        parallel_env(SCENARIO, uav__count=0)


def test_the_frame_shows_the_uavs_where_they_are():
    pz = parallel_env(SCENARIO, render_mode="rgb_array", **SHORT)
    pz.reset(seed=1)
    for _ in range(30):  # UAV 1 is down by now
        pz.step({a: 2 for a in pz.agents})
    img = pz.render()
    assert img.shape == (RENDER_PX, RENDER_PX, 3) and img.dtype == np.uint8
    sc, w = pz.scenario, pz.batched.world
    R = sc.area.radius_m
    for u in range(3):
        x, y = w.uav_pos_m[0, u] - np.asarray(sc.area.center_m)
        pixel = img[int(RENDER_PX / 2 - y / (2 * R) * RENDER_PX), int(x / (2 * R) * RENDER_PX + RENDER_PX / 2)]
        assert tuple(pixel) == ((0, 0, 0) if u == 1 else (30, 60, 230))
    assert parallel_env(SCENARIO).render() is None
