"""Warm start by imitation (DAgger) of an observation-only teacher, before PPO takes over.

Round 0 rolls out the teacher; later rounds roll out the student and label its states with the
teacher's actions, so the recurrent actor learns on the states it visits itself. The actor is
trained with cross-entropy over the same BPTT chunks as PPO (state carried, detached, between
chunks), dead UAVs masked out. Only teachers that act on the observation (`heuristic:lead`) can
be imitated exactly; the planners that read the whole world state cannot (an earlier attempt
with them reached 42-59 % agreement and a worse policy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from evaluation.heuristics import make_heuristic

from .learner import ChunkedLearner


@dataclass(frozen=True)
class ImitationConfig:
    teacher: str = "heuristic:lead"
    """Teacher policy; it must act on the observation alone (an `act_on(obs)` method)."""
    rounds: int = 4
    """DAgger rounds (round 0: the teacher flies)."""
    epochs: int = 80
    """Passes over the data of the last `keep_rounds` rounds, after each round."""
    keep_rounds: int = 2
    """Rounds of data trained on (older rounds are dropped: they hold the early student's states)."""
    lr: float = 3e-3
    """Adam learning rate of the actor during imitation."""

    def validate(self) -> ImitationConfig:
        if self.rounds < 1 or self.epochs < 1 or self.keep_rounds < 1 or not self.lr > 0:
            raise ValueError("imitation: rounds, epochs and keep_rounds >= 1 and lr > 0 are required")
        return self


def _rollout(learner: ChunkedLearner, teacher, student: bool, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    env = learner.env
    T = env.scenario.time.episode_slots
    B, U, D = env.num_envs, env.n_uav, env.obs_dim
    N = B * U
    obs_buf, lab_buf, alive_buf = torch.zeros(T, N, D), torch.zeros(T, N, dtype=torch.long), torch.zeros(T, N)
    res = env.reset(seed)
    teacher.reset(env)
    h, c = learner.actor.initial_state(N)
    with torch.no_grad():
        for t in range(T):
            label = teacher.act_on(res.obs)
            obs = torch.from_numpy(res.obs).view(1, N, D)
            logits, h, c = learner.actor(obs, h, c)
            action = logits[0].argmax(-1).view(B, U).numpy() if student else label
            obs_buf[t], lab_buf[t] = obs[0], torch.from_numpy(label.reshape(N))
            alive_buf[t] = torch.from_numpy(res.alive.reshape(N).astype(np.float32))
            res = env.step(action)
    return obs_buf, lab_buf, alive_buf


def warm_start(learner: ChunkedLearner, cfg: ImitationConfig = ImitationConfig(), seed: int = 0, log=print) -> dict:
    """Train `learner.actor` to imitate the teacher; returns the final agreement on student rollouts.
    Only learners whose registry entry has `capabilities.warm_start` qualify (train.py checks)."""
    cfg.validate()
    teacher = make_heuristic(cfg.teacher)
    if not hasattr(teacher, "act_on"):
        raise ValueError(f"{cfg.teacher} reads the world state, not the observation: it cannot be imitated exactly")
    actor = learner.actor
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    chunk = learner.chunk
    data = []
    agreement = 0.0
    for r in range(cfg.rounds):
        obs, lab, alive = _rollout(learner, teacher, student=r > 0, seed=seed + 1000 * r)
        data = (data + [(obs, lab, alive)])[-cfg.keep_rounds :]
        for _ in range(cfg.epochs):
            for obs_r, lab_r, alive_r in data:
                T, N, _ = obs_r.shape
                h, c = actor.initial_state(N)
                for t0 in range(0, T, chunk):
                    logits, h, c = actor(obs_r[t0 : t0 + chunk], h, c)
                    h, c = h.detach(), c.detach()
                    ce = nn.functional.cross_entropy(
                        logits.reshape(-1, logits.shape[-1]), lab_r[t0 : t0 + chunk].reshape(-1), reduction="none"
                    )
                    m = alive_r[t0 : t0 + chunk].reshape(-1)
                    loss = (ce * m).sum() / m.sum().clamp(min=1.0)
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(actor.parameters(), 10.0)
                    opt.step()
        # agreement of the student with the teacher on the student's own states
        obs_s, lab_s, alive_s = _rollout(learner, teacher, student=True, seed=seed + 1000 * r + 500)
        with torch.no_grad():
            h, c = actor.initial_state(obs_s.shape[1])
            pred = actor(obs_s, h, c)[0].argmax(-1)
        agreement = float(((pred == lab_s).float() * alive_s).sum() / alive_s.sum())
        log(f"imitation round {r}: agreement {agreement:.1%} on the student's own states")
    return {"teacher": cfg.teacher, "rounds": cfg.rounds, "agreement": agreement}
