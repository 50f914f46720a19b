"""Exported .lbdpolicy artifacts: the same actor as the checkpoint, manifest checks, bad files."""

import hashlib
import json
import os
import re
import zipfile

import numpy as np
import pytest
import torch

from evaluation.evaluate import evaluate
from policy_runtime.artifact import load_artifact
from tests.conftest import ROOT, make_scenario
from training.export import export_policy
from training.learner import actor_from_checkpoint, load_checkpoint, save_checkpoint
from training.loading import load_policy
from training.registry import make_learner
from world_model import OBS_LAYOUT_VERSION
from world_model.observation import upgrade_layout_dict

KEPT = ROOT / "checkpoints" / "paper_mappo_tm.pt"
SHIPPED = ROOT / "policies" / "paper_mappo_tm.lbdpolicy"
SMALL = ("time.episode_slots=30", "sensors.count=8")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("art") / "p.lbdpolicy"
    manifest = export_policy(str(KEPT), out, onnx=True)
    return out, manifest


def test_manifest_records_what_the_policy_depends_on(exported):
    out, manifest = exported
    with zipfile.ZipFile(out) as z:
        assert sorted(z.namelist()) == ["actor.onnx", "actor.pt", "manifest.json"]
        assert json.loads(z.read("manifest.json")) == manifest
    assert manifest["format"] == 1 and manifest["algorithm"] == "mappo-tm"
    assert manifest["obs_layout"]["version"] == OBS_LAYOUT_VERSION == 4 and manifest["obs_dim"] == 125
    assert manifest["actions"]["names"] == ["N", "NE", "E", "SE", "S", "SW", "W", "NW"]
    assert manifest["actions"]["step_m"] == 5.0 and manifest["altitude_m"] == 80.0
    assert manifest["actor"] == {"hidden": 128, "lstm_hidden": 64, "lstm_layers": 1, "per_agent": 0, "n_actions": 8}
    assert manifest["normalisation"]["position_scale_m"] == 500.0
    assert manifest["source"]["checkpoint"] == str(KEPT) and len(manifest["source"]["sha256"]) == 64
    assert manifest["onnx"]["members"] == ["actor.onnx"] and manifest["onnx"]["max_abs_diff"] < 1e-5


def test_torchscript_actor_equals_the_checkpoint_actor(exported):
    sc = make_scenario()
    art = load_artifact(exported[0], sc)
    actor = actor_from_checkpoint(load_checkpoint(KEPT), sc, KEPT)
    obs = torch.randn(7, 5, 125)
    h, c = actor.initial_state(5)
    with torch.no_grad():
        want = actor(obs, h, c)
        got = art(obs, h, c)
    for w, g in zip(want, got, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)


def test_shipped_artifact_loads_and_acts_like_its_checkpoint():
    sc = make_scenario()
    art = load_artifact(SHIPPED, sc)
    assert art.manifest["source"]["sha256"] == __import__("hashlib").sha256(KEPT.read_bytes()).hexdigest()
    a = evaluate(load_policy(str(SHIPPED), sc), sc, episodes=1)
    b = evaluate(load_policy(str(KEPT), sc), sc, episodes=1)
    for key in ("peak_aoi_s", "mean_aoi_s", "dead_uavs", "collisions", "min_battery_fraction"):
        assert a[key] == b[key], key
    assert a["policy"] == f"mappo-tm:{SHIPPED}"


def test_per_uav_actors_export_and_route_by_agent_id(tmp_path):
    sc = make_scenario(*SMALL)
    learner, _ = make_learner("mappo-tm", sc, {"num_envs": 2, "chunk_len": 10, "share_actor": False}, seed=0)
    learner.iterate()
    ckpt = tmp_path / "c.pt"
    save_checkpoint(ckpt, "mappo-tm", learner, sc)
    manifest = export_policy(str(ckpt), tmp_path / "p.lbdpolicy", onnx=True)
    assert manifest["actor"]["per_agent"] == 4
    assert manifest["onnx"]["members"] == [f"actor_{u}.onnx" for u in range(4)]
    art = load_artifact(tmp_path / "p.lbdpolicy", sc)
    obs = torch.randn(3, 8, learner.env.obs_dim)
    obs[..., -4:] = torch.eye(4)[[2, 0, 3, 1, 1, 2, 0, 3]]  # UAV ids in scrambled order
    h, c = art.initial_state(8)
    with torch.no_grad():
        want = learner.actor(obs, h, c)[0]
        torch.testing.assert_close(art(obs, h, c)[0], want)
    # each UAV's ONNX graph is that UAV's actor
    from policy_runtime.backends import OnnxStep

    for row, u in enumerate([2, 0, 3, 1]):
        step = OnnxStep(art, art.onnx_graph(u))
        got = np.stack([step(obs[t : t + 1, row : row + 1].numpy().copy()) for t in range(3)])
        np.testing.assert_allclose(got, want[:, row].numpy(), atol=1e-5)


