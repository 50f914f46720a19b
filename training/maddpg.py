"""MADDPG (Lowe et al. 2017) with Gumbel-softmax actors for the 8 compass actions."""

from __future__ import annotations

from dataclasses import dataclass

from .offpolicy import OffPolicyConfig, OffPolicyLearner


@dataclass(frozen=True)
class MaddpgConfig(OffPolicyConfig):
    twin_critics: bool = False
    """One centralised critic."""
    policy_delay: int = 1
    """Actor updated with every critic update."""
    target_noise: float = 0.0
    """No target policy smoothing."""


class Maddpg(OffPolicyLearner):
    name = "maddpg"
