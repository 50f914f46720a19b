"""Training-time env options: exploring starts and observation noise."""

import numpy as np
import pytest

from tests.conftest import make_scenario
from training.starts import exploring_starts
from world_model import BatchedEnv


def test_exploring_starts_spread_a_fraction_of_the_envs_over_the_area():
    env = BatchedEnv(make_scenario(), 16)
    assert exploring_starts(env, 0.0, 0) is None
    start = exploring_starts(env, 0.5, 3)
    paper = np.broadcast_to(env.model.start_pos_m, start.shape)
    moved = ~np.all(start == paper, axis=(1, 2))
    assert moved.sum() == 8
    assert np.all(np.hypot(start[..., 0], start[..., 1]) <= 500.0)
    assert np.hypot(start[moved][..., 0], start[moved][..., 1]).max() > 250.0  # not only near the site
    np.testing.assert_array_equal(start, exploring_starts(env, 0.5, 3))  # seeded
    res = env.reset(0, start)
    np.testing.assert_array_equal(env.world.uav_pos_m, start)
    np.testing.assert_allclose(res.obs[:, :, 0], start[..., 0] / 500.0, rtol=1e-6)
    with pytest.raises(ValueError, match=r"start_pos_m has shape \(2, 4, 2\), expected \(16, 4, 2\)"):
        env.reset(0, start[:2])


def test_random_starts_must_be_a_fraction():
    from training.registry import make_learner

    with pytest.raises(ValueError, match=r"random_starts = 1.5: must lie in \[0, 1\]"):
        make_learner("mappo-tm", make_scenario(), {"random_starts": 1.5})


@pytest.mark.parametrize("algo", ["mappo-tm", "matd3"])
def test_observation_noise_reaches_the_training_env_and_is_validated(algo):
    from training.registry import make_learner

    learner, _ = make_learner(algo, make_scenario(), {"num_envs": 2, "obs_position_noise_m": 1.5})
    assert learner.env.obs_position_noise_m == 1.5
    a = learner.env.reset(0)
    b = BatchedEnv(learner.env.scenario, 2).reset(0)
    np.testing.assert_array_equal(a.state, b.state)
    assert np.abs(a.obs[..., :2] - b.obs[..., :2]).max() > 0  # own position features are perturbed
    with pytest.raises(ValueError, match="obs_position_noise_m = -0.1"):
        make_learner(algo, make_scenario(), {"obs_position_noise_m": -0.1})
