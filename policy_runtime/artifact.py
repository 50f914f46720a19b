"""The exported policy: a `.lbdpolicy` file that a runtime loads without the training code.

A `.lbdpolicy` is a zip archive with two members:

- `manifest.json`: artifact format version, algorithm, observation layout (version, fields,
  normalisation, digest), action table, the scenario the policy was trained on and its digest,
  the actor's sizes and the checkpoint it came from;
- `actor.pt`: the actor as TorchScript, `forward(obs (L, N, D), h (1, N, H), c (1, N, H))
  -> (logits (L, N, A), h, c)`, the same contract as `training.nets.Actor`;
- optionally (`export --onnx`) `actor.onnx` (one per UAV, `actor_<i>.onnx`, for per-UAV actors):
  one step for a batch of N, inputs obs (1, N, D), h, c (1, N, H); outputs logits, h_out, c_out.
  ONNX Runtime runs it about five times faster than TorchScript for the runtime's batch of one
  (docs/performance.md); the manifest records how closely it matches the TorchScript actor.

TorchScript (not a pickled module) so that loading needs torch only; a zip so that the manifest
can be read, diffed and checked with any tool before a vehicle flies.
"""
# no `from __future__ import annotations`: TorchScript reads the Final[...] annotations at runtime

import dataclasses
import hashlib
import io
import json
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import torch
from torch import nn

from world_model import ObservationLayout, Scenario
from world_model.interface import dict_diff, policy_interface, scenario_digest
from world_model.observation import upgrade_layout_dict
from world_model.scenario import scenario_from_dict

ARTIFACT_FORMAT = 1
MANIFEST = "manifest.json"
ACTOR = "actor.pt"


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
        ids = obs[0, :, obs.shape[2] - self.n_route:].argmax(-1)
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


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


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
            "position_scale_m": layout.area_radius_m, "radio_scale_m": layout.radius_m,
            "age_scale_s": layout.episode_slots * layout.slot_s, "energy_scale_j": layout.capacity_j,
        },
        "actions": iface["actions"],
        "altitude_m": iface["altitude_m"],
        "scenario": scenario.to_dict(),
        "scenario_digest": scenario_digest(scenario),
        "actor": {"hidden": spec["hidden"], "lstm_hidden": spec["lstm_hidden"] or 0,
                  "lstm_layers": 1 if spec["lstm_hidden"] else 0, "per_agent": spec.get("per_agent", 0),
                  "n_actions": spec["n_actions"]},
        "source": {"checkpoint": str(checkpoint), "sha256": _file_sha256(checkpoint),
                   "env_steps": payload.get("env_steps"), "iteration": payload.get("iteration"),
                   "interface_digest": payload.get("interface_digest")},
    }


ONNX_OPSET = 17
ONNX_MATCH_ATOL = 1e-4   # export refuses an ONNX graph whose logits differ more from TorchScript


def _onnx_member(agent: int, per_agent: bool) -> str:
    return f"actor_{agent}.onnx" if per_agent else "actor.onnx"


def _export_onnx(actor: nn.Module, obs_dim: int, lstm_hidden: int) -> tuple[bytes, float]:
    """One actor step as ONNX, and its largest logit difference from the PyTorch actor."""
    step = _StepActor(actor).eval()
    size = lstm_hidden or 1
    gen = torch.Generator().manual_seed(0)
    example = (torch.rand(1, 3, obs_dim, generator=gen), torch.zeros(1, 3, size), torch.zeros(1, 3, size))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter warns about batch_first-less LSTMs and deprecations
        torch.onnx.export(step, example, buf, input_names=["obs", "h", "c"], output_names=["logits", "h_out", "c_out"],
                          dynamic_axes={name: {1: "n"} for name in ("obs", "h", "c", "logits", "h_out", "c_out")},
                          opset_version=ONNX_OPSET, dynamo=False)
    import onnxruntime as ort
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    obs = torch.rand(1, 5, obs_dim, generator=gen)
    h, c = torch.randn(1, 5, size, generator=gen), torch.randn(1, 5, size, generator=gen)
    with torch.no_grad():
        want = step(obs, h, c)
    got = sess.run(None, {"obs": obs.numpy(), "h": h.numpy(), "c": c.numpy()})
    diff = max(float(np.abs(w.numpy() - g).max()) for w, g in zip(want, got))
    return buf.getvalue(), diff


def export_policy(spec: str, out: Path, onnx: bool = False) -> dict:
    """Export the actor of a run directory or checkpoint to `out` (.lbdpolicy); returns the manifest.
    `onnx` adds ONNX graphs of the actor (needs the `onnx` extra: onnx and onnxruntime)."""
    from training.learner import actor_from_checkpoint, load_checkpoint
    from training.loading import checkpoint_path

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
            extra[_onnx_member(u, per_agent)], diff = _export_onnx(a, actor.obs_dim, actor.lstm_hidden or 0)
            worst = max(worst, diff)
        if worst > ONNX_MATCH_ATOL:
            raise ValueError(f"ONNX export differs from the TorchScript actor by {worst:.2e} (> {ONNX_MATCH_ATOL})")
        manifest["onnx"] = {"members": sorted(extra), "opset": ONNX_OPSET, "per_agent": per_agent,
                            "inputs": ["obs (1, N, D)", "h (1, N, H)", "c (1, N, H)"],
                            "outputs": ["logits (1, N, A)", "h_out", "c_out"], "max_abs_diff": worst}
    manifest = json.loads(json.dumps(manifest))  # as it will read back
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # torch >= 2.10 marks TorchScript deprecated in favour of torch.export; TorchScript is
        # still the format that loads without Python model code on every torch we support
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.script(_ExportedActor(actors, hasattr(actor, "agents"), actor.obs_dim, actor.n_actions).eval())
        torch.jit.save(module, buf)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr(MANIFEST, json.dumps(manifest, indent=2, sort_keys=True))
        z.writestr(ACTOR, buf.getvalue())
        for name, data in extra.items():
            z.writestr(name, data)
    tmp.replace(out)
    return manifest


