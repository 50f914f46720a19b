"""MAPPO-TM (paper Sec. IV-F): LSTM actor (eq. 15-16) and the coordinated value (eq. 17)."""

from __future__ import annotations

from dataclasses import dataclass

from .ppo import PPOConfig, PPOLearner


@dataclass(frozen=True)
class MappoTmConfig(PPOConfig):
    lstm_hidden: int = 64
    """LSTM hidden size h_t of the actor (temporal memory)."""
    coordinated_value: bool = True
    """V_i = w_l V_local(o_i) + w_g V_global(s) with learnable w_l, w_g."""


class MappoTm(PPOLearner):
    name = "mappo-tm"
