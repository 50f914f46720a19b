"""Faults injected into real sessions on loopback: what keeps flying, what is recorded, the exit codes.

Every process a test starts is stopped by it (also on failure).
"""

import json
import os
import signal
import time
from dataclasses import replace

from sil import launch as launch_mod
from sil.launch import SESSION_WORLD, LaunchConfig, run_launch
from sil.recordings import check_tlog
from tests.integration.procs import Procs, wait_for
from tests.integration.test_session import POLICY, SCENARIO, decisions, launch, world_slot
from world_model.scenario import ScenarioRef


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by a dead parent's init) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _state(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/status") as f:
            return " ".join(line.strip() for line in f if line.startswith(("State", "PPid", "Threads")))
    except OSError:
        return "gone"


def readable_tlog(path) -> dict:
    """A tlog of whole records; after a SIGKILL at most the batch being written is cut (the reader skips it)."""
    t = check_tlog(str(path))
    assert t["records"] > 100 and (t["whole"] or t["bytes"] - t["broken_at"] < 2**20), t
    return t


def session_pids(run):
    return wait_for(
        lambda: (run / "pids.json").exists() and json.loads((run / "pids.json").read_text()), 60, "the launcher's pid file"
    )


def test_launcher_fails_fast_with_the_runtimes_own_error_when_a_runtime_cannot_load_its_policy(tmp_path, monkeypatch):
    broken = tmp_path / "broken.lbdpolicy"
    broken.write_bytes(b"not a zip")
    build = launch_mod.runtime_config

    def runtime_config(cfg, endpoint, sysids, out, key="", plan=""):
        rc = build(cfg, endpoint, sysids, out, key, plan)
        return replace(rc, policy=str(broken)) if sysids == (2,) else rc  # only runtime 2 cannot load it

    monkeypatch.setattr(launch_mod, "runtime_config", runtime_config)
    cfg = LaunchConfig(
        scenario=ScenarioRef(SCENARIO),
        policy=POLICY,
        clock="x20",
        world=replace(SESSION_WORLD, airborne=True, start_timeout_s=90),
        out=str(tmp_path / "run"),
        status_every_s=0,
    )
    t0 = time.monotonic()
    result = run_launch(cfg)
    wall_s = time.monotonic() - t0
    assert result["error"].startswith("runtime 2 exited with rc 2 before the session started: ")
    assert "not an lbdsil policy artifact" in result["error"]
    assert wall_s < 60, f"{wall_s:.0f} s: waited for the world's start timeout (90 s) instead of failing fast"
    run = tmp_path / "run"
    assert not (run / "summary.json").exists()
    assert json.loads((run / "error.json").read_text())["error"] == result["error"]
    pids = json.loads((run / "pids.json").read_text())
    assert not [p for p in [pids["world"], *pids["runtimes"].values()] if alive(p)]


def test_children_end_with_a_launcher_killed_by_sigkill(tmp_path):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch(procs, run, "--clock", "x5", "--airborne")
        pids = session_pids(run)
        wait_for(lambda: len(decisions(run / "runtime-1.jsonl")) > 3, 90, "the mission to start")
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        children = [pids["world"], *pids["runtimes"].values()]
        try:  # each ends on SIGTERM, at the latest after its stop deadline (15 s)
            wait_for(lambda: not [c for c in children if alive(c)], 45, "the world and the runtimes to end")
        except AssertionError:
            raise AssertionError({c: _state(c) for c in children if alive(c)}) from None
    # the world ended on SIGTERM: its summary is complete (written atomically), never half a file
    world = json.loads((run / "world.json").read_text())
    assert 0 < world["slots"] < 600 and world["peak_aoi_s"] is not None
    assert not (run / "summary.json").exists()  # the launcher died before it could write one
    assert readable_tlog(run / "session.tlog")["whole"]  # closed by the world on SIGTERM


def test_a_killed_world_ends_the_session_with_an_error_and_no_summary(tmp_path):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch(procs, run, "--clock", "x5", "--airborne", "--status-every", "0.2")
        pids = session_pids(run)
        # the launcher's view shows the world's slots (its own Zenoh session may connect a little later)
        wait_for(lambda: world_slot(tmp_path / "launch.log") > 3, 90, "the mission to start")
        os.kill(pids["world"], signal.SIGKILL)
        assert p.wait(60) == 1
    log = (tmp_path / "launch.log").read_text()
    assert "lbdsil launch: error: world exited with rc -9" in log and "outputs in" not in log
    assert not (run / "summary.json").exists() and not (run / "world.json").exists()
    error = json.loads((run / "error.json").read_text())
    assert error["exit_codes"]["world"] == -9 and error["last_metrics"]["slot"] > 0
    readable_tlog(run / "session.tlog")
    assert not [c for c in pids["runtimes"].values() if alive(c)]


def test_a_runtime_whose_world_never_comes_exits_after_the_orphan_timeout(tmp_path):
    from wire.link import free_tcp_port

    with Procs(tmp_path) as procs:
        p = procs.start(
            "rt",
            [
                "runtime",
                "--policy",
                POLICY,
                "--sysid",
                "1",
                "--connect",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--orphan-timeout",
                "2",
            ],
        )
        assert p.wait(60) == 0
    assert "nothing from the world for 2 s: exiting" in (tmp_path / "rt.log").read_text()


def test_junk_on_the_clock_key_does_not_keep_a_signed_runtime_alive(tmp_path):
    """A signed runtime whose world is gone exits after its orphan timeout even while a peer without
    the key keeps putting clock samples (plain and badly sealed) on the session's clock key."""
    import zenoh

    from wire.json_seal import JsonSeal
    from wire.link import FrameLink, LinkConfig, free_tcp_port
    from wire.signing import create_key_file

    key = tmp_path / "session.key"
    create_key_file(key)
    port = free_tcp_port()
    peer = LinkConfig(listen=(f"tcp/127.0.0.1:{port}",))
    with zenoh.open(peer.zenoh_config()) as session, Procs(tmp_path) as procs:
        link = FrameLink(session, peer)
        p = procs.start(
            "rt",
            [
                "runtime",
                "--policy",
                POLICY,
                "--sysid",
                "1",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--orphan-timeout",
                "3",
                "--mavlink-key",
                str(key),
            ],
        )
        fake = JsonSeal(bytes(32))
        clock = peer.key("clock")
        deadline = time.monotonic() + 60.0
        while p.poll() is None and time.monotonic() < deadline:
            link.publish(clock, b'{"slot": 0, "clock": "x10"}')
            link.publish(clock, fake.seal(clock, {"slot": 0, "clock": "x10"}))
            time.sleep(0.05)
        link.close()
        assert p.wait(10) == 0
    assert "nothing from the world for 3 s: exiting" in (tmp_path / "rt.log").read_text()
