"""PPO machinery: GAE, the recurrent replay path, the coordinated value's weights."""

import numpy as np
import pytest
import torch

from tests.conftest import make_scenario
from training.mappo import Mappo, MappoConfig
from training.mappo_tm import MappoTm, MappoTmConfig
from training.ppo import chunk_length, clipped_surrogate, compute_gae, gae
from world_model import BatchedEnv


def reference_gae(r, v, term, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            nxt = 0.0 if term[t, n] or t == T - 1 else v[t + 1, n]
            delta = r[t, n] + gamma * nxt - v[t, n]
            running = delta + (0.0 if term[t, n] else gamma * lam * running)
            adv[t, n] = running
    return adv


def test_gae_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    T, N = 37, 5
    r, v = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    term = rng.random((T, N)) < 0.1
    term[-1] = True
    got = compute_gae(torch.tensor(r), torch.tensor(v), torch.tensor(term), 0.97, 0.9)
    np.testing.assert_allclose(got.numpy(), reference_gae(r, v, term, 0.97, 0.9), atol=1e-12)


def test_gae_single_step_by_hand():
    adv = compute_gae(
        torch.tensor([[1.0], [2.0]]), torch.tensor([[0.5], [0.25]]), torch.tensor([[False], [True]]), gamma=0.9, lam=0.5
    )
    d1 = 2.0 - 0.25
    d0 = 1.0 + 0.9 * 0.25 - 0.5
    assert adv[:, 0].tolist() == pytest.approx([d0 + 0.9 * 0.5 * d1, d1])


def test_gae_of_steps_of_different_lengths_by_hand():
    """The fleet policy's semi-MDP: each decision discounted by gamma^(slots it took), lambda on top;
    no bootstrap after the last one (discount 0)."""
    gamma, lam = 0.99, 0.95
    r, v = [1.0, -2.0, 0.5], [0.3, 0.2, 0.1]
    slots = [4, 10]  # the first two decisions took 4 and 10 slots; the last ends the episode
    disc = [gamma ** slots[0], gamma ** slots[1], 0.0]
    nxt = [v[1], v[2], 0.0]
    d2 = r[2] - v[2]
    d1 = r[1] + disc[1] * v[2] - v[1]
    d0 = r[0] + disc[0] * v[1] - v[0]
    want = [d0 + disc[0] * lam * (d1 + disc[1] * lam * d2), d1 + disc[1] * lam * d2, d2]

    def col(xs):
        return torch.tensor(xs, dtype=torch.float64)[:, None]

    got = gae(col(r), col(v), col(nxt), col(disc), col([x * lam for x in disc]))
    assert got[:, 0].tolist() == pytest.approx(want, abs=1e-12)


def test_the_clipped_surrogate_is_eq_14():
    ratio, adv = torch.tensor([0.5, 1.1, 1.5, 0.7]), torch.tensor([1.0, 1.0, 1.0, -1.0])
    # r A unless r leaves [0.8, 1.2] in the direction that would raise the objective
    assert clipped_surrogate(ratio, adv, 0.2).tolist() == pytest.approx([0.5, 1.1, 1.2, -0.8])


def test_chunk_length_divides_the_episode():
    assert chunk_length(600, 25) == 25
    assert chunk_length(40, 25) == 20
    assert chunk_length(7, 25) == 7


def tiny(*extra):
    return make_scenario("time.episode_slots=24", "sensors.count=6", *extra)


def test_recurrent_replay_reproduces_rollout_log_probs():
    learner = MappoTm(BatchedEnv(tiny(), 3), MappoTmConfig(num_envs=3, chunk_len=8), seed=1)
    buf = learner.collect()
    T, N = buf["reward"].shape
    seq = torch.arange((T // learner.chunk) * N)
    with torch.no_grad():
        tt, n, _, dist = learner.replay_chunks(buf, seq)
        logp = dist.log_prob(buf["action"][tt, n])
    np.testing.assert_allclose(logp.numpy(), buf["logp"][tt, n].numpy(), atol=1e-5)
    # chunks that start mid-episode depend on the stored state: zero states give other values
    buf0 = dict(buf, h=torch.zeros_like(buf["h"]), c=torch.zeros_like(buf["c"]))
    with torch.no_grad():
        _, _, _, dist0 = learner.replay_chunks(buf0, seq)
    late = tt[0] > 0
    assert not torch.allclose(dist0.logits[:, late], dist.logits[:, late])


def test_coordination_weights_receive_gradients_and_change():
    learner = MappoTm(BatchedEnv(tiny(), 2), MappoTmConfig(num_envs=2, chunk_len=8, epochs=1, minibatches=1), seed=0)
    w_l, w_g = learner.critic.w_l.item(), learner.critic.w_g.item()
    buf = learner.collect()
    grads = {}
    hooks = [
        learner.critic.w_l.register_hook(lambda g: grads.setdefault("w_l", g.clone())),
        learner.critic.w_g.register_hook(lambda g: grads.setdefault("w_g", g.clone())),
    ]
    learner.update(buf)
    for h in hooks:
        h.remove()
    assert grads["w_l"].abs() > 0 and grads["w_g"].abs() > 0
    assert learner.critic.w_l.item() != w_l and learner.critic.w_g.item() != w_g


def test_mappo_is_feed_forward_with_a_global_critic():
    learner = Mappo(BatchedEnv(tiny(), 2), MappoConfig(num_envs=2), seed=0)
    assert not learner.actor.recurrent
    assert not hasattr(learner.critic, "w_l")
    tm = MappoTm(BatchedEnv(tiny(), 2), MappoTmConfig(num_envs=2), seed=0)
    assert tm.actor.recurrent and hasattr(tm.critic, "w_l")


def test_dead_uavs_are_masked_out_of_the_loss():
    sc = tiny("uav.initial_energy_fraction=0.002", "uav.start_positions_m=[[400,0],[-400,0],[0,400],[0,-400]]")
    learner = MappoTm(BatchedEnv(sc, 2), MappoTmConfig(num_envs=2, chunk_len=8), seed=0)
    buf = learner.collect()
    assert (~buf["alive"]).any()  # they die within a few slots
    losses = learner.update(buf)
    assert all(np.isfinite(v) for v in losses.values())


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="clip = 0"):
        MappoTmConfig(clip=0).validate()
    with pytest.raises(ValueError, match=r"gamma = 1.5"):
        MappoTmConfig(gamma=1.5).validate()


def test_per_agent_actors_route_rows_by_agent_id_and_replay_exactly():
    env = BatchedEnv(tiny(), 3)
    learner = MappoTm(env, MappoTmConfig(num_envs=3, chunk_len=8, share_actor=False), seed=2)
    actor = learner.actor
    assert len(actor.agents) == 4
    res = env.reset(0)
    obs = torch.from_numpy(res.obs).view(1, 12, -1)
    h, c = actor.initial_state(12)
    logits, _, _ = actor(obs, h, c)
    for n in range(12):  # row n is UAV n % 4: its own network, run alone, gives the same logits
        own, _, _ = actor.agents[n % 4](obs[:, n : n + 1], h[:, n : n + 1], c[:, n : n + 1])
        torch.testing.assert_close(logits[:, n], own[:, 0])
    buf = learner.collect()
    T, N = buf["reward"].shape
    with torch.no_grad():
        tt, n, _, dist = learner.replay_chunks(buf, torch.arange((T // learner.chunk) * N))
    np.testing.assert_allclose(dist.log_prob(buf["action"][tt, n]).numpy(), buf["logp"][tt, n].numpy(), atol=1e-5)
    assert np.isfinite(list(learner.update(buf).values())).all()