@dataclass
class PolicyArtifact:
    """A loaded `.lbdpolicy`: the manifest, the TorchScript actor and the scenario it was made for."""

    path: Path
    manifest: dict
    module: torch.jit.ScriptModule
    scenario: Scenario
    onnx: dict[str, bytes] = dataclasses.field(default_factory=dict)
    """Raw ONNX members by name (empty if the artifact has none)."""

    def onnx_graph(self, agent: int) -> bytes | None:
        """The ONNX graph that acts for UAV `agent`, if the artifact has one."""
        info = self.manifest.get("onnx")
        if not info:
            return None
        return self.onnx.get(_onnx_member(agent, bool(info.get("per_agent"))))

    @property
    def name(self) -> str:
        return f"{self.manifest['algorithm']}:{self.path}"

    @property
    def obs_dim(self) -> int:
        return int(self.manifest["obs_dim"])

    @property
    def n_actions(self) -> int:
        return int(self.manifest["actor"]["n_actions"])

    @property
    def lstm_hidden(self) -> int:
        return int(self.manifest["actor"]["lstm_hidden"])

    def initial_state(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.lstm_hidden or 1
        return torch.zeros(1, n, size), torch.zeros(1, n, size)

    def __call__(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        return self.module(obs, h, c)

    def check(self, scenario: Scenario, allow_scenario_change: bool = False) -> None:
        check_manifest(self.manifest, scenario, allow_scenario_change, what=f"policy {self.path}")


def check_manifest(manifest: dict, scenario: Scenario, allow_scenario_change: bool = False,
                   what: str = "policy") -> None:
    """Refuse a scenario the policy does not fit, naming every differing field.

    Observation layout, action table and altitude must always match. Any other scenario change
    (a sensor layout, the laser efficiency, ...) is refused unless `allow_scenario_change`.
    """
    here = json.loads(json.dumps(policy_interface(scenario)))  # tuples -> lists, as in the manifest
    names = ("artifact", "scenario")
    diffs = dict_diff(upgrade_layout_dict(manifest["obs_layout"]), here["obs_layout"], "obs_layout", names)
    diffs += dict_diff(manifest["actions"], here["actions"], "actions", names)
    diffs += dict_diff(manifest["altitude_m"], here["altitude_m"], "altitude_m", names)
    if diffs:
        raise ValueError(f"{what} does not fit this scenario (observation layout or actions differ): "
                         + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else ""))
    if allow_scenario_change:
        return
    # compare scenarios as this version resolves them, so that a field added later (with its
    # default) does not make every older artifact "another scenario"
    own = scenario_from_dict(manifest["scenario"])
    if scenario_digest(own) != scenario_digest(scenario):
        changed = dict_diff(json.loads(json.dumps(own.to_dict())), json.loads(json.dumps(scenario.to_dict())),
                            "scenario", names)
        raise ValueError(f"{what} was exported for another scenario (digest {scenario_digest(own)}, "
                         f"here {scenario_digest(scenario)}): " + "; ".join(changed[:6])
                         + (" ..." if len(changed) > 6 else "")
                         + ". Pass allow_scenario_change (--allow-scenario-change) if the policy should fly it anyway.")


def load_artifact(path: str | Path, scenario: Scenario | None = None,
                  allow_scenario_change: bool = False) -> PolicyArtifact:
    """Load and validate a `.lbdpolicy`. Without `scenario` the artifact's own scenario is used."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy artifact not found: {path}")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            missing = {MANIFEST, ACTOR} - names
            if missing:
                raise ValueError(f"{path}: not an lbdsil policy artifact (missing {', '.join(sorted(missing))})")
            manifest = json.loads(z.read(MANIFEST))
            actor_bytes = z.read(ACTOR)
            onnx = {n: z.read(n) for n in names if n.endswith(".onnx")}
    except zipfile.BadZipFile:
        raise ValueError(f"{path}: not an lbdsil policy artifact (not a zip archive)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: manifest.json is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != ARTIFACT_FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{path}: artifact format {got!r}, this version reads format {ARTIFACT_FORMAT}")
    for key in ("algorithm", "obs_layout", "obs_dim", "actions", "altitude_m", "scenario", "scenario_digest", "actor"):
        if key not in manifest:
            raise ValueError(f"{path}: manifest lacks {key!r}")
    try:
        own = scenario_from_dict(manifest["scenario"])
    except ValueError as exc:
        raise ValueError(f"{path}: manifest scenario is invalid: {exc}") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(io.BytesIO(actor_bytes), map_location="cpu")
    except Exception as exc:  # torch raises several kinds on a corrupt archive
        raise ValueError(f"{path}: actor.pt is not a loadable TorchScript module ({type(exc).__name__})") from None
    module.eval()
    if isinstance(manifest.get("onnx"), dict):
        missing = sorted(set(manifest["onnx"].get("members", [])) - set(onnx))
        if missing:
            raise ValueError(f"{path}: manifest lists ONNX members that are not in the archive: {', '.join(missing)}")
    art = PolicyArtifact(path, manifest, module, own, onnx)
    art.check(own)  # the artifact is consistent with its own scenario
    if scenario is not None:
        art.check(scenario, allow_scenario_change)
        art.scenario = scenario
    return art
