"""Flags generated from the config dataclasses, config files, and what the launcher starts."""

from __future__ import annotations

import argparse
import json
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from lbdsil.args import add_config_args, config_from_args, field_docs, flag_name
from policy_runtime.process import RuntimeProcessConfig
from sil.autopilot import AutopilotConfig
from sil.launch import SESSION_WORLD, LaunchConfig, runtime_config, world_config
from sil.world import WorldConfig
from sil.world_process import WorldProcessConfig
from wire.link import LinkConfig
from world_model.scenario import ScenarioRef, to_plain_dict

ROOT = Path(__file__).resolve().parents[2]
PAPER = str(ROOT / "scenarios" / "paper.toml")


def _parse(cls, argv: list[str]):
    p = argparse.ArgumentParser()
    add_config_args(p, cls)
    return config_from_args(cls, p.parse_args(argv))


@dataclass(frozen=True)
class _Inner:
    rate_hz: float = 2.0
    """How often."""
    names: tuple[str, ...] = ()
    """Repeatable names."""

    def validate(self):
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz = {self.rate_hz}: must be > 0")
        return self


@dataclass(frozen=True)
class _Outer:
    width_m: float
    """Width of the thing (required)."""
    inner: _Inner = field(default_factory=_Inner)
    """Nested."""
    ids: tuple[int, ...] = (1, 2)
    """Some ids."""
    verbose: bool = False
    """Talk more."""
    checks: bool = True
    """Check things."""
    limit: float | None = None
    """Optional limit."""
    tag: str = field(default="a", metadata={"flag": "--label", "choices": ("a", "b")})
    """A label."""

    def validate(self):
        self.inner.validate()
        return self


def test_every_field_is_a_flag_with_its_docstring_as_help():
    p = argparse.ArgumentParser()
    add_config_args(p, _Outer)
    helps = {a.option_strings[0]: a.help for a in p._actions if a.option_strings}
    # units dropped from the flag, metadata names one, nested fields flattened
    assert {"--width", "--rate", "--names", "--ids", "--verbose", "--checks", "--limit", "--label", "--config"} <= set(helps)
    assert helps["--width"] == "Width of the thing (required). (required)"
    assert helps["--rate"] == "How often. (default: 2.0)"
    cfg = _parse(
        _Outer,
        [
            "--width",
            "3",
            "--rate",
            "5",
            "--names",
            "x",
            "--names",
            "y",
            "--ids",
            "4,5",
            "--verbose",
            "--no-checks",
            "--limit",
            "1.5",
            "--label",
            "b",
        ],
    )
    assert cfg == _Outer(3.0, _Inner(5.0, ("x", "y")), (4, 5), True, False, 1.5, "b")
    assert _parse(_Outer, ["--width", "1"]) == _Outer(1.0)


def test_bad_flags_are_errors_that_name_the_field(tmp_path, capsys):
    with pytest.raises(ValueError, match="--width is required"):
        _parse(_Outer, [])
    with pytest.raises(ValueError, match=r"rate_hz = -1.0: must be > 0"):
        _parse(_Outer, ["--width", "1", "--rate", "-1"])
    with pytest.raises(SystemExit):
        _parse(_Outer, ["--width", "1", "--label", "c"])
    assert "invalid choice: 'c'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse(_Outer, ["--width", "1", "--ids", "1,x"])
    assert "expected comma-separated integers, got '1,x'" in capsys.readouterr().err

    @dataclass(frozen=True)
    class Clash:
        a: _Inner = field(default_factory=_Inner)
        b: _Inner = field(default_factory=_Inner)

    with pytest.raises(ValueError, match="fields a.rate_hz and b.rate_hz both want the flag --rate"):
        add_config_args(argparse.ArgumentParser(), Clash)


def test_a_config_file_is_read_strictly_and_flags_override_it(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"width_m": 2.0, "inner": {"rate_hz": 4.0}, "ids": [7]}))
    assert _parse(_Outer, ["--config", str(f)]) == _Outer(2.0, _Inner(4.0), (7,))
    assert _parse(_Outer, ["--config", str(f), "--rate", "9"]).inner.rate_hz == 9.0
    t = tmp_path / "c.toml"
    t.write_text("width_m = 5.0\n[inner]\nnames = ['q']\n")
    assert _parse(_Outer, ["--config", str(t)]) == _Outer(5.0, _Inner(names=("q",)))
    f.write_text(json.dumps({"width_m": 2.0, "inner": {"rate": 4.0}}))
    with pytest.raises(ValueError, match=r"inner.rate: unknown key \(known: names, rate_hz\)"):
        _parse(_Outer, ["--config", str(f)])
    f.write_text(json.dumps({"width_m": "wide"}))
    with pytest.raises(ValueError, match="width_m"):
        _parse(_Outer, ["--config", str(f)])
    f.write_text("{not json")
    with pytest.raises(ValueError, match=r"--config .*c.json: not valid JSON"):
        _parse(_Outer, ["--config", str(f)])
    with pytest.raises(ValueError, match="--config .*missing.json: cannot read it"):
        _parse(_Outer, ["--config", str(tmp_path / "missing.json")])


