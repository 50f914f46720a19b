"""Export a fleet checkpoint to a `.lbdpolicy` the runtime flies (kind "fleet").

Members: `manifest.json`, `actor.pt` (TorchScript, traced) and `actor.onnx`, both one decision
step of the `FleetActor` for N deciding UAVs over S sensor and M teammate tokens:

    inputs  own (N, Fo), sensors (N, S, Fs), sensor_mask (N, S) bool, mates (N, M, Fm),
            mate_mask (N, M) bool, allowed (N, S + 1) bool, h (N, H), c (N, H)
    outputs logits (N, S + 1), h_out (N, H), c_out (N, H)

N, S and M are dynamic axes: one file for every fleet and field size the manifest's `ranges`
allow. The manifest records each member's SHA-256 (the loader refuses a member that does not
match), the entity layout, the target-level action rules and how closely ONNX matches TorchScript.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from planning.fleet import WorldRanges
from world_model.entities import (AGE_SCALE_S, ENTITY_LAYOUT_VERSION, MATE_FEATURES, OWN_FEATURES,
                                  SENSOR_FEATURES)

from .fleet_net import FleetActor

FLEET_ARTIFACT_FORMAT = 1
ONNX_OPSET = 17
ONNX_MATCH_ATOL = 1e-4
INPUTS = ("own", "sensors", "sensor_mask", "mates", "mate_mask", "allowed", "h", "c")
OUTPUTS = ("logits", "h_out", "c_out")


def example_inputs(actor: FleetActor, n: int, s: int, m: int, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    allowed = torch.rand(n, s + 1, generator=g) > 0.2
    allowed[:, -1] = True
    return (torch.rand(n, len(OWN_FEATURES), generator=g), torch.rand(n, s, len(SENSOR_FEATURES), generator=g),
            torch.rand(n, s, generator=g) > 0.1, torch.rand(n, m, len(MATE_FEATURES), generator=g),
            torch.rand(n, m, generator=g) > 0.3, allowed,
            torch.randn(n, actor.lstm_hidden, generator=g), torch.randn(n, actor.lstm_hidden, generator=g))


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def export_fleet(checkpoint: str | Path, out: str | Path, onnx: bool = True, extra_manifest: dict | None = None,
                 tour: str | None = None) -> dict:
    """Write `out` (.lbdpolicy) from a fleet checkpoint; returns the manifest. `tour` overrides the
    checkpoint's `targets.tour` (the tour the artifact flies: "tspn", "cycle" or "best")."""
    from .fleet import read_fleet_checkpoint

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
        warnings.simplefilter("ignore")        # tracer and TorchScript deprecation warnings
        traced = torch.jit.trace(actor, ex, check_trace=False)
        buf = io.BytesIO()
        torch.jit.save(traced, buf)
    members = {"actor.pt": buf.getvalue()}
    # the traced graph must not have frozen any size: check it on other N, S, M
    worst_ts = 0.0
    for n, s, m in ((1, 30, 1), (5, 100, 7)):
        x = example_inputs(actor, n, s, m, seed=n)
        with torch.no_grad():
            worst_ts = max(worst_ts, max(float((a - b).abs().max()) for a, b in zip(actor(*x), traced(*x))))
    if worst_ts > 1e-5:
        raise ValueError(f"traced actor differs from the module by {worst_ts:.2e} on other sizes")
    manifest = {
        "format": FLEET_ARTIFACT_FORMAT, "kind": "fleet", "algorithm": "fleet-mappo-tm",
        "entity_layout": {"version": ENTITY_LAYOUT_VERSION, "own": list(OWN_FEATURES),
                          "sensor": list(SENSOR_FEATURES), "mate": list(MATE_FEATURES), "age_scale_s": AGE_SCALE_S,
                          "length_scale": "area radius"},
        "ranges": ranges.to_dict(), "targets": _targets(payload["targets"], tour),
        "actor": {"embed": int(spec["embed"]), "lstm_hidden": int(spec["lstm_hidden"]),
                  "inputs": list(INPUTS), "outputs": list(OUTPUTS)},
        "source": {"checkpoint": str(checkpoint), "sha256": _sha(checkpoint.read_bytes()),
                   "iteration": payload.get("iteration"), "env_steps": payload.get("env_steps"),
                   "decisions": payload.get("decisions"), "seed": payload.get("seed")},
    }
    if onnx:
        members["actor.onnx"], diff = _export_onnx(actor)
        manifest["onnx"] = {"opset": ONNX_OPSET, "max_abs_diff": diff}
    manifest["members"] = {name: _sha(data) for name, data in members.items()}
    manifest.update(extra_manifest or {})
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr("manifest.json", json.dumps(manifest, indent=2, sort_keys=True))
        for name, data in members.items():
            z.writestr(name, data)
    tmp.replace(out)
    return manifest


def _targets(saved: dict, tour: str | None) -> dict:
    import dataclasses

    from planning.targets import TargetConfig
    return dataclasses.asdict(TargetConfig.from_dict({**saved, **({"tour": tour} if tour else {})}))


def _export_onnx(actor: FleetActor) -> tuple[bytes, float]:
    buf = io.BytesIO()
    dyn = {"own": {0: "n"}, "sensors": {0: "n", 1: "s"}, "sensor_mask": {0: "n", 1: "s"}, "mates": {0: "n", 1: "m"},
           "mate_mask": {0: "n", 1: "m"}, "allowed": {0: "n", 1: "s1"}, "h": {0: "n"}, "c": {0: "n"},
           "logits": {0: "n", 1: "s1"}, "h_out": {0: "n"}, "c_out": {0: "n"}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(actor, example_inputs(actor, 3, 7, 2), buf, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes=dyn, opset_version=ONNX_OPSET, dynamo=False)
    import onnxruntime as ort
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    worst = 0.0
    for n, s, m in ((1, 30, 1), (4, 50, 3), (2, 100, 7)):
        x = example_inputs(actor, n, s, m, seed=s)
        with torch.no_grad():
            want = actor(*x)
        got = sess.run(None, {k: v.numpy() for k, v in zip(INPUTS, x)})
        # forbidden logits are -1e9 in both; compare the allowed ones
        allowed = x[5].numpy()
        worst = max(worst, float(np.abs(np.where(allowed, want[0].numpy() - got[0], 0.0)).max()),
                    float(np.abs(want[1].numpy() - got[1]).max()), float(np.abs(want[2].numpy() - got[2]).max()))
    if worst > ONNX_MATCH_ATOL:
        raise ValueError(f"ONNX export differs from the actor by {worst:.2e} (> {ONNX_MATCH_ATOL})")
    return buf.getvalue(), worst
