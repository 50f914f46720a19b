"""MAVLink2 signing: key files, signed round trips, and the refusals counted by cause."""

import hashlib
import os
import stat
import time

import numpy as np
import pytest

from sil.autopilot import Mode
from sil.world import World
from tests.conftest import make_scenario
from wire import dialect
from wire.frames import new_parser, parse_sample
from wire.signing import (
    NEW_STREAM_WINDOW_UNITS,
    ReplayWindow,
    Speaker,
    Verifier,
    check_exposure,
    create_key_file,
    endpoint_host,
    load_key,
    now_timestamp,
    sign_outgoing,
)

KEY = bytes(range(32))


@pytest.fixture(scope="module")
def m():
    return dialect.load()


def sender(m, key=KEY, link_id=0, sysid=255):
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=190)
    if key is not None:
        sign_outgoing(mav, key, link_id)
    return mav


def land(m, mav, target=2) -> bytes:
    return m.MAVLink_command_long_message(target, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)


def test_create_key_file_is_private_atomic_and_loads_back(tmp_path):
    path = tmp_path / "session.key"
    key = create_key_file(path)
    assert len(key) == 32 and path.read_bytes() == key
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_key(path) == key
    assert create_key_file(path) != key  # a new key replaces the old one whole
    assert [p.name for p in tmp_path.iterdir()] == ["session.key"]  # no temporary file left


def test_hex_key_files_load_and_bad_ones_are_refused_by_name(tmp_path):
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex() + "\n")
    os.chmod(hexed, 0o600)
    assert load_key(hexed) == KEY
    shared = tmp_path / "shared.key"
    shared.write_bytes(KEY)
    os.chmod(shared, 0o644)
    with pytest.raises(ValueError, match=r"shared.key: mode 0644 lets group/others read it; run `chmod 600"):
        load_key(shared)
    short = tmp_path / "short.key"
    short.write_bytes(KEY[:16])
    os.chmod(short, 0o600)
    with pytest.raises(ValueError, match=r"short.key: 16 bytes; expected 32 raw bytes or 64 hex digits"):
        load_key(short)
    with pytest.raises(ValueError, match=r"missing.key: cannot read it"):
        load_key(tmp_path / "missing.key")


def test_signature_is_the_spec_one(m):
    """First 6 bytes of SHA-256(key + header + payload + CRC + link id + timestamp)."""
    frame = land(m, sender(m, link_id=7))
    assert frame[0] == 0xFD and frame[2] & 0x01 and frame[-13] == 7
    assert frame[-6:] == hashlib.sha256(KEY + frame[:-6]).digest()[:6]
    assert abs(int.from_bytes(frame[-12:-6], "little") - now_timestamp()) < 5 * 100_000


def test_signed_frames_round_trip_and_the_rest_is_refused_by_cause(m):
    tx, parser, ver = sender(m), new_parser(m), Verifier(KEY)
    first = land(m, tx)
    msgs, bad = parse_sample(parser, m, first + land(m, tx), ver)
    assert [x.get_type() for x in msgs] == ["COMMAND_LONG"] * 2 and bad == 0 and ver.accepted == 2
    assert msgs[0].command == m.MAV_CMD_NAV_LAND and msgs[0].target_system == 2
    # unsigned, another key, a replay of a frame already accepted: dropped, counted, not "bad"
    assert parse_sample(parser, m, land(m, sender(m, key=None)), ver) == ([], 0)
    assert parse_sample(parser, m, land(m, sender(m, key=os.urandom(32))), ver) == ([], 0)
    assert parse_sample(parser, m, first, ver) == ([], 0)
    assert (ver.rejected.unsigned, ver.rejected.bad_signature, ver.rejected.replay) == (1, 1, 1)
    assert ver.rejected.as_dict() == {
        "rejected_unsigned": 1,
        "rejected_bad_signature": 1,
        "rejected_replay": 1,
        "rejected_foreign": 0,
    }
    # a changed signature is a bad one; a changed payload already fails the CRC (bad, as before)
    tampered = bytearray(land(m, tx))
    tampered[-1] ^= 0xFF
    assert parse_sample(parser, m, bytes(tampered), ver) == ([], 0) and ver.rejected.bad_signature == 2
    tampered = bytearray(land(m, tx))
    tampered[12] ^= 0xFF
    assert parse_sample(parser, m, bytes(tampered), ver) == ([], 1)
    assert len(parse_sample(parser, m, land(m, tx), ver)[0]) == 1  # genuine frames still pass
    # MAVLink1 cannot be signed
    v1 = m.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3).pack(sender(m, key=None), force_mavlink1=True)
    assert parse_sample(parser, m, v1, ver) == ([], 0) and ver.rejected.unsigned == 2