def test_world_and_runtime_flags_build_the_same_configs_as_code():
    w = _parse(
        WorldProcessConfig,
        [
            "--scenario",
            PAPER,
            "--set",
            "uav.count=2",
            "--listen",
            "tcp/127.0.0.1:7000",
            "--clock",
            "x20",
            "--gps-noise",
            "2",
            "--failsafe",
            "0",
            "--latency",
            "0.05",
            "--wait-for",
            "1,2",
            "--rate",
            "GLOBAL_POSITION_INT=5",
            "--airborne",
        ],
    )
    assert w == WorldProcessConfig(
        scenario=ScenarioRef(PAPER, ("uav.count=2",)),
        link=LinkConfig(listen=("tcp/127.0.0.1:7000",)),
        clock="x20",
        airborne=True,
        world=WorldConfig(
            gps_noise_m=2.0, autopilot=AutopilotConfig(failsafe_fraction=0.0), rates_hz=(("GLOBAL_POSITION_INT", 5.0),)
        ),
        latency_s=0.05,
        wait_for=(1, 2),
    )
    r = _parse(
        RuntimeProcessConfig,
        [
            "--policy",
            "heuristic:cycle",
            "--sysid",
            "3",
            "--scenario",
            PAPER,
            "--fix-sigma",
            "0",
            "--waypoints",
            "target",
            "--keep-running",
        ],
    )
    assert (r.sysid, r.runtime.estimator.fix_sigma_m, r.runtime.waypoints, r.keep_running) == (3, 0.0, "target", True)
    assert r.scenario == ScenarioRef(PAPER) and not ScenarioRef("").given
    with pytest.raises(ValueError, match="sysid = 70: must lie in"):
        _parse(RuntimeProcessConfig, ["--policy", "heuristic:cycle", "--sysid", "70"])
    # the state file: one per vehicle of a process, in a directory that exists
    base = ["--policy", "heuristic:tour-targets", "--sysid", "1", "--scenario", PAPER]
    r = _parse(RuntimeProcessConfig, [*base, "--sysids", "1,2", "--state-file", "/tmp/uav{sysid}.json"])
    assert [r.for_vehicle(k).state_file for k in r.vehicles()] == ["/tmp/uav1.json", "/tmp/uav2.json"]
    with pytest.raises(ValueError, match=r"state_file = '/tmp/uav.json': with several sysids it needs '\{sysid\}'"):
        _parse(RuntimeProcessConfig, [*base, "--sysids", "1,2", "--state-file", "/tmp/uav.json"])
    with pytest.raises(ValueError, match="scenario file not found: nowhere.toml"):
        _parse(WorldProcessConfig, ["--scenario", "nowhere.toml"])
    assert field_docs(WorldConfig)["gps_noise_m"].startswith("Std of the Gaussian noise")


def test_the_launchers_child_configs_read_back_exactly(tmp_path):
    """What the launcher writes is what the child parses (world.config.json, runtime-<n>.config.json)."""
    cfg = LaunchConfig(
        scenario=ScenarioRef(PAPER, ("laser.efficiency=0.1",)),
        clock="x10",
        world=replace(SESSION_WORLD, world=WorldConfig(gps_noise_m=2.0, autopilot=AutopilotConfig(failsafe_fraction=0.3))),
        sim_latency_s=0.5,
        policy=str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy"),
    )
    w = world_config(cfg, "tcp/127.0.0.1:7447", 4, tmp_path)
    assert (w.latency_s, w.world.autopilot.failsafe_fraction, w.wait_for) == (0.05, 0.3, (1, 2, 3, 4))
    r = runtime_config(cfg, "tcp/127.0.0.1:7447", 2, tmp_path)
    assert (r.runtime.waypoints, r.runtime.estimator.battery_sigma_j) == ("target", 300.0)
    assert r.resume_fraction == pytest.approx(0.45)  # failsafe + 0.15: no flapping at the threshold
    low = replace(cfg, world=replace(SESSION_WORLD, world=WorldConfig(autopilot=AutopilotConfig(failsafe_fraction=0.05))))
    assert runtime_config(low, "tcp/127.0.0.1:7447", 2, tmp_path).resume_fraction == 0.4  # the runtime's own, never lowered
    assert r.scenario == cfg.scenario  # a fleet policy takes the mission's scenario
    for c in (w, r):
        f = tmp_path / "c.json"
        f.write_text(json.dumps(to_plain_dict(c)))
        assert _parse(type(c), ["--config", str(f)]) == c


