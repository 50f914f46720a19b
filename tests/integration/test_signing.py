"""Signed SIL sessions as separate processes on loopback: parity with `lbdsil evaluate` holds, and an
unauthenticated Zenoh peer can neither command a vehicle nor spoof telemetry. Plus the GCS
bridge's peer filter and the refusal of unsigned non-loopback endpoints.

Every process a test starts is stopped by it (also on failure); all traffic is on 127.0.0.1.
"""

import json
import os
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from policy_runtime.process import RuntimeProcessConfig
from sil.gcs_bridge import GcsBridge
from sil.world_process import WorldProcessConfig
from tests.conftest import ROOT, InThread, make_scenario
from tests.integration.procs import Procs, wait_for
from training.loading import load_policy
from wire import dialect
from wire.frames import new_parser, parse_sample
from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port
from wire.signing import SESSION_NONCE_BYTES, Verifier, create_key_file, session_key, sign_outgoing
from world_model import BatchedEnv

POLICY = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")
SCENARIO = str(ROOT / "scenarios" / "paper.toml")
SLOTS = 60  # a short session: --duration (the paper artifact's layout fixes the episode length)


class Attacker(InThread):
    """A Zenoh peer on the session's router without the session key. It holds the key file of
    another session (frames recorded there are frames signed with the same secret under another
    nonce) and, every 20 ms:
      - sends vehicle 2 an unsigned NAV_LAND, and one signed as in another session;
      - moves what it hears between keys: vehicle 2's frames (a second old) onto vehicle 1's key and
        vehicle 3's fleet key, its fleet copies onto its own key, runtime 1's commands onto vehicle
        2's input, and puts each back on its own key (replays);
      - puts a fix of vehicle 2 from another session on vehicle 2's keys;
      - puts runtime statuses and clock ticks that are not sealed;
    and once puts a burst of keyless junk on every vehicle key. It records vehicle 2's mode from the
    session's metrics."""

    JUNK_PUTS = 2_000

    def __init__(self, endpoint: str, session: str, secret: bytes):
        self.cfg = LinkConfig(mode="client", connect=(endpoint,), session=session)
        self.old_key = session_key(secret, os.urandom(SESSION_NONCE_BYTES).hex())
        self.stop = threading.Event()
        self.sent, self.modes2 = 0, []
        self.moved = {"out2->out1": 0, "out2->fleet3": 0, "fleet2->out2": 0, "in1->in2": 0, "replays": 0}
        self.junk = self.slot = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        m, k = dialect.load(), self.cfg
        mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
        old_runtime = m.MAVLink(None, srcSystem=192, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER)
        sign_outgoing(old_runtime, self.old_key, link_id=2)
        old_vehicle = m.MAVLink(None, srcSystem=2, srcComponent=1)
        sign_outgoing(old_vehicle, self.old_key, link_id=2)
        heard: dict[str, list[bytes]] = {k.vehicle_out(2): [], k.vehicle_fleet(2): [], k.vehicle_in(1): []}
        with zenoh.open(self.cfg.zenoh_config()) as session:
            link = FrameLink(session, self.cfg)
            metrics, inbox = Inbox(), Inbox()
            link.subscribe(k.key("metrics"), metrics)
            for key in heard:
                link.subscribe(key, inbox)
            while not self.stop.is_set():
                land = m.MAVLink_command_long_message(2, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
                link.publish(k.vehicle_in(2), land.pack(mav))
                link.publish(k.vehicle_in(2), land.pack(old_runtime))
                fix = m.MAVLink_local_position_ned_message(1000, 300.0, 300.0, -80.0, 0, 0, 0)
                link.publish(k.vehicle_out(2), fix.pack(old_vehicle))
                link.publish(k.vehicle_fleet(2), fix.pack(old_vehicle))
                self.sent += 1
                for key, data in inbox.drain():
                    heard[key].append(data)
                for src, dst, name in (
                    (k.vehicle_out(2), k.vehicle_out(1), "out2->out1"),
                    (k.vehicle_out(2), k.vehicle_fleet(3), "out2->fleet3"),
                    (k.vehicle_fleet(2), k.vehicle_out(2), "fleet2->out2"),
                    (k.vehicle_in(1), k.vehicle_in(2), "in1->in2"),
                ):
                    if heard[src]:
                        old = heard[src][max(0, len(heard[src]) - 50)]
                        link.publish(dst, old)
                        link.publish(src, old)
                        self.moved[name] += 1
                        self.moved["replays"] += 1
                for u in (1, 2, 3, 4):
                    link.publish(k.key("runtime", u, "status"), json.dumps({"phase": "ready", "slot": 0}).encode())
                link.publish(k.key("clock"), json.dumps({"slot": 10**6, "clock": "lockstep"}).encode())
                if self.slot >= 20 and not self.junk:  # the mission is under way: a burst of keyless junk
                    keys = [k.vehicle_in(u) for u in (1, 2, 3, 4)] + [k.vehicle_out(u) for u in (1, 2, 3, 4)]
                    for i in range(self.JUNK_PUTS):
                        link.publish(keys[i % len(keys)], os.urandom(40 + i % 60))
                        self.junk += 1
                for _, data in metrics.drain():
                    doc = json.loads(data)
                    self.slot = max(self.slot, int(doc.get("slot", 0)))
                    self.modes2 += [v["mode"] for v in doc.get("uavs", []) if v["sysid"] == 2]
                time.sleep(0.02)
            link.close()


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def reference():
    """What `lbdsil evaluate` flies (the env, seed 0) over the first SLOTS slots: the episode stats
    of its accumulator at that point and the trajectory."""
    sc = make_scenario()
    policy = load_policy(POLICY, sc)
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy.reset(env)
    paths = [env.world.uav_pos_m[0].copy()]
    for _ in range(SLOTS):
        res = env.step(policy.act(env, res))
        paths.append(env.world.uav_pos_m[0].copy())
    return env.metrics.stats(env.world, sc.uav.capacity_j).to_dict(), np.array(paths)


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """A signed lockstep session (`lbdsil launch`, its own session key) with an attacker on the network."""
    tmp = tmp_path_factory.mktemp("signed")
    run = tmp / "run"
    port = free_tcp_port()
    router = f"tcp/127.0.0.1:{port}"
    key = tmp / "fleet.key"
    secret = create_key_file(key)
    with Procs(tmp) as procs:
        # every process meets at a router, the attacker too: it reaches the runtimes, not just the world
        procs.start("router", ["router", "--listen", router, "--status-every", "0"])
        wait_for(lambda: _listening(port), 30, "the router")
        with Attacker(router, "sig", secret) as attacker:
            p = procs.start(
                "launch",
                [
                    "launch",
                    "--scenario",
                    SCENARIO,
                    "--duration",
                    str(SLOTS),
                    "--policy",
                    POLICY,
                    "--out",
                    str(run),
                    "--status-every",
                    "0",
                    "--clock",
                    "lockstep",
                    "--airborne",
                    "--failsafe",
                    "0",
                    "--router",
                    router,
                    "--session",
                    "sig",
                    "--mavlink-key",
                    str(key),
                ],
            )
            assert p.wait(180) == 0, (tmp / "launch.log").read_text()[-2000:]
    return json.loads((run / "summary.json").read_text()), run, attacker


def test_signed_lockstep_session_still_equals_evaluate(attacked, reference):
    summary, run, _ = attacked
    stats, paths = reference
    assert summary["peak_aoi_s"] == stats["peak_aoi_s"]
    assert summary["mean_aoi_s"] == pytest.approx(stats["mean_aoi_s"], abs=1e-9)
    assert summary["dead_uavs"] == stats["dead_uavs"] and summary["collisions"] == stats["collisions"]
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == SLOTS
    world = json.loads((run / "world.json").read_text())
    np.testing.assert_array_equal(np.array(world["trajectory_m"]), paths.round(6))
    assert all(code == 0 for code in summary["exit_codes"].values())
    # the key file given went to every child through its config, with one nonce for the session
    key = run.parent / "fleet.key"
    nonces = set()
    for name in ("world.config.json", "runtime-1.config.json", "runtime-4.config.json"):
        assert json.loads((run / name).read_text())["mavlink_key"] == str(key)
        nonces.add(json.loads((run / name).read_text())["session_nonce"])
    (nonce,) = nonces  # one per session, the same for every process of it
    assert len(nonce) == 32 and int(nonce, 16) >= 0
    assert summary["security"]["signing"] is True and all(r["signing"] for r in summary["runtimes"].values())


def test_frames_moved_between_keys_or_from_another_session_are_refused_and_counted(attacked):
    """Nothing of what the attacker moved, replayed or brought from another session was taken (the
    flight equals evaluate, above); here, that each was refused for its cause, where it arrived."""
    summary, run, attacker = attacked
    assert min(attacker.moved.values()) > 20, attacker.moved
    world = json.loads((run / "world.json").read_text())
    in2, in1 = world["link"]["2"], world["link"]["1"]
    assert in2["rejected_foreign"] > 0 and in1["rejected_foreign"] == 0  # runtime 1's commands on vehicle 2's key
    assert in1["rejected_replay"] > 0  # ... and again on its own
    assert in2["rejected_bad_signature"] > 0 and in2["rejected_unsigned"] > 0  # the NAV_LANDs of both kinds
    rt1, rt2, rt3 = (summary["runtimes"][k] for k in ("1", "2", "3"))
    assert rt1["rejected_foreign"] > 0  # vehicle 2's frames on vehicle 1's key
    assert rt2["rejected_foreign"] > 0  # its fleet copies on its own key
    assert rt2["rejected_replay"] > 0 and rt2["rejected_bad_signature"] > 0  # its own, again; another session's fixes
    assert rt3["rejected_foreign"] == 0 == rt3["rejected_bad_signature"]  # nothing was put on vehicle 3's key
    for r in summary["runtimes"].values():
        # the teammate feed: vehicle 2's own frames on vehicle 3's fleet key, replays, another session's fixes
        feed = r["teammate_feed"]
        assert feed["rejected_foreign"] > 0 and feed["rejected_replay"] > 0 and feed["rejected_bad_signature"] > 0
        assert r["bad_clock"] > 0  # the unsealed ticks
    assert summary["security"]["status_rejected"]["unsigned"] > 0


def test_a_burst_of_keyless_junk_displaces_no_genuine_frame(attacked):
    summary, run, attacker = attacked
    assert attacker.junk == Attacker.JUNK_PUTS
    world = json.loads((run / "world.json").read_text())
    mav_in = world["inbox"]["mav_in"]
    junk_pieces = sum(
        n for cause, n in mav_in["rejected"].items() if cause not in ("unsigned", "bad_signature", "replay", "foreign")
    )
    assert junk_pieces + mav_in["dropped_unscreened"] >= Attacker.JUNK_PUTS // 2  # all of it came and was counted
    assert mav_in["dropped_full"] == mav_in["dropped_unscreened"]
    for r in summary["runtimes"].values():
        assert r["inbox"]["dropped_full"] == r["inbox"].get("dropped_unscreened", 0)


def test_an_unauthenticated_peer_cannot_land_a_vehicle(attacked):
    summary, run, attacker = attacked
    assert attacker.sent > 20 and attacker.modes2 and "LAND" not in attacker.modes2
    assert set(attacker.modes2) == {"GUIDED"}
    assert not any("LAND" in e["text"].upper() for e in summary["events"])
    path2 = np.array(json.loads((run / "world.json").read_text())["trajectory_m"])[:, 1]
    assert np.hypot(*(path2[-1] - path2[-6])) > 10.0  # still flying its mission at the end
    assert summary["security"]["rejected_unsigned"] > 0  # the NAV_LANDs, counted by the world
    world = json.loads((run / "world.json").read_text())
    # every unsigned frame counted once, where it came: vehicle 2's NAV_LANDs (and what of the junk burst
    # happened to parse as an unsigned frame on any vehicle's key)
    assert sum(link["rejected_unsigned"] for link in world["link"].values()) == summary["security"]["rejected_unsigned"]
    assert world["link"]["2"]["rejected_unsigned"] >= min(attacker.sent, summary["slots"])


def test_gcs_bridge_drops_datagrams_from_anyone_but_its_peer():
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    bridge = GcsBridge(f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
    anyone = GcsBridge(f"udpout:127.0.0.1:{gcs.getsockname()[1]}", accept_any=True)
    try:
        other.sendto(b"from elsewhere", ("127.0.0.1", bridge.port))
        gcs.sendto(b"from the gcs", ("127.0.0.1", bridge.port))
        other.sendto(b"from elsewhere", ("127.0.0.1", anyone.port))
        got: list[bytes] = []
        wait_for(lambda: got.extend(bridge.receive()) or (got and bridge.rejected_peer), 5, "both datagrams")
        assert got == [b"from the gcs"] and bridge.rejected_peer == 1 and bridge.received == 1
        assert wait_for(lambda: anyone.receive(), 5, "the accepted datagram") == [b"from elsewhere"]
        assert anyone.rejected_peer == 0
    finally:
        for closable in (gcs, other, bridge, anyone):
            closable.close()


def test_gcs_bridge_with_a_gcs_key_passes_only_frames_signed_with_it_and_signs_what_it_sends():
    m = dialect.load()
    gcs_key = os.urandom(32)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(5.0)
    bridge = GcsBridge(f"udpout:127.0.0.1:{gcs.getsockname()[1]}", key=gcs_key)
    try:
        mavproxy = m.MAVLink(None, srcSystem=255, srcComponent=190)
        land = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        gcs.sendto(land.pack(mavproxy), ("127.0.0.1", bridge.port))  # unsigned
        sign_outgoing(mavproxy, gcs_key)
        signed = land.pack(mavproxy)
        gcs.sendto(signed, ("127.0.0.1", bridge.port))
        got: list[bytes] = []
        wait_for(lambda: got.extend(bridge.receive()) or (got and bridge.verifier.rejected.unsigned), 5, "both frames")
        assert got == [signed] and bridge.verified
        assert bridge.summary()["rejected_unsigned"] == 1 and bridge.summary()["signing"]
        # a vehicle frame (signed with the session key or not) reaches the GCS signed with the GCS key
        vehicle = m.MAVLink(None, srcSystem=1, srcComponent=1)
        sign_outgoing(vehicle, os.urandom(32), link_id=1)
        for mav in (vehicle, m.MAVLink(None, srcSystem=2, srcComponent=1)):
            bridge.send(m.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3).pack(mav))
        check, parser = Verifier(gcs_key), new_parser(m)
        for _ in range(2):
            msgs, bad = parse_sample(parser, m, gcs.recv(65535), check)
            assert [x.get_type() for x in msgs] == ["HEARTBEAT"] and bad == 0
        assert check.rejected.total() == 0
    finally:
        gcs.close()
        bridge.close()


def test_unsigned_non_loopback_endpoints_are_refused_unless_insecure():
    exposed = LinkConfig(listen=("tcp/0.0.0.0:7447",))
    with pytest.raises(ValueError, match="not on loopback and no --mavlink-key is given.*--insecure"):
        WorldProcessConfig(link=exposed).validate()
    WorldProcessConfig(link=exposed, insecure=True).validate()
    with pytest.raises(ValueError, match="udpin:192.0.2.1:14550 are not on loopback"):
        RuntimeProcessConfig(policy="heuristic:cycle", sysid=1, mavlink="udpin:192.0.2.1:14550").validate()
    WorldProcessConfig(link=LinkConfig(listen=("tcp/127.0.0.1:7447",))).validate()  # loopback: unsigned is fine
    with pytest.raises(ValueError, match="gcs_key needs a GCS bridge"):
        WorldProcessConfig(gcs_key="some.key").validate()


@pytest.mark.parametrize("trusted", [False, True])
def test_a_local_gcs_that_cannot_sign_commands_a_signed_world_only_with_gcs_unsigned(tmp_path, trusted):
    """A signed `lbdsil world` with a GCS bridge on loopback: an unsigned DO_SET_MODE LOITER from the
    GCS (MAVSDK cannot sign) is refused, unless `--gcs-unsigned`, which hands it on and counts it."""
    from wire.signing import create_key_file

    key = tmp_path / "session.key"
    create_key_file(key)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(1.0)
    summary = tmp_path / "world.json"
    m = dialect.load()
    mav, rx = m.MAVLink(None, srcSystem=255, srcComponent=190), m.MAVLink(None)
    try:
        with Procs(tmp_path) as procs:
            world = procs.start(
                "world",
                [
                    "world",
                    "--scenario",
                    SCENARIO,
                    "--clock",
                    "x5",
                    "--airborne",
                    "--duration",
                    "40",  # simulated: 8 s of wall time at x5, counted from the world's start
                    "--listen",
                    f"tcp/127.0.0.1:{free_tcp_port()}",
                    "--mavlink-key",
                    str(key),
                    "--gcs",
                    f"udpout:127.0.0.1:{gcs.getsockname()[1]}",
                    "--summary",
                    str(summary),
                    *(["--gcs-unsigned"] if trusted else []),
                ],
            )
            bridge, acks, deadline, heard = None, [], time.monotonic() + 30.0, None
            while time.monotonic() < deadline and not acks:
                try:
                    data, bridge = gcs.recvfrom(65535)
                except OSError:
                    continue
                heard = heard or time.monotonic()
                acks += [
                    x
                    for x in (rx.parse_buffer(data) or [])
                    if x.get_type() == "COMMAND_ACK" and x.command == m.MAV_CMD_DO_SET_MODE
                ]
                # after 1 s of telemetry: timed from the world's first packet, not from the test's
                # start (a world that started fast had ended before a send timed from the start)
                if time.monotonic() > heard + 1.0:
                    gcs.sendto(
                        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0).pack(mav), bridge
                    )
            assert world.wait(60) == 0, (tmp_path / "world.log").read_text()[-2000:]
    finally:
        gcs.close()
    doc = json.loads(summary.read_text())
    if trusted:
        assert acks and acks[0].result == m.MAV_RESULT_ACCEPTED
        assert doc["gcs"]["unsigned_trusted"] > 0
    else:
        assert not acks and doc["security"]["rejected_unsigned"] > 0 and "unsigned_trusted" not in doc["gcs"]


def test_gcs_unsigned_is_refused_for_a_gcs_off_loopback_or_with_a_gcs_key():
    with pytest.raises(ValueError, match="udpout:192.0.2.7:14550 is not on loopback"):
        WorldProcessConfig(gcs="udpout:192.0.2.7:14550", gcs_unsigned=True).validate()
    with pytest.raises(ValueError, match="gcs_unsigned needs a GCS bridge"):
        WorldProcessConfig(gcs_unsigned=True).validate()
    from lbdsil.cli import main

    assert main(["launch", "--gcs", "udpout:192.0.2.7:14550", "--gcs-unsigned", "--policy", "heuristic:cycle"]) == 2
