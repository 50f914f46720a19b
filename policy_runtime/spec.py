"""What a `--policy` argument names, decided once: a heuristic, a fleet artifact, a paper-policy
artifact, or (training side only) a run directory or checkpoint.

Every command that takes a policy asks `PolicySpec.parse` instead of testing prefixes or opening
the artifact itself. An artifact's kind is read from its manifest once per file version (the
answer is cached by path, size and modification time).
"""

from __future__ import annotations

import functools
import json
import os
import zipfile
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from .artifact import read_manifest

HEURISTIC_PREFIX = "heuristic:"
ARTIFACT_SUFFIX = ".lbdpolicy"


class PolicyKind(Enum):
    HEURISTIC = "heuristic"
    """heuristic:<name>: a hand-written controller (the planner and the tour teacher fly)."""
    FLEET_ARTIFACT = "fleet artifact"
    """A .lbdpolicy whose manifest says kind = fleet (target-level, any fleet size)."""
    PAPER_ARTIFACT = "paper artifact"
    """Any other .lbdpolicy: the paper's per-UAV actor."""
    RUN = "run"
    """A run directory or a checkpoint (evaluation and export only; nothing flies it)."""


@dataclass(frozen=True)
class PolicySpec:
    text: str
    """The argument as given."""
    kind: PolicyKind
    heuristic: str = ""
    """The name after heuristic: ('' for the other kinds)."""

    @classmethod
    def parse(cls, text: str | Path) -> PolicySpec:
        text = str(text)
        if text.startswith(HEURISTIC_PREFIX):
            return cls(text, PolicyKind.HEURISTIC, text[len(HEURISTIC_PREFIX) :])
        if _artifact_kind(text) == "fleet":
            return cls(text, PolicyKind.FLEET_ARTIFACT)
        if text.endswith(ARTIFACT_SUFFIX):
            return cls(text, PolicyKind.PAPER_ARTIFACT)
        return cls(text, PolicyKind.RUN)

    @property
    def is_heuristic(self) -> bool:
        return self.kind is PolicyKind.HEURISTIC

    @property
    def is_fleet(self) -> bool:
        return self.kind is PolicyKind.FLEET_ARTIFACT

    @property
    def is_artifact(self) -> bool:
        return self.kind in (PolicyKind.FLEET_ARTIFACT, PolicyKind.PAPER_ARTIFACT)


def is_fleet_artifact(path: str | Path) -> bool:
    """A fleet .lbdpolicy (by its manifest's kind)."""
    return _artifact_kind(str(path)) == "fleet"


def _artifact_kind(path: str) -> str:
    try:
        st = os.stat(path)
    except OSError:
        return ""
    return _manifest_kind(path, st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _manifest_kind(path: str, size: int, mtime_ns: int) -> str:
    """The manifest's kind of the artifact at `path` as it is now ('' if it is none)."""
    try:
        with zipfile.ZipFile(path) as z:
            kind = json.loads(read_manifest(Path(path), z)).get("kind")
    except Exception:  # not a zip, no manifest, bad JSON: not a fleet artifact
        return ""
    return kind if isinstance(kind, str) else ""
