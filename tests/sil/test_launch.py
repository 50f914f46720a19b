"""The launcher's handling of what it reads from the network and of its command line."""

import json
import os
from dataclasses import replace

import pytest

from lbdsil.cli import main
from sil.launch import LaunchConfig
from sil.session_watch import decode_metrics, render_status
from sil.world import World
from tests.conftest import make_scenario
from wire.messages import RuntimeReport


def test_the_worlds_own_metrics_pass_and_a_fake_sample_is_refused():
    world = World(make_scenario(), airborne=True)
    for _ in range(world.cfg.substeps):
        world.step()
    report = RuntimeReport("mission", 0, targets_sent=1)
    doc = json.loads(json.dumps(world.metrics({1: report}).encode()))
    m = decode_metrics(doc)
    assert m is not None and m.runtimes == {1: report} and m.slot == 1
    text = render_status(m, m.runtimes)
    assert "slot    1" in text and "UAV 1: GUIDED" in text and text.count("runtime mission") == 1
    assert text.count("runtime -") == 3  # the other three runtimes were never heard
    for fake in (
        {"slot": 1},
        [],
        None,
        "x",
        {k: v for k, v in doc.items() if k != "v"},  # on the wire the version is required
        {**doc, "v": 2},
        {**doc, "slot": "1"},
        {**doc, "uavs": [{"sysid": 1}]},
        {**doc, "runtimes": {"one": {}}},
        {**doc, "runtimes": {"1": {"phase": "mission"}}},
        {**doc, "peak_aoi_s": True},
        {**doc, "collisions": "0"},
        {**doc, "uavs": [{k: v for k, v in u.items() if k != "alt_m"} for u in doc["uavs"]]},
        {k: v for k, v in doc.items() if k != "sensors"},
    ):
        assert decode_metrics(fake) is None, fake


@pytest.mark.parametrize(
    "argv, message",
    [
        (["launch", "--duration", "-5"], "--duration: duration_s = -5.0: must be a finite number >= 0"),
        (["launch", "--sim-latency", "inf"], "--sim-latency: sim_latency_s = inf: must be a finite number >= 0"),
        (["launch", "--drop-rate", "1"], "--drop-rate: drop_rate = 1"),
        (["world", "--lockstep-timeout", "nan"], "--lockstep-timeout: lockstep_timeout_s = nan: must be a finite number > 0"),
        (["world", "--start-timeout", "0"], "--start-timeout: start_timeout_s = 0.0: must be a finite number > 0"),
        (["closed-loop", "--gps-noise", "-1"], "--gps-noise: gps_noise_m = -1.0: must be a finite number >= 0"),
        (
            ["launch", "--autopilot", "arducopter", "--set", "dynamics.model=arducopter"],
            "dynamics.model = 'arducopter' models the emulated autopilot: with --autopilot arducopter",
        ),
        (["launch", "--port", "7447", "--router", "tcp/127.0.0.1:7448"], "with a router the world listens nowhere"),
        (["launch", "--router", "tcp/127.0.0.1:99999"], "99999"),
        (
            ["launch", "--clock", "lockstep", "--replan-wait", "30", "--replan-timeout", "60"],
            "replan_wait_s = 30: below the runtimes' replan_timeout_s = 60",
        ),
    ],
)
def test_bad_numbers_on_the_command_line_name_the_flag(argv, message, capsys, tmp_path):
    assert main(argv + (["--out", str(tmp_path / "run")] if argv[0] == "launch" else [])) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("where", ["file", "under-a-file"])
