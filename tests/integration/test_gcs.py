"""A real ground-station client against `lbdsil world --gcs`, and the GCS bridge's own link rules.

MAVSDK (the native library of pip `mavsdk`, in a process of its own so that nothing it does can
hang the test run) discovers a vehicle, waits for the health MAVSDK's examples wait for, arms,
takes off, flies to a latitude/longitude 100 m north at an altitude above mean sea level, holds,
flies an offboard position target, returns; sets WPNAV_SPEED (and is refused LBD_RADIUS), uploads a
3-waypoint MissionRaw mission, downloads it, flies it in AUTO at WPNAV_SPEED, uploads a geofence that
refuses a goto_location, clears the mission and lands. MAVProxy, as a router in front of the world,
carries a pymavlink station's arm, takeoff, mode changes, PARAM_SET and mission upload. Loopback only;
the world, MAVProxy and the client are processes this test starts and always stops; every step of a
client is bounded in time.

The MAVSDK client is tests/integration/mavsdk_flight.py; the MAVProxy router's ground station is
tests/integration/gcs_router.py.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sil.gcs_bridge import GcsBridge
from tests.conftest import ROOT
from tests.integration.gcs_router import RouterClient
from tests.integration.mavsdk_flight import GOTO_M, HOME_ALT_M, NORTH_M, SPEED_MPS, TAKEOFF_M, WPNAV_CMPS
from tests.integration.procs import Procs
from wire import dialect
from wire.link import free_tcp_port

SCENARIO = str(ROOT / "scenarios" / "paper.toml")
CLOCK = "x5"
"""MAVSDK keeps up with an accelerated world (its timeouts are wall time, the world answers at once)."""
CLIENT_TIMEOUT_S = 80.0


# --- the bridge's link rules, without processes -----------------------------------------------
def _receiver() -> socket.socket:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    return rx


def _frames(m, tx):
    return [
        m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3).pack(tx),
        m.MAVLink_lbdsil_sensor_beacon_message(0, 7, 1.0, 2.0, 3.0, 0, 0).pack(tx),
        m.MAVLink_lbdsil_charging_status_message(*([0] * len(m.MAVLink_lbdsil_charging_status_message.fieldnames))).pack(tx),
        m.MAVLink_sys_status_message(1, 2, 3, 0, 16000, -1, 60, 0, 0, 0, 0, 0, 0).pack(tx),
    ]


def test_the_gcs_link_numbers_its_own_frames_and_leaves_the_beacons_out():
    m = dialect.load()
    rx = _receiver()
    bridge = GcsBridge(f"udpout:127.0.0.1:{rx.getsockname()[1]}")
    try:
        tx = m.MAVLink(None, srcSystem=1, srcComponent=1)
        tx.seq = 200  # the world's own numbering, gaps and all, is not the link's
        for frame in _frames(m, tx) * 3:
            bridge.send(frame)
        parser = m.MAVLink(None)
        got = [msg for _ in range(6) for msg in parser.parse_buffer(rx.recvfrom(4096)[0]) or []]
        assert [x.get_type() for x in got] == ["HEARTBEAT", "SYS_STATUS"] * 3
        assert [x.get_seq() for x in got] == list(range(6))  # no gap: a lossless link shows no loss
        assert bridge.summary()["lbdsil_left_out"] == 6
        beacons = GcsBridge(f"udpout:127.0.0.1:{rx.getsockname()[1]}", beacons=True)  # --gcs-beacons
        beacons.send(_frames(m, tx)[1])
        assert parser.parse_buffer(rx.recvfrom(4096)[0])[0].get_type() == "LBDSIL_SENSOR_BEACON"
        beacons.close()
    finally:
        bridge.close()
        rx.close()


def test_a_ground_station_without_the_lbdsil_dialect_counts_no_loss_on_the_bridge():
    """MAVProxy's `link` counts loss by sequence gaps among the frames it can decode (pymavlink's
    mavfile.mav_loss, ardupilotmega dialect): the bridge leaves the lbdsil messages out, so a
    lossless link reads 0 %; with them (--gcs-beacons) every lbdsil frame reads as one lost."""
    from pymavlink import mavutil

    m = dialect.load()
    for beacons, lost in ((False, 0), (True, 2 * 20)):
        port = free_tcp_port()
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega", source_system=255)
        bridge = GcsBridge(f"udpout:127.0.0.1:{port}", beacons=beacons)
        try:
            tx = m.MAVLink(None, srcSystem=1, srcComponent=1)
            for frame in _frames(m, tx) * 20:
                bridge.send(frame)
            known = []
            deadline = time.monotonic() + 5.0
            while len(known) < 40 and time.monotonic() < deadline:
                msg = gcs.recv_match(blocking=True, timeout=0.5)
                if msg is not None and msg.get_type() in ("HEARTBEAT", "SYS_STATUS"):
                    known.append(msg)
            assert len(known) == 40 and gcs.mav_loss == lost, (beacons, len(known), gcs.mav_loss)
        finally:
            bridge.close()
            gcs.close()


def test_a_mavlink1_ground_station_is_answered_in_mavlink1_until_it_speaks_mavlink2():
    m = dialect.load()
    rx = _receiver()
    bridge = GcsBridge(f"udpout:127.0.0.1:{rx.getsockname()[1]}")
    try:
        gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)
        hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        rx.sendto(hb.pack(gcs, force_mavlink1=True), ("127.0.0.1", bridge.port))
        deadline = time.monotonic() + 2.0
        while not bridge.receive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert bridge.mavlink1
        for frame in _frames(m, m.MAVLink(None, srcSystem=1, srcComponent=1)):
            bridge.send(frame)
        first, second = rx.recvfrom(4096)[0], rx.recvfrom(4096)[0]
        assert first[0] == second[0] == 0xFE  # MAVLink1; the beacon has no MAVLink1 form
        from pymavlink.dialects.v10 import common as mavlink1

        parsed = mavlink1.MAVLink(None).parse_buffer(first + second)
        assert [(x.get_type(), x.get_seq()) for x in parsed] == [("HEARTBEAT", 0), ("SYS_STATUS", 1)]
        rx.sendto(hb.pack(gcs), ("127.0.0.1", bridge.port))  # MAVLink2 heard: MAVLink2 from now on
        deadline = time.monotonic() + 2.0
        while not bridge.receive() and time.monotonic() < deadline:
            time.sleep(0.01)
        bridge.send(_frames(m, m.MAVLink(None, srcSystem=1, srcComponent=1))[0])
        assert rx.recvfrom(4096)[0][0] == 0xFD and not bridge.mavlink1
    finally:
        bridge.close()
        rx.close()


# --- processes: the world, MAVProxy, a client ---------------------------------------------------
def _start_world(procs: Procs, gcs_port: int, session: str, summary: Path, *extra: str) -> subprocess.Popen:
    """`lbdsil world` on the paper scenario, its GCS link udpout to `gcs_port`; `extra`: more options."""
    args = ["world", "--scenario", SCENARIO, *extra, "--gcs", f"udpout:127.0.0.1:{gcs_port}"]
    args += ["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--session", session, "--summary", str(summary)]
    return procs.start("world", args)


def _start_mavproxy(procs: Procs, master: int, out: int, *extra: str) -> subprocess.Popen:
    """MAVProxy routing the world's GCS link (udpin `master`) to a ground station (udpout `out`)."""
    argv = [str(Path(sys.executable).parent / "mavproxy.py"), "--master", f"udpin:127.0.0.1:{master}"]
    argv += ["--out", f"udpout:127.0.0.1:{out}", *extra, "--daemon", "--non-interactive"]
    return procs.spawn("mavproxy", argv, cwd=procs.tmp)