def test_flag_names_drop_units_only():
    fields = {f.name: f for f in WorldProcessConfig.__dataclass_fields__.values()}
    assert flag_name(fields["lockstep_timeout_s"]) == "--lockstep-timeout"
    assert flag_name(fields["drop_rate"]) == "--drop-rate"


def test_launch_refuses_a_modified_artifact_before_it_starts_anything(tmp_path):
    import zipfile

    src = ROOT / "policies" / "fleet_mappo_tm.lbdpolicy"
    bad = tmp_path / "bad.lbdpolicy"
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(bad, "w") as out:
        for name in z.namelist():
            data = z.read(name)
            out.writestr(name, data[:-1] + bytes([data[-1] ^ 1]) if name == "actor.onnx" else data)
    with pytest.raises(ValueError, match="member actor.onnx does not match its SHA-256"):
        LaunchConfig(policy=str(bad), out=str(tmp_path / "run")).validate()
    assert not (tmp_path / "run").exists()


def test_launch_refuses_a_policy_that_does_not_fit_the_mission(tmp_path):
    def fleet_of(n):
        starts = ",".join(f"[{10 * (k % 3)},{10 * (k // 3)}]" for k in range(n))
        return ScenarioRef(PAPER, (f"uav.count={n}", f"uav.start_positions_m=[{starts}]"))

    paper = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")
    with pytest.raises(ValueError, match="does not fit this scenario"):  # 6 UAVs: another observation
        LaunchConfig(policy=paper, scenario=fleet_of(6), out=str(tmp_path / "r")).validate()
    fleet = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    most = json.loads(zipfile.ZipFile(fleet).read("manifest.json"))["ranges"]["uavs"][1]
    with pytest.raises(ValueError, match=f"uav.count = {most + 1} is outside"):  # one more than the policy's range
        LaunchConfig(policy=fleet, scenario=fleet_of(most + 1), out=str(tmp_path / "r")).validate()
    LaunchConfig(policy=fleet, scenario=fleet_of(6), out=str(tmp_path / "r")).validate()  # inside: fine
    assert not (tmp_path / "r").exists()


@dataclass(frozen=True)
class _Paths:
    kind: str = field(metadata={"positional": True, "choices": ("copy", "move")})
    """What to do."""
    out: str = field(metadata={"aliases": ("-o",)})
    """Where to."""
    second: str = field(default="", metadata={"positional": True, "metavar": "SECOND_PATH"})
    """An optional second path."""
    level: int = 1
    """How hard."""

    def validate(self):
        if self.second == "bad":
            raise ValueError(f"second = {self.second!r}: not that one")
        return self


@dataclass(frozen=True)
class _Many:
    out: str = field(metadata={"aliases": ("-o",)})
    """Where to."""
    inputs: tuple[str, ...] = field(default=(), metadata={"positional": True})
    """Files to read."""


def test_positional_fields_are_positional_arguments_in_field_order(tmp_path, capsys):
    assert _parse(_Paths, ["copy", "-o", "f"]) == _Paths("copy", "f")
    assert _parse(_Paths, ["move", "b", "--out", "f", "--level", "3"]) == _Paths("move", "f", "b", 3)
    assert _parse(_Many, ["-o", "f"]) == _Many("f") and _parse(_Many, ["x", "y", "-o", "f"]) == _Many("f", ("x", "y"))
    p = argparse.ArgumentParser()
    add_config_args(p, _Paths)
    usage = p.format_usage()
    assert "{copy,move} [SECOND_PATH]" in usage
    helps = {a.metavar: a.help for a in p._actions if not a.option_strings and a.dest != "help"}
    assert helps == {"{copy,move}": "What to do.", "SECOND_PATH": "An optional second path."}
    # an absent positional keeps the config file's value; one given overrides it
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"kind": "move", "out": "g", "second": "from-file"}))
    assert _parse(_Paths, ["copy", "--config", str(f)]) == _Paths("copy", "g", "from-file")
    assert _parse(_Paths, ["copy", "other", "--config", str(f)]).second == "other"


def test_bad_positionals_are_errors_that_name_them(capsys):
    with pytest.raises(SystemExit):
        _parse(_Paths, ["copy2", "-o", "f"])
    assert "argument {copy,move}: invalid choice: 'copy2' (choose from copy, move)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse(_Paths, ["-o", "f"])
    assert "the following arguments are required: {copy,move}" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"^SECOND_PATH: second = 'bad': not that one$"):
        _parse(_Paths, ["copy", "bad", "-o", "f"])
    assert flag_name(_Paths.__dataclass_fields__["second"]) == "SECOND_PATH"
    assert flag_name(_Many.__dataclass_fields__["inputs"]) == "INPUTS"

    @dataclass(frozen=True)
    class Count:
        n: int = field(default=0, metadata={"positional": True})

    with pytest.raises(TypeError, match=r"n: a positional is a str or tuple\[str, ...\]"):
        add_config_args(argparse.ArgumentParser(), Count)
