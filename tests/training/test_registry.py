"""The algorithm registry: its names, capabilities that match what the learners really do, clear
errors, and the shared config base."""

import ast
import dataclasses
import inspect
import itertools
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT, make_scenario
from training import registry
from training.config import LearnerConfig
from training.learner import ChunkedLearner, Learner, ReplayLearner
from training.offpolicy import OffPolicyConfig, OffPolicyLearner
from training.ppo import PPOConfig, PPOLearner

SMALL = ("time.episode_slots=30", "sensors.count=8")
LEAD = ("observation.stale_lead=true", "observation.stale_sensors=8")
TINY_ALGO = {"num_envs": 2}
TINY_OFF = {"learning_starts": 40, "batch_size": 32}


def _learner(name: str, *overrides: str):
    on = registry.get(name).capabilities.on_policy
    learner, _ = registry.make_learner(name, make_scenario(*SMALL, *overrides), TINY_ALGO | ({} if on else TINY_OFF))
    return learner


def test_the_registry_lists_the_four_algorithms_and_the_fleet_trainer_with_consistent_specs():
    assert registry.names() == ("mappo-tm", "mappo", "matd3", "maddpg", "fleet")
    assert registry.names(target_level=False) == ("mappo-tm", "mappo", "matd3", "maddpg")
    assert tuple(registry.ALGORITHMS) == registry.names()
    for name in registry.names(target_level=False):
        spec = registry.get(name)
        assert spec.name == name and spec.learner_cls.name == name  # checkpoints store the learner's name
    for name in registry.names():
        assert registry.get(name).description and "\n" not in registry.get(name).description
    assert registry.names(warm_start=True) == ("mappo-tm", "mappo")
    assert registry.names(on_policy=False) == ("matd3", "maddpg")
    assert registry.names(recurrent=True, on_policy=True) == ("mappo-tm", "fleet")


def test_the_fleet_trainer_is_the_registrys_target_level_learner():
    """`fleet` names the fleet policy's trainer and its config; the per-slot paths refuse it, naming
    the command that trains it."""
    from lbdsil.cli import main
    from training.experiment import ExperimentConfig
    from training.fleet_train import FleetTrainConfig, FleetTrainer
    from training.train import TrainConfig

    spec = registry.get("fleet")
    assert (spec.learner_cls, spec.config_cls) == (FleetTrainer, FleetTrainConfig)
    caps = spec.capabilities
    assert caps.target_level and caps.on_policy and caps.recurrent and not caps.warm_start
    assert registry.names(target_level=True) == ("fleet",)
    with pytest.raises(ValueError, match="train it with lbdsil fleet-train"):
        registry.make_learner("fleet", make_scenario(*SMALL))
    with pytest.raises(ValueError, match="trained with lbdsil fleet-train"):
        TrainConfig(algo="fleet").validate()
    with pytest.raises(ValueError, match="fleet is trained with lbdsil fleet-train"):
        ExperimentConfig(algos=("mappo", "fleet")).validate()
    assert main(["train", "--algo", "fleet", "--out", "/nonexistent/never-written"]) == 2


@pytest.mark.parametrize("name", registry.names(target_level=False))
def test_capabilities_match_what_the_learner_does(name):
    caps = registry.get(name).capabilities
    learner = _learner(name)
    assert isinstance(learner, Learner)
    # on-policy = the PPO family (fresh rollouts); off-policy = a replay buffer filled before updates
    assert isinstance(learner, PPOLearner) == caps.on_policy
    assert isinstance(learner, (OffPolicyLearner, ReplayLearner)) == (not caps.on_policy)
    assert (learner.actor.lstm is not None) == caps.recurrent == learner.actor.recurrent
    assert isinstance(learner, ChunkedLearner) == caps.warm_start
    if not caps.on_policy:
        learner.iterate()  # 2 envs x 30 slots = 60 >= learning_starts (40)
        assert learner.replay.size == 60


@pytest.mark.parametrize("name", registry.names(warm_start=True))
def test_warm_start_capable_learners_can_be_warm_started(name):
    from training.imitation import ImitationConfig, warm_start

    learner = _learner(name, *LEAD)
    info = warm_start(learner, ImitationConfig(rounds=1, epochs=1), log=lambda _: None)
    assert 0 <= info["agreement"] <= 1


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match=r"unknown algorithm 'ppo2': choose one of mappo-tm, mappo, matd3, maddpg, fleet"):
        registry.get("ppo2")
    with pytest.raises(ValueError, match="unknown algorithm 'ppo2'"):
        registry.make_learner("ppo2", make_scenario(*SMALL))
    with pytest.raises(ValueError, match=r"unknown capabilities \['lstm'\]"):
        registry.names(lstm=True)
    from training.experiment import ExperimentConfig

    with pytest.raises(ValueError, match="unknown algorithm 'ppo2'"):
        ExperimentConfig(algos=("mappo", "ppo2")).validate()
    assert ExperimentConfig().algos == registry.names(target_level=False)
    with pytest.raises(ValueError, match=r"warm_start works with mappo-tm and mappo only, not \['maddpg', 'matd3'\]"):
        ExperimentConfig(algos=("matd3", "mappo", "maddpg", "matd3"), warm_start="heuristic:lead").validate()


CONFIGS = [LearnerConfig, PPOConfig, OffPolicyConfig, *(registry.get(n).config_cls for n in registry.names(target_level=False))]
BASE_BAD = [
    ("num_envs", 0, "num_envs = 0: must be >= 1"),
    ("hidden", -2, "hidden = -2: must be >= 1"),
    ("lr_actor", 0.0, r"lr_actor = 0.0: must be > 0"),
    ("lr_critic", -1e-3, r"lr_critic = -0.001: must be > 0"),
    ("max_grad_norm", float("nan"), "max_grad_norm = nan: must be > 0"),
    ("gamma", 1.5, r"gamma = 1.5: must lie in \[0, 1\]"),
    ("random_starts", -0.5, r"random_starts = -0.5: must lie in \[0, 1\]"),
    ("obs_position_noise_m", float("inf"), "obs_position_noise_m = inf: must be a finite number >= 0"),
]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("field, value, message", BASE_BAD, ids=[b[0] for b in BASE_BAD])
def test_the_shared_validate_names_the_field_and_the_value_in_every_config(cls, field, value, message):
    with pytest.raises(ValueError, match=message):
        cls(**{field: value}).validate()


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_config_validates_its_defaults_and_documents_every_field(cls):
    cfg = cls()
    assert cfg.validate() is cfg
    assert issubclass(cls, LearnerConfig)
    documented = set()
    for klass in cls.__mro__:
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        documented |= {
            node.target.id
            for node, nxt in itertools.pairwise(body)
            if isinstance(node, ast.AnnAssign)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        }
    assert {f.name for f in dataclasses.fields(cls)} <= documented


def test_the_families_keep_their_own_defaults_and_checks():
    assert (PPOConfig().lr_actor, PPOConfig().lr_critic) == (5e-4, 5e-4)
    assert (OffPolicyConfig().lr_actor, OffPolicyConfig().lr_critic) == (3e-4, 1e-3)
    with pytest.raises(ValueError, match="clip = 0"):
        PPOConfig(clip=0).validate()
    with pytest.raises(ValueError, match="learning_starts = 10: must be >= batch_size"):
        OffPolicyConfig(learning_starts=10, batch_size=32).validate()


def test_listing_the_algorithms_loads_neither_torch_nor_the_simulator():
    # the CLI builds its parser from names(): that must stay cheap
    code = (
        "import sys, training.registry as r\nr.names(); r.get('mappo')\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'world_model'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