def _run_client(procs: Procs, module: str, timeout_s: float, *args: str) -> int | None:
    """`python -m module ARGS` (output in client.log), stopped with the world whatever happens;
    its return code, or None if it did not end within `timeout_s`."""
    client = procs.spawn("client", [sys.executable, "-m", module, *args])
    try:
        return client.wait(timeout_s)
    except subprocess.TimeoutExpired:
        return None


# --- MAVSDK against the world ---------------------------------------------------------------
def _report(path: Path) -> dict[str, dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    return {row["step"]: row for row in rows}


def test_mavsdk_discovers_arms_takes_off_flies_to_a_latlon_holds_returns_and_lands(tmp_path):
    try:
        import mavsdk  # noqa: F401
    except ImportError:
        pytest.fail("pip `mavsdk` is missing: it is in the test extra (pip install -e '.[test]')")
    udp = free_tcp_port()  # a free port number for the GCS's UDP socket
    report, summary = tmp_path / "mavsdk.jsonl", tmp_path / "world.json"
    started = time.monotonic()
    with Procs(tmp_path) as procs:
        opts = ("--clock", CLOCK, "--duration", "500", "--tlog", str(tmp_path / "world.tlog"))
        world = _start_world(procs, udp, "mavsdk", summary, *opts)
        rc = _run_client(procs, "tests.integration.mavsdk_flight", CLIENT_TIMEOUT_S, str(udp), str(report))
        assert world.poll() is None, (tmp_path / "world.log").read_text()[-2000:]
        procs.stop(world)
    steps = _report(report)
    detail = f"client rc {rc}; steps {list(steps)}; {steps.get('error')}\n" + (tmp_path / "client.log").read_text()[-3000:]
    assert rc == 0 and "done" in steps, detail
    assert time.monotonic() - started < 90

    assert steps["connected"]["autopilot"] == "ARDUPILOT"
    health = steps["health"]
    assert health["health"]["is_global_position_ok"] and health["health"]["is_armable"] and health["all_ok"]
    assert health["fix"] == "FIX_3D" and health["satellites"] >= 6 and math.isfinite(health["heading_deg"])
    assert steps["takeoff"]["relative_alt_m"] == pytest.approx(TAKEOFF_M, abs=0.5)
    goto = steps["goto_location"]  # 100 m north at 528 m AMSL = 40 m above home
    assert goto["north_m"] == pytest.approx(NORTH_M, abs=1.0) and abs(goto["east_m"]) < 1.0
    assert goto["relative_alt_m"] == pytest.approx(GOTO_M, abs=0.5)
    assert goto["absolute_alt_m"] == pytest.approx(HOME_ALT_M + GOTO_M, abs=0.5)
    assert goto["max_north_mps"] == pytest.approx(SPEED_MPS, abs=0.3)  # set_current_speed(8) was flown
    assert goto["heading_deg"] == pytest.approx(0.0, abs=2.0) or goto["heading_deg"] == pytest.approx(360.0, abs=2.0)
    assert goto["ground_speed_mps"] == pytest.approx(SPEED_MPS, abs=0.3)  # GPS_RAW_INT while flying
    hold = steps["hold"]
    assert hold["mode"] == "HOLD" and hold["drift_m"] < 0.1 and hold["speed_mps"] < 0.1
    offboard = steps["offboard"]
    assert offboard["east_m"] == pytest.approx(30.0, abs=0.5) and offboard["heading_deg"] == pytest.approx(90.0, abs=3.0)
    assert steps["offboard_stop"]["mode"] == "HOLD"
    assert steps["rtl"]["mode"] == "RETURN_TO_LAUNCH" and steps["rtl"]["relative_alt_m"] > 79.0
    params = steps["params"]
    assert params["wpnav_speed"] == WPNAV_CMPS and params["read_only_error"] and params["lbd_radius"] == 250.0
    upload = steps["mission_upload"]
    assert upload["downloaded"] == upload["uploaded"] and len(upload["uploaded"]) == 6
    flown = steps["mission_flown"]
    assert flown["finished"] and flown["mode"] == "MISSION"
    assert flown["visited"] == [True, True, True]  # every waypoint passed within 1 m
    assert flown["max_speed_mps"] == pytest.approx(WPNAV_CMPS / 100, abs=0.3)  # WPNAV_SPEED was flown
    assert flown["progress_total"] == 6 and flown["progress_current_max"] >= 4
    fence = steps["geofence"]
    assert fence["goto_inside_exclusion"].startswith("ActionError") and fence["goto_outside_ok"]
    # MAVSDK clears an ArduPilot mission by uploading home alone (item 0): what is left is that item
    assert steps["mission_clear"]["downloaded"] == 1
    assert steps["land"]["armed"] is False and steps["land"]["in_air"] is False

    world_summary = json.loads(summary.read_text())
    gcs = world_summary["gcs"]
    assert gcs["received"] > 0 and gcs["sent"] > 0 and gcs["lbdsil_left_out"] > 0 and gcs["rejected_peer"] == 0
    assert world_summary["link"]["1"]["bad_frames"] == 0


# --- MAVProxy as a router in front of the world ---------------------------------------------------
def _take_off_through_the_router(client: RouterClient) -> None:
    """GUIDED, armed, taken off to 20 m: every command ACKed as accepted (or, for a resent takeoff,
    refused as already flying)."""
    m = client.m
    assert client.command(m.MAV_CMD_DO_SET_MODE, 1, 4).result == m.MAV_RESULT_ACCEPTED  # GUIDED
    assert client.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    takeoff = client.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20)
    # a resend after a lost ACK meets a vehicle that is already climbing, and is refused as such
    if takeoff.result != m.MAV_RESULT_ACCEPTED:
        assert client.sent[m.MAV_CMD_NAV_TAKEOFF] > 1, takeoff.result
        client.wait(
            "the refusal's reason",
            lambda x: x.get_type() == "STATUSTEXT" and x.text == "takeoff: already flying",
            5.0,
        )
    client.wait("20 m above home", lambda x: x.get_type() == "GLOBAL_POSITION_INT" and x.relative_alt >= 19_900, 15.0)


