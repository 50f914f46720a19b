"""Export a trained actor to a `.lbdpolicy` artifact the policy runtime flies without training code.

Two kinds, both zip archives with a `manifest.json` that any tool can read before a vehicle flies:

- the paper's flat policies (`export_policy`): `actor.pt`, the actor as TorchScript,
  `forward(obs (L, N, D), h (1, N, H), c (1, N, H)) -> (logits (L, N, A), h, c)`, the same contract as
  `training.nets.Actor`; with `onnx` also `actor.onnx` (one per UAV, `actor_<i>.onnx`, for per-UAV
  actors): one step for a batch of N, inputs obs (1, N, D), h, c (1, N, H); outputs logits, h_out,
  c_out. ONNX Runtime runs it about five times faster than TorchScript for the runtime's batch of one
  (docs/performance.md); the manifest records how closely it matches the TorchScript actor.
- the fleet policy (`export_fleet`, kind "fleet"): `actor.pt` (traced) and `actor.onnx`, one
  decision step of the `FleetActor` for N deciding UAVs over S sensor and M teammate tokens:

      inputs  own (N, Fo), sensors (N, S, Fs), sensor_mask (N, S) bool, mates (N, M, Fm),
              mate_mask (N, M) bool, allowed (N, S + 1) bool, h (N, H), c (N, H)
      outputs logits (N, S + 1), h_out (N, H), c_out (N, H)

  N, S and M are dynamic axes: one file for every fleet and field size the manifest's `ranges` allow.
  The manifest records each member's SHA-256 (the loader refuses a member that does not match), the
  entity layout, the target-level action rules and how closely ONNX matches TorchScript.

Either kind may be signed (`sign`, `lbdsil export --sign KEY.pem`; `sign_artifact` signs an
artifact already exported): `manifest.sig` holds an Ed25519 signature of the exact manifest bytes,
which hold every other member's digest (format in `policy_runtime.artifact_signing`).

Loading lives in `policy_runtime.artifact` and `policy_runtime.fleet_artifact` (no training code,
torch only for TorchScript); this module is the training side and needs torch.
"""
# no `from __future__ import annotations`: TorchScript reads the Final[...] annotations at runtime

import io
import json
import warnings
import zipfile
from pathlib import Path
from typing import Final

import numpy as np
import torch
from torch import nn

from fleet_brain.ranges import WorldRanges
from policy_runtime.actor_session import onnx_session
from policy_runtime.artifact import ACTOR, ARTIFACT_FORMAT, MANIFEST, load_artifact, onnx_member, sha256_hex
from policy_runtime.artifact_signing import SIGNATURE, load_private_key, sign_manifest
from policy_runtime.fleet_artifact import FLEET_ARTIFACT_FORMAT
from world_model import ObservationLayout, Scenario
from world_model.entities import AGE_SCALE_S, ENTITY_LAYOUT_VERSION, MATE_FEATURES, OWN_FEATURES, SENSOR_FEATURES
from world_model.interface import policy_interface, scenario_digest
from world_model.scenario import scenario_from_dict

from .fleet_net import FleetActor

ONNX_OPSET = 17
ONNX_MATCH_ATOL = 1e-4  # export refuses an ONNX graph whose logits differ more from TorchScript


class _StepActor(nn.Module):
    """TorchScript-friendly copy of one `training.nets.Actor` (same parameters, same maths)."""

    recurrent: Final[bool]

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.body = actor.body
        self.head = actor.head
        self.recurrent = bool(actor.lstm is not None)
        # TorchScript compiles both branches: a feed-forward actor gets a never-used 1x1 LSTM
        self.lstm = actor.lstm if actor.lstm is not None else nn.LSTM(1, 1)

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        x = self.body(obs)
        if self.recurrent:
            x, (h, c) = self.lstm(x, (h, c))
        return self.head(x), h, c


class _ExportedActor(nn.Module):
    """One shared actor, or one actor per UAV routed by the one-hot UAV index at the end of obs."""

    n_route: Final[int]
    obs_dim: Final[int]
    n_actions: Final[int]

    def __init__(self, actors: list[nn.Module], per_agent: bool, obs_dim: int, n_actions: int):
        super().__init__()
        self.agents = nn.ModuleList([_StepActor(a) for a in actors])
        self.n_route = len(actors) if per_agent else 0
        self.obs_dim, self.n_actions = obs_dim, n_actions

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        if obs.dim() != 3 or obs.shape[2] != self.obs_dim:
            raise ValueError("obs must have shape (L, N, obs_dim)")
        if self.n_route == 0:
            return self.agents[0](obs, h, c)
        ids = obs[0, :, obs.shape[2] - self.n_route :].argmax(-1)
        logits = obs.new_zeros(obs.shape[0], obs.shape[1], self.n_actions)
        h_out, c_out = h.clone(), c.clone()
        for u, actor in enumerate(self.agents):
            rows = (ids == u).nonzero()[:, 0]
            if rows.numel() > 0:
                lg, hu, cu = actor(obs[:, rows], h[:, rows], c[:, rows])
                logits[:, rows] = lg
                h_out[:, rows] = hu
                c_out[:, rows] = cu
        return logits, h_out, c_out


