"""Resolve a --policy argument to something that acts: a heuristic, a run directory or a checkpoint."""

from __future__ import annotations

from pathlib import Path

from world_model import Scenario

from .heuristics import make_heuristic
from .learner import TorchActorPolicy, actor_from_checkpoint, load_checkpoint


def checkpoint_path(spec: str) -> Path:
    path = Path(spec)
    if path.is_dir():
        for name in ("best.pt", "checkpoint.pt"):
            if (path / name).exists():
                return path / name
        raise ValueError(f"{path}: no best.pt or checkpoint.pt in this run directory")
    return path


def load_policy(spec: str, scenario: Scenario, deterministic: bool = True):
    if spec.startswith("heuristic:"):
        return make_heuristic(spec)
    path = checkpoint_path(spec)
    payload = load_checkpoint(path)
    actor = actor_from_checkpoint(payload, scenario, path)
    return TorchActorPolicy(actor, f"{payload['algo']}:{path}", deterministic)