def test_a_forged_future_timestamp_does_not_poison_the_stream(m):
    """pymavlink records a stream's timestamp before checking the signature; the verifier does not."""
    ver, parser = Verifier(KEY), new_parser(m)
    forger = sender(m, key=os.urandom(32))
    forger.signing.timestamp = now_timestamp() + 10**12
    assert parse_sample(parser, m, land(m, forger), ver)[0] == [] and ver.rejected.bad_signature == 1
    assert len(parse_sample(parser, m, land(m, sender(m)), ver)[0]) == 1


def test_a_new_stream_older_than_a_minute_is_a_replay(m):
    ver, parser = Verifier(KEY), new_parser(m)
    old = sender(m)
    old.signing.timestamp = now_timestamp() - NEW_STREAM_WINDOW_UNITS - 100_000
    assert parse_sample(parser, m, land(m, old), ver)[0] == [] and ver.rejected.replay == 1
    recent = sender(m, sysid=254)
    recent.signing.timestamp = now_timestamp() - NEW_STREAM_WINDOW_UNITS // 2
    assert len(parse_sample(parser, m, land(m, recent), ver)[0]) == 1


def test_streams_are_kept_apart_by_link_system_and_component(m):
    ver, parser = Verifier(KEY), new_parser(m)
    a, b = sender(m, link_id=1), sender(m, link_id=2)
    b.signing.timestamp = a.signing.timestamp - 10  # older, but another stream
    assert len(parse_sample(parser, m, land(m, a) + land(m, b), ver)[0]) == 2


def test_verifiers_sharing_a_window_take_a_frame_once_and_a_speaker_refuses_what_was_moved(m):
    """Two keys of one process: a frame accepted on one is a replay on the other; a key whose speaker
    is link 2 refuses a genuine frame of link 1 as foreign, before it can mark the window (so the
    frame still verifies where it belongs)."""
    window = ReplayWindow()
    own, mates = Verifier(KEY, window), Verifier(KEY, window)
    parser = new_parser(m)
    frame = land(m, sender(m, link_id=1, sysid=1))
    assert len(parse_sample(parser, m, frame, own)[0]) == 1
    assert parse_sample(parser, m, frame, mates)[0] == [] and mates.rejected.replay == 1
    moved = land(m, sender(m, link_id=1, sysid=1))
    assert parse_sample(parser, m, moved, own, speaker=Speaker(link_id=2))[0] == []
    assert own.rejected.foreign == 1 and own.rejected.replay == 0
    assert parse_sample(parser, m, moved, own, speaker=Speaker(sysid=3))[0] == [] and own.rejected.foreign == 2
    assert len(parse_sample(parser, m, moved, mates, speaker=Speaker(link_id=1, sysid=1))[0]) == 1
    assert own.rejected.total() == 2 and (own.accepted, mates.accepted) == (1, 1)


def test_a_restarted_sender_continues_its_stream(m):
    """A restarted runtime or world signs from the wall clock again: newer than what it sent before."""
    ver, parser = Verifier(KEY), new_parser(m)
    assert len(parse_sample(parser, m, land(m, sender(m, link_id=3)), ver)[0]) == 1
    time.sleep(0.002)
    assert len(parse_sample(parser, m, land(m, sender(m, link_id=3)), ver)[0]) == 1 and ver.rejected.total() == 0


def test_a_signing_world_refuses_an_unsigned_land_and_obeys_a_signed_one(m):
    sc = make_scenario("uav.count=2", "uav.start_positions_m=[[0,0],[5,0]]")
    world = World(sc, airborne=True)
    world.mav.enable_signing(KEY)
    assert world.mav.signing
    world.receive(1, land(m, sender(m, key=None)))
    assert world.fleet.vehicles[1].mode == Mode.GUIDED
    stats = world.mav.links[1].stats
    assert stats.rejected_unsigned == 1 and world.mav.rejections().unsigned == 1 and stats.received == 0
    # signed, but under vehicle 1's link (its runtime's frame moved onto vehicle 2's key): foreign
    world.receive(1, land(m, sender(m, link_id=1)))
    assert world.fleet.vehicles[1].mode == Mode.GUIDED and stats.rejected_foreign == 1
    replies = world.receive(1, land(m, sender(m, link_id=2)))
    assert world.fleet.vehicles[1].mode == Mode.LAND
    ver, parser = Verifier(KEY), new_parser(m)  # the ACK is signed by vehicle 2 as link id 2
    acks, _ = parse_sample(parser, m, b"".join(replies), ver)
    assert [x.get_type() for x in acks] == ["COMMAND_ACK"] and acks[0].get_msgbuf()[-13] == 2
    for frames in world.snapshot().values():  # so is its telemetry
        assert parse_sample(parser, m, b"".join(frames), ver)[0] and ver.rejected.total() == 0