def build_manifest(payload: dict, scenario: Scenario, checkpoint: Path) -> dict:
    layout = ObservationLayout.from_scenario(scenario)
    iface = policy_interface(scenario)
    spec = payload["actor_spec"]
    return {
        "format": ARTIFACT_FORMAT,
        "algorithm": payload["algo"],
        "obs_layout": iface["obs_layout"],
        "obs_layout_digest": layout.digest(),
        "obs_dim": layout.dim,
        "normalisation": {
            "where": "inside the encoder (world_model.observation); the actor takes its output as is",
            "position_scale_m": layout.area_radius_m,
            "radio_scale_m": layout.radius_m,
            "age_scale_s": layout.episode_slots * layout.slot_s,
            "energy_scale_j": layout.capacity_j,
        },
        "actions": iface["actions"],
        "altitude_m": iface["altitude_m"],
        "scenario": scenario.to_dict(),
        "scenario_digest": scenario_digest(scenario),
        "actor": {
            "hidden": spec["hidden"],
            "lstm_hidden": spec["lstm_hidden"] or 0,
            "lstm_layers": 1 if spec["lstm_hidden"] else 0,
            "per_agent": spec.get("per_agent", 0),
            "n_actions": spec["n_actions"],
        },
        "source": {
            "checkpoint": str(checkpoint),
            "sha256": sha256_hex(checkpoint.read_bytes()),
            "env_steps": payload.get("env_steps"),
            "iteration": payload.get("iteration"),
            "interface_digest": payload.get("interface_digest"),
        },
    }


def _export_onnx(actor: nn.Module, obs_dim: int, lstm_hidden: int) -> tuple[bytes, float]:
    """One actor step as ONNX, and its largest logit difference from the PyTorch actor."""
    step = _StepActor(actor).eval()
    size = lstm_hidden or 1
    gen = torch.Generator().manual_seed(0)
    example = (torch.rand(1, 3, obs_dim, generator=gen), torch.zeros(1, 3, size), torch.zeros(1, 3, size))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter warns about batch_first-less LSTMs and deprecations
        torch.onnx.export(
            step,
            example,
            buf,
            input_names=["obs", "h", "c"],
            output_names=["logits", "h_out", "c_out"],
            dynamic_axes={name: {1: "n"} for name in ("obs", "h", "c", "logits", "h_out", "c_out")},
            opset_version=ONNX_OPSET,
            dynamo=False,
        )
    sess = onnx_session(buf.getvalue(), threads=None)
    obs = torch.rand(1, 5, obs_dim, generator=gen)
    h, c = torch.randn(1, 5, size, generator=gen), torch.randn(1, 5, size, generator=gen)
    with torch.no_grad():
        want = step(obs, h, c)
    got = sess.run(None, {"obs": obs.numpy(), "h": h.numpy(), "c": c.numpy()})
    diff = max(float(np.abs(w.numpy() - g).max()) for w, g in zip(want, got, strict=True))
    return buf.getvalue(), diff


def _write_artifact(out: str | Path, manifest: dict, members: dict[str, bytes], sign: str | Path | None) -> None:
    """The zip at `out` (written whole, then renamed): manifest.json, the members and, with a
    signing key, manifest.sig, the signature of the manifest's exact bytes."""
    manifest_bytes = json.dumps(manifest, indent=2, sort_keys=True).encode()
    if sign:
        members = {**members, SIGNATURE: sign_manifest(manifest_bytes, load_private_key(sign))}
    _write_zip(out, manifest_bytes, members)


def _write_zip(out: str | Path, manifest_bytes: bytes, members: dict[str, bytes]) -> None:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr(MANIFEST, manifest_bytes)
        for name, data in members.items():
            z.writestr(name, data)
    tmp.replace(out)  # a reader never sees half an artifact


