"""MAVSDK-Python 4.1 against real ArduCopter and against `lbdsil world`, call by call.

The same script of Action / Param / MissionRaw / Geofence calls (`mavsdk_calls.py`, in a process of
its own) is played against one ArduCopter SITL (../shared/sitl/arducopter; MAVSDK on the SITL's
second serial port) and against an emulated one-UAV world (MAVSDK on its --gcs bridge). Every call
must end the same way on both: success, or the same MAVSDK error; a TIMEOUT only where ArduCopter
does not answer either (an unknown parameter). Loopback only; both vehicles are stopped by the test.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sil.arducopter import checkout_sitl_binary
from tests.conftest import ROOT
from tests.integration.procs import Procs
from wire.link import free_tcp_port

BINARY = checkout_sitl_binary()
SPEEDUP = 10.0
CLIENT_TIMEOUT_S = 200.0
DELIBERATE: dict[str, str] = {}
"""Calls whose outcome differs on purpose (call name -> reason); none today."""


def _client(port: int, report: Path, log: Path) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "tests.integration.mavsdk_calls", str(port), str(report)],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _wait(client: subprocess.Popen) -> int | None:
    try:
        return client.wait(CLIENT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        client.kill()
        client.wait(10)
        return None


def _outcomes(report: Path) -> dict[str, dict]:
    """call -> {"outcome", "value"?} from a client's report (its timing and error detail left out)."""
    rows = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    return {r["call"]: {k: v for k, v in r.items() if k in ("outcome", "value")} for r in rows}


def differences(sitl: dict[str, dict], emulated: dict[str, dict]) -> list[str]:
    """Calls that ended otherwise on the emulated vehicle than on ArduCopter (outside DELIBERATE)."""
    return [
        f"{call}: ArduCopter {sitl.get(call)}, emulated {emulated.get(call)}"
        for call in sorted(set(sitl) | set(emulated))
        if call not in DELIBERATE and sitl.get(call) != emulated.get(call)
    ]


def _against_arducopter(tmp: Path) -> dict[str, dict]:
    from sil.conformance_link import SitlLink

    port = free_tcp_port()  # a free port number: MAVSDK listens on it over UDP
    link = SitlLink(BINARY, tmp / "sitl", speedup=SPEEDUP, serial1=f"udpclient:127.0.0.1:{port}")
    stop = threading.Event()

    def drain() -> None:  # the first port is read too: ArduPilot never blocks on it
        while not stop.is_set() and link.alive:
            link.vehicle.poll()
            time.sleep(0.01)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        client = _client(port, tmp / "sitl.jsonl", tmp / "sitl-client.log")
        try:
            rc = _wait(client)
        finally:
            if client.poll() is None:
                client.kill()
                client.wait(10)
    finally:
        stop.set()
        reader.join(5)
        link.close()
    assert rc == 0, (tmp / "sitl-client.log").read_text()[-3000:]
    return _outcomes(tmp / "sitl.jsonl")


def _against_the_world(tmp: Path) -> dict[str, dict]:
    port = free_tcp_port()
    with Procs(tmp) as procs:
        world = procs.start(
            "world",
            [
                "world",
                "--scenario",
                str(ROOT / "scenarios" / "paper.toml"),
                "--set",
                "uav.count=1",
                "--set",
                "uav.start_positions_m=[[0,0]]",
                "--clock",
                f"x{SPEEDUP:g}",
                "--duration",
                "2000",
                "--gcs",
                f"udpout:127.0.0.1:{port}",
                "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--session",
                "mavsdk-calls",
            ],
        )
        client = _client(port, tmp / "world.jsonl", tmp / "world-client.log")
        procs.procs.append(client)
        rc = _wait(client)
        assert world.poll() is None, (tmp / "world.log").read_text()[-2000:]
    assert rc == 0, (tmp / "world-client.log").read_text()[-3000:]
    return _outcomes(tmp / "world.jsonl")


@pytest.mark.skipif(not BINARY.is_file(), reason=f"no ArduCopter SITL binary at {BINARY}")
def test_every_mavsdk_call_ends_on_the_emulated_vehicle_as_on_arducopter(tmp_path):
    sitl = _against_arducopter(tmp_path)
    emulated = _against_the_world(tmp_path)
    assert "done" in sitl and "done" in emulated, (sitl, emulated)
    assert len(sitl) >= 40
    assert differences(sitl, emulated) == []
    # MAVSDK's own TIMEOUT only where ArduCopter does not answer: unknown parameter names
    assert {c for c, o in emulated.items() if o.get("outcome") in ("TIMEOUT", "NO_ANSWER")} == {
        "get_param_float NO_SUCH_PARAM",
        "set_param_float NO_SUCH_PARAM",
    }
    assert emulated["get_param_float WPNAV_SPEED after set"]["value"] == 600
    assert emulated["disarm flying"]["outcome"] == emulated["takeoff disarmed"]["outcome"] == "FAILED"


def test_a_call_that_ends_otherwise_is_a_difference():
    sitl = {"arm": {"outcome": "ok"}, "download_mission": {"outcome": "ok", "value": 4}}
    emulated = {"arm": {"outcome": "DENIED"}, "download_mission": {"outcome": "ok", "value": 3}}
    assert differences(sitl, emulated) == [
        "arm: ArduCopter {'outcome': 'ok'}, emulated {'outcome': 'DENIED'}",
        "download_mission: ArduCopter {'outcome': 'ok', 'value': 4}, emulated {'outcome': 'ok', 'value': 3}",
    ]
    assert differences(sitl, {"arm": {"outcome": "ok"}}) == [
        "download_mission: ArduCopter {'outcome': 'ok', 'value': 4}, emulated None"
    ]
