"""The algorithm registry: name -> learner class, config class, capabilities (BenchMARL style).

Adding an algorithm touches two files only:

1. its own module, training/<algo>.py: a config dataclass deriving from `training.config.LearnerConfig`
   (in practice from PPOConfig or OffPolicyConfig) and a learner class with `name = "<algo>"` that
   implements `training.learner.Learner` (in practice a PPOLearner or OffPolicyLearner subclass);
2. one `AlgorithmSpec` entry in `ALGORITHMS` below, stating its capabilities.

Everything else reads this module: the CLI's algorithm choices and defaults and the experiment's
algorithm list (`names(target_level=False)`), the warm-start checks (`names(warm_start=True)`,
`get(name).capabilities`), the benchmarks. Never branch on an algorithm's name or probe a learner
with hasattr: add a field to `Capabilities` instead. The fleet policy's trainer ("fleet") is here
too, as a `target_level` learner: it has its own loop (`lbdsil fleet-train`), not the `Learner`
protocol, and `make_learner` refuses it.

Learner and config classes are given as "module:Class" and imported on first use, so that listing
the algorithms (the CLI builds its parser from `names()`) loads neither torch nor the simulator.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from world_model import Scenario

    from .config import LearnerConfig
    from .learner import Learner


@dataclass(frozen=True)
class Capabilities:
    on_policy: bool
    """Learns from fresh rollouts of its current policy (PPO); False = from a replay buffer
    (`learner.replay`, training.learner.ReplayLearner) that must hold `cfg.learning_starts`
    env-steps before the first update."""
    recurrent: bool
    """With its default config the actor is an LSTM trained over BPTT chunks (else feed-forward)."""
    warm_start: bool
    """Supports the imitation (DAgger) warm start before training, training/imitation.py (the
    learner is a training.learner.ChunkedLearner)."""
    target_level: bool
    """Decides each UAV's next target (a sensor or the charging area) when it arrives, with the
    entity network, over a new world (fleet, field, start) every iteration: the fleet policy,
    trained by `lbdsil fleet-train` (training/fleet_train.py, its own loop: imitation of the tour
    teacher, then semi-MDP PPO from the shared pieces of training/ppo.py). False: a compass move
    per UAV and slot on one scenario's env, through the `Learner` protocol (`lbdsil train`,
    `experiment`)."""


@dataclass(frozen=True)
class AlgorithmSpec:
    name: str
    """Registry key: the --algo value and the `algo` of checkpoints."""
    learner: str
    """Learner class as "module:Class" (see `learner_cls`)."""
    config: str
    """Config dataclass as "module:Class" (see `config_cls`)."""
    capabilities: Capabilities
    """What the experiment loop may ask of this learner."""
    description: str
    """One line for listings."""

    @property
    def learner_cls(self) -> type:
        return _import(self.learner)

    @property
    def config_cls(self) -> type:
        return _import(self.config)


def _import(ref: str) -> type:
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


ALGORITHMS: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in (
        AlgorithmSpec(
            "mappo-tm",
            "training.mappo_tm:MappoTm",
            "training.mappo_tm:MappoTmConfig",
            Capabilities(on_policy=True, recurrent=True, warm_start=True, target_level=False),
            "MAPPO with temporal memory (LSTM actor) and the coordinated value (paper Sec. IV-F)",
        ),
        AlgorithmSpec(
            "mappo",
            "training.mappo:Mappo",
            "training.mappo:MappoConfig",
            Capabilities(on_policy=True, recurrent=False, warm_start=True, target_level=False),
            "MAPPO (Yu et al. 2022): feed-forward actor, centralised critic V(s)",
        ),
        AlgorithmSpec(
            "matd3",
            "training.matd3:Matd3",
            "training.matd3:Matd3Config",
            Capabilities(on_policy=False, recurrent=False, warm_start=False, target_level=False),
            "MATD3 (Ackermann et al. 2019): twin critics, delayed actor, target smoothing",
        ),
        AlgorithmSpec(
            "maddpg",
            "training.maddpg:Maddpg",
            "training.maddpg:MaddpgConfig",
            Capabilities(on_policy=False, recurrent=False, warm_start=False, target_level=False),
            "MADDPG (Lowe et al. 2017) with Gumbel-softmax actors",
        ),
        AlgorithmSpec(
            "fleet",
            "training.fleet_train:FleetTrainer",
            "training.fleet_train:FleetTrainConfig",
            Capabilities(on_policy=True, recurrent=True, warm_start=False, target_level=True),
            "the fleet policy: entity encoder, LSTM over decisions, pointer head; DAgger on the tour teacher, then PPO",
        ),
    )
}


def names(**required: bool) -> tuple[str, ...]:
    """Registered algorithm names in registry order; keywords keep those whose capabilities
    match, e.g. `names(warm_start=True)`."""
    known = {f.name for f in dataclasses.fields(Capabilities)}
    if unknown := sorted(set(required) - known):
        raise ValueError(f"unknown capabilities {unknown}: choose from {', '.join(sorted(known))}")
    return tuple(
        name for name, spec in ALGORITHMS.items() if all(getattr(spec.capabilities, k) == v for k, v in required.items())
    )


def get(name: str) -> AlgorithmSpec:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}: choose one of {', '.join(ALGORITHMS)}") from None


def make_learner(algo: str, scenario: Scenario, config: dict | None = None, seed: int = 0) -> tuple[Learner, LearnerConfig]:
    """Build a learner with its env; `config` overrides fields of the algorithm's config."""
    # imported here so that `names()` stays cheap (see the module docstring)
    from world_model import BatchedEnv
    from world_model.scenario import build_dataclass

    spec = get(algo)
    if spec.capabilities.target_level:
        raise ValueError(f"{algo} learns target-level decisions over drawn worlds: train it with lbdsil fleet-train")
    cfg = build_dataclass(spec.config_cls, config or {}, prefix=algo).validate()
    return spec.learner_cls(BatchedEnv(scenario, cfg.num_envs), cfg, seed), cfg