def test_mavproxy_as_a_router_arms_takes_off_changes_modes_sets_a_param_and_uploads_a_mission(tmp_path):
    try:
        import MAVProxy  # noqa: F401
    except ImportError:
        pytest.fail("MAVProxy is missing: it is in the test extra (pip install -e '.[test]')")
    master, out = free_tcp_port(), free_tcp_port()  # free port numbers for MAVProxy's UDP sockets
    summary = tmp_path / "world.json"
    started = time.monotonic()
    client = RouterClient(out)
    m = client.m
    try:
        with Procs(tmp_path) as procs:
            opts = ("--clock", CLOCK, "--duration", "300", "--tlog", str(tmp_path / "world.tlog"))
            world = _start_world(procs, master, "mavproxy", summary, *opts)
            router = _start_mavproxy(procs, master, out)  # stopped with the world, whatever happens
            try:
                client.wait("HEARTBEAT of vehicle 1", lambda x: x.get_type() == "HEARTBEAT", 30.0)
                _take_off_through_the_router(client)
                ack = client.request(
                    m.MAVLink_set_mode_message(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5),  # LOITER
                    "SET_MODE's ACK",
                    lambda x: x.get_type() == "COMMAND_ACK" and x.command == m.MAVLINK_MSG_ID_SET_MODE,
                )
                assert ack.result == m.MAV_RESULT_ACCEPTED
                client.wait("HEARTBEAT in LOITER", lambda x: x.get_type() == "HEARTBEAT" and x.custom_mode == 5)
                p = client.request(
                    m.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 700.0, m.MAV_PARAM_TYPE_REAL32),
                    "PARAM_VALUE WPNAV_SPEED",
                    lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == "WPNAV_SPEED" and x.param_value == 700.0,
                )
                assert p.param_count == 10
                items = [
                    m.MAVLink_mission_item_int_message(1, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0, 473980000, 85456000, 30.0, 0)
                    for seq in (0, 1)
                ]
                ack = client.upload_mission(items)
                if ack.type != m.MAV_MISSION_ACCEPTED:
                    # the world gives an upload up after 5 re-requests 1.5 s apart in its time, 1.8 s of wall
                    # time at x5: a loaded machine can take longer to route an item both ways. A ground
                    # station then uploads again; only that reason is let through.
                    assert any("upload: no item" in t and "cancelled" in t for t in client.texts), (ack, client.texts)
                    ack = client.upload_mission(items)
                assert ack.type == m.MAV_MISSION_ACCEPTED
                assert client.command(m.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == m.MAV_RESULT_ACCEPTED
                client.wait("HEARTBEAT in RTL", lambda x: x.get_type() == "HEARTBEAT" and x.custom_mode == 6)
                assert world.poll() is None and router.poll() is None
            finally:
                procs.stop(world)
    finally:
        client.close()
    # every command ACKed, never more often than it was sent (a resend answers again, as ArduCopter does)
    no_ack = {m.MAVLINK_MSG_ID_PARAM_SET, m.MAVLINK_MSG_ID_MISSION_COUNT, m.MAVLINK_MSG_ID_MISSION_ITEM_INT}
    assert client.acks.keys() == client.sent.keys() - no_ack, (client.acks, client.sent)
    assert all(1 <= n <= client.sent[cmd] for cmd, n in client.acks.items()), (client.acks, client.sent)
    seqs = client.vehicle_seqs  # the bridge's numbering, routed unchanged:
    steps = [(b - a) % 256 for a, b in itertools.pairwise(seqs)]  # in order, never repeated; UDP may lose some
    assert len(seqs) > 50 and all(1 <= s < 128 for s in steps) and steps.count(1) >= 0.9 * len(steps), steps
    link = json.loads(summary.read_text())["link"]["1"]
    assert link["bad_frames"] == 0 and link["received"] > 10  # MAVProxy's own requests, too
    assert time.monotonic() - started < 45


def test_mavsdk_behind_a_signing_mavproxy_flies_a_signed_world(tmp_path):
    """MAVSDK cannot sign; MAVProxy in front of a signed world signs for it. MAVProxy re-packs what it
    forwards under its own system and component ids, so the vehicle's COMMAND_ACKs go to those: with
    `--source-system 245 --source-component 190` (MAVSDK's own) they reach MAVSDK, and every call of
    a flight succeeds (with MAVProxy's default 255/230 each command ends in MAVSDK's TIMEOUT, as it
    would with ArduPilot)."""
    import hashlib

    passphrase = "lbdsil-test"
    key = tmp_path / "session.key"  # MAVProxy's key is SHA-256(passphrase)
    key.write_text(hashlib.sha256(passphrase.encode()).hexdigest() + "\n")
    key.chmod(0o600)
    master, out = free_tcp_port(), free_tcp_port()
    summary, report = tmp_path / "world.json", tmp_path / "flight.jsonl"
    with Procs(tmp_path) as procs:
        one_uav = ("--set", "uav.count=1", "--set", "uav.start_positions_m=[[0,0]]")
        world = _start_world(
            procs, master, "mavproxy-signed", summary, *one_uav, "--clock", "x10", "--duration", "2000", "--mavlink-key", str(key)
        )
        signing = (
            "--source-system",
            "245",
            "--source-component",
            "190",
            "--cmd",
            f"module load signing; signing key {passphrase}",
        )
        _start_mavproxy(procs, master, out, *signing)
        rc = _run_client(procs, "tests.integration.mavsdk_calls", CLIENT_TIMEOUT_S + 60, str(out), str(report), "flight")
        assert world.poll() is None, (tmp_path / "world.log").read_text()[-2000:]
        procs.stop(world)
    rows = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    calls = {r["call"]: r for r in rows if "outcome" in r}
    assert rc == 0 and rows and rows[-1]["call"] == "done", (rc, rows, (tmp_path / "client.log").read_text()[-2000:])
    assert len(calls) == 11 and all(r["outcome"] == "ok" for r in calls.values()), calls
    # a lost exchange is tried again once (three Python processes share two loaded cores); more
    # than two of them in one short flight is not load but a transfer that does not work
    assert sum("retried" in r for r in calls.values()) <= 2, calls
    assert calls["download_mission"]["value"] == 4 and calls["get_param_float WPNAV_SPEED after set"]["value"] == 600
    doc = json.loads(summary.read_text())
    assert doc["security"]["signing"] and doc["gcs"]["received"] > 20
    assert doc["security"]["rejected_unsigned"] == doc["security"]["rejected_bad_signature"] == 0
