"""Resolve a --policy argument to something that acts: a heuristic, a run directory, a checkpoint
or an exported `.lbdpolicy` artifact."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.fleet_policy import FleetPolicy
from evaluation.heuristics import make_heuristic
from policy_runtime.fleet_artifact import ArtifactChooser, load_fleet_artifact
from policy_runtime.spec import PolicyKind, PolicySpec
from world_model import Scenario

from .fleet_rollout import fleet_policy_from_checkpoint, read_fleet_checkpoint
from .learner import TorchActorPolicy, actor_from_checkpoint, load_checkpoint


class _OnnxActor:
    """An artifact's ONNX member, called the way `TorchActorPolicy` calls an actor."""

    def __init__(self, art):
        from policy_runtime.actor_session import onnx_session

        self.art = art
        self.session = onnx_session(art.onnx_graph(0), threads=None)

    def initial_state(self, n: int):
        return self.art.initial_state(n)

    def __call__(self, obs, h, c):
        import torch

        out = self.session.run(None, {"obs": obs.numpy().astype(np.float32), "h": h.numpy(), "c": c.numpy()})
        return tuple(torch.from_numpy(v) for v in out)


def checkpoint_path(spec: str) -> Path:
    path = Path(spec)
    if path.is_dir():
        for name in ("best.pt", "checkpoint.pt"):
            if (path / name).exists():
                return path / name
        raise ValueError(f"{path}: no best.pt or checkpoint.pt in this run directory")
    return path


def load_policy(spec: str, scenario: Scenario, deterministic: bool = True, trusted_key: str | None = None):
    """Evaluation may use another scenario than the policy's (sensor layouts, eta_le sweeps): only
    the observation layout and the action table must match. With `trusted_key` only a `.lbdpolicy`
    signed by that key loads (verified in the same read that loads it)."""
    parsed = PolicySpec.parse(spec)
    if trusted_key and not parsed.is_artifact:
        raise ValueError(f"--trusted-key {trusted_key}: {spec} is not a .lbdpolicy artifact (only artifacts are signed)")
    if parsed.is_heuristic:
        return make_heuristic(spec)
    if parsed.is_fleet:
        art = load_fleet_artifact(spec, scenario, trusted_key=trusted_key)
        return FleetPolicy(ArtifactChooser(art, deterministic=deterministic), name=art.name, cfg=art.targets)
    if parsed.kind is PolicyKind.PAPER_ARTIFACT:
        from policy_runtime.actor_session import choose_backend
        from policy_runtime.artifact import load_artifact

        art = load_artifact(spec, scenario, allow_scenario_change=True, trusted_key=trusted_key)
        # score the member a runtime flies: ONNX Runtime when the artifact has it ("auto" backend)
        per_agent = bool((art.manifest.get("onnx") or {}).get("per_agent"))
        if not per_agent and choose_backend("auto", art.onnx_graph(0) is not None, art.path) == "onnxruntime":
            return TorchActorPolicy(_OnnxActor(art), art.name, deterministic)
        return TorchActorPolicy(art, art.name, deterministic)
    path = checkpoint_path(spec)
    fleet = read_fleet_checkpoint(path)
    if fleet is not None:
        return fleet_policy_from_checkpoint(fleet, scenario, f"fleet:{path}", deterministic)
    payload = load_checkpoint(path)
    actor = actor_from_checkpoint(payload, scenario, path)
    return TorchActorPolicy(actor, f"{payload['algo']}:{path}", deterministic)
