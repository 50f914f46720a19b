"""MAPPO from TorchRL's own parts on our world (`world_model.torchrl`), none of this project's learners.

The layout follows TorchRL's multi-agent PPO tutorial: a shared-parameter MultiAgentMLP actor on
each UAV's local observation, a centralised MultiAgentMLP critic (every UAV's observation), GAE,
ClipPPOLoss, a Collector. Then the greedy policy flies the paper layout (seed 0) and the result is
written as JSON next to this file (docs/results.md "An outside MAPPO").

    python docs/results/outside_mappo/torchrl_mappo.py --minutes 20 --seed 0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from world_model import BatchedEnv, load_scenario
from world_model.torchrl import LbdsilTorchRLEnv

ROOT = Path(__file__).resolve().parents[3]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=20.0, help="wall-clock training budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--out", default=str(Path(__file__).with_name("result.json")))
    return ap.parse_args(argv)


def actor_critic(n_uav: int, obs_dim: int, n_actions: int):
    """The tutorial's pair: a shared-parameter actor on each UAV's observation (its net, for the
    greedy flight, and the sampling actor) and a centralised critic."""
    actor_net = nn.Sequential(
        MultiAgentMLP(obs_dim, n_actions, n_uav, centralized=False, share_params=True, depth=2, num_cells=128)
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[("agents", "observation")], out_keys=[("agents", "logits")]),
        in_keys={"logits": ("agents", "logits")},
        out_keys=[("agents", "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        log_prob_key=("agents", "sample_log_prob"),
    )
    critic = TensorDictModule(
        MultiAgentMLP(obs_dim, 1, n_uav, centralized=True, share_params=True, depth=2, num_cells=128),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "state_value")],
    )
    return actor_net, actor, critic


def ppo_loss(actor, critic) -> ClipPPOLoss:
    """ClipPPOLoss on the per-agent keys, with GAE."""
    loss = ClipPPOLoss(
        actor_network=actor, critic_network=critic, clip_epsilon=0.2, entropy_coeff=0.01, normalize_advantage=False
    )
    loss.set_keys(
        reward=("agents", "reward"),
        action=("agents", "action"),
        value=("agents", "state_value"),
        sample_log_prob=("agents", "sample_log_prob"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    return loss


def train(collector: Collector, loss: ClipPPOLoss, frames_per_batch: int, minutes: float) -> list[dict]:
    """PPO iterations (one collected batch each) until `minutes` of wall clock; a row per iteration."""
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    start, history = time.perf_counter(), []
    for it, batch in enumerate(collector):
        nxt = batch.get("next")
        for key in ("done", "terminated"):  # the root flags, per agent, as the loss reads them
            nxt.set(("agents", key), nxt.get(key).unsqueeze(-1).expand(nxt.get(("agents", "reward")).shape))
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        flat = batch.reshape(-1)
        for _ in range(4):  # epochs
            for idx in torch.randperm(flat.shape[0]).split(flat.shape[0] // 8):
                parts = loss(flat[idx])
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                opt.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                opt.step()
        collector.update_policy_weights_()
        ret = float(nxt.get(("agents", "reward")).sum(dim=1).mean())
        history.append(
            {
                "iteration": it,
                "frames": (it + 1) * frames_per_batch,
                "episode_return": ret,
                "wall_s": round(time.perf_counter() - start, 1),
            }
        )
        print(json.dumps(history[-1]), flush=True)
        if time.perf_counter() - start > 60 * minutes:
            break
    collector.shutdown()
    return history


def fly_greedy(actor_net: nn.Module, scenario: Path):
    """The greedy policy on the paper layout, through BatchedEnv (the evaluation's env): the last step."""
    ref = BatchedEnv(load_scenario(scenario), 1)
    res = ref.reset(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while not res.done.all():
            logits = actor_net(torch.as_tensor(res.obs, dtype=torch.float32))
            res = ref.step(logits.argmax(-1).numpy().astype(np.int64))
    return res


def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    scenario = ROOT / "scenarios" / "paper.toml"
    env = LbdsilTorchRLEnv(scenario, num_envs=args.envs, seed=1000 * args.seed)
    actor_net, actor, critic = actor_critic(env.batched.n_uav, env.batched.obs_dim, env.batched.n_actions)
    loss = ppo_loss(actor, critic)
    frames_per_batch = args.envs * env.scenario.time.episode_slots  # one episode per world and iteration
    history = train(
        Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1), loss, frames_per_batch, args.minutes
    )
    res = fly_greedy(actor_net, scenario)
    out = {
        "implementation": "TorchRL components (MultiAgentMLP, ClipPPOLoss, GAE, Collector)",
        "torchrl": __import__("torchrl").__version__,
        "seed": args.seed,
        "envs": args.envs,
        "iterations": len(history),
        "env_steps": len(history) * frames_per_batch,
        "wall_s": history[-1]["wall_s"] if history else 0.0,
        "history": history,
        "paper_layout": {
            "peak_aoi_s": float(res.info["peak_aoi_s"][0]),
            "mean_aoi_s": float(res.info["mean_aoi_s"][0]),
            "dead_uavs": int(res.info["dead"][0].sum()),
        },
    }
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out["paper_layout"]))


if __name__ == "__main__":
    main()
