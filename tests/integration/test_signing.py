"""Signed SIL sessions as separate processes on loopback: parity with `lbdsil evaluate` holds, and an
unauthenticated Zenoh peer can neither command a vehicle nor spoof telemetry. Plus the GCS
bridge's peer filter and the refusal of unsigned non-loopback endpoints.

Every process a test starts is stopped by it (also on failure); all traffic is on 127.0.0.1.
"""

import json
import os
import socket
import stat
import threading
import time

import numpy as np
import pytest
import zenoh

from policy_runtime.process import RuntimeProcessConfig
from sil.world_process import GcsBridge, WorldProcessConfig
from tests.conftest import ROOT, InThread, make_scenario
from tests.integration.procs import Procs, wait_for
from training.loading import load_policy
from wire import dialect
from wire.frames import new_parser, parse_sample
from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port
from wire.signing import Verifier, sign_outgoing
from world_model import BatchedEnv

POLICY = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")
SCENARIO = str(ROOT / "scenarios" / "paper.toml")
SLOTS = 60          # a short session: --duration (the paper artifact's layout fixes the episode length)


class Attacker(InThread):
    """A Zenoh peer without the key: publishes unsigned COMMAND_LONG NAV_LAND to vehicle 2 every
    20 ms and records vehicle 2's mode from the session's metrics. (It connects to the world only,
    and Zenoh peers do not forward for each other, so spoofed telemetry would not reach the
    runtimes here; the runtime's refusal is tested in tests/wire/test_signing.py.)"""

    def __init__(self, endpoint: str, session: str):
        self.cfg = LinkConfig(connect=(endpoint,), session=session)
        self.stop = threading.Event()
        self.sent, self.modes2 = 0, []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        m = dialect.load()
        mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
        with zenoh.open(self.cfg.zenoh_config()) as session:
            link = FrameLink(session, self.cfg)
            metrics = Inbox()
            link.subscribe(self.cfg.key("metrics"), metrics)
            while not self.stop.is_set():
                land = m.MAVLink_command_long_message(2, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
                link.publish(self.cfg.vehicle_in(2), land)
                self.sent += 1
                for _, data in metrics.drain():
                    doc = json.loads(data)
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
    with Procs(tmp) as procs:
        p = procs.start("launch", ["launch", "--scenario", SCENARIO, "--duration", str(SLOTS), "--policy", POLICY,
                                   "--out", str(run), "--status-every", "0", "--clock", "lockstep", "--airborne",
                                   "--failsafe", "0", "--port", str(port), "--session", "sig"])
        wait_for(lambda: (run / "pids.json").exists(), 60, "the launcher's pid file")
        # connect once the world listens: a peer whose first connect fails retries only after a back-off
        wait_for(lambda: _listening(port), 60, "the world's endpoint")
        with Attacker(f"tcp/127.0.0.1:{port}", "sig") as attacker:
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
    # the launcher made a private key of its own and gave it to every child through its config
    key = run / "session.key"
    assert key.stat().st_size == 32 and stat.S_IMODE(key.stat().st_mode) == 0o600
    nonces = set()
    for name in ("world.config.json", "runtime-1.config.json", "runtime-4.config.json"):
        assert json.loads((run / name).read_text())["mavlink_key"] == str(key.resolve())
        nonces.add(json.loads((run / name).read_text())["session_nonce"])
    (nonce,) = nonces                     # one per session, the same for every process of it
    assert len(nonce) == 32 and int(nonce, 16) >= 0
    assert summary["security"]["signing"] is True
    assert summary["security"]["rejected_bad_signature"] == 0 and summary["security"]["rejected_replay"] == 0
    assert all(r["signing"] and r["rejected_bad_signature"] == 0 == r["rejected_replay"]
               for r in summary["runtimes"].values())


def test_an_unauthenticated_peer_cannot_land_a_vehicle(attacked):
    summary, run, attacker = attacked
    assert attacker.sent > 20 and attacker.modes2 and "LAND" not in attacker.modes2
    assert set(attacker.modes2) == {"GUIDED"}
    assert not any("LAND" in e["text"].upper() for e in summary["events"])
    path2 = np.array(json.loads((run / "world.json").read_text())["trajectory_m"])[:, 1]
    assert np.hypot(*(path2[-1] - path2[-6])) > 10.0           # still flying its mission at the end
    assert summary["security"]["rejected_unsigned"] > 0        # the NAV_LANDs, counted by the world
    world = json.loads((run / "world.json").read_text())
    assert world["link"]["2"]["rejected_unsigned"] == summary["security"]["rejected_unsigned"]


def test_gcs_bridge_drops_datagrams_from_anyone_but_its_peer():
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    bridge = GcsBridge(f"udp:127.0.0.1:{gcs.getsockname()[1]}")
    anyone = GcsBridge(f"udp:127.0.0.1:{gcs.getsockname()[1]}", accept_any=True)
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
    bridge = GcsBridge(f"udp:127.0.0.1:{gcs.getsockname()[1]}", key=gcs_key)
    try:
        mavproxy = m.MAVLink(None, srcSystem=255, srcComponent=190)
        land = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        gcs.sendto(land.pack(mavproxy), ("127.0.0.1", bridge.port))            # unsigned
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
    with pytest.raises(ValueError, match="udp:192.0.2.1:14550 are not on loopback"):
        RuntimeProcessConfig(policy="heuristic:cycle", sysid=1, mavlink="udp:192.0.2.1:14550").validate()
    WorldProcessConfig(link=LinkConfig(listen=("tcp/127.0.0.1:7447",))).validate()   # loopback: unsigned is fine
    with pytest.raises(ValueError, match="gcs_key needs a GCS bridge"):
        WorldProcessConfig(gcs_key="some.key").validate()
