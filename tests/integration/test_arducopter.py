"""Real ArduCopter SITL in the loop, with real processes on loopback: a launch whose world flies
ArduCopters for the runtimes, a launcher killed mid-flight leaving no SITL behind, and a runtime
on the companion-computer path flying one ArduCopter directly (no world), obeying an operator."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from sil.arducopter import resolve_sitl_binary, sitl_command
from tests.integration.procs import Procs, wait_for
from tests.integration.test_faults import alive, session_pids
from tests.integration.test_session import POLICY, SCENARIO, decisions
from wire import dialect
from wire.link import free_tcp_port

FLEET_POLICY = str(Path(SCENARIO).parents[1] / "policies" / "fleet_mappo_tm.lbdpolicy")


@pytest.fixture(scope="module")
def binary() -> str:
    try:
        return str(resolve_sitl_binary())
    except ValueError as exc:
        pytest.skip(f"no ArduCopter SITL binary here ({exc})")


def sitl_pids(under: Path) -> list[int]:
    """ArduCopter processes whose working directory lies under `under` (this test's SITLs only)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cwd = os.readlink(f"/proc/{entry}/cwd")
            exe = os.path.basename(os.readlink(f"/proc/{entry}/exe"))
        except OSError:
            continue
        if exe == "arducopter" and cwd.startswith(str(under)) and alive(int(entry)):
            found.append(int(entry))
    return found


def launch_two(procs: Procs, run: Path, binary: str, *extra: str) -> subprocess.Popen:
    """`lbdsil launch` of the fleet policy on two real ArduCopters at x10 into `run`."""
    return procs.start(
        "launch",
        [
            "launch",
            "--scenario",
            SCENARIO,
            "--policy",
            FLEET_POLICY,
            "--out",
            str(run),
            "--status-every",
            "0",
            "--autopilot",
            "arducopter",
            "--sitl-binary",
            binary,
            "--clock",
            "x10",
            "--set",
            "uav.count=2",
            *extra,
        ],
    )


def test_launch_flies_the_fleet_policy_on_real_arducopters(tmp_path, binary):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch_two(procs, run, binary, "--duration", "70")
        assert p.wait(240) == 0, (tmp_path / "launch.log").read_text()[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["autopilot"] == "arducopter" and summary["dead_uavs"] == 0 and summary["slots"] == 70
    ac = summary["arducopter"]
    assert ac["version"].startswith("ArduCopter ") and ac["wind"]["speed_mps"] == 0.0
    assert [v["sysid"] for v in ac["vehicles"]] == [1, 2] and all(v["armed"] for v in ac["vehicles"])
    path = np.array(json.loads((run / "world.json").read_text())["trajectory_m"])
    for u in range(2):  # each runtime armed its ArduCopter, took off to H and flew the policy's targets
        rows = decisions(run / f"runtime-{u + 1}.jsonl")
        assert len(rows) > 10, rows[:3]
        assert np.hypot(*(path[-1, u] - path[0, u])) > 30, path[[0, -1], u]
    assert not sitl_pids(run)  # every SITL stopped with the world


def test_a_uav_lost_on_real_arducopters_is_stopped_for_good_and_its_teammate_flies_on(tmp_path, binary):
    """The scenario's loss on a real ArduCopter: the world stops its motors (forced disarm) and
    answers for it from then on, so its runtime's attempts to fly it again are refused; its
    teammate's runtime sees it leave the fleet and goes on alone."""
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch_two(procs, run, binary, "--duration", "90", "--set", "events.uav_lost=[[1,60]]")
        assert p.wait(240) == 0, (tmp_path / "launch.log").read_text()[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["lost_uavs"] == 1 and summary["dead_uavs"] == 0 and summary["slots"] == 90
    lost, mate = summary["arducopter"]["vehicles"][1], summary["arducopter"]["vehicles"][0]
    assert lost["motors_stopped_by_ledger"] and not lost["armed"] and not mate["motors_stopped_by_ledger"] and mate["armed"]
    texts = [e["text"] for e in summary["events"] if e["sysid"] == 2]
    assert "vehicle lost (scenario event): motors stopped" in texts, summary["events"]
    assert lost["commands_refused_down"] > 0  # its runtime kept asking (GUIDED, arm, targets)
    assert summary["runtimes"]["1"]["runtime"]["respaced"] == 1  # the survivor's replica saw it go
    path = np.array(json.loads((run / "world.json").read_text())["trajectory_m"])
    assert np.ptp(path[62:, 1], axis=0).max() < 1e-9  # the lost one stays where it went down
    assert np.hypot(*(path[-1, 0] - path[62, 0])) > 20  # its teammate flies on
    assert not sitl_pids(run)


def test_a_launcher_killed_by_sigkill_leaves_no_sitl_behind(tmp_path, binary):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch_two(procs, run, binary)
        pids = session_pids(run)
        wait_for(lambda: len(sitl_pids(run)) == 2, 60, "two SITL processes")
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        wait_for(lambda: not sitl_pids(run) and not alive(pids["world"]), 45, "the world and its SITLs to end")


def test_a_sitl_that_dies_ends_the_session_naming_the_vehicle(tmp_path, binary):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch_two(procs, run, binary)
        wait_for(lambda: len(decisions(run / "runtime-2.jsonl")) > 2, 90, "the mission to start")
        victim = next(pid for pid in sitl_pids(run) if os.readlink(f"/proc/{pid}/cwd").endswith("uav2"))
        os.kill(victim, signal.SIGKILL)
        assert p.wait(60) == 1
    error = json.loads((run / "error.json").read_text())["error"]
    assert "ArduCopter SITL of vehicle 2 exited with signal SIGKILL" in error and "STATUSTEXT: " in error, error
    assert not sitl_pids(run)


class Observer:
    """A ground station on the SITL's second serial port (it connects to us)."""

    def __init__(self):
        self.m = dialect.load()
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.mav = self.m.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = self.m.MAVLink(None)
        self.parser.robust_parsing = True
        self.conn: socket.socket | None = None
        self.last: dict = {}
        self.asked = -1e9

    def accept(self) -> None:
        self.srv.settimeout(30)
        self.conn, _ = self.srv.accept()
        self.conn.settimeout(0.05)
        self.asked = -1e9

    def ask_for_position(self) -> None:
        """ArduPilot streams per port what that port asked for (asked again until it comes)."""
        if "LOCAL_POSITION_NED" not in self.last and time.monotonic() - self.asked > 1.0:
            m = self.m
            self.send(
                m.MAVLink_command_long_message(
                    1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000, 0, 0, 0, 0, 0
                )
            )
            self.asked = time.monotonic()

    def send(self, msg) -> None:
        assert self.conn is not None
        self.conn.sendall(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ask_for_position()
            try:
                data = self.conn.recv(65536) if self.conn else b""
            except TimeoutError:
                continue
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
                    self.last[msg.get_type()] = msg

    def mode(self) -> int:
        hb = self.last.get("HEARTBEAT")
        return -1 if hb is None else int(hb.custom_mode)

    def local_xy(self) -> np.ndarray:
        lp = self.last.get("LOCAL_POSITION_NED")
        return np.array([lp.x, lp.y]) if lp is not None else np.full(2, np.nan)

    def close(self) -> None:
        for s in (self.conn, self.srv):
            if s is not None:
                s.close()


def test_companion_runtime_flies_an_arducopter_directly_and_obeys_the_operator(tmp_path, binary):
    """`lbdsil runtime --mavlink` on one ArduCopter SITL, no world: it sets GUIDED, arms, takes off to
    H and flies its targets; an operator's BRAKE is left alone (the runtime does not take the vehicle
    back) until the operator hands it back with GUIDED."""
    udp = free_tcp_port()
    obs = Observer()
    home = (47.397742, 8.545594, 488.0)
    cmd = sitl_command(
        Path(binary),
        0,
        1,
        home,
        10.0,
        (Path(binary).parent / "copter.parm",),
        f"udpclient:127.0.0.1:{udp}",
        serial1=f"tcpclient:127.0.0.1:{obs.port}",
    )
    log = tmp_path / "rt1.jsonl"
    sitl = None
    with Procs(tmp_path) as procs:
        try:
            rt = procs.start(
                "rt1",
                [
                    "runtime",
                    "--policy",
                    POLICY,
                    "--sysid",
                    "1",
                    "--mavlink",
                    f"udpin:127.0.0.1:{udp}",
                    "--fix-sigma",
                    "0",
                    "--battery-sigma",
                    "0",
                    "--keep-running",
                    "--log",
                    str(log),
                ],
            )
            time.sleep(3)  # the runtime listens before ArduPilot sends
            sitl_log = open(tmp_path / "sitl.log", "wb")  # noqa: SIM115 (SITL writes it while it runs)
            sitl = subprocess.Popen(cmd, cwd=tmp_path, stdout=sitl_log, stderr=subprocess.STDOUT)
            obs.accept()
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and not (obs.mode() == 4 and len(decisions(log)) > 8):
                obs.pump(0.5)
            assert obs.mode() == 4 and len(decisions(log)) > 8, ((tmp_path / "rt1.log").read_text()[-2000:], obs.last)
            alt = -obs.last["LOCAL_POSITION_NED"].z
            assert abs(alt - 80.0) < 1.0  # the scenario's H
            flown = obs.local_xy()
            obs.pump(2.0)
            assert np.hypot(*(obs.local_xy() - flown)) > 3.0  # flying the policy's moves
            # the operator takes over: BRAKE (17; LOITER would follow the RC throttle, which no one holds
            # here: ArduCopter then descends); the runtime must not take the vehicle back
            obs.send(obs.m.MAVLink_command_long_message(1, 1, obs.m.MAV_CMD_DO_SET_MODE, 0, 1, 17, 0, 0, 0, 0, 0))
            obs.pump(1.0)
            assert obs.mode() == 17
            held = obs.local_xy()
            obs.pump(3.0)  # 30 s of ArduPilot's time
            assert obs.mode() == 17 and np.hypot(*(obs.local_xy() - held)) < 3.0
            assert abs(-obs.last["LOCAL_POSITION_NED"].z - 80.0) < 1.0
            # handed back with GUIDED: the runtime flies on
            obs.send(obs.m.MAVLink_command_long_message(1, 1, obs.m.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
            obs.pump(3.0)
            assert obs.mode() == 4 and np.hypot(*(obs.local_xy() - held)) > 3.0
            procs.stop(rt)
        finally:
            obs.close()
            if sitl is not None:
                sitl.kill()
                sitl.wait(10)
    events = [json.loads(ln).get("event") for ln in log.read_text().splitlines() if ln.startswith("{")]
    assert "operator" in " ".join(str(e) for e in events), events
