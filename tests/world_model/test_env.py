"""Batched env: determinism, batched == loop of single envs, API contract and errors."""

import numpy as np
import pytest

from tests.conftest import make_scenario
from world_model import BatchedEnv, encode_observations


def rollout(env, seed, actions):
    out = [env.reset(seed)]
    for a in actions:
        out.append(env.step(a))
    return out


def random_actions(env, n, seed):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, env.n_actions, size=(env.num_envs, env.n_uav)) for _ in range(n)]


def assert_same(a, b):
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.reward, b.reward)
    for name in ("aoi", "penalty", "collection"):
        np.testing.assert_array_equal(getattr(a.parts, name), getattr(b.parts, name))
    for key in a.info:
        np.testing.assert_array_equal(a.info[key], b.info[key], err_msg=key)


def test_same_seed_and_actions_give_identical_trajectories():
    sc = make_scenario("time.episode_slots=120", "sensors.layout=per_episode")
    env1, env2 = BatchedEnv(sc, 3), BatchedEnv(sc, 3)
    acts = random_actions(env1, 120, seed=5)
    for a, b in zip(rollout(env1, 11, acts), rollout(env2, 11, acts), strict=True):
        assert_same(a, b)


def test_batched_equals_loop_of_single_envs():
    sc = make_scenario(
        "time.episode_slots=150",
        "sensors.layout=per_episode",
        "actions.allow_hold=true",
        "uav.initial_energy_fraction=0.05",
        "uav.start_positions_m=[[400,0],[-400,0],[0,400],[0,-30]]",
    )
    B = 4
    batched = BatchedEnv(sc, B)
    acts = random_actions(batched, 150, seed=2)
    big = rollout(batched, 100, acts)
    assert big[-1].info["dead"].any()  # low start energy: the death path is exercised too
    for b in range(B):
        single = rollout(BatchedEnv(sc, 1), 100 + b, [a[b : b + 1] for a in acts])
        for t, (x, y) in enumerate(zip(big, single, strict=True)):
            np.testing.assert_array_equal(x.obs[b], y.obs[0], err_msg=f"env {b} slot {t}")
            np.testing.assert_array_equal(x.state[b], y.state[0])
            np.testing.assert_array_equal(x.reward[b], y.reward[0])
            for key in x.info:
                np.testing.assert_array_equal(x.info[key][b], y.info[key][0], err_msg=key)


def test_fixed_layout_ignores_seed_and_per_episode_layout_uses_it():
    fixed = BatchedEnv(make_scenario(), 2)
    a, b = fixed.layouts_for(0), fixed.layouts_for(7)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], a[1])
    per = BatchedEnv(make_scenario("sensors.layout=per_episode"), 2)
    c = per.layouts_for(3)
    assert not np.array_equal(c[0], c[1])
    np.testing.assert_array_equal(c[1], per.layouts_for(4)[0])
    r = np.linalg.norm(c, axis=-1)
    assert r.max() <= 500.0


def test_step_contract_shapes_rewards_and_done():
    sc = make_scenario("time.episode_slots=5")
    env = BatchedEnv(sc, 2)
    res = env.reset(0)
    assert res.obs.shape == (2, 4, env.obs_dim) and res.obs.dtype == np.float32
    assert res.state.shape == (2, env.state_dim) == (2, 4 * 4 + 4 * 50 + 1)
    assert not res.done.any()
    for t in range(5):
        res = env.step(np.full((2, 4), t % 8))
        p = res.parts
        w = sc.reward
        np.testing.assert_allclose(res.reward, w.alpha * p.aoi + w.beta * p.penalty + w.gamma * p.collection)
        assert np.all(p.aoi <= 0) and np.all(p.aoi >= -1) and np.all(p.collection >= 0)
    assert res.done.all()
    w = env.world
    ok = env.model.sensor_operational(w)
    direct = encode_observations(env.layout, w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok)
    np.testing.assert_array_equal(res.obs, direct)  # the env uses the one encoder, nothing else
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.zeros((2, 4), dtype=np.int64))


