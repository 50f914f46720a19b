"""A real ground-station client against `lbdsil world --gcs`, and the GCS bridge's own link rules.

MAVSDK (the native library of pip `mavsdk`, in a process of its own so that nothing it does can
hang the test run) discovers a vehicle, waits for the health MAVSDK's examples wait for, arms,
takes off, flies to a latitude/longitude 100 m north at an altitude above mean sea level, holds,
flies an offboard position target, returns and lands. Loopback only; the world and the client are
processes this test starts and always stops; every step of the client is bounded in time.

Run by hand: `python -m tests.integration.test_gcs PORT REPORT` flies a world whose --gcs is
udp:127.0.0.1:PORT and writes one JSON line per step to REPORT.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sil.world_process import GcsBridge
from tests.conftest import ROOT
from tests.integration.procs import Procs
from wire import dialect
from wire.link import free_tcp_port

SCENARIO = str(ROOT / "scenarios" / "paper.toml")
CLOCK = "x5"
"""MAVSDK keeps up with an accelerated world (its timeouts are wall time, the world answers at once)."""
CLIENT_TIMEOUT_S = 75.0
HOME_ALT_M = 488.0            # sil.vehicle.Home's default
TAKEOFF_M, GOTO_M, NORTH_M, SPEED_MPS = 30.0, 40.0, 100.0, 8.0


# --- the bridge's link rules, without processes -----------------------------------------------
def _receiver() -> socket.socket:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    return rx


def _frames(m, tx):
    return [m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3).pack(tx),
            m.MAVLink_lbdsil_sensor_beacon_message(0, 7, 1.0, 2.0, 3.0, 0, 0).pack(tx),
            m.MAVLink_sys_status_message(1, 2, 3, 0, 16000, -1, 60, 0, 0, 0, 0, 0, 0).pack(tx)]


def test_the_gcs_link_numbers_its_own_frames_and_leaves_the_beacons_out():
    m = dialect.load()
    rx = _receiver()
    bridge = GcsBridge(f"udp:127.0.0.1:{rx.getsockname()[1]}")
    try:
        tx = m.MAVLink(None, srcSystem=1, srcComponent=1)
        tx.seq = 200                           # the world's own numbering, gaps and all, is not the link's
        for frame in _frames(m, tx) * 3:
            bridge.send(frame)
        parser = m.MAVLink(None)
        got = [msg for _ in range(6) for msg in parser.parse_buffer(rx.recvfrom(4096)[0]) or []]
        assert [x.get_type() for x in got] == ["HEARTBEAT", "SYS_STATUS"] * 3
        assert [x.get_seq() for x in got] == list(range(6))      # no gap: a lossless link shows no loss
        assert bridge.summary()["beacons_left_out"] == 3
        beacons = GcsBridge(f"udp:127.0.0.1:{rx.getsockname()[1]}", beacons=True)    # --gcs-beacons
        beacons.send(_frames(m, tx)[1])
        assert parser.parse_buffer(rx.recvfrom(4096)[0])[0].get_type() == "LBDSIL_SENSOR_BEACON"
        beacons.close()
    finally:
        bridge.close()
        rx.close()


def test_a_mavlink1_ground_station_is_answered_in_mavlink1_until_it_speaks_mavlink2():
    m = dialect.load()
    rx = _receiver()
    bridge = GcsBridge(f"udp:127.0.0.1:{rx.getsockname()[1]}")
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
        assert first[0] == second[0] == 0xFE                      # MAVLink1; the beacon has no MAVLink1 form
        from pymavlink.dialects.v10 import common as mavlink1
        parsed = mavlink1.MAVLink(None).parse_buffer(first + second)
        assert [(x.get_type(), x.get_seq()) for x in parsed] == [("HEARTBEAT", 0), ("SYS_STATUS", 1)]
        rx.sendto(hb.pack(gcs), ("127.0.0.1", bridge.port))       # MAVLink2 heard: MAVLink2 from now on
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
    udp = free_tcp_port()                  # a free port number for the GCS's UDP socket
    report, summary = tmp_path / "mavsdk.jsonl", tmp_path / "world.json"
    started = time.monotonic()
    with Procs(tmp_path) as procs:
        world = procs.start("world", ["world", "--scenario", SCENARIO, "--clock", CLOCK, "--duration", "500",
                                      "--gcs", f"udp:127.0.0.1:{udp}", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}",
                                      "--session", "mavsdk", "--summary", str(summary)])
        with open(tmp_path / "client.log", "w") as log:
            client = subprocess.Popen([sys.executable, "-m", "tests.integration.test_gcs", str(udp), str(report)],
                                      cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.procs.append(client)         # stopped with the world, whatever happens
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
    goto = steps["goto_location"]               # 100 m north at 528 m AMSL = 40 m above home
    assert goto["north_m"] == pytest.approx(NORTH_M, abs=1.0) and abs(goto["east_m"]) < 1.0
    assert goto["relative_alt_m"] == pytest.approx(GOTO_M, abs=0.5)
    assert goto["absolute_alt_m"] == pytest.approx(HOME_ALT_M + GOTO_M, abs=0.5)
    assert goto["max_north_mps"] == pytest.approx(SPEED_MPS, abs=0.3)        # set_current_speed(8) was flown
    assert goto["heading_deg"] == pytest.approx(0.0, abs=2.0) or goto["heading_deg"] == pytest.approx(360.0, abs=2.0)
    assert goto["ground_speed_mps"] == pytest.approx(SPEED_MPS, abs=0.3)    # GPS_RAW_INT while flying
    hold = steps["hold"]
    assert hold["mode"] == "HOLD" and hold["drift_m"] < 0.1 and hold["speed_mps"] < 0.1
    offboard = steps["offboard"]
    assert offboard["east_m"] == pytest.approx(30.0, abs=0.5) and offboard["heading_deg"] == pytest.approx(90.0, abs=3.0)
    assert steps["offboard_stop"]["mode"] == "HOLD"
    assert steps["rtl"]["mode"] == "RETURN_TO_LAUNCH" and steps["rtl"]["relative_alt_m"] > 79.0
    assert steps["land"]["armed"] is False and steps["land"]["in_air"] is False

    world_summary = json.loads(summary.read_text())
    gcs = world_summary["gcs"]
    assert gcs["received"] > 0 and gcs["sent"] > 0 and gcs["beacons_left_out"] > 0 and gcs["rejected_peer"] == 0
    assert world_summary["link"]["1"]["bad_frames"] == 0


# --- the client, in a process of its own ------------------------------------------------------
async def _until(probe, timeout_s: float, what: str):
    """Poll the async `probe` until it returns something truthy; TimeoutError naming `what`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = await asyncio.wait_for(probe(), timeout_s)
        if got:
            return got
        await asyncio.sleep(0.05)
    raise TimeoutError(f"{what} (after {timeout_s:g} s)")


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
        system = await _until(system_1, 20.0, "system 1 discovered")
        log("connected", autopilot=Autopilot(int(await system.autopilot_type())).name)
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def healthy():
            h = await tel.health()
            return h if await tel.health_all_ok() and h.is_armable else None
        health = await _until(healthy, 15.0, "health all OK and armable")
        gps, heading = await tel.gps_info(), await tel.heading()
        log("health", health={k: bool(getattr(health, k)) for k in dir(health) if k.startswith("is_")},
            all_ok=await tel.health_all_ok(), fix=gps.fix_type.name, satellites=gps.num_satellites,
            heading_deg=heading.heading_deg)
        home = await tel.home()

        await step(action.set_takeoff_altitude(TAKEOFF_M))
        await step(action.arm())
        await step(action.takeoff())

        async def at_height(alt_m: float):
            p = await tel.position()
            return p if abs(p.relative_altitude_m - alt_m) < 0.3 else None
        p = await _until(lambda: at_height(TAKEOFF_M), 20.0, "takeoff altitude")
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
        pv = await _until(arrived, 20.0, "goto_location target")
        p = await tel.position()
        log("goto_location", north_m=pv.position.north_m, east_m=pv.position.east_m,
            relative_alt_m=p.relative_altitude_m, absolute_alt_m=p.absolute_altitude_m, max_north_mps=max_north,
            ground_speed_mps=ground_speed, heading_deg=(await tel.heading()).heading_deg,
            mode=(await tel.flight_mode()).name)

        await step(action.hold())

        async def mode_is(name: str):
            return (await tel.flight_mode()).name == name
        await _until(lambda: mode_is("HOLD"), 5.0, "HOLD mode")
        before = (await tel.position_velocity_ned()).position
        await asyncio.sleep(1.0)                                    # 5 s of the world's time
        pv = await tel.position_velocity_ned()
        drift = math.hypot(pv.position.north_m - before.north_m, pv.position.east_m - before.east_m)
        log("hold", mode=(await tel.flight_mode()).name, drift_m=drift,
            speed_mps=math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s))

        await step(offboard.set_position_ned(PositionNedYaw(NORTH_M, 30.0, -GOTO_M, 90.0)))
        await step(offboard.start())

        async def offboard_there():
            pv = await tel.position_velocity_ned()
            h = (await tel.heading()).heading_deg
            return pv if abs(pv.position.east_m - 30.0) < 0.3 and abs(h - 90.0) < 2.0 else None
        pv = await _until(offboard_there, 15.0, "offboard position target")
        log("offboard", east_m=pv.position.east_m, heading_deg=(await tel.heading()).heading_deg,
            mode=(await tel.flight_mode()).name)
        await step(offboard.stop())
        await _until(lambda: mode_is("HOLD"), 5.0, "HOLD after offboard stop")
        log("offboard_stop", mode=(await tel.flight_mode()).name)

        await step(action.return_to_launch())
        p = await _until(lambda: at_height(80.0), 20.0, "RTL climb to the mission altitude")
        log("rtl", mode=(await tel.flight_mode()).name, relative_alt_m=p.relative_altitude_m)

        await step(action.land())

        async def landed():
            return not await tel.armed() and not await tel.in_air()
        await _until(landed, 25.0, "landed and disarmed")
        log("land", armed=await tel.armed(), in_air=await tel.in_air())
        log("done")
    except Exception as exc:       # the test shows the failing step
        log("error", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        sdk.destroy()


if __name__ == "__main__":
    with open(sys.argv[2], "w") as report:
        asyncio.run(fly(int(sys.argv[1]), report))
