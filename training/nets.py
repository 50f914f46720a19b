"""Networks shared by the learners: actors (MLP or LSTM), centralised and coordinated critics."""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


def layer_init(layer: nn.Linear, gain: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(sizes: list[int], act: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [layer_init(nn.Linear(a, b)), act()]
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(a | o) for one UAV; with `lstm_hidden` it is eq. (15)-(16): h_t = LSTM(o_t, h_{t-1})."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 128, lstm_hidden: int | None = None):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden, self.lstm_hidden = obs_dim, n_actions, hidden, lstm_hidden
        self.body = mlp([obs_dim, hidden, hidden])
        self.lstm = nn.LSTM(hidden, lstm_hidden) if lstm_hidden else None
        if self.lstm is not None:
            for name, p in self.lstm.named_parameters():
                if "weight" in name:
                    nn.init.orthogonal_(p)
                else:
                    nn.init.zeros_(p)
        self.head = layer_init(nn.Linear(lstm_hidden or hidden, n_actions), gain=0.01)

    @property
    def recurrent(self) -> bool:
        return self.lstm_hidden is not None and self.lstm_hidden > 0

    def initial_state(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.lstm_hidden or 1
        return torch.zeros(1, n, size), torch.zeros(1, n, size)

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs (L, N, D) with state (1, N, H) -> logits (L, N, A) and the state after step L.

        No resets inside the sequence: callers start sequences at episode starts or from stored
        states (episodes are whole rollouts, so a stored chunk never spans an episode start).
        """
        if obs.dim() != 3 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"obs has shape {tuple(obs.shape)}, expected (L, N, {self.obs_dim})")
        x = self.body(obs)
        if self.lstm is not None:
            x, (h, c) = self.lstm(x, (h, c))
        return self.head(x), h, c


class PerAgentActor(nn.Module):
    """One Actor per UAV (the paper's layout) behind the shared-actor interface.

    Rows are routed by the one-hot UAV index at the end of the observation (layout feature
    `agent_id.*`), so rollout, replay and evaluation code stay the same.
    """

    def __init__(self, obs_dim: int, n_actions: int, n_agents: int, hidden: int = 128, lstm_hidden: int | None = None):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden, self.lstm_hidden = obs_dim, n_actions, hidden, lstm_hidden
        self.n_agents = n_agents
        self.agents = nn.ModuleList([Actor(obs_dim, n_actions, hidden, lstm_hidden) for _ in range(n_agents)])

    recurrent = Actor.recurrent
    initial_state = Actor.initial_state

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        ids = obs[0, :, -self.n_agents :].argmax(-1)  # (N,), constant along a row's sequence
        logits = obs.new_zeros(*obs.shape[:2], self.n_actions)
        h_out, c_out = h.clone(), c.clone()
        for u, actor in enumerate(self.agents):
            rows = (ids == u).nonzero(as_tuple=True)[0]
            if len(rows) == 0:
                continue
            lg, hu, cu = actor(obs[:, rows], h[:, rows], c[:, rows])
            logits[:, rows] = lg
            h_out[:, rows], c_out[:, rows] = hu, cu
        return logits, h_out, c_out


class GlobalValue(nn.Module):
    """V_global(s, i): centralised critic on the global state plus a one-hot agent index."""

    def __init__(self, state_dim: int, n_agents: int, hidden: int = 128):
        super().__init__()
        self.n_agents = n_agents
        self.net = nn.Sequential(mlp([state_dim + n_agents, hidden, hidden]), layer_init(nn.Linear(hidden, 1), 1.0))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """state (..., U, G) already tiled per agent -> (..., U)."""
        eye = torch.eye(self.n_agents, dtype=state.dtype).expand(*state.shape[:-1], self.n_agents)
        return self.net(torch.cat([state, eye], dim=-1)).squeeze(-1)


class CoordinatedValue(nn.Module):
    """Eq. (17): V_i = w_l V_local(o_i) + w_g V_global(s), with learnable scalar weights."""

    def __init__(self, obs_dim: int, state_dim: int, n_agents: int, hidden: int = 128, local_hidden: int = 64):
        super().__init__()
        self.local = nn.Sequential(mlp([obs_dim, local_hidden]), layer_init(nn.Linear(local_hidden, 1), 1.0))
        self.glob = GlobalValue(state_dim, n_agents, hidden)
        self.w_l = nn.Parameter(torch.tensor(0.5))
        self.w_g = nn.Parameter(torch.tensor(0.5))

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return self.w_l * self.local(obs).squeeze(-1) + self.w_g * self.glob(state)


class CentralValue(nn.Module):
    """Plain MAPPO critic: V_global(s, i) only (the obs argument is ignored)."""

    def __init__(self, obs_dim: int, state_dim: int, n_agents: int, hidden: int = 128):
        super().__init__()
        self.glob = GlobalValue(state_dim, n_agents, hidden)

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return self.glob(state)