def test_aoi_reward_peak_part_telescopes_to_the_peak_aoi():
    T = 60
    env = BatchedEnv(make_scenario(f"time.episode_slots={T}", "reward.aoi_peak_weight=1.0"), 2)
    env.reset(0)
    total = np.zeros((2, 4))
    rng = np.random.default_rng(3)
    for _ in range(T):
        res = env.step(rng.integers(0, 8, size=(2, 4)))
        total += res.parts.aoi
    # sum over the episode of r_a = -peak AoI / (T t_d), for every UAV
    np.testing.assert_allclose(total, -(res.info["peak_aoi_s"] / T)[:, None] * np.ones((1, 4)), rtol=1e-12)


def test_aoi_reward_mean_part_is_the_normalised_mean_age():
    T = 20
    env = BatchedEnv(make_scenario(f"time.episode_slots={T}", "reward.aoi_peak_weight=0.0"), 1)
    env.reset(0)
    for _ in range(T):
        res = env.step(np.zeros((1, 4), dtype=np.int64))
    ages = env.world.sensor_age_s[0]
    assert res.parts.aoi[0].tolist() == pytest.approx([-ages.mean() / T / T] * 4)


def test_aoi_reward_excess_part_sums_ages_above_the_threshold():
    T = 20
    sc = make_scenario(
        f"time.episode_slots={T}",
        "reward.aoi_peak_weight=0.0",
        "reward.aoi_excess_weight=2.0",
        "reward.aoi_excess_threshold_s=12",
        "sensors.faulty_ids=[3]",
        "sensors.faulty_from_slot=[0]",
    )
    env = BatchedEnv(sc, 1)
    env.reset(0)
    for _ in range(T):
        res = env.step(np.zeros((1, 4), dtype=np.int64))
    ages = env.world.sensor_age_s[0]
    ok = np.ones(len(ages), dtype=bool)
    ok[3] = False  # the faulty sensor does not count
    excess = np.maximum(ages[ok] - 12.0, 0.0).sum()
    assert excess > 0
    want = -(ages[ok].mean() / T + 2.0 * excess / T) / T
    assert res.parts.aoi[0].tolist() == pytest.approx([want] * 4)


def test_bad_actions_are_refused():
    env = BatchedEnv(make_scenario(), 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 4), dtype=np.int64))
    env.reset(0)
    with pytest.raises(ValueError, match=r"actions have shape \(2, 3\), expected \(2, 4\)"):
        env.step(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"must lie in \[0, 8\)"):
        env.step(np.full((2, 4), 8))  # hold is not enabled in the paper scenario
    with pytest.raises(ValueError, match="integer action indices"):
        env.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="num_envs = 0"):
        BatchedEnv(make_scenario(), 0)


def test_results_of_earlier_steps_are_not_mutated_by_later_steps():
    env = BatchedEnv(make_scenario("time.episode_slots=30"), 2)
    first = env.step(np.zeros((2, 4), dtype=np.int64)) if env.reset(0) else None
    snapshot = {k: v.copy() for k, v in first.info.items()}
    obs, alive = first.obs.copy(), first.alive.copy()
    for _ in range(20):
        env.step(np.full((2, 4), 2))
    for key, value in snapshot.items():
        np.testing.assert_array_equal(first.info[key], value, err_msg=key)
    np.testing.assert_array_equal(first.obs, obs)
    np.testing.assert_array_equal(first.alive, alive)