def test_an_artifact_refuses_another_layout_or_scenario_naming_the_field(exported):
    out, _ = exported
    with pytest.raises(ValueError, match=r"obs_layout.stale_sensors: artifact 8, scenario 5"):
        load_artifact(out, make_scenario("observation.stale_sensors=5"))
    with pytest.raises(ValueError, match=r"actions.names: artifact .*'NW'\], scenario .*'HOLD'\]"):
        load_artifact(out, make_scenario("actions.allow_hold=true"))
    with pytest.raises(ValueError, match=r"another scenario .*scenario.laser.efficiency: artifact 0.15, scenario 0.1"):
        load_artifact(out, make_scenario("laser.efficiency=0.1"))
    art = load_artifact(out, make_scenario("laser.efficiency=0.1"), allow_scenario_change=True)
    assert art.scenario.laser.efficiency == 0.1
    # the observation cannot be overridden, even with the flag
    with pytest.raises(ValueError, match="obs_layout.radius_m"):
        load_artifact(out, make_scenario("observation.radius_m=150"), allow_scenario_change=True)


def test_a_v3_manifest_is_read_as_v4_and_a_different_layout_is_refused_naming_the_field(exported, tmp_path):
    out, manifest = exported
    # the kept checkpoint was saved as layout v3 (hint block, before the bump); the shipped
    # artifact was exported again from it as v4
    with zipfile.ZipFile(SHIPPED) as z:
        shipped = json.loads(z.read("manifest.json"))
    assert shipped["obs_layout"] == manifest["obs_layout"] and shipped["obs_layout"]["version"] == 4
    saved = load_checkpoint(KEPT)["interface"]["obs_layout"]
    assert saved["version"] == 3 and json.loads(json.dumps(upgrade_layout_dict(saved))) == manifest["obs_layout"]
    actor_from_checkpoint(load_checkpoint(KEPT), make_scenario(), KEPT)
    v3 = json.loads(json.dumps(manifest))
    v3["obs_layout"]["version"] = 3
    art = load_artifact(_rewrite(out, tmp_path / "v3.lbdpolicy", manifest=v3), make_scenario())
    assert art.manifest["obs_layout"]["version"] == 3 and art.obs_dim == 125

    def refused(field, value, match):
        bad = json.loads(json.dumps(v3))
        if field == "obs_dim":
            bad["obs_dim"] = value
        else:
            bad["obs_layout"][field] = value
        with pytest.raises(ValueError, match=match):
            load_artifact(_rewrite(out, tmp_path / f"{field}.lbdpolicy", manifest=bad))

    refused("stale_sensors", 5, r"obs_layout.stale_sensors: artifact 5, scenario 8")
    refused("stale_hint", False, r"obs_layout.stale_hint: artifact False, scenario True")
    refused("hint_extra", 1, r"obs_layout.hint_extra: artifact 1, scenario None")
    refused("version", 5, r"obs_layout.version: artifact 5, scenario 4")
    refused("obs_dim", 123, r"obs_dim: artifact 123, scenario 125")


def _rewrite(src, dst, manifest=None, actor=None, drop=None, redigest=True, add=None):
    """A copy of artifact `src` with a changed manifest or members. `redigest`: the manifest's member
    and scenario digests follow the change (an artifact exported that way); False: a tampered copy."""
    with zipfile.ZipFile(src) as z:
        members = {n: z.read(n) for n in z.namelist()}
    man = json.loads(members["manifest.json"]) if manifest is None else json.loads(json.dumps(manifest))
    if actor is not None:
        members["actor.pt"] = actor
    if drop:
        members.pop(drop)
    members.update(add or {})
    if redigest and isinstance(man.get("members"), dict):
        man["members"] = {n: hashlib.sha256(d).hexdigest() for n, d in members.items() if n != "manifest.json"}
    if redigest and "scenario" in man and "scenario_digest" in man:
        man["scenario_digest"] = hashlib.sha256(json.dumps(man["scenario"], sort_keys=True).encode()).hexdigest()[:16]
    members["manifest.json"] = json.dumps(man).encode()
    with zipfile.ZipFile(dst, "w") as z:
        for n, data in members.items():
            z.writestr(n, data)
    return dst


