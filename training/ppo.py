"""PPO machinery shared by MAPPO-TM and MAPPO: rollout storage, GAE, value normalisation, the
recurrent clipped-surrogate update. The two algorithm modules only choose the networks.

Rollouts are whole episodes (T slots in every env of the batch), so a BPTT chunk never spans an
episode start: chunks start from the actor state stored during the rollout (zeros at t = 0).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Self

import torch
from torch import nn
from torch.distributions import Categorical

from evaluation.evaluate import EpisodeTracker
from world_model import BatchedEnv
from world_model.checks import fields_at_least_one, fields_in_unit_interval, fields_positive

from .config import LearnerConfig
from .learner import IterationResult, TorchActorPolicy
from .nets import Actor, CentralValue, CoordinatedValue, PerAgentActor
from .starts import exploring_starts


@dataclass(frozen=True)
class PPOConfig(LearnerConfig):
    # num_envs, gamma, hidden, max_grad_norm, random_starts, obs_position_noise_m: LearnerConfig
    lr_actor: float = 5e-4
    """Adam learning rate of the actor."""
    lr_critic: float = 5e-4
    """Adam learning rate of the critic (and w_l, w_g)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """Clip range epsilon of eq. (14)."""
    epochs: int = 5
    """Passes over each rollout."""
    minibatches: int = 8
    """Minibatches per epoch (split over whole BPTT chunks)."""
    chunk_len: int = 25
    """BPTT chunk length in slots (the largest divisor of T not above this is used)."""
    entropy_coef: float = 0.01
    """Entropy bonus weight."""
    huber_delta: float = 10.0
    """Huber threshold of the value loss (on normalised returns)."""
    lstm_hidden: int = 64
    """LSTM size of the actor; 0 = feed-forward actor."""
    coordinated_value: bool = True
    """Eq. (17) value w_l V_local(o) + w_g V_global(s) instead of V_global(s) alone."""
    value_norm: bool = True
    """Normalise value targets with running statistics."""
    share_actor: bool = True
    """One actor for all UAVs (the agent id is in the observation); False = one actor per UAV."""

    def validate(self) -> Self:
        super().validate()
        fields_at_least_one(self, "epochs", "minibatches", "chunk_len")
        fields_positive(self, "clip", "huber_delta")
        fields_in_unit_interval(self, "gae_lambda")
        if self.lstm_hidden < 0 or self.entropy_coef < 0:
            raise ValueError("lstm_hidden and entropy_coef must be >= 0")
        return self


def gae(
    rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, discount: torch.Tensor, lam_discount: torch.Tensor
) -> torch.Tensor:
    """Generalised advantages over the leading (step) axis, for steps of any length:
    A_t = delta_t + lam_discount_t A_{t+1}, delta_t = r_t + discount_t next_values_t - values_t.
    The per-slot learners pass discount gamma (0 where the episode ends) and lam_discount
    gamma lambda (`compute_gae`); the fleet policy's semi-MDP gamma^(slots its decision took)."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + discount[t] * next_values[t] - values[t]
        last = delta + lam_discount[t] * last
        adv[t] = last
    return adv


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, terminal: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Advantages (T, N). terminal[t] = the agent's episode ends after step t (no bootstrap)."""
    nonterm = (~terminal).to(rewards.dtype)
    next_values = torch.cat([values[1:], torch.zeros_like(values[:1])])
    return gae(rewards, values, next_values, gamma * nonterm, gamma * lam * nonterm)


def clipped_surrogate(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's clipped surrogate, eq. (14): min(r A, clip(r, 1 - eps, 1 + eps) A), per sample."""
    return torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv)


class ValueNorm(nn.Module):
    """Running mean/variance of value targets (debiased exponential averages)."""

    def __init__(self, beta: float = 0.99999, eps: float = 1e-5):
        super().__init__()
        self.beta, self.eps = beta, eps
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    def update(self, x: torch.Tensor) -> None:
        self.mean.mul_(self.beta).add_(x.mean() * (1 - self.beta))
        self.mean_sq.mul_(self.beta).add_((x**2).mean() * (1 - self.beta))
        self.debias.mul_(self.beta).add_(1 - self.beta)

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=self.eps)
        mean = self.mean / d
        var = (self.mean_sq / d - mean**2).clamp(min=1e-2)
        return mean, var.sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return (x - m) / s

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return x * s + m


