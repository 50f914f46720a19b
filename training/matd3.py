"""MATD3 (Ackermann et al. 2019): MADDPG with twin critics, delayed actor updates and target smoothing."""

from __future__ import annotations

from dataclasses import dataclass

from .offpolicy import OffPolicyConfig, OffPolicyLearner


@dataclass(frozen=True)
class Matd3Config(OffPolicyConfig):
    twin_critics: bool = True
    """Targets use the minimum of two critics."""
    policy_delay: int = 2
    """Actor and targets updated every second critic update."""
    target_noise: float = 0.2
    """Std of the Gaussian noise added to target logits."""


class Matd3(OffPolicyLearner):
    name = "matd3"
