"""The fleet policy's networks: an entity encoder, an LSTM over decisions and a pointer head.

Shapes are batch-first: N deciding UAVs, S sensor tokens, M teammate tokens; S and M vary with the
layout and the fleet, the weights do not. The actor is MAPPO-TM's (eq. 15-16: the LSTM carries
the UAV's history from decision to decision); the critic is eq. (17): w_l V_local + w_g V_global,
with V_local from the UAV's own token and memory and V_global from every token it sees.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from world_model.entities import MATE_FEATURES, OWN_FEATURES, SENSOR_FEATURES

from .nets import layer_init

NEG = -1e9


def _mlp(a: int, b: int, out: int) -> nn.Sequential:
    return nn.Sequential(layer_init(nn.Linear(a, b)), nn.ReLU(), layer_init(nn.Linear(b, out)), nn.ReLU())


def masked_mean_max(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(N, K, E) tokens with (N, K) mask -> (N, 2E) mean and max over the valid tokens (0 if none)."""
    # one masked zero token more, so that K = 0 (a fleet of one) reduces like any other size
    x = torch.cat([x, x.new_zeros(x.shape[0], 1, x.shape[2])], 1)
    mask = torch.cat([mask, mask.new_zeros(mask.shape[0], 1)], 1)
    m = mask.unsqueeze(-1).to(x.dtype)
    n = m.sum(1).clamp(min=1.0)
    mean = (x * m).sum(1) / n
    mx = torch.where(mask.unsqueeze(-1), x, torch.full_like(x, NEG)).amax(1)
    mx = torch.where(mask.any(1, keepdim=True), mx, torch.zeros_like(mx))
    return torch.cat([mean, mx], -1)


class EntityEncoder(nn.Module):
    """own (N,Fo), sensors (N,S,Fs), mates (N,M,Fm) + masks -> context (N,C) and sensor keys (N,S,E)."""

    def __init__(self, embed: int = 64):
        super().__init__()
        self.embed = embed
        self.own = _mlp(len(OWN_FEATURES), embed, embed)
        self.sensor = _mlp(len(SENSOR_FEATURES), embed, embed)
        self.mate = _mlp(len(MATE_FEATURES), embed, embed)
        self.query = layer_init(nn.Linear(embed, embed), gain=1.0)
        self.sensor_ctx = _mlp(2 * embed, embed, embed)  # sensors seen with the fleet's pooled view
        self.context_dim = 6 * embed

    def forward(self, own, sensors, sensor_mask, mates, mate_mask):
        e_own = self.own(own)
        e_mate = self.mate(mates)
        pooled_mates = masked_mean_max(e_mate, mate_mask)  # (N, 2E)
        e_s = self.sensor(sensors)  # (N, S, E)
        q = self.query(e_own).unsqueeze(1)
        score = (e_s * q).sum(-1) / math.sqrt(self.embed)
        score = torch.where(sensor_mask, score, torch.full_like(score, NEG))
        att = torch.softmax(score, -1) * sensor_mask.any(1, keepdim=True).to(score.dtype)
        attended = (att.unsqueeze(-1) * e_s).sum(1)  # (N, E)
        pooled_s = masked_mean_max(e_s, sensor_mask)  # (N, 2E)
        keys = self.sensor_ctx(torch.cat([e_s, pooled_s[:, None, : self.embed].expand_as(e_s)], -1))
        ctx = torch.cat([e_own, attended, pooled_s, pooled_mates[:, : self.embed]], -1)
        ctx = torch.cat([ctx, pooled_mates[:, self.embed :]], -1)
        return ctx, keys


class FleetActor(nn.Module):
    """pi(target | tokens, memory): pointer logits over the S sensors, then the charging area."""

    def __init__(self, embed: int = 64, lstm_hidden: int = 128):
        super().__init__()
        self.embed, self.lstm_hidden = embed, lstm_hidden
        self.encoder = EntityEncoder(embed)
        self.cell = nn.LSTMCell(self.encoder.context_dim, lstm_hidden)
        for name, p in self.cell.named_parameters():
            (nn.init.orthogonal_ if "weight" in name else nn.init.zeros_)(p)
        self.ptr_q = layer_init(nn.Linear(lstm_hidden, embed), gain=1.0)
        self.ptr = nn.Sequential(layer_init(nn.Linear(2 * embed, embed)), nn.ReLU(), layer_init(nn.Linear(embed, 1), gain=0.01))
        self.charge = nn.Sequential(
            layer_init(nn.Linear(lstm_hidden + embed, embed)), nn.ReLU(), layer_init(nn.Linear(embed, 1), gain=0.01)
        )

    def initial_state(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(n, self.lstm_hidden), torch.zeros(n, self.lstm_hidden)

    def forward(self, own, sensors, sensor_mask, mates, mate_mask, allowed, h, c):
        """-> logits (N, S + 1) with forbidden targets at -1e9, and the new memory (h, c)."""
        N, S, _ = sensors.shape
        if allowed.shape != (N, S + 1):
            raise ValueError(f"allowed has shape {tuple(allowed.shape)}, expected ({N}, {S + 1})")
        ctx, keys = self.encoder(own, sensors, sensor_mask, mates, mate_mask)
        h, c = self.cell(ctx, (h, c))
        q = self.ptr_q(h)
        logit_s = self.ptr(torch.cat([keys, q[:, None, :].expand(N, S, self.embed)], -1)).squeeze(-1)
        logit_c = self.charge(torch.cat([h, self.encoder.own(own)], -1))
        logits = torch.cat([logit_s, logit_c], -1)
        return torch.where(allowed, logits, torch.full_like(logits, NEG)), h, c


class FleetCritic(nn.Module):
    """Eq. (17): V = w_l V_local(own token, memory) + w_g V_global(all tokens)."""

    def __init__(self, embed: int = 64, lstm_hidden: int = 128):
        super().__init__()
        self.encoder = EntityEncoder(embed)
        self.local = nn.Sequential(
            layer_init(nn.Linear(embed + lstm_hidden, embed)), nn.Tanh(), layer_init(nn.Linear(embed, 1), gain=1.0)
        )
        self.glob = nn.Sequential(
            layer_init(nn.Linear(self.encoder.context_dim, 2 * embed)), nn.Tanh(), layer_init(nn.Linear(2 * embed, 1), gain=1.0)
        )
        self.w = nn.Parameter(torch.zeros(2))

    @property
    def weights(self) -> torch.Tensor:
        return torch.softmax(self.w, 0)

    def forward(self, own, sensors, sensor_mask, mates, mate_mask, h):
        ctx, _ = self.encoder(own, sensors, sensor_mask, mates, mate_mask)
        w = self.weights
        v_l = self.local(torch.cat([self.encoder.own(own), h.detach()], -1)).squeeze(-1)
        return w[0] * v_l + w[1] * self.glob(ctx).squeeze(-1)
