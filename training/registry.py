"""Algorithm name -> (learner class, config class)."""

from __future__ import annotations

from world_model import BatchedEnv, Scenario
from world_model.scenario import build_dataclass

from .maddpg import Maddpg, MaddpgConfig
from .mappo import Mappo, MappoConfig
from .mappo_tm import MappoTm, MappoTmConfig
from .matd3 import Matd3, Matd3Config

ALGORITHMS = {
    "mappo-tm": (MappoTm, MappoTmConfig),
    "mappo": (Mappo, MappoConfig),
    "matd3": (Matd3, Matd3Config),
    "maddpg": (Maddpg, MaddpgConfig),
}


def make_learner(algo: str, scenario: Scenario, config: dict | None = None, seed: int = 0):
    """Build a learner with its env; `config` overrides fields of the algorithm's config."""
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}: choose one of {', '.join(ALGORITHMS)}")
    cls, cfg_cls = ALGORITHMS[algo]
    cfg = build_dataclass(cfg_cls, config or {}, prefix=algo).validate()
    return cls(BatchedEnv(scenario, cfg.num_envs), cfg, seed), cfg
