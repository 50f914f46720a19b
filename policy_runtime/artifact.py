"""Loading an exported `.lbdpolicy` of the paper's flat policies (written by `training.export`).

A `.lbdpolicy` is a zip archive: `manifest.json` (artifact format version, algorithm, observation
layout with version and digest, action table, the scenario the policy was trained on and its
digest, the actor's sizes and its source checkpoint), `actor.pt` (the actor as TorchScript) and,
optionally, `actor.onnx` (or `actor_<i>.onnx` per UAV) for ONNX Runtime, and `manifest.sig`, an
Ed25519 signature of the manifest (`policy_runtime.artifact_signing`), checked when the loader is
given a trusted key.

TorchScript (not a pickled module) so that loading needs no model code; a zip so that the manifest
can be read, diffed and checked with any tool before a vehicle flies. torch is imported only when
the TorchScript member is used (`PolicyArtifact.module`): a runtime flying the ONNX member runs
without torch installed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

from world_model import Scenario
from world_model.interface import check_interface, dict_diff, scenario_digest
from world_model.scenario import scenario_from_dict

from .actor_session import load_torchscript
from .artifact_signing import SIGNATURE, verify_signature

ARTIFACT_FORMAT = 1
MANIFEST = "manifest.json"
ACTOR = "actor.pt"


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def onnx_member(agent: int, per_agent: bool) -> str:
    return f"actor_{agent}.onnx" if per_agent else "actor.onnx"


def verify_members(path: Path, listed, members: dict[str, bytes]) -> None:
    """Every member of the archive is listed in the manifest with its SHA-256, and matches it. The
    one exception is the signature (`manifest.sig`), which signs the manifest and so cannot be in it."""
    if not isinstance(listed, dict) or not all(isinstance(v, str) for v in listed.values()):
        raise ValueError(f"{path}: manifest 'members' must map member names to SHA-256 digests")
    for name, digest in sorted(listed.items()):
        if name not in members:
            raise ValueError(f"{path}: member {name} is listed in the manifest but missing")
        if sha256_hex(members[name]) != digest:
            raise ValueError(f"{path}: member {name} does not match its SHA-256 in the manifest (modified?)")
    extra = sorted(set(members) - set(listed) - {SIGNATURE})
    if extra:
        raise ValueError(f"{path}: members not in the manifest: {', '.join(extra)}")


MAX_MEMBERS = 64
"""Members an artifact may have (a paper artifact has 3 + one ONNX graph per UAV at most)."""
MAX_MANIFEST_BYTES = 1 << 20
"""Size bound of manifest.json and manifest.sig, read (and verified) before any other member."""
MAX_MEMBER_BYTES = 256 << 20
"""Size bound of any other member as it decompresses (a 16-UAV fleet actor is ~1.3 MB)."""
MAX_COMPRESSION_RATIO = 100.0
"""Decompressed / compressed size above which a member counts as a zip bomb (exports are stored)."""


def _check_sizes(path: Path, infos: list[zipfile.ZipInfo]) -> None:
    """From the central directory alone: nothing is decompressed that could blow up memory."""
    if len(infos) > MAX_MEMBERS:
        raise ValueError(f"{path}: {len(infos)} members in the archive, at most {MAX_MEMBERS}")
    for info in infos:
        limit = MAX_MANIFEST_BYTES if info.filename in (MANIFEST, SIGNATURE) else MAX_MEMBER_BYTES
        if info.file_size > limit:
            raise ValueError(f"{path}: member {info.filename} is {info.file_size} bytes decompressed, at most {limit}")
        if info.file_size > (1 << 20) and info.file_size > MAX_COMPRESSION_RATIO * max(info.compress_size, 1):
            raise ValueError(
                f"{path}: member {info.filename} decompresses {info.file_size / max(info.compress_size, 1):.0f}"
                f"-fold, at most {MAX_COMPRESSION_RATIO:.0f} (a zip bomb?)"
            )


def _read_member(path: Path, z: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    """A member's bytes, never more than its declared size (a central directory that lies is refused)."""
    with z.open(info) as f:
        data = f.read(info.file_size + 1)
    if len(data) != info.file_size:
        raise ValueError(f"{path}: member {info.filename} is not the size its directory entry says")
    return data


