"""What every learner shares: the `Learner` protocol, the iteration result, the actor-as-policy
wrapper, checkpoints."""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
import torch

from world_model import BatchedEnv, StepResult
from world_model.interface import check_interface, interface_digest, policy_interface
from world_model.metrics import EpisodeStats

from .config import LearnerConfig
from .nets import Actor, PerAgentActor

CHECKPOINT_FORMAT = 1


@dataclass
class IterationResult:
    episodes: list[EpisodeStats]
    """Episodes that finished during the iteration."""
    losses: dict[str, float] = field(default_factory=dict)
    """Scalar diagnostics of the updates (losses, entropy, w_l / w_g, ...)."""


class TorchActorPolicy:
    """Runs a trained actor on the env's observations (greedy argmax by default)."""

    def __init__(self, actor: Actor, name: str, deterministic: bool = True, seed: int = 0):
        self.actor, self.name, self.deterministic = actor, name, deterministic
        self.gen = torch.Generator().manual_seed(seed)

    def reset(self, env: BatchedEnv) -> None:
        self.h, self.c = self.actor.initial_state(env.num_envs * env.n_uav)

    @torch.no_grad()
    def logits(self, obs: np.ndarray) -> torch.Tensor:
        B, U, D = obs.shape
        out, self.h, self.c = self.actor(torch.from_numpy(obs).view(1, B * U, D), self.h, self.c)
        return out[0].view(B, U, -1)

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        logits = self.logits(res.obs)
        if self.deterministic:
            return logits.argmax(-1).numpy()
        probs = torch.softmax(logits, -1).view(-1, logits.shape[-1])
        return torch.multinomial(probs, 1, generator=self.gen).view(logits.shape[:2]).numpy()


@runtime_checkable
class Learner(Protocol):
    """What the experiment loop (training/train.py), the benchmarks and the checkpoints use of a
    learner. What else a learner can do is stated by its registry entry (training/registry.py,
    `AlgorithmSpec.capabilities`), never probed with hasattr; the members a capability promises
    are the sub-protocols below."""

    name: ClassVar[str]
    """Registry name of the algorithm (the policy's name)."""
    env: BatchedEnv
    """The training envs (cfg.num_envs of them)."""
    cfg: LearnerConfig
    """The validated algorithm config."""
    actor: Actor | PerAgentActor
    """The policy network; checkpoints and exports save it."""
    env_steps: int
    """Env-steps (slots x envs) collected so far: the budget's unit."""
    iteration: int
    """Iterations done so far (one episode in every env each)."""

    def iterate(self) -> IterationResult:
        """Collect one episode in every env and update; advances env_steps and iteration."""
        ...

    def policy(self, deterministic: bool = True) -> TorchActorPolicy:
        """The current actor as an evaluation policy."""
        ...

    def state_dict(self) -> dict:
        """Everything a resumed run needs (networks, optimisers, counters)."""
        ...

    def load_state_dict(self, d: dict) -> None:
        """Continue from a state_dict() (the config must match: --resume keeps it)."""
        ...


@runtime_checkable
class ChunkedLearner(Learner, Protocol):
    """Capabilities.warm_start: the actor is trained over BPTT chunks, which imitation reuses."""

    chunk: int
    """BPTT chunk length in slots (a divisor of the episode length)."""


class _Replay(Protocol):
    size: int
    """Env-steps held."""


@runtime_checkable
class ReplayLearner(Learner, Protocol):
    """Capabilities.on_policy is False: updates start once the replay holds cfg.learning_starts
    env-steps."""

    replay: _Replay


def save_checkpoint(path: Path, algo: str, learner: Learner, scenario, extra: dict | None = None) -> None:
    iface = policy_interface(scenario)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "scenario": scenario.to_dict(),
        "interface": iface,
        "interface_digest": interface_digest(iface),
        "actor_spec": {
            "obs_dim": learner.actor.obs_dim,
            "n_actions": learner.actor.n_actions,
            "hidden": learner.actor.hidden,
            "lstm_hidden": learner.actor.lstm_hidden,
            "per_agent": getattr(learner.actor, "n_agents", 0),
        },
        "learner": learner.state_dict(),
        **(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint behind


def load_checkpoint(path: Path) -> dict:
    if not path.exists():
        raise ValueError(f"checkpoint not found: {path}")
    try:
        # tensors and plain data only: a checkpoint is data, and a crafted file must not run code
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        what = next((ln.strip() for ln in str(exc).splitlines() if "unsupported global" in ln.lower()), "")[:160]
        if not what:  # not a pickle at all (a truncated or corrupt file)
            raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
        raise ValueError(
            f"{path}: refused: it holds more than tensors and plain data, which could run code on load ({what})"
        ) from None
    except Exception as exc:  # torch raises many kinds on a corrupt file
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an lbdsil checkpoint of format {CHECKPOINT_FORMAT}")
    return payload


def actor_from_checkpoint(payload: dict, scenario, path: Path) -> Actor:
    """The checkpoint's actor, after checking that it fits `scenario` (obs layout and actions)."""
    check_interface(payload["interface"], scenario, what=f"checkpoint {path}")
    spec = payload["actor_spec"]
    if spec.get("per_agent"):
        actor = PerAgentActor(spec["obs_dim"], spec["n_actions"], spec["per_agent"], spec["hidden"], spec["lstm_hidden"])
    else:
        actor = Actor(spec["obs_dim"], spec["n_actions"], spec["hidden"], spec["lstm_hidden"])
    actor.load_state_dict(payload["learner"]["actor"])
    actor.eval()
    return actor