def sign_artifact(src: str | Path, out: str | Path, sign: str | Path) -> dict:
    """A signed copy of the artifact `src` (paper or fleet) at `out` (may be `src`): the same manifest
    and members byte for byte, with `manifest.sig` added or replaced. `src` is verified first (member
    digests); its signature, if any, is not needed. Returns the manifest."""
    from policy_runtime.artifact import read_archive
    from policy_runtime.fleet_artifact import load_fleet_artifact
    from policy_runtime.spec import PolicySpec

    key = load_private_key(sign)
    src = Path(src)
    (load_fleet_artifact if PolicySpec.parse(src).is_fleet else load_artifact)(src)  # refuses a tampered source
    with zipfile.ZipFile(src) as z:
        manifest_bytes, members = read_archive(src, z)
    members[SIGNATURE] = sign_manifest(manifest_bytes, key)
    _write_zip(out, manifest_bytes, members)
    return json.loads(manifest_bytes)


def export_policy(spec: str, out: Path, onnx: bool = False, sign: str | Path | None = None) -> dict:
    """Export the actor of a run directory or checkpoint to `out` (.lbdpolicy); returns the manifest.
    `onnx` adds ONNX graphs of the actor (needs the `onnx` extra: onnx and onnxruntime); `sign` (an
    Ed25519 private key PEM file) adds the signature member `manifest.sig`."""
    from training.learner import actor_from_checkpoint, load_checkpoint
    from training.loading import checkpoint_path

    if sign:
        load_private_key(sign)  # a missing or open key fails before the export's work
    path = checkpoint_path(spec)
    payload = load_checkpoint(path)
    scenario = scenario_from_dict(payload["scenario"])
    actor = actor_from_checkpoint(payload, scenario, path)
    actors = list(actor.agents) if hasattr(actor, "agents") else [actor]
    manifest = build_manifest(payload, scenario, path)
    per_agent = hasattr(actor, "agents")
    extra: dict[str, bytes] = {}
    if onnx:
        worst = 0.0
        for u, a in enumerate(actors):
            extra[onnx_member(u, per_agent)], diff = _export_onnx(a, actor.obs_dim, actor.lstm_hidden or 0)
            worst = max(worst, diff)
        if worst > ONNX_MATCH_ATOL:
            raise ValueError(f"ONNX export differs from the TorchScript actor by {worst:.2e} (> {ONNX_MATCH_ATOL})")
        manifest["onnx"] = {
            "members": sorted(extra),
            "opset": ONNX_OPSET,
            "per_agent": per_agent,
            "inputs": ["obs (1, N, D)", "h (1, N, H)", "c (1, N, H)"],
            "outputs": ["logits (1, N, A)", "h_out", "c_out"],
            "max_abs_diff": worst,
        }
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # torch >= 2.10 marks TorchScript deprecated in favour of torch.export; TorchScript is
        # still the format that loads without Python model code on every torch we support
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.script(_ExportedActor(actors, hasattr(actor, "agents"), actor.obs_dim, actor.n_actions).eval())
        torch.jit.save(module, buf)
    # every member's digest: the loader refuses an artifact whose members were changed or added
    manifest["members"] = {ACTOR: sha256_hex(buf.getvalue()), **{n: sha256_hex(d) for n, d in extra.items()}}
    manifest = json.loads(json.dumps(manifest))  # as it will read back
    _write_artifact(out, manifest, {ACTOR: buf.getvalue(), **extra}, sign)
    return manifest


INPUTS = ("own", "sensors", "sensor_mask", "mates", "mate_mask", "allowed", "h", "c")
OUTPUTS = ("logits", "h_out", "c_out")