def test_bad_artifact_files_are_clear_errors(exported, tmp_path):
    out, manifest = exported
    with pytest.raises(ValueError, match="policy artifact not found"):
        load_artifact(tmp_path / "missing.lbdpolicy")
    (tmp_path / "junk.lbdpolicy").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a zip archive"):
        load_artifact(tmp_path / "junk.lbdpolicy")
    with pytest.raises(ValueError, match="missing actor.pt"):
        load_artifact(_rewrite(out, tmp_path / "a.lbdpolicy", drop="actor.pt"))
    with pytest.raises(ValueError, match="artifact format 99, this version reads format 1"):
        load_artifact(_rewrite(out, tmp_path / "b.lbdpolicy", manifest={**manifest, "format": 99}))
    with pytest.raises(ValueError, match="manifest lacks 'scenario_digest'"):
        load_artifact(
            _rewrite(out, tmp_path / "c.lbdpolicy", manifest={k: v for k, v in manifest.items() if k != "scenario_digest"})
        )
    with pytest.raises(ValueError, match="actor.pt is not a loadable TorchScript module"):
        load_artifact(_rewrite(out, tmp_path / "d.lbdpolicy", actor=b"\x00" * 100))
    bad = json.loads(json.dumps(manifest))
    bad["scenario"]["uav"]["speed_mps"] = -1
    with pytest.raises(ValueError, match="ONNX members that are not in the archive: actor.onnx"):
        load_artifact(_rewrite(out, tmp_path / "f.lbdpolicy", drop="actor.onnx"))
    with pytest.raises(ValueError, match="manifest scenario is invalid: uav.speed_mps"):
        load_artifact(_rewrite(out, tmp_path / "e.lbdpolicy", manifest=bad))


def test_export_cli_and_evaluate_cli_on_the_artifact(tmp_path, capsys):
    from lbdsil.cli import main

    out = tmp_path / "x.lbdpolicy"
    assert main(["export", str(KEPT), "-o", str(out)]) == 0
    assert "obs layout v4 (125 features), 8 actions" in capsys.readouterr().out
    assert main(["evaluate", "--policy", str(out), "--episodes", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["peak_aoi_s"]["mean"] == 327.0 and report["mean_aoi_s"]["mean"] == pytest.approx(100.1536, abs=1e-3)
    assert main(["export", str(tmp_path / "none.pt"), "-o", str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_an_artifact_from_before_a_new_scenario_field_still_fits(exported, tmp_path):
    out, manifest = exported
    older = json.loads(json.dumps(manifest))
    del older["scenario"]["reward"]["aoi_excess_weight"]  # written before that field existed
    art = load_artifact(_rewrite(out, tmp_path / "old.lbdpolicy", manifest=older), make_scenario())
    assert art.scenario.reward.aoi_excess_weight == 0.0


def test_a_changed_or_added_member_or_an_edited_scenario_is_refused_everywhere(exported, tmp_path, capsys):
    from lbdsil.cli import main

    out, manifest = exported
    with zipfile.ZipFile(out) as z:
        onnx = z.read("actor.onnx")
    cases = {
        "actor.pt": (
            _rewrite(out, tmp_path / "pt.lbdpolicy", actor=b"\x00" * 100, redigest=False),
            "member actor.pt does not match its SHA-256",
        ),
        "actor.onnx": (
            _rewrite(out, tmp_path / "onnx.lbdpolicy", add={"actor.onnx": onnx[:-1] + b"\x01"}, redigest=False),
            "member actor.onnx does not match its SHA-256",
        ),
        "extra": (
            _rewrite(out, tmp_path / "extra.lbdpolicy", add={"actor_9.onnx": onnx}, redigest=False),
            "members not in the manifest: actor_9.onnx",
        ),
    }
    edited = json.loads(json.dumps(manifest))
    edited["scenario"]["laser"]["efficiency"] = 0.5
    cases["scenario"] = (
        _rewrite(out, tmp_path / "sc.lbdpolicy", manifest=edited, redigest=False),
        "manifest scenario does not match its scenario_digest",
    )
    unlisted = {k: v for k, v in manifest.items() if k != "members"}
    cases["old"] = (_rewrite(out, tmp_path / "old.lbdpolicy", manifest=unlisted), "manifest lacks 'members' .*export it again")
    for name, (path, match) in cases.items():
        with pytest.raises(ValueError, match=match):
            load_artifact(path)
        assert main(["evaluate", "--policy", str(path), "--episodes", "1", "--no-bound"]) == 2, name
        assert re.search(match, capsys.readouterr().err), name
    # the runtime refuses it too, before it flies
    from policy_runtime.pilot import Pilot
    from policy_runtime.process_config import RuntimeProcessConfig

    with pytest.raises(ValueError, match="member actor.onnx does not match"):
        Pilot(RuntimeProcessConfig(policy=str(cases["actor.onnx"][0]), sysid=1), transport=None, clock="world")


def test_a_pickle_payload_in_a_checkpoint_does_not_run(tmp_path, capsys):
    from lbdsil.cli import main

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": 1, "algo": "mappo-tm", "x": Payload()}, evil)
    for argv in (
        ["evaluate", "--policy", str(evil), "--episodes", "1", "--no-bound"],
        ["export", str(evil), "-o", str(tmp_path / "e.lbdpolicy")],
    ):
        assert main(argv) == 2
        assert "refused: it holds more than tensors and plain data" in capsys.readouterr().err
    assert not marker.exists()