def read_manifest(path: Path, z: zipfile.ZipFile) -> bytes:
    """manifest.json alone, bounded (to tell an artifact's kind before it is loaded)."""
    info = z.getinfo(MANIFEST)
    _check_sizes(path, [info])
    return _read_member(path, z, info)


def _listed(manifest_bytes: bytes) -> set[str] | None:
    """The member names the manifest lists, if it lists any (its other checks come later)."""
    try:
        listed = json.loads(manifest_bytes).get("members")
    except (ValueError, AttributeError):
        return None
    return set(listed) if isinstance(listed, dict) else None


def read_archive(path: Path, z: zipfile.ZipFile, trusted_key: str | Path | None = None) -> tuple[bytes, dict[str, bytes]]:
    """The exact bytes of manifest.json (what a signature signs) and every other member.

    Bounded whatever the file holds: member count, sizes and compression ratios are checked from
    the central directory first; then the manifest and its signature are read and, with
    `trusted_key`, verified; a member the manifest does not list is refused before it is read.
    """
    infos = z.infolist()
    names = [i.filename for i in infos]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:  # two members of one name: another zip reader could see other bytes than we verified
        raise ValueError(f"{path}: duplicate member names: {', '.join(dup)}")
    if MANIFEST not in names:
        raise ValueError(f"{path}: not an lbdsil policy artifact (missing {MANIFEST})")
    _check_sizes(path, infos)
    by_name = {i.filename: i for i in infos}
    manifest_bytes = _read_member(path, z, by_name[MANIFEST])
    members = {SIGNATURE: _read_member(path, z, by_name[SIGNATURE])} if SIGNATURE in by_name else {}
    check_signature(path, manifest_bytes, members, trusted_key)  # before anything else is read
    listed = _listed(manifest_bytes)
    if listed is not None:
        extra = sorted(set(names) - listed - {MANIFEST, SIGNATURE})
        if extra:
            raise ValueError(f"{path}: members not in the manifest: {', '.join(extra)}")
    members.update({n: _read_member(path, z, by_name[n]) for n in names if n not in (MANIFEST, SIGNATURE)})
    return manifest_bytes, members


def check_signature(path: Path, manifest_bytes: bytes, members: dict[str, bytes], trusted_key: str | Path | None) -> None:
    """With a trusted key, the artifact must carry a valid signature by it; without, nothing is checked."""
    if trusted_key:
        verify_signature(path, manifest_bytes, members.get(SIGNATURE), trusted_key)