class _Brain:
    def __init__(self):
        self.fixes = []

    def on_fix(self, t_s, pos):
        self.fixes.append(pos)

    def __getattr__(self, name):  # on_battery, on_beacon, on_teammate...: ignored here
        return lambda *a, **k: None


class _Listener:
    def __getattr__(self, name):
        return lambda *a, **k: None


def test_the_runtime_refuses_spoofed_telemetry_and_counts_it(m):
    from policy_runtime.telemetry import TelemetryDecoder

    counters = {"frames_in": 0, "bad_frames": 0}
    brain = _Brain()
    dec = TelemetryDecoder(m, 2, 4, 1.0, 30000.0, brain, _Listener(), counters, Verifier(KEY))
    autopilot = sender(m, sysid=2)
    autopilot.srcComponent = 1
    spoofer = sender(m, key=None, sysid=2)
    spoofer.srcComponent = 1
    fix = m.MAVLink_local_position_ned_message(1000, 10.0, 20.0, -50.0, 0, 0, 0)
    dec.handle_sample(fix.pack(spoofer))
    assert brain.fixes == [] and counters["rejected_unsigned"] == 1 and counters["frames_in"] == 0
    dec.handle_sample(fix.pack(autopilot))
    assert brain.fixes == [[20.0, 10.0]] and counters["frames_in"] == 1
    assert counters["rejected_bad_signature"] == counters["rejected_replay"] == 0


def test_frames_the_gcs_bridge_verified_with_its_own_key_are_not_checked_again(m):
    world = World(make_scenario("uav.count=2", "uav.start_positions_m=[[0,0],[5,0]]"), airborne=True)
    world.mav.enable_signing(KEY)
    world.receive(1, land(m, sender(m, key=os.urandom(32))), verified=True)
    assert world.fleet.vehicles[1].mode == Mode.LAND and world.mav.rejections().total() == 0


def test_unsigned_worlds_accept_unsigned_frames_as_before(m):
    world = World(make_scenario("uav.count=2", "uav.start_positions_m=[[0,0],[5,0]]"), airborne=True)
    world.receive(1, land(m, sender(m, key=None)))
    assert world.fleet.vehicles[1].mode == Mode.LAND and not world.mav.signing
    assert np.isfinite(world.pos).all()


def test_non_loopback_endpoints_need_a_key_or_insecure():
    assert endpoint_host("tcp/127.0.0.1:7447") == "127.0.0.1" and endpoint_host("tcp/[::1]:7447") == "::1"
    assert endpoint_host("udpin:10.0.0.2:14550") == endpoint_host("udpout:10.0.0.2:14550") == "10.0.0.2"
    check_exposure(("tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:2"), "", False)
    with pytest.raises(ValueError, match=r"tcp/0.0.0.0:7447 are not on loopback .* --mavlink-key FILE .* --insecure"):
        check_exposure(("tcp/0.0.0.0:7447",), "", False)
    check_exposure(("tcp/0.0.0.0:7447",), "", True)
    check_exposure(("tcp/10.0.0.1:7447",), "some.key", False)


def test_a_session_nonce_gives_each_session_a_key_of_its_own():
    """Frames of a session with nonce A never verify in one with nonce B (same key file), however
    fresh their timestamps; without a nonce the key file's key is used as it is."""
    from wire import dialect
    from wire.signing import Verifier, check_session_nonce, session_key, sign_outgoing

    secret = bytes(range(32))
    a, b = "ab" * 16, "cd" * 16
    assert session_key(secret) == secret and session_key(secret, a) != session_key(secret, b) != secret
    assert len(session_key(secret, a)) == 32
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=1, srcComponent=1)
    sign_outgoing(tx, session_key(secret, a), link_id=1)
    frame = m.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(tx)
    assert Verifier(session_key(secret, a)).check(frame, 1, 1) is None
    other = Verifier(session_key(secret, b))
    assert other.check(frame, 1, 1) == "bad_signature" and other.rejected.bad_signature == 1
    for bad in ("ab", "AB" * 16, "zz" * 16):
        with pytest.raises(ValueError, match="session_nonce"):
            check_session_nonce(bad)
