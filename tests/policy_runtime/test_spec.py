"""`--policy` parsed once (policy_runtime/spec.py), and nothing else tells policies apart by hand."""

import re
import shutil
import zipfile

from policy_runtime.spec import PolicyKind, PolicySpec, is_fleet_artifact
from tests.conftest import ROOT


def test_each_kind_of_policy_argument():
    h = PolicySpec.parse("heuristic:cycle")
    assert h.kind is PolicyKind.HEURISTIC and h.heuristic == "cycle" and h.is_heuristic and not h.is_artifact
    fleet = PolicySpec.parse(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    paper = PolicySpec.parse(str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy"))
    assert fleet.kind is PolicyKind.FLEET_ARTIFACT and fleet.is_fleet and fleet.is_artifact
    assert paper.kind is PolicyKind.PAPER_ARTIFACT and not paper.is_fleet and paper.is_artifact
    assert PolicySpec.parse("runs/some-run").kind is PolicyKind.RUN
    assert PolicySpec.parse("missing.lbdpolicy").kind is PolicyKind.PAPER_ARTIFACT  # its loader says it is missing


def test_the_kind_follows_the_file_as_it_changes(tmp_path):
    path = tmp_path / "x.lbdpolicy"
    path.write_bytes(b"not a zip")
    assert not is_fleet_artifact(path) and PolicySpec.parse(path).kind is PolicyKind.PAPER_ARTIFACT
    shutil.copy(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy", path)
    assert is_fleet_artifact(path)
    with zipfile.ZipFile(path, "w") as z:  # another file at the same path: read again
        z.writestr("manifest.json", '{"kind": "paper"}')
    assert not is_fleet_artifact(path)


def test_no_module_tells_policies_apart_by_hand():
    """The spec parser is the one place that reads a policy's prefix or an artifact's kind."""
    offenders = []
    packages = ("world_model", "planning", "wire", "policy_runtime", "evaluation", "sil", "training", "lbdsil", "benchmarks")
    for p in sorted(f for pkg in packages for f in (ROOT / pkg).rglob("*.py")):
        rel = p.relative_to(ROOT).as_posix()
        if rel == "policy_runtime/spec.py":
            continue
        text = p.read_text()
        if 'startswith("heuristic:")' in text or re.search(r"\bis_fleet_artifact\(", text):
            offenders.append(rel)
    assert offenders == []


def test_the_backend_is_chosen_in_one_place():
    import pytest

    from policy_runtime.actor_session import choose_backend, onnxruntime_available

    assert onnxruntime_available()  # the runtime extra is installed in the tests
    assert choose_backend("auto", True, "a") == "onnxruntime" and choose_backend("auto", False, "a") == "torchscript"
    assert choose_backend("torchscript", True, "a") == "torchscript"
    with pytest.raises(ValueError, match="a.lbdpolicy has no ONNX actor"):
        choose_backend("onnxruntime", False, "a.lbdpolicy")
    with pytest.raises(ValueError, match="backend = 'tpu'"):
        choose_backend("tpu", True, "a")
