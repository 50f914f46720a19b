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

Run by hand: `python -m tests.integration.test_gcs PORT REPORT` flies a world whose --gcs is
udpout:127.0.0.1:PORT and writes one JSON line per step to REPORT.
"""

from __future__ import annotations

import asyncio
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
from tests.integration.mavsdk_calls import until
from tests.integration.procs import Procs
from wire import dialect
from wire.link import free_tcp_port

SCENARIO = str(ROOT / "scenarios" / "paper.toml")
CLOCK = "x5"
"""MAVSDK keeps up with an accelerated world (its timeouts are wall time, the world answers at once)."""
CLIENT_TIMEOUT_S = 80.0
HOME_ALT_M = 488.0  # sil.vehicle.Home's default
TAKEOFF_M, GOTO_M, NORTH_M, SPEED_MPS = 30.0, 40.0, 100.0, 8.0
WPNAV_CMPS = 600.0  # set_param_float: the AUTO legs' speed
MISSION_M = 40.0  # the mission's waypoints: above home
WAYPOINTS_NE_M = ((60.0, 0.0), (60.0, 60.0), (0.0, 60.0))
FENCE_NE_M, FENCE_RADIUS_M = (-80.0, -80.0), 30.0  # an exclusion circle, away from the waypoints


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
        world = procs.start(
            "world",
            [
                "world",
                "--scenario",
                SCENARIO,
                "--clock",
                CLOCK,
                "--duration",
                "500",
                "--gcs",
                f"udpout:127.0.0.1:{udp}",
                "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--session",
                "mavsdk",
                "--summary",
                str(summary),
                "--tlog",
                str(tmp_path / "world.tlog"),
            ],
        )
        with open(tmp_path / "client.log", "w") as log:
            client = subprocess.Popen(
                [sys.executable, "-m", "tests.integration.test_gcs", str(udp), str(report)],
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        procs.procs.append(client)  # stopped with the world, whatever happens
        try:
            rc = client.wait(CLIENT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            rc = None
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
class RouterClient:
    """A pymavlink ground station (system 245) on UDP port `port`, behind MAVProxy's `--out udpout:`.
    Every wait is bounded by its own deadline."""

    def __init__(self, port: int):
        self.m = dialect.load()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a starved reader loses less
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.tx = self.m.MAVLink(None, srcSystem=245, srcComponent=190)
        self.rx = self.m.MAVLink(None)
        self.peer: tuple[str, int] | None = None
        self.vehicle_seqs: list[int] = []
        self.acks: dict[int, int] = {}
        self.sent: dict[int, int] = {}
        self.texts: list[str] = []

    def _receive(self) -> list:
        try:
            data, self.peer = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        msgs = [x for x in (self.rx.parse_buffer(data) or []) if x.get_type() != "BAD_DATA"]
        for x in msgs:
            if (x.get_srcSystem(), x.get_srcComponent()) == (1, 1):
                self.vehicle_seqs.append(x.get_seq())
                if x.get_type() == "COMMAND_ACK" and x.target_system == 245:
                    self.acks[x.command] = self.acks.get(x.command, 0) + 1
                if x.get_type() == "STATUSTEXT":
                    self.texts.append(x.text)
        return msgs

    def wait(self, what: str, pred, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for x in self._receive():
                if x.get_srcSystem() == 1 and pred(x):
                    return x
        raise AssertionError(f"through MAVProxy: no {what} within {timeout_s:g} s")

    def send(self, msg) -> None:
        assert self.peer is not None, "nothing heard from MAVProxy yet"
        self.sock.sendto(msg.pack(self.tx), self.peer)

    def request(self, msg, what: str, pred, attempts: int = 3, timeout_s: float = 4.0):
        """Send `msg` and wait for its answer, resending on silence as ground stations do: UDP through a
        router on a loaded machine can lose a datagram either way."""
        cmd = msg.command if msg.get_type() == "COMMAND_LONG" else msg.get_msgId()
        for attempt in range(attempts):
            self.send(msg)
            self.sent[cmd] = self.sent.get(cmd, 0) + 1
            try:
                return self.wait(what, pred, timeout_s)
            except AssertionError:
                if attempt == attempts - 1:
                    raise

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        return self.request(
            self.m.MAVLink_command_long_message(1, 1, cmd, 0, *p),
            f"COMMAND_ACK {cmd}",
            lambda x: x.get_type() == "COMMAND_ACK" and x.command == cmd and x.target_system == 245,
        )

    def close(self) -> None:
        self.sock.close()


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
            world = procs.start(
                "world",
                [
                    "world",
                    "--scenario",
                    SCENARIO,
                    "--clock",
                    CLOCK,
                    "--duration",
                    "300",
                    "--gcs",
                    f"udpout:127.0.0.1:{master}",
                    "--listen",
                    f"tcp/127.0.0.1:{free_tcp_port()}",
                    "--session",
                    "mavproxy",
                    "--summary",
                    str(summary),
                    "--tlog",
                    str(tmp_path / "world.tlog"),
                ],
            )
            with open(tmp_path / "mavproxy.log", "w") as log:
                router = subprocess.Popen(
                    [
                        str(Path(sys.executable).parent / "mavproxy.py"),
                        "--master",
                        f"udpin:127.0.0.1:{master}",
                        "--out",
                        f"udpout:127.0.0.1:{out}",
                        "--daemon",
                        "--non-interactive",
                    ],
                    cwd=tmp_path,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            procs.procs.append(router)  # stopped with the world, whatever happens
            try:
                client.wait("HEARTBEAT of vehicle 1", lambda x: x.get_type() == "HEARTBEAT", 30.0)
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

                def upload(timeout_s: float = 20.0):
                    """As ground stations upload: send the count, answer whichever item the vehicle asks
                    for (again, if it asks again) until its MISSION_ACK; the count is sent again only while
                    nothing was asked (a repeated count restarts the upload, as on ArduCopter). Under load
                    a copy of an item can arrive late: refused as out of sequence, the upload goes on."""
                    items = [
                        m.MAVLink_mission_item_int_message(1, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0, 473980000, 85456000, 30.0, 0)
                        for seq in (0, 1)
                    ]
                    count, asked = m.MAVLink_mission_count_message(1, 1, len(items), 0), False
                    deadline = time.monotonic() + timeout_s
                    while time.monotonic() < deadline:
                        if not asked:
                            client.send(count)
                        try:
                            x = client.wait(
                                "the vehicle's next mission message",
                                lambda x: x.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK") and x.target_system == 245,
                                4.0,
                            )
                        except AssertionError:
                            continue
                        if x.get_type() == "MISSION_ACK":
                            if x.type == m.MAV_MISSION_INVALID_SEQUENCE:  # a late copy; the vehicle asks again
                                continue
                            return x
                        asked = True
                        if 0 <= x.seq < len(items):
                            client.send(items[x.seq])
                    raise AssertionError(f"through MAVProxy: the mission upload did not end within {timeout_s:g} s")

                ack = upload()
                if ack.type != m.MAV_MISSION_ACCEPTED:
                    # the world gives an upload up after 5 re-requests 1.5 s apart in its time, 1.8 s of wall
                    # time at x5: a loaded machine can take longer to route an item both ways. A ground
                    # station then uploads again; only that reason is let through.
                    assert any("upload: no item" in t and "cancelled" in t for t in client.texts), (ack, client.texts)
                    ack = upload()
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
        world = procs.start(
            "world",
            [
                "world",
                "--scenario",
                SCENARIO,
                "--set",
                "uav.count=1",
                "--set",
                "uav.start_positions_m=[[0,0]]",
                "--clock",
                "x10",
                "--duration",
                "2000",
                "--gcs",
                f"udpout:127.0.0.1:{master}",
                "--mavlink-key",
                str(key),
                "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--session",
                "mavproxy-signed",
                "--summary",
                str(summary),
            ],
        )
        with open(tmp_path / "mavproxy.log", "w") as log:
            router = subprocess.Popen(
                [
                    str(Path(sys.executable).parent / "mavproxy.py"),
                    "--master",
                    f"udpin:127.0.0.1:{master}",
                    "--out",
                    f"udpout:127.0.0.1:{out}",
                    "--source-system",
                    "245",
                    "--source-component",
                    "190",
                    "--cmd",
                    f"module load signing; signing key {passphrase}",
                    "--daemon",
                    "--non-interactive",
                ],
                cwd=tmp_path,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        procs.procs.append(router)
        with open(tmp_path / "client.log", "w") as log:
            client = subprocess.Popen(
                [sys.executable, "-m", "tests.integration.mavsdk_calls", str(out), str(report), "flight"],
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        procs.procs.append(client)
        try:
            rc = client.wait(CLIENT_TIMEOUT_S + 60)
        except subprocess.TimeoutExpired:
            rc = None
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


# --- the client, in a process of its own ------------------------------------------------------
async def fly(port: int, out) -> None:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    def log(step: str, **data) -> None:
        out.write(json.dumps({"step": step, "t_s": round(time.monotonic() - t0, 2), **data}) + "\n")
        out.flush()

    async def step(coro, timeout_s: float = 10.0):
        return await asyncio.wait_for(coro, timeout_s)

    t0 = time.monotonic()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await step(sdk.add_any_connection(f"udpin://127.0.0.1:{port}"))

        async def system_1():
            for s in await sdk.get_systems():
                if await s.get_system_id() == 1 and await s.is_connected():
                    return s
            return None

        system = await until(system_1, 20.0, "system 1 discovered")
        log("connected", autopilot=Autopilot(int(await system.autopilot_type())).name)
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def healthy():
            h = await tel.health()
            return h if await tel.health_all_ok() and h.is_armable else None

        health = await until(healthy, 15.0, "health all OK and armable")
        gps, heading = await tel.gps_info(), await tel.heading()
        log(
            "health",
            health={k: bool(getattr(health, k)) for k in dir(health) if k.startswith("is_")},
            all_ok=await tel.health_all_ok(),
            fix=gps.fix_type.name,
            satellites=gps.num_satellites,
            heading_deg=heading.heading_deg,
        )
        home = await tel.home()

        await step(action.set_takeoff_altitude(TAKEOFF_M))
        await step(action.arm())
        await step(action.takeoff())

        async def at_height(alt_m: float):
            p = await tel.position()
            return p if abs(p.relative_altitude_m - alt_m) < 0.3 else None

        p = await until(lambda: at_height(TAKEOFF_M), 20.0, "takeoff altitude")
        log("takeoff", relative_alt_m=p.relative_altitude_m)

        await step(action.set_current_speed(SPEED_MPS))
        lat = home.latitude_deg + math.degrees(NORTH_M / 6378137.0)
        await step(action.goto_location(lat, home.longitude_deg, HOME_ALT_M + GOTO_M, 0.0))
        max_north, ground_speed = 0.0, 0.0

        async def arrived():
            nonlocal max_north, ground_speed
            pv = await tel.position_velocity_ned()
            max_north = max(max_north, pv.velocity.north_m_s)
            ground_speed = max(ground_speed, (await tel.raw_gps()).velocity_m_s)
            close = abs(pv.position.north_m - NORTH_M) < 0.5 and abs(pv.position.down_m + GOTO_M) < 0.3
            return pv if close else None

        pv = await until(arrived, 20.0, "goto_location target")
        p = await tel.position()
        log(
            "goto_location",
            north_m=pv.position.north_m,
            east_m=pv.position.east_m,
            relative_alt_m=p.relative_altitude_m,
            absolute_alt_m=p.absolute_altitude_m,
            max_north_mps=max_north,
            ground_speed_mps=ground_speed,
            heading_deg=(await tel.heading()).heading_deg,
            mode=(await tel.flight_mode()).name,
        )

        await step(action.hold())

        async def mode_is(name: str):
            return (await tel.flight_mode()).name == name

        await until(lambda: mode_is("HOLD"), 5.0, "HOLD mode")
        before = (await tel.position_velocity_ned()).position
        await asyncio.sleep(1.0)  # 5 s of the world's time
        pv = await tel.position_velocity_ned()
        drift = math.hypot(pv.position.north_m - before.north_m, pv.position.east_m - before.east_m)
        log(
            "hold",
            mode=(await tel.flight_mode()).name,
            drift_m=drift,
            speed_mps=math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s),
        )

        await step(offboard.set_position_ned(PositionNedYaw(NORTH_M, 30.0, -GOTO_M, 90.0)))
        await step(offboard.start())

        async def offboard_there():
            pv = await tel.position_velocity_ned()
            h = (await tel.heading()).heading_deg
            return pv if abs(pv.position.east_m - 30.0) < 0.3 and abs(h - 90.0) < 2.0 else None

        pv = await until(offboard_there, 15.0, "offboard position target")
        log(
            "offboard",
            east_m=pv.position.east_m,
            heading_deg=(await tel.heading()).heading_deg,
            mode=(await tel.flight_mode()).name,
        )
        await step(offboard.stop())
        await until(lambda: mode_is("HOLD"), 5.0, "HOLD after offboard stop")
        log("offboard_stop", mode=(await tel.flight_mode()).name)

        await step(action.return_to_launch())
        p = await until(lambda: at_height(80.0), 20.0, "RTL climb to the mission altitude")
        log("rtl", mode=(await tel.flight_mode()).name, relative_alt_m=p.relative_altitude_m)

        await fly_mission(system, tel, action, home, log, step, mode_is)

        await step(action.land())

        async def landed():
            return not await tel.armed() and not await tel.in_air()

        await until(landed, 25.0, "landed and disarmed")
        log("land", armed=await tel.armed(), in_air=await tel.in_air())
        log("done")
    except Exception as exc:  # the test shows the failing step
        log("error", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        sdk.destroy()


def _ne_to_latlon(home, north_m: float, east_m: float) -> tuple[float, float]:
    lat = home.latitude_deg + math.degrees(north_m / 6378137.0)
    lon = home.longitude_deg + math.degrees(east_m / (6378137.0 * math.cos(math.radians(home.latitude_deg))))
    return lat, lon


async def fly_mission(system, tel, action, home, log, step, mode_is) -> None:
    """Params, a MissionRaw upload / download, the mission flown in AUTO at WPNAV_SPEED, a geofence that
    refuses a goto, the mission cleared."""
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point
    from mavsdk.plugins.mission_raw import MissionItem

    param, mission, geofence = ParamAsync(system), MissionRawAsync(system), GeofenceAsync(system)
    await step(param.set_param_float("WPNAV_SPEED", WPNAV_CMPS))
    wpnav = await step(param.get_param_float("WPNAV_SPEED"))
    try:  # physics: the echo keeps the value, MAVSDK reports an error
        await step(param.set_param_float("LBD_RADIUS", 5.0), 15.0)
        read_only_error = ""
    except Exception as exc:
        read_only_error = f"{type(exc).__name__}: {exc}"
    log("params", wpnav_speed=wpnav, read_only_error=read_only_error, lbd_radius=await step(param.get_param_float("LBD_RADIUS")))

    rel, nav = 6, 16  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT
    hx, hy = int(round(home.latitude_deg * 1e7)), int(round(home.longitude_deg * 1e7))
    items = [
        MissionItem(0, 0, nav, 0, 1, 0.0, 0.0, 0.0, 0.0, hx, hy, 0.0, 0),  # ArduPilot's item 0: home
        MissionItem(1, rel, 22, 1, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, TAKEOFF_M, 0),
    ]  # NAV_TAKEOFF (flying: done)
    for k, (n, e) in enumerate(WAYPOINTS_NE_M):
        lat, lon = _ne_to_latlon(home, n, e)
        items.append(
            MissionItem(
                2 + k, rel, nav, 0, 1, 0.0, 0.0, 0.0, float("nan"), int(round(lat * 1e7)), int(round(lon * 1e7)), MISSION_M, 0
            )
        )
    items.append(MissionItem(5, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0))  # NAV_RETURN_TO_LAUNCH
    await step(mission.upload_mission(items))
    got = await step(mission.download_mission())

    def key(it):
        return [it.seq, it.frame, it.command, it.x, it.y, round(it.z, 3)]

    log("mission_upload", uploaded=[key(it) for it in items], downloaded=[key(it) for it in got])

    await step(mission.start_mission())
    await until(lambda: mode_is("MISSION"), 5.0, "MISSION (AUTO) mode")
    targets = [_ne_to_latlon(home, n, e) for n, e in WAYPOINTS_NE_M]
    visited, max_speed, current_max, total = [False] * 3, 0.0, 0, 0

    async def finished():
        nonlocal max_speed, current_max, total
        pv = await tel.position_velocity_ned()
        for k, (n, e) in enumerate(WAYPOINTS_NE_M):
            visited[k] |= math.hypot(pv.position.north_m - n, pv.position.east_m - e) < 1.0
        max_speed = max(max_speed, math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s))
        progress = await mission.mission_progress()
        current_max, total = max(current_max, progress.current), progress.total
        return await mission.is_mission_finished()

    await until(finished, 30.0, "mission finished")
    log(
        "mission_flown",
        finished=True,
        visited=visited,
        max_speed_mps=max_speed,
        progress_current_max=current_max,
        progress_total=total,
        mode=(await tel.flight_mode()).name,
        waypoints=targets,
    )

    lat, lon = _ne_to_latlon(home, *FENCE_NE_M)
    circle = Circle(Point(lat, lon), FENCE_RADIUS_M, FenceType.EXCLUSION)
    await step(geofence.upload_geofence(GeofenceData([], [circle])))
    try:
        await step(action.goto_location(lat, lon, HOME_ALT_M + MISSION_M, 0.0))
        inside = "accepted"
    except Exception as exc:
        inside = f"{type(exc).__name__}: {exc}"
    lat2, lon2 = _ne_to_latlon(home, FENCE_NE_M[0], FENCE_NE_M[1] + 3 * FENCE_RADIUS_M)
    await step(action.goto_location(lat2, lon2, HOME_ALT_M + MISSION_M, 0.0))
    log("geofence", goto_inside_exclusion=inside, goto_outside_ok=True)

    await step(mission.clear_mission())
    try:
        left: int | str = len(await step(mission.download_mission()))
    except Exception as exc:  # MAVSDK may call an empty list an error
        left = f"{type(exc).__name__}: {exc}"
    log("mission_clear", downloaded=left)
    await step(geofence.clear_geofence())


if __name__ == "__main__":
    with open(sys.argv[2], "w") as report:
        asyncio.run(fly(int(sys.argv[1]), report))
