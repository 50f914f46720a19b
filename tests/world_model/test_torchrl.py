"""The TorchRL env: TorchRL's own spec check, and exact parity with BatchedEnv."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from tests.conftest import ROOT, make_scenario
from world_model import BatchedEnv
from world_model.torchrl import LbdsilTorchRLEnv

SCENARIO = ROOT / "scenarios" / "paper.toml"


def test_torchrls_spec_check_passes_and_a_rollout_crosses_an_episode_end():
    env = LbdsilTorchRLEnv(SCENARIO, num_envs=4, overrides=["time.episode_slots=20", "uav.count=3"])
    check_env_specs(env)
    td = env.rollout(25, break_when_any_done=False)
    assert td["next", "agents", "reward"].shape == (4, 25, 3, 1)
    done = td["next", "done"][..., 0]
    assert done[:, 19].all() and done.sum() == 4  # every world ends at slot 20, then starts again
    assert not td["next", "terminated"].any() and td["next", "truncated"][:, 19].all()


def test_it_is_the_batched_env_step_for_step():
    sc = make_scenario("time.episode_slots=40", "uav.count=3", "events.uav_lost=[[2, 10]]")
    env = LbdsilTorchRLEnv(sc, num_envs=2, seed=5)
    ref = BatchedEnv(sc, 2)
    td = env.reset()
    res = ref.reset(5)
    rng = np.random.default_rng(1)
    for _ in range(40):
        np.testing.assert_array_equal(td["agents", "observation"].numpy(), res.obs)
        np.testing.assert_array_equal(td["state"].numpy(), res.state)
        moves = rng.integers(0, ref.n_actions, size=(2, 3))
        td["agents", "action"] = torch.as_tensor(moves)
        out = env.step(td)["next"]
        res = ref.step(moves)
        np.testing.assert_array_equal(out["agents", "reward"][..., 0].numpy(), res.reward.astype(np.float32))
        np.testing.assert_array_equal(out["agents", "alive"].numpy(), res.alive)
        td = out
    assert not res.alive[:, 2].any() and td["done"].all()


def test_bad_actions_are_named():
    env = LbdsilTorchRLEnv(SCENARIO, num_envs=2, overrides=["uav.count=2"])
    td = env.reset()
    td["agents", "action"] = torch.full((2, 2), 99)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, "):
        env.step(td)
    with pytest.raises(ValueError, match="overrides apply to a scenario file"):
        LbdsilTorchRLEnv(make_scenario(), overrides=["uav.count=2"])