def chunk_length(T: int, wanted: int) -> int:
    return max(d for d in range(1, min(T, wanted) + 1) if T % d == 0)


class PPOLearner:
    """MAPPO family on a BatchedEnv, one actor shared by all UAVs (agent id in the observation)."""

    name = "ppo"

    def __init__(self, env: BatchedEnv, cfg: PPOConfig, seed: int = 0):
        self.cfg = cfg.validate()
        self.env, self.seed = env, seed
        env.set_observation_noise(cfg.obs_position_noise_m, seed)
        torch.manual_seed(seed)
        if cfg.share_actor:
            self.actor = Actor(env.obs_dim, env.n_actions, cfg.hidden, cfg.lstm_hidden or None)
        else:
            if not env.layout.include_agent_id:
                raise ValueError("share_actor = False routes rows by the agent id: set observation.include_agent_id")
            self.actor = PerAgentActor(env.obs_dim, env.n_actions, env.n_uav, cfg.hidden, cfg.lstm_hidden or None)
        value_cls = CoordinatedValue if cfg.coordinated_value else CentralValue
        self.critic = value_cls(env.obs_dim, env.state_dim, env.n_uav, cfg.hidden)
        self.value_norm = ValueNorm() if cfg.value_norm else None
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic, eps=1e-5)
        self.env_steps = 0
        self.iteration = 0
        self.chunk = chunk_length(env.scenario.time.episode_slots, cfg.chunk_len)

    # --- rollout -------------------------------------------------------------------------------
    def _value(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Critic output in return units; state (..., G), obs (..., U, D) -> (..., U)."""
        tiled = state.unsqueeze(-2).expand(*obs.shape[:-1], state.shape[-1])
        v = self.critic(tiled, obs)
        return self.value_norm.denormalize(v) if self.value_norm is not None else v

    @torch.no_grad()
    def collect(self) -> dict:
        env, T = self.env, self.env.scenario.time.episode_slots
        B, U, D = env.num_envs, env.n_uav, env.obs_dim
        N = B * U
        H = self.actor.lstm_hidden or 1
        buf = {
            "obs": torch.zeros(T, B, U, D),
            "state": torch.zeros(T, B, env.state_dim),
            "h": torch.zeros(T, N, H),
            "c": torch.zeros(T, N, H),
            "action": torch.zeros(T, N, dtype=torch.long),
            "logp": torch.zeros(T, N),
            "value": torch.zeros(T, N),
            "reward": torch.zeros(T, N),
            "alive": torch.zeros(T, N, dtype=torch.bool),
            "alive_next": torch.zeros(T, N, dtype=torch.bool),
        }
        seed = self.seed + self.iteration * B
        res = env.reset(seed, exploring_starts(env, self.cfg.random_starts, seed))
        tracker = EpisodeTracker(B)
        h, c = self.actor.initial_state(N)
        for t in range(T):
            obs = torch.from_numpy(res.obs)
            state = torch.from_numpy(res.state)
            buf["obs"][t], buf["state"][t], buf["h"][t], buf["c"][t] = obs, state, h[0], c[0]
            buf["alive"][t] = torch.from_numpy(res.alive.reshape(N))
            logits, h, c = self.actor(obs.view(1, N, D), h, c)
            dist = Categorical(logits=logits[0])
            action = dist.sample()
            buf["action"][t], buf["logp"][t] = action, dist.log_prob(action)
            buf["value"][t] = self._value(state, obs).reshape(N)
            res = env.step(action.view(B, U).numpy())
            tracker.add(res)
            buf["reward"][t] = torch.from_numpy(res.reward.reshape(N)).float()
            buf["alive_next"][t] = torch.from_numpy(res.alive.reshape(N))
        self.env_steps += T * B
        buf["episodes"] = tracker.finish(env, res)
        return buf

    # --- update --------------------------------------------------------------------------------
    def update(self, buf: dict) -> dict:
        cfg, env = self.cfg, self.env
        T, N = buf["reward"].shape
        B, U = env.num_envs, env.n_uav
        terminal = ~buf["alive_next"]
        terminal[-1] = True
        adv = compute_gae(buf["reward"], buf["value"], terminal, cfg.gamma, cfg.gae_lambda)
        returns = adv + buf["value"]
        mask = buf["alive"].float()
        alive = buf["alive"]
        adv = (adv - adv[alive].mean()) / (adv[alive].std() + 1e-8)
        if self.value_norm is not None:
            self.value_norm.update(returns[alive])
            target = self.value_norm.normalize(returns)
        else:
            target = returns

        n_chunks = T // self.chunk
        state_n = buf["state"].unsqueeze(2).expand(T, B, U, env.state_dim).reshape(T, N, env.state_dim)
        seq_ids = torch.randperm(n_chunks * N)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_frac": 0.0}
        n_updates = 0
        for _ in range(cfg.epochs):
            seq_ids = seq_ids[torch.randperm(len(seq_ids))]
            for mb in torch.chunk(seq_ids, cfg.minibatches):
                tt, n, o, dist = self.replay_chunks(buf, mb)
                logp = dist.log_prob(buf["action"][tt, n])
                m = mask[tt, n]
                msum = m.sum().clamp(min=1.0)
                ratio = torch.exp(logp - buf["logp"][tt, n])
                a = adv[tt, n]
                surr = clipped_surrogate(ratio, a, cfg.clip)
                entropy = (dist.entropy() * m).sum() / msum
                policy_loss = -(surr * m).sum() / msum
                self.actor_opt.zero_grad()
                (policy_loss - cfg.entropy_coef * entropy).backward()
                nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()

                # critic on the same samples: obs grouped per env so V_global sees (s, agent i)
                v = self._critic_rows(state_n[tt, n], o, n % U)
                vl = nn.functional.huber_loss(v, target[tt, n], reduction="none", delta=cfg.huber_delta)
                value_loss = (vl * m).sum() / msum
                self.critic_opt.zero_grad()
                value_loss.backward()
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.critic_opt.step()

                with torch.no_grad():
                    log_ratio = logp - buf["logp"][tt, n]
                    stats["approx_kl"] += float((((ratio - 1) - log_ratio) * m).sum() / msum)
                    stats["clip_frac"] += float((((ratio - 1).abs() > cfg.clip).float() * m).sum() / msum)
                stats["policy_loss"] += policy_loss.item()
                stats["value_loss"] += value_loss.item()
                stats["entropy"] += entropy.item()
                n_updates += 1
        return {k: v / n_updates for k, v in stats.items()}

    def replay_chunks(self, buf: dict, seq_ids: torch.Tensor):
        """Re-run the actor over BPTT chunks `seq_ids` (chunk index * N + agent row) from the states
        stored in the rollout. Returns time indices (L, M), rows (M,), obs (L, M, D), the policy."""
        T, N = buf["reward"].shape
        L = self.chunk
        k, n = seq_ids // N, seq_ids % N
        tt = (k * L)[None, :] + torch.arange(L)[:, None]
        o = buf["obs"].view(T, N, -1)[tt, n]
        logits, _, _ = self.actor(o, buf["h"][k * L, n][None], buf["c"][k * L, n][None])
        return tt, n, o, Categorical(logits=logits)

    def _critic_rows(self, state: torch.Tensor, obs: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        """Critic output (normalised space) for rows of (state, obs, agent index)."""
        crit = self.critic
        glob = crit.glob
        onehot = nn.functional.one_hot(agent, glob.n_agents).float().expand(*state.shape[:-1], glob.n_agents)
        vg = glob.net(torch.cat([state, onehot], dim=-1)).squeeze(-1)
        if isinstance(crit, CoordinatedValue):
            return crit.w_l * crit.local(obs).squeeze(-1) + crit.w_g * vg
        return vg

    def iterate(self) -> IterationResult:
        buf = self.collect()
        losses = self.update(buf)
        self.iteration += 1
        if isinstance(self.critic, CoordinatedValue):
            losses["w_local"] = self.critic.w_l.item()
            losses["w_global"] = self.critic.w_g.item()
        return IterationResult(episodes=buf["episodes"], losses=losses)

    # --- persistence ---------------------------------------------------------------------------
    def policy(self, deterministic: bool = True) -> TorchActorPolicy:
        return TorchActorPolicy(self.actor, self.name, deterministic)

    def state_dict(self) -> dict:
        return {
            "config": dataclasses.asdict(self.cfg),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "value_norm": self.value_norm.state_dict() if self.value_norm is not None else None,
            "env_steps": self.env_steps,
            "iteration": self.iteration,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        if self.value_norm is not None and d["value_norm"] is not None:
            self.value_norm.load_state_dict(d["value_norm"])
        self.env_steps, self.iteration = d["env_steps"], d["iteration"]
        torch.set_rng_state(d["torch_rng"])
