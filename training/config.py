"""The config fields every learner family shares, and their checks.

`LearnerConfig` holds what PPOConfig (training/ppo.py) and OffPolicyConfig (training/offpolicy.py)
both have; each family derives from it, adds its own fields and calls `super().validate()` first.
A family may redeclare a base field to change its default or docstring: the field keeps its place.
Every base field has a default so that the subclasses' own (defaulted) fields can follow it.
The `check_*` helpers give every config the same message shape: "<field> = <value>: must ...".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Self

from world_model.checks import fields_at_least_one, fields_in_unit_interval, fields_positive


@dataclass(frozen=True)
class LearnerConfig:
    num_envs: int = 16
    """Parallel envs; one iteration = one episode in each."""
    lr_actor: float = 3e-4
    """Adam learning rate of the actor."""
    lr_critic: float = 1e-3
    """Adam learning rate of the critic(s)."""
    gamma: float = 0.99
    """Discount factor."""
    hidden: int = 128
    """Width of the actor and critic MLP layers."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of the actor and critic updates."""
    random_starts: float = 0.0
    """Fraction of envs whose UAVs start at random positions in the flight area (exploring
    starts, training/starts.py); evaluation always uses the scenario's starts."""
    obs_position_noise_m: float = 0.0
    """Std (m, per axis) of noise on the UAV positions the actors observe during training
    (BatchedEnv.set_observation_noise); 0 = exact positions. Evaluation is noise-free."""

    def validate(self) -> Self:
        fields_at_least_one(self, "num_envs", "hidden")
        fields_positive(self, "lr_actor", "lr_critic", "max_grad_norm")
        fields_in_unit_interval(self, "gamma", "random_starts")
        if not 0 <= self.obs_position_noise_m < float("inf"):
            raise ValueError(f"obs_position_noise_m = {self.obs_position_noise_m}: must be a finite number >= 0")
        return self
