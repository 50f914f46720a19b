"""Loading a fleet `.lbdpolicy` (kind "fleet") and running its actor at the decisions.

The loader checks the manifest (format, entity layout, ranges) and every member's SHA-256
against the manifest before anything runs, and first, given a trusted key, the manifest's
signature. The actor runs under ONNX Runtime when the artifact has an ONNX member and onnxruntime
is installed (no torch needed), else as TorchScript (torch is imported only then).
`ArtifactChooser` is the `fleet_brain.driver.Chooser` both the policy runtime and `lbdsil evaluate`
use for a fleet artifact, so evaluation scores the member that flies.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet_brain.ranges import WorldRanges
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import distinct_picks
from world_model.entities import ENTITY_LAYOUT_VERSION, MATE_FEATURES, OWN_FEATURES, SENSOR_FEATURES

from .actor_session import choose_backend, load_torchscript, onnx_session
from .artifact import read_archive, verify_members
from .spec import PolicySpec

FLEET_ARTIFACT_FORMAT = 1
_KEYS = ("own", "sensors", "sensor_mask", "mates", "mate_mask")


@dataclass
class FleetArtifact:
    path: Path
    manifest: dict
    members: dict[str, bytes]
    ranges: WorldRanges
    targets: TargetConfig

    @property
    def name(self) -> str:
        return f"{self.manifest['algorithm']}:{self.path}"

    @property
    def lstm_hidden(self) -> int:
        return int(self.manifest["actor"]["lstm_hidden"])

    def check(self, scenario) -> None:
        self.ranges.check(scenario, what=f"policy {self.path}")


def tour_settings(policy: str, scenario, trusted_key: str | Path | None = None) -> tuple[TargetConfig, str] | None:
    """The target settings a fleet runtime plans its mission's tour with, and the policy's name:
    the fleet artifact's (checked against the scenario), or the tour teacher's for
    heuristic:tour-targets; None for any other policy (it flies no tour)."""
    from fleet_brain.teacher import TEACHER_POLICY, TEACHER_TARGETS

    if policy == TEACHER_POLICY:
        return TEACHER_TARGETS, TEACHER_POLICY
    if not PolicySpec.parse(policy).is_fleet:
        return None
    art = load_fleet_artifact(policy, scenario, trusted_key=trusted_key)
    return art.targets, art.name


def load_fleet_artifact(path: str | Path, scenario=None, trusted_key: str | Path | None = None) -> FleetArtifact:
    """Load and check a fleet artifact (and that it fits `scenario`, if given). With `trusted_key`
    (an Ed25519 public key PEM file) it must be signed by that key; without, a signature is
    neither required nor checked."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy artifact not found: {path}")
    try:
        with zipfile.ZipFile(path) as z:
            # the signature first, before anything of it is interpreted (or read past the manifest)
            manifest_bytes, members = read_archive(path, z, trusted_key)
    except (zipfile.BadZipFile, KeyError):
        raise ValueError(f"{path}: not an lbdsil policy artifact (no zip with manifest.json)") from None
    try:
        manifest = json.loads(manifest_bytes)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: manifest.json is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != "fleet":
        raise ValueError(f"{path}: not a fleet policy artifact")
    if manifest.get("format") != FLEET_ARTIFACT_FORMAT:
        raise ValueError(f"{path}: fleet artifact format {manifest.get('format')!r}, this version reads {FLEET_ARTIFACT_FORMAT}")
    lay = manifest.get("entity_layout", {})
    want = {
        "version": ENTITY_LAYOUT_VERSION,
        "own": list(OWN_FEATURES),
        "sensor": list(SENSOR_FEATURES),
        "mate": list(MATE_FEATURES),
    }
    for key, value in want.items():
        if lay.get(key) != value:
            raise ValueError(f"{path}: entity_layout.{key} = {lay.get(key)!r}, this build encodes {value!r}")
    listed = manifest.get("members")
    if not isinstance(listed, dict) or "actor.pt" not in listed:
        raise ValueError(f"{path}: manifest lists no members with their SHA-256")
    verify_members(path, listed, members)
    try:
        ranges = WorldRanges.from_dict(manifest["ranges"])
        targets = TargetConfig.from_dict(manifest["targets"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad ranges or targets in the manifest ({exc})") from None
    art = FleetArtifact(path, manifest, members, ranges, targets)
    if scenario is not None:
        art.check(scenario)
    return art


class _OnnxActor:
    name = "onnxruntime"

    def __init__(self, graph: bytes):
        self.sess = onnx_session(graph, threads=1)

    def __call__(self, inputs: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(self.sess.run(None, inputs))


class _TorchScriptActor:
    name = "torchscript"

    def __init__(self, data: bytes, path: str | Path):
        import torch

        self.torch = torch
        self.module = load_torchscript(data, path)

    def __call__(self, inputs: dict):
        t = self.torch
        with t.no_grad():
            out = self.module(*(t.from_numpy(np.ascontiguousarray(v)) for v in inputs.values()))
        return tuple(o.numpy() for o in out)


def make_actor(art: FleetArtifact, backend: str = "auto"):
    if choose_backend(backend, "actor.onnx" in art.members, art.path) == "onnxruntime":
        return _OnnxActor(art.members["actor.onnx"])
    return _TorchScriptActor(art.members["actor.pt"], art.path)


class ArtifactChooser:
    """`fleet_brain.driver.Chooser` over an artifact's actor: memory per UAV, argmax (or sampled) targets.

    `only` (a UAV index) restricts the decisions taken to that UAV's (a runtime replays its
    teammates' decisions from their reports instead; see policy_runtime.fleet_runtime)."""

    def __init__(self, art: FleetArtifact, backend: str = "auto", deterministic: bool = True, seed: int = 0):
        self.art, self.actor = art, make_actor(art, backend)
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def reset(self, driver) -> None:
        n = driver.B * driver.U
        self.h = np.zeros((n, self.art.lstm_hidden), dtype=np.float32)
        self.c = np.zeros((n, self.art.lstm_hidden), dtype=np.float32)

    def choose(self, driver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        B, U = decide.shape
        rows = np.flatnonzero(decide.reshape(-1))
        inputs = {k: np.ascontiguousarray(tokens[k].reshape((B * U,) + tokens[k].shape[2:])[rows]) for k in _KEYS}
        inputs["allowed"] = np.ascontiguousarray(allowed.reshape(B * U, -1)[rows])
        inputs["h"], inputs["c"] = self.h[rows], self.c[rows]
        logits, h, c = self.actor(inputs)
        self.calls += 1
        self.h[rows], self.c[rows] = h, c
        if self.deterministic:
            act = logits.argmax(-1)
        else:
            p = np.exp(logits - logits.max(-1, keepdims=True))
            p /= p.sum(-1, keepdims=True)
            act = np.array([self.rng.choice(p.shape[1], p=row) for row in p])
        act = distinct_picks(act, logits, rows // U, allowed.shape[-1] - 1)
        out = np.zeros(B * U, dtype=np.int64)
        out[rows] = act
        self.last_logits = logits
        return out.reshape(B, U)