def test_staleness_shaping_is_potential_based_and_points_at_stale_sensors():
    T = 40
    extra = (
        f"time.episode_slots={T}",
        "uav.count=1",
        "uav.start_positions_m=[[0,0]]",
        "sensors.count=2",
        "sensors.positions_m=[[300,0],[-100,0]]",
    )
    shaped = BatchedEnv(make_scenario(*extra, "reward.staleness_shaping=50"), 1)
    plain = BatchedEnv(make_scenario(*extra), 1)
    shaped.reset(0), plain.reset(0)
    diff = []
    for t in range(T):
        a = np.array([[2 if t < 20 else 6]])  # 20 slots east, then back west
        diff.append(float(shaped.step(a).reward[0, 0] - plain.step(a).reward[0, 0]))
    assert sum(diff) == pytest.approx(0.0, abs=1e-9)  # telescopes: Phi(s_0) = 0 = Phi(s_T)
    # Phi after slot 1 by hand: ages 1 s, the UAV 5 m east: distances 295 m and 105 m
    w = (1 / T) ** 2
    assert diff[0] == pytest.approx(50 * -(w * 295 + w * 105) / 1000, rel=1e-9)


def test_observation_noise_perturbs_only_the_observed_uav_positions():
    sc = make_scenario("time.episode_slots=40")
    exact, noisy = BatchedEnv(sc, 2), BatchedEnv(sc, 2)
    noisy.set_observation_noise(2.0, seed=7)
    draws = np.random.default_rng(7)
    acts = random_actions(exact, 40, seed=3)
    results = [(exact.reset(0), noisy.reset(0))]
    for a in acts:
        results.append((exact.step(a), noisy.step(a)))
        w = noisy.world
        if len(results) == 2:
            draws.normal(0.0, 2.0, w.uav_pos_m.shape)  # the draw of reset()
        seen = w.uav_pos_m + draws.normal(0.0, 2.0, w.uav_pos_m.shape)
        expected = encode_observations(
            noisy.layout,
            seen,
            w.uav_energy_j,
            w.uav_alive,
            w.slot,
            w.sensor_pos_m,
            w.sensor_age_s,
            results[-1][1].info["sensor_ok"],
        )
        np.testing.assert_array_equal(results[-1][1].obs, expected)
    for e, n in results:
        np.testing.assert_array_equal(e.state, n.state)  # the critic, dynamics and rewards see the truth
        np.testing.assert_array_equal(e.reward, n.reward)
        np.testing.assert_array_equal(e.info["energy_j"], n.info["energy_j"])
    changed = np.mean([np.any(e.obs != n.obs) for e, n in results])
    assert changed == 1.0
    with pytest.raises(ValueError, match="position_sigma_m = -1"):
        noisy.set_observation_noise(-1.0)
    noisy.set_observation_noise(0.0)
    np.testing.assert_array_equal(noisy.reset(0).obs, exact.reset(0).obs)


def test_takeoff_slots_hold_every_uav_on_the_ground_then_the_mission_starts():
    """uav.takeoff_slots = 3: three slots without moves, collection, beam or propulsion power (the
    ledger only spends reception, and nothing is received); then the same moves as an airborne start."""
    sc = make_scenario("uav.takeoff_slots=3")
    env, air = BatchedEnv(sc, 2), BatchedEnv(make_scenario(), 2)
    env.reset(0)
    air.reset(0)
    start_pos, start_energy = env.world.uav_pos_m.copy(), env.world.uav_energy_j.copy()
    north = np.full((2, env.n_uav), 0)  # action 0 every slot
    for k in range(3):
        env.step(north)
        np.testing.assert_array_equal(env.world.uav_pos_m, start_pos)
        np.testing.assert_array_equal(env.world.uav_energy_j, start_energy)
        # every operational sensor aged one slot per slot: nobody collects on the ground
        np.testing.assert_allclose(env.world.sensor_age_s, (k + 1) * sc.time.slot_s)
    env.step(north)
    air.step(north)
    np.testing.assert_allclose(env.world.uav_pos_m, air.world.uav_pos_m)  # the first move, as from t = 0
    for bad in ("-1", "1.5", "true"):
        with pytest.raises(ValueError, match="uav.takeoff_slots"):
            make_scenario(f"uav.takeoff_slots={bad}")