def test_an_output_path_that_cannot_be_a_directory_is_a_clear_error(where, capsys, tmp_path):
    (tmp_path / "f").write_text("")
    out = tmp_path / "f" if where == "file" else tmp_path / "f" / "run"
    assert main(["launch", "--policy", "heuristic:cycle", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"out = '{out}': not a writable directory" in err and "Traceback" not in err


def test_a_child_whose_named_parent_is_gone_exits_at_once():
    import subprocess
    import sys

    from wire.supervision import PARENT_PID_ENV

    gone = "1" if os.getppid() != 1 else "2"  # not our parent: as if the launcher had died
    code = "from wire.supervision import exit_with_parent; exit_with_parent(); print('still here')"
    p = subprocess.run(
        [sys.executable, "-c", code], env=os.environ | {PARENT_PID_ENV: gone}, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 1 and f"parent process {gone} is gone" in p.stderr and "still here" not in p.stdout
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "still here" in p.stdout  # no parent named: nothing to watch


def test_a_zenoh_config_reaches_every_process_of_the_session_by_role(tmp_path):
    from sil.launch import SESSION_LINK, LaunchConfig, runtime_config, world_config
    from world_model.scenario import ScenarioRef

    for role in ("observer", "uav1", "uav2", "uav3", "uav4"):
        (tmp_path / f"{role}.json5").write_text('{ mode: "client", connect: { endpoints: ["tcp/192.0.2.1:7447"] } }')
    (tmp_path / "world.json5").write_text('{ mode: "client" }')
    cfg = LaunchConfig(
        scenario=ScenarioRef("scenarios/paper.toml"),
        policy="heuristic:cycle",
        link=replace(SESSION_LINK, zenoh_config_file=str(tmp_path / "{role}.json5")),
        out=str(tmp_path / "run"),
    ).validate()
    ep = "tcp/127.0.0.1:7000"
    world = world_config(cfg, ep, 4, tmp_path).link
    rt3 = runtime_config(cfg, ep, 3, tmp_path).link
    assert world.zenoh_config_file == str(tmp_path / "world.json5") and rt3.zenoh_config_file == str(tmp_path / "uav3.json5")
    # the session's endpoints and peer mode win over the file's client settings (a file's extra connect
    # endpoints would be kept by the listening world: the docs say to leave endpoints out)
    assert world.endpoints() == (ep,) and rt3.endpoints() == (ep,) and rt3.effective_mode() == "peer"
    (tmp_path / "uav4.json5").unlink()
    with pytest.raises(ValueError, match="uav4.json5'?: no such file"):
        replace(cfg).validate()


@pytest.mark.parametrize("shutdown_s, expected_rc", [(0.0, 0), (60.0, 128 + 15)])
def test_a_stopped_process_ends_after_two_quick_signals_and_within_its_stop_deadline(shutdown_s, expected_rc):
    """SIGTERM twice in a row (the launcher's parent-death signal, then a terminate) must not hang the
    handler; a shutdown that hangs (60 s here) is cut at the deadline (1 s here) with 128 + SIGTERM."""
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import sys, time; from wire.supervision import stop_on_signals\n"
        "stop = stop_on_signals(1.0); print('ready', flush=True)\n"
        "while not stop.wait(0.01): pass\n"
        f"time.sleep({shutdown_s}); print('closed', flush=True)"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        for _ in range(2):
            p.send_signal(signal.SIGTERM)
        assert p.wait(20) == expected_rc
        assert time.monotonic() - t0 < 10
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def test_an_earlier_sessions_files_move_aside_whole_and_nothing_else_moves(tmp_path):
    from sil.session_dir import archive_previous_session

    out = tmp_path / "run"
    out.mkdir()
    assert archive_previous_session(out) is None  # an empty directory: nothing to move
    written = {
        "session.tlog": b"\x00" * 8,
        "summary.json": b"{}",
        "runtime-3.jsonl": b"{}\n",
        "runtime-1-4.out": b"x",
        "world.config.json": b"{}",
        "rejected.log": b"",
    }
    for name, data in written.items():
        (out / name).write_bytes(data)
    (out / "mine.toml").write_text("[uav]\n")  # not a session's file: it stays
    first = archive_previous_session(out)
    assert first is not None and first.parent == out / "previous"
    assert {f.name: f.read_bytes() for f in first.iterdir()} == written
    assert sorted(f.name for f in out.iterdir()) == ["mine.toml", "previous"]
    os.utime(out / "mine.toml")
    (out / "session.tlog").write_bytes(b"\x01" * 8)
    os.utime(out / "session.tlog", (first.stat().st_mtime, (first / "session.tlog").stat().st_mtime))
    second = archive_previous_session(out)  # same start second: a folder of its own
    assert second != first and second.name.startswith(first.name)
    assert (second / "session.tlog").read_bytes() == b"\x01" * 8
    assert (first / "session.tlog").read_bytes() == b"\x00" * 8


def test_a_childs_error_survives_an_err_file_that_cannot_be_written(tmp_path):
    """The launcher keeps the tail of each child's stderr in memory: with the run directory's disk
    full (/dev/full: every write fails with ENOSPC) the child's reason is still what error() says."""
    import sys

    from sil.children import Proc

    code = "import sys, time; time.sleep(0.5); print('lbdsil world: error: the tlog cannot be written', file=sys.stderr)"
    p = Proc("world", [sys.executable, "-c", code + "; sys.exit(3)"], tmp_path)
    p.stderr.close()
    p.stderr = open("/dev/full", "w")  # noqa: SIM115 (what the pump writes to from now on fails)
    try:
        assert p.p.wait(30) == 3
        assert p.error() == "lbdsil world: error: the tlog cannot be written"
        assert p.stderr_lost == 1
    finally:
        p.stop(1.0)


def test_the_summary_carries_the_worlds_gcs_and_security_counters_and_the_dynamics(tmp_path):
    from sil.session_dir import summarise
    from world_model.scenario import ScenarioRef

    gcs = {"sent": 12, "received": 3, "rejected_peer": 1, "rejected_unsigned": 2}
    (tmp_path / "world.json").write_text(json.dumps({"gcs": gcs, "security": {"signing": True}}))
    cfg = LaunchConfig(scenario=ScenarioRef("scenarios/paper.toml", ("dynamics.model=arducopter",)), policy="heuristic:cycle")
    summary = summarise(cfg, cfg.scenario.load(), tmp_path, {}, {}, 1.0, False, {})
    assert summary["gcs"] == gcs and summary["security"] == {"signing": True} and summary["dynamics"] == "arducopter"


def _leaves(cls, path=()):
    """Dotted paths of every leaf field of a (nested) config dataclass."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]) and not f.metadata.get("flag"):
            yield from _leaves(hints[f.name], (*path, f.name))
        else:
            yield ".".join((*path, f.name))


def _get(cfg, dotted):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def test_every_child_field_is_a_launch_flag_or_set_by_the_launcher_and_the_defaults_agree(tmp_path):
    """The launcher composes its children's configs: each field of the world's, the runtimes' and their
    links' configs is a `launch` flag or set by the launcher (listed in sil/launch.py), and a flag's
    default is the child's own, but for the waits of SESSION_WORLD and the session name of SESSION_LINK."""
    from lbdsil.args import config_from_args
    from lbdsil.cli import build_parser
    from policy_runtime.process import RuntimeProcessConfig
    from sil import launch
    from sil.world_process import WorldProcessConfig
    from wire.link import LinkConfig

    parser = build_parser("launch")
    flags = {a.dest[4:] for a in parser._subparsers._group_actions[0].choices["launch"]._actions if a.dest.startswith("cfg:")}
    children = {
        "world": (WorldProcessConfig, launch.WORLD_SET_BY_LAUNCHER),
        "runtime": (RuntimeProcessConfig, launch.RUNTIME_SET_BY_LAUNCHER),
        "link": (LinkConfig, launch.LINK_SET_BY_LAUNCHER),
    }
    for name, (cls, sets) in children.items():
        for leaf in _leaves(cls):
            set_here = any(leaf == s or leaf.startswith(s + ".") for s in sets)
            assert (f"{name}.{leaf}" in flags) != set_here, f"{name}.{leaf}: a flag xor set by the launcher"
        assert all(any(leaf == s or leaf.startswith(s + ".") for leaf in _leaves(cls)) for s in sets)  # no stale entries
    # the world's and the runtimes' links are the session's link, set per process by the launcher
    assert "link" in launch.WORLD_SET_BY_LAUNCHER and "link" in launch.RUNTIME_SET_BY_LAUNCHER

    cfg = config_from_args(launch.LaunchConfig, parser.parse_args(["launch", "--policy", "heuristic:cycle"]))
    assert cfg == launch.LaunchConfig(policy="heuristic:cycle")
    bases = {"world": WorldProcessConfig(), "runtime": RuntimeProcessConfig(policy="", sysid=1), "link": LinkConfig()}
    differ = {f for f in flags if f.split(".")[0] in bases and _get(cfg, f) != _get(bases[f.split(".")[0]], f.split(".", 1)[1])}
    assert differ == set()  # a session flies its children with their own defaults
    # and what the flags say is what the children get
    world = launch.world_config(cfg, "tcp/127.0.0.1:7000", 4, tmp_path)
    runtime = launch.runtime_config(cfg, "tcp/127.0.0.1:7000", 1, tmp_path)
    for f in flags:
        name, _, leaf = f.partition(".")
        if name in ("world", "runtime"):
            assert _get({"world": world, "runtime": runtime}[name], leaf) == _get(cfg, f), f
        elif name == "link":
            assert _get(world.link, leaf) == _get(runtime.link, leaf) == _get(cfg, f), f


def test_one_name_one_meaning_between_the_launcher_and_its_children():
    """A field of the launcher's own that a child has too is handed to it (scenario, clock, policy) or
    says how the launcher picks the child's (mavlink_key: '' = a new key; waypoints: auto); delays in
    simulated seconds have names of their own (the world's latency_s is wall seconds)."""
    import dataclasses

    from policy_runtime.process import RuntimeProcessConfig
    from policy_runtime.runtime import RuntimeConfig
    from sil.launch import LaunchConfig
    from sil.world_process import WorldProcessConfig

    own = {f.name for f in dataclasses.fields(LaunchConfig)} - {"world", "runtime", "link"}
    child = {f.name for cls in (WorldProcessConfig, RuntimeProcessConfig, RuntimeConfig) for f in dataclasses.fields(cls)}
    assert own & child == {"scenario", "clock", "policy", "mavlink_key", "waypoints"}
    assert {"sim_latency_s", "sim_jitter_s"} <= own


def test_a_value_the_launcher_sets_is_refused_in_a_config_file(tmp_path):
    from lbdsil.args import config_from_args
    from lbdsil.cli import build_parser

    f = tmp_path / "launch.json"
    f.write_text(json.dumps({"policy": "heuristic:cycle", "world": {"tlog": "elsewhere.tlog", "airborne": True}}))
    with pytest.raises(ValueError, match=r"world.tlog = 'elsewhere.tlog': the launcher sets it \(<out>/session.tlog\)"):
        config_from_args(LaunchConfig, build_parser("launch").parse_args(["launch", "--config", str(f)]))
    f.write_text(json.dumps({"policy": "heuristic:cycle", "world": {"airborne": True}}))
    cfg = config_from_args(LaunchConfig, build_parser("launch").parse_args(["launch", "--config", str(f), "--drop-rate", "0.1"]))
    assert cfg.world.airborne and cfg.world.drop_rate == 0.1 and cfg.world.lockstep_timeout_s == 5.0
