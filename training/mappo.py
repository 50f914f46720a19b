"""MAPPO (Yu et al. 2022): MLP actor, centralised critic V(s). Everything else as MAPPO-TM."""

from __future__ import annotations

from dataclasses import dataclass

from .ppo import PPOConfig, PPOLearner


@dataclass(frozen=True)
class MappoConfig(PPOConfig):
    lstm_hidden: int = 0
    """No temporal memory: a feed-forward actor."""
    coordinated_value: bool = False
    """Centralised critic V_global(s) only."""


class Mappo(PPOLearner):
    name = "mappo"