def example_inputs(actor: FleetActor, n: int, s: int, m: int, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    allowed = torch.rand(n, s + 1, generator=g) > 0.2
    allowed[:, -1] = True
    return (
        torch.rand(n, len(OWN_FEATURES), generator=g),
        torch.rand(n, s, len(SENSOR_FEATURES), generator=g),
        torch.rand(n, s, generator=g) > 0.1,
        torch.rand(n, m, len(MATE_FEATURES), generator=g),
        torch.rand(n, m, generator=g) > 0.3,
        allowed,
        torch.randn(n, actor.lstm_hidden, generator=g),
        torch.randn(n, actor.lstm_hidden, generator=g),
    )


def export_fleet(
    checkpoint: str | Path,
    out: str | Path,
    onnx: bool = True,
    extra_manifest: dict | None = None,
    tour: str | None = None,
    sign: str | Path | None = None,
) -> dict:
    """Write `out` (.lbdpolicy) from a fleet checkpoint; returns the manifest. `tour` overrides the
    checkpoint's `targets.tour` (the tour the artifact flies: "tspn", "cycle" or "best"); `sign`
    (an Ed25519 private key PEM file) adds the signature member `manifest.sig`."""
    from .fleet_rollout import read_fleet_checkpoint

    if sign:
        load_private_key(sign)  # a missing or open key fails before the export's work
    checkpoint = Path(checkpoint)
    payload = read_fleet_checkpoint(checkpoint)
    if payload is None:
        raise ValueError(f"{checkpoint}: not a fleet checkpoint")
    spec = payload["actor_spec"]
    actor = FleetActor(int(spec["embed"]), int(spec["lstm_hidden"]))
    actor.load_state_dict(payload["actor"])
    actor.eval()
    ranges = WorldRanges.from_dict(payload["ranges"])
    ex = example_inputs(actor, 3, 7, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer and TorchScript deprecation warnings
        traced = torch.jit.trace(actor, ex, check_trace=False)
        buf = io.BytesIO()
        torch.jit.save(traced, buf)
    members = {"actor.pt": buf.getvalue()}
    # the traced graph must not have frozen any size: check it on other N, S, M
    worst_ts = 0.0
    for n, s, m in ((1, 30, 1), (5, 100, 7)):
        x = example_inputs(actor, n, s, m, seed=n)
        with torch.no_grad():
            worst_ts = max(worst_ts, max(float((a - b).abs().max()) for a, b in zip(actor(*x), traced(*x), strict=True)))
    if worst_ts > 1e-5:
        raise ValueError(f"traced actor differs from the module by {worst_ts:.2e} on other sizes")
    manifest = {
        "format": FLEET_ARTIFACT_FORMAT,
        "kind": "fleet",
        "algorithm": "fleet-mappo-tm",
        "entity_layout": {
            "version": ENTITY_LAYOUT_VERSION,
            "own": list(OWN_FEATURES),
            "sensor": list(SENSOR_FEATURES),
            "mate": list(MATE_FEATURES),
            "age_scale_s": AGE_SCALE_S,
            "length_scale": "area radius",
        },
        "ranges": ranges.to_dict(),
        "targets": _targets(payload["targets"], tour),
        "actor": {
            "embed": int(spec["embed"]),
            "lstm_hidden": int(spec["lstm_hidden"]),
            "inputs": list(INPUTS),
            "outputs": list(OUTPUTS),
        },
        "source": {
            "checkpoint": str(checkpoint),
            "sha256": sha256_hex(checkpoint.read_bytes()),
            "iteration": payload.get("iteration"),
            "env_steps": payload.get("env_steps"),
            "decisions": payload.get("decisions"),
            "seed": payload.get("seed"),
        },
    }
    if onnx:
        members["actor.onnx"], diff = _export_fleet_onnx(actor)
        manifest["onnx"] = {"opset": ONNX_OPSET, "max_abs_diff": diff}
    manifest["members"] = {name: sha256_hex(data) for name, data in members.items()}
    manifest.update(extra_manifest or {})
    _write_artifact(out, manifest, members, sign)
    return manifest


def _targets(saved: dict, tour: str | None) -> dict:
    import dataclasses

    from fleet_brain.targets import TargetConfig

    return dataclasses.asdict(TargetConfig.from_dict({**saved, **({"tour": tour} if tour else {})}))


def _export_fleet_onnx(actor: FleetActor) -> tuple[bytes, float]:
    buf = io.BytesIO()
    dyn = {
        "own": {0: "n"},
        "sensors": {0: "n", 1: "s"},
        "sensor_mask": {0: "n", 1: "s"},
        "mates": {0: "n", 1: "m"},
        "mate_mask": {0: "n", 1: "m"},
        "allowed": {0: "n", 1: "s1"},
        "h": {0: "n"},
        "c": {0: "n"},
        "logits": {0: "n", 1: "s1"},
        "h_out": {0: "n"},
        "c_out": {0: "n"},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            actor,
            example_inputs(actor, 3, 7, 2),
            buf,
            input_names=list(INPUTS),
            output_names=list(OUTPUTS),
            dynamic_axes=dyn,
            opset_version=ONNX_OPSET,
            dynamo=False,
        )
    sess = onnx_session(buf.getvalue(), threads=None)
    worst = 0.0
    for n, s, m in ((1, 30, 1), (4, 50, 3), (2, 100, 7)):
        x = example_inputs(actor, n, s, m, seed=s)
        with torch.no_grad():
            want = actor(*x)
        got = sess.run(None, {k: v.numpy() for k, v in zip(INPUTS, x, strict=True)})
        # forbidden logits are -1e9 in both; compare the allowed ones
        allowed = x[5].numpy()
        worst = max(
            worst,
            float(np.abs(np.where(allowed, want[0].numpy() - got[0], 0.0)).max()),
            float(np.abs(want[1].numpy() - got[1]).max()),
            float(np.abs(want[2].numpy() - got[2]).max()),
        )
    if worst > ONNX_MATCH_ATOL:
        raise ValueError(f"ONNX export differs from the actor by {worst:.2e} (> {ONNX_MATCH_ATOL})")
    return buf.getvalue(), worst
