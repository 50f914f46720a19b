"""Deterministic-policy-gradient machinery shared by MADDPG and MATD3 for the discrete action set.

Actors output logits; the critic sees one-hot joint actions, and actor gradients pass through a
straight-through Gumbel-softmax sample (Lowe et al. 2017, discrete variant). Centralised critics
Q(s, a_1..a_U, i) are shared across UAVs with a one-hot agent index, like the actor.
MATD3 adds twin critics (min of both targets), delayed actor updates and target smoothing.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Self

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from evaluation.evaluate import EpisodeTracker
from world_model import BatchedEnv
from world_model.checks import fields_at_least_one, fields_positive

from .config import LearnerConfig
from .learner import IterationResult, TorchActorPolicy
from .nets import Actor, layer_init, mlp
from .starts import exploring_starts


@dataclass(frozen=True)
class OffPolicyConfig(LearnerConfig):
    # num_envs, lr_actor, lr_critic, gamma, hidden, max_grad_norm, random_starts,
    # obs_position_noise_m: LearnerConfig (its defaults are the off-policy ones)
    buffer_size: int = 100_000
    """Replay capacity in env-steps (each holds all UAVs)."""
    batch_size: int = 512
    """Env-steps per gradient update."""
    learning_starts: int = 5_000
    """Env-steps collected before the first update."""
    update_every: int = 4
    """Batched env steps between gradient updates (16 envs x 4 = 64 new env-steps per update)."""
    tau: float = 0.01
    """Polyak factor of the target networks."""
    gumbel_temperature: float = 1.0
    """Temperature of the straight-through Gumbel-softmax."""
    explore_eps: float = 0.05
    """Probability of a uniformly random action while collecting (on top of Gumbel sampling)."""
    logit_reg: float = 1e-3
    """L2 penalty on actor logits (keeps the softmax from saturating)."""
    twin_critics: bool = False
    """MATD3: two critics, targets use their minimum."""
    policy_delay: int = 1
    """MATD3: actor and target updates every this many critic updates."""
    target_noise: float = 0.0
    """MATD3: std of Gaussian noise on target logits (target policy smoothing)."""
    target_noise_clip: float = 0.5
    """MATD3: clip of that noise."""

    def validate(self) -> Self:
        super().validate()
        fields_at_least_one(self, "buffer_size", "batch_size", "update_every", "policy_delay")
        fields_positive(self, "gumbel_temperature")
        if not 0 < self.tau <= 1 or not 0 <= self.explore_eps <= 1:
            raise ValueError("tau in (0, 1], gamma in [0, 1] and explore_eps in [0, 1] are required")
        if self.learning_starts < self.batch_size:
            raise ValueError(f"learning_starts = {self.learning_starts}: must be >= batch_size ({self.batch_size})")
        return self


class JointQ(nn.Module):
    """Q(s, joint one-hot action, agent i) -> (..., U)."""

    def __init__(self, state_dim: int, n_agents: int, n_actions: int, hidden: int):
        super().__init__()
        self.n_agents, self.n_actions = n_agents, n_actions
        self.net = nn.Sequential(
            mlp([state_dim + n_agents * n_actions + n_agents, hidden, hidden], nn.ReLU), layer_init(nn.Linear(hidden, 1), 1.0)
        )

    def forward(self, state: torch.Tensor, joint: torch.Tensor) -> torch.Tensor:
        """state (N, G), joint (N, U, U*A): row i is the joint action seen by agent i."""
        N, U = joint.shape[:2]
        eye = torch.eye(U).expand(N, U, U)
        x = torch.cat([state.unsqueeze(1).expand(N, U, state.shape[-1]), joint, eye], dim=-1)
        return self.net(x).squeeze(-1)


class Replay:
    """Ring buffer of env-steps (all UAVs of one env in one row)."""

    def __init__(self, capacity: int, U: int, D: int, G: int):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.obs = torch.zeros(capacity, U, D)
        self.next_obs = torch.zeros(capacity, U, D)
        self.state = torch.zeros(capacity, G)
        self.next_state = torch.zeros(capacity, G)
        self.action = torch.zeros(capacity, U, dtype=torch.long)
        self.reward = torch.zeros(capacity, U)
        self.alive = torch.zeros(capacity, U, dtype=torch.bool)
        self.terminal = torch.zeros(capacity, U, dtype=torch.bool)

    def add(self, **rows: torch.Tensor) -> None:
        n = len(rows["obs"])
        idx = (self.ptr + torch.arange(n)) % self.capacity
        for k, v in rows.items():
            getattr(self, k)[idx] = v
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.size, (n,), generator=gen)
        return {
            k: getattr(self, k)[idx] for k in ("obs", "next_obs", "state", "next_state", "action", "reward", "alive", "terminal")
        }


class OffPolicyLearner:
    name = "offpolicy"

    def __init__(self, env: BatchedEnv, cfg: OffPolicyConfig, seed: int = 0):
        self.cfg = cfg.validate()
        self.env, self.seed = env, seed
        env.set_observation_noise(cfg.obs_position_noise_m, seed)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        U, A = env.n_uav, env.n_actions
        self.actor = Actor(env.obs_dim, A, cfg.hidden)
        self.critics = nn.ModuleList([JointQ(env.state_dim, U, A, cfg.hidden) for _ in range(2 if cfg.twin_critics else 1)])
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_targets = copy.deepcopy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=cfg.lr_critic)
        self.replay = Replay(cfg.buffer_size, U, env.obs_dim, env.state_dim)
        self.env_steps = self.iteration = self.n_updates = 0

    def _logits(self, actor: Actor, obs: torch.Tensor) -> torch.Tensor:
        """obs (N, U, D) -> logits (N, U, A) (feed-forward actor, no state)."""
        N, U, D = obs.shape
        h, c = actor.initial_state(N * U)
        return actor(obs.reshape(1, N * U, D), h, c)[0][0].view(N, U, -1)

    @torch.no_grad()
    def _explore(self, obs: torch.Tensor) -> torch.Tensor:
        logits = self._logits(self.actor, obs)
        action = F.gumbel_softmax(logits, tau=self.cfg.gumbel_temperature, hard=True).argmax(-1)
        rand = torch.from_numpy(self.rng.random(action.shape) < self.cfg.explore_eps)
        return torch.where(rand, torch.randint(0, self.env.n_actions, action.shape, generator=self.gen), action)

    def _joint(self, onehot: torch.Tensor, own: torch.Tensor | None = None) -> torch.Tensor:
        """(N, U, A) actions -> (N, U, U*A) per-agent joint inputs; row i uses own[:, i] if given."""
        N, U, A = onehot.shape
        joint = onehot.unsqueeze(1).expand(N, U, U, A).clone()
        if own is not None:
            eye = torch.eye(U, dtype=torch.bool)[None, :, :, None]
            joint = torch.where(eye, own.unsqueeze(1).expand(N, U, U, A), joint)
        return joint.reshape(N, U, U * A)

    def _update(self) -> dict:
        cfg, A = self.cfg, self.env.n_actions
        b = self.replay.sample(cfg.batch_size, self.gen)
        mask = b["alive"].float()
        msum = mask.sum().clamp(min=1.0)
        with torch.no_grad():
            next_logits = self._logits(self.actor_target, b["next_obs"])
            if cfg.target_noise > 0:
                noise = torch.randn(next_logits.shape, generator=self.gen) * cfg.target_noise
                next_logits = next_logits + noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
            next_a = F.one_hot(next_logits.argmax(-1), A).float()
            q_next = torch.stack([q(b["next_state"], self._joint(next_a)) for q in self.critic_targets]).min(0).values
            y = b["reward"] + cfg.gamma * (~b["terminal"]).float() * q_next
        joint = self._joint(F.one_hot(b["action"], A).float())
        critic_loss = sum((((q(b["state"], joint) - y) ** 2) * mask).sum() / msum for q in self.critics)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critics.parameters(), cfg.max_grad_norm)
        self.critic_opt.step()
        self.n_updates += 1
        out = {"critic_loss": critic_loss.item()}
        if self.n_updates % cfg.policy_delay == 0:
            logits = self._logits(self.actor, b["obs"])
            own = F.gumbel_softmax(logits, tau=cfg.gumbel_temperature, hard=True)
            q = self.critics[0](b["state"], self._joint(F.one_hot(b["action"], A).float(), own))
            actor_loss = -(q * mask).sum() / msum + cfg.logit_reg * (logits**2).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
            self.actor_opt.step()
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_target), (self.critics, self.critic_targets)):
                    for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                        tp.mul_(1 - cfg.tau).add_(p, alpha=cfg.tau)
            out["actor_loss"] = actor_loss.item()
        return out

    def iterate(self) -> IterationResult:
        env, cfg = self.env, self.cfg
        B, T = env.num_envs, env.scenario.time.episode_slots
        seed = self.seed + self.iteration * B
        res = env.reset(seed, exploring_starts(env, cfg.random_starts, seed))
        tracker = EpisodeTracker(B)
        losses: dict[str, list[float]] = {}
        for t in range(T):
            obs, state, alive = torch.from_numpy(res.obs), torch.from_numpy(res.state), torch.from_numpy(res.alive)
            action = self._explore(obs)
            res = env.step(action.numpy())
            tracker.add(res)
            terminal = ~torch.from_numpy(res.alive) | bool(res.done.all())
            self.replay.add(
                obs=obs,
                next_obs=torch.from_numpy(res.obs),
                state=state,
                next_state=torch.from_numpy(res.state),
                action=action,
                reward=torch.from_numpy(res.reward).float(),
                alive=alive,
                terminal=terminal,
            )
            self.env_steps += B
            if self.replay.size >= cfg.learning_starts and t % cfg.update_every == 0:
                for k, v in self._update().items():
                    losses.setdefault(k, []).append(v)
        self.iteration += 1
        return IterationResult(episodes=tracker.finish(env, res), losses={k: float(np.mean(v)) for k, v in losses.items()})

    def policy(self, deterministic: bool = True) -> TorchActorPolicy:
        return TorchActorPolicy(self.actor, self.name, deterministic)

    def state_dict(self) -> dict:
        # the replay buffer is not saved: a resumed run refills it before updating again
        return {
            "config": dataclasses.asdict(self.cfg),
            "actor": self.actor.state_dict(),
            "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_targets": self.critic_targets.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "env_steps": self.env_steps,
            "iteration": self.iteration,
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, d: dict) -> None:
        for name in ("actor", "critics", "actor_target", "critic_targets", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(d[name])
        self.env_steps, self.iteration, self.n_updates = d["env_steps"], d["iteration"], d["n_updates"]