def _check_torchscript_archive(data: bytes, path: Path) -> None:
    """A TorchScript file is a zip with data.pkl and code/ members: checked without torch."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = z.namelist()
    except zipfile.BadZipFile:
        names = []
    if not any(n.endswith("/data.pkl") for n in names) or not any("/code/" in n for n in names):
        raise ValueError(f"{path}: actor.pt is not a loadable TorchScript module (not a TorchScript archive)")


@dataclass
class PolicyArtifact:
    """A loaded `.lbdpolicy`: the manifest, the TorchScript actor and the scenario it was made for."""

    path: Path
    manifest: dict
    actor_pt: bytes
    """The TorchScript member as stored (loaded on first use of `module`)."""
    scenario: Scenario
    onnx: dict[str, bytes] = dataclasses.field(default_factory=dict)
    """Raw ONNX members by name (empty if the artifact has none)."""
    _module: object = dataclasses.field(default=None, repr=False)

    @property
    def module(self):
        """The TorchScript actor (imports torch on first use)."""
        if self._module is None:
            self._module = load_torchscript(self.actor_pt, self.path)
        return self._module

    def onnx_graph(self, agent: int) -> bytes | None:
        """The ONNX graph that acts for UAV `agent`, if the artifact has one."""
        info = self.manifest.get("onnx")
        if not info:
            return None
        return self.onnx.get(onnx_member(agent, bool(info.get("per_agent"))))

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

    def initial_state(self, n: int):
        """Zero (h, c) torch tensors of shape (1, n, H) for the TorchScript actor."""
        import torch

        size = self.lstm_hidden or 1
        return torch.zeros(1, n, size), torch.zeros(1, n, size)

    def __call__(self, obs, h, c):
        return self.module(obs, h, c)

    def check(self, scenario: Scenario, allow_scenario_change: bool = False) -> None:
        check_manifest(self.manifest, scenario, allow_scenario_change, what=f"policy {self.path}")


def check_manifest(manifest: dict, scenario: Scenario, allow_scenario_change: bool = False, what: str = "policy") -> None:
    """Refuse a scenario the policy does not fit, naming every differing field.

    Observation layout, action table and altitude must always match. Any other scenario change
    (a sensor layout, the laser efficiency, ...) is refused unless `allow_scenario_change`.
    """
    names = ("artifact", "scenario")
    saved = {k: manifest[k] for k in ("obs_layout", "actions", "altitude_m")}
    check_interface(saved, scenario, what, names, obs_dim=manifest.get("obs_dim"))
    if allow_scenario_change:
        return
    # compare scenarios as this version resolves them, so that a field added later (with its
    # default) does not make every older artifact "another scenario"
    own = scenario_from_dict(manifest["scenario"])
    if scenario_digest(own) != scenario_digest(scenario):
        changed = dict_diff(json.loads(json.dumps(own.to_dict())), json.loads(json.dumps(scenario.to_dict())), "scenario", names)
        raise ValueError(
            f"{what} was exported for another scenario (digest {scenario_digest(own)}, "
            f"here {scenario_digest(scenario)}): "
            + "; ".join(changed[:6])
            + (" ..." if len(changed) > 6 else "")
            + ". Pass allow_scenario_change (--allow-scenario-change) if the policy should fly it anyway."
        )


def load_artifact(
    path: str | Path, scenario: Scenario | None = None, allow_scenario_change: bool = False, trusted_key: str | Path | None = None
) -> PolicyArtifact:
    """Load and validate a `.lbdpolicy`. Without `scenario` the artifact's own scenario is used.
    With `trusted_key` (an Ed25519 public key PEM file) the artifact must be signed by that key
    (`policy_runtime.artifact_signing`); without, a signature is neither required nor checked."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy artifact not found: {path}")
    try:
        with zipfile.ZipFile(path) as z:
            missing = {MANIFEST, ACTOR} - set(z.namelist())
            if missing:
                raise ValueError(f"{path}: not an lbdsil policy artifact (missing {', '.join(sorted(missing))})")
            # the signature first: nothing of an artifact that is not trusted is interpreted
            manifest_bytes, members = read_archive(path, z, trusted_key)
    except zipfile.BadZipFile:
        raise ValueError(f"{path}: not an lbdsil policy artifact (not a zip archive)") from None
    try:
        manifest = json.loads(manifest_bytes)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: manifest.json is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != ARTIFACT_FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{path}: artifact format {got!r}, this version reads format {ARTIFACT_FORMAT}")
    for key in ("algorithm", "obs_layout", "obs_dim", "actions", "altitude_m", "scenario", "scenario_digest", "actor", "members"):
        if key not in manifest:
            hint = " (exported before members were verified: export it again)" if key == "members" else ""
            raise ValueError(f"{path}: manifest lacks {key!r}{hint}")
    verify_members(path, manifest["members"], members)
    actor_bytes, onnx = members[ACTOR], {n: d for n, d in members.items() if n.endswith(".onnx")}
    # the scenario the manifest carries is the one its digest was taken of (nobody edited it)
    if sha256_hex(json.dumps(manifest["scenario"], sort_keys=True).encode())[:16] != manifest["scenario_digest"]:
        raise ValueError(f"{path}: manifest scenario does not match its scenario_digest (modified?)")
    try:
        own = scenario_from_dict(manifest["scenario"])
    except ValueError as exc:
        raise ValueError(f"{path}: manifest scenario is invalid: {exc}") from None
    _check_torchscript_archive(actor_bytes, path)
    if isinstance(manifest.get("onnx"), dict):
        absent = sorted(set(manifest["onnx"].get("members", [])) - set(onnx))
        if absent:
            raise ValueError(f"{path}: manifest lists ONNX members that are not in the archive: {', '.join(absent)}")
    art = PolicyArtifact(path, manifest, actor_bytes, own, onnx)
    art.check(own)  # the artifact is consistent with its own scenario
    if scenario is not None:
        art.check(scenario, allow_scenario_change)
        art.scenario = scenario
    return art
