"""Zenoh link on loopback: real sessions, explicit endpoints, no multicast, always closed."""

import argparse
import json
import time
from pathlib import Path

import pytest
import zenoh

from wire.link import MAVLINK_ENCODING, FrameLink, Inbox, LinkConfig, free_tcp_port


def wait_for(inbox, n, timeout_s=5.0):
    got, deadline = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += inbox.drain()
        time.sleep(0.01)
    return got


def test_vehicle_frames_cross_two_loopback_sessions():
    port = free_tcp_port()
    world_cfg = LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="t1")
    rt_cfg = LinkConfig(connect=(f"tcp/127.0.0.1:{port}",), session="t1")
    with zenoh.open(world_cfg.zenoh_config()) as a, zenoh.open(rt_cfg.zenoh_config()) as b:
        world, runtime = FrameLink(a, world_cfg), FrameLink(b, rt_cfg)
        inbox = Inbox()
        runtime.subscribe(rt_cfg.vehicle_out(2), inbox)
        other = Inbox()
        runtime.subscribe(rt_cfg.vehicle_out(3), other)
        time.sleep(0.3)  # let the subscription reach the other peer
        deadline = time.monotonic() + 5.0
        got = []
        while len(got) < 3 and time.monotonic() < deadline:
            world.publish(world_cfg.vehicle_out(2), b"\xfd" + bytes([len(got)]))
            got += wait_for(inbox, 1, 0.2)
        assert [k for k, _ in got[:3]] == ["lbdsil/t1/uav/2/mav/out"] * 3
        assert other.drain() == []
        world.close()
        runtime.close()


def test_inbox_drops_oldest_when_full():
    box = Inbox(maxlen=3)
    for i in range(5):
        box.push(i)
    assert box.drain() == [2, 3, 4] and box.dropped == 2 and box.drain() == []


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mode": "mesh"}, "mode = 'mesh'"),
        ({"listen": ("127.0.0.1:7447",)}, "expected <proto>/<address>"),
        ({"session": "a/b"}, "session = 'a/b'"),
        ({"mode": "client"}, "client mode needs at least one connect endpoint"),
    ],
)
def test_bad_link_config_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LinkConfig(**kwargs).validate()


def test_key_expressions():
    cfg = LinkConfig(prefix="lbdsil", session="s")
    assert cfg.vehicle_in(4) == "lbdsil/s/uav/4/mav/in" and cfg.key("clock") == "lbdsil/s/clock"
    assert MAVLINK_ENCODING == "application/x-mavlink2"


def test_the_inbox_is_bounded_in_samples_bytes_and_sample_size_and_counts_every_drop():
    from wire.link import MAX_SAMPLE_BYTES, Inbox

    box = Inbox(maxlen=4, max_bytes=1000)
    box.push(("k", b"x" * (MAX_SAMPLE_BYTES + 1)))  # one oversize sample (e.g. 14 MB from a peer)
    for i in range(6):
        box.push(("k", bytes([i]) * 300))  # 6 x 300 B into 1000 B: the oldest go
    got = box.drain()
    assert [d[0] for _, d in got] == [3, 4, 5]
    assert box.counters() == {"dropped_full": 3, "dropped_oversize": 1}
    assert len(got) + sum(box.counters().values()) == 1 + 6  # every sample accounted for
    for i in range(6):
        box.push(("k", b"%d" % i))  # the sample count bound
    assert len(box.drain()) == 4 and box.dropped == 5


DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def test_a_missing_or_refused_zenoh_config_file_is_a_value_error_naming_it(tmp_path):
    with pytest.raises(ValueError, match="zenoh_config_file = '/nonexistent/z.json5': no such file"):
        LinkConfig(zenoh_config_file="/nonexistent/z.json5").validate()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match=f"zenoh_config_file = '{bad}': zenoh refuses it"):
        LinkConfig(zenoh_config_file=str(bad)).zenoh_config()
    no_connect = tmp_path / "client.json5"
    no_connect.write_text('{ mode: "client" }')
    with pytest.raises(ValueError, match="client mode needs at least one connect endpoint"):
        LinkConfig(zenoh_config_file=str(no_connect)).validate()
    LinkConfig(zenoh_config_file=str(no_connect), connect=("tcp/127.0.0.1:7447",)).validate()


def _get(c, key):
    return json.loads(c.get_json(key))


def test_the_fields_that_are_set_go_on_top_of_the_zenoh_config_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{ mode: "client", connect: { endpoints: ["tls/ground.example:7448"] },
                      listen: { endpoints: ["tcp/127.0.0.1:7001"] }, scouting: { multicast: { enabled: true } },
                      transport: { link: { tls: { root_ca_certificate: "/etc/lbdsil/tls/ca.pem" } } } }""")
    kept = LinkConfig(zenoh_config_file=str(f)).zenoh_config()
    assert _get(kept, "mode") == "client" and _get(kept, "connect/endpoints") == ["tls/ground.example:7448"]
    assert _get(kept, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _get(kept, "scouting/multicast/enabled") is False  # forced off whatever the file says
    assert _get(kept, "transport/link/tls/root_ca_certificate") == "/etc/lbdsil/tls/ca.pem"
    over = LinkConfig(
        zenoh_config_file=str(f), mode="peer", listen=("tcp/127.0.0.1:7002",), connect=("tcp/127.0.0.1:7003",)
    ).zenoh_config()
    assert _get(over, "mode") == "peer" and _get(over, "listen/endpoints") == ["tcp/127.0.0.1:7002"]
    assert _get(over, "connect/endpoints") == ["tcp/127.0.0.1:7003"]
    assert _get(over, "transport/link/tls/root_ca_certificate") == "/etc/lbdsil/tls/ca.pem"
    assert LinkConfig(zenoh_config_file=str(f)).endpoints() == ("tcp/127.0.0.1:7001", "tls/ground.example:7448")


def test_no_mode_means_peer_and_a_file_without_listen_listens_nowhere(tmp_path):
    assert LinkConfig().effective_mode() == "peer" and _get(LinkConfig().zenoh_config(), "mode") == "peer"
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { link: { tls: { enable_mtls: true } } } }")
    c = LinkConfig(zenoh_config_file=str(f)).zenoh_config()
    # zenoh's own default would be a peer listening on every interface
    assert _get(c, "mode") == "peer" and _get(c, "listen/endpoints") == [] and _get(c, "connect/endpoints") == []
    assert _get(c, "transport/link/tls/enable_mtls") is True


@pytest.mark.parametrize(
    "name, cert",
    [
        ("client-world.json5", "world"),
        ("client-runtime.json5", "uav1"),
        ("client-observer.json5", "observer"),
        ("client.json5", None),
    ],
)
def test_the_shipped_client_configs_load_as_clients(name, cert):
    cfg = LinkConfig(zenoh_config_file=str(DEPLOY / name))
    c = cfg.zenoh_config()
    assert cfg.effective_mode(c) == "client" and _get(c, "listen/endpoints") == []
    assert len(cfg.endpoints()) == 1 and cfg.endpoints()[0].startswith("tls/" if cert else "tcp/")
    if cert:
        tls = _get(c, "transport/link/tls")
        assert tls["connect_certificate"] == f"/etc/lbdsil/tls/{cert}.pem" and tls["enable_mtls"] is True
        assert tls["connect_private_key"] == f"/etc/lbdsil/tls/{cert}-key.pem"


def test_zenoh_config_is_a_flag_and_a_missing_file_names_it():
    from lbdsil.args import add_config_args, config_from_args

    parser = argparse.ArgumentParser()
    add_config_args(parser, LinkConfig, config_file=False)
    cfg = config_from_args(LinkConfig, parser.parse_args(["--zenoh-config", str(DEPLOY / "client-world.json5")]))
    assert cfg.zenoh_config_file.endswith("client-world.json5") and cfg.mode == ""
    with pytest.raises(ValueError, match="--zenoh-config: zenoh_config_file = '/nonexistent.json5': no such file"):
        config_from_args(LinkConfig, parser.parse_args(["--zenoh-config", "/nonexistent.json5"]))


def test_a_screened_inbox_keeps_every_screened_sample_under_a_flood_of_junk():
    """maxlen 50, 2 000 junk samples with 20 genuine ones among them: every genuine one comes out,
    in arrival order with the junk that survived; only junk was dropped, and every sample is
    accounted for."""
    inbox = Inbox(maxlen=50, screen=lambda item: item[1].startswith(b"ok"))
    for k in range(2000):
        inbox.push(("k", b"ok%04d" % k if k % 100 == 7 else b"junk%04d" % k))
    got = [d for _, d in inbox.drain()]
    genuine = [d for d in got if d.startswith(b"ok")]
    assert genuine == [b"ok%04d" % k for k in range(7, 2000, 100)]
    assert [int(d[-4:]) for d in got] == sorted(int(d[-4:]) for d in got)  # arrival order
    acc = inbox.accounting()
    assert acc["dropped_full"] == acc["dropped_unscreened"] == 2000 - 50
    assert acc["received"] == acc["taken"] + acc["dropped_full"] + acc["dropped_oversize"] + acc["queued"]
    # screened samples alone fill it: then the oldest of them goes, and a junk sample is refused
    full = Inbox(maxlen=3, screen=lambda item: item[1] == b"ok")
    for data in (b"ok", b"ok", b"ok", b"junk", b"ok"):
        full.push(("k", data))
    assert [d for _, d in full.drain()] == [b"ok"] * 3 and full.dropped == 2 and full.dropped_unscreened == 1


def test_the_intake_screen_passes_frames_signed_with_the_key_only():
    from wire import dialect
    from wire.signing import first_frame_signed, sign_outgoing

    m = dialect.load()
    key, other = bytes(range(32)), bytes(32)
    tx = m.MAVLink(None, srcSystem=191, srcComponent=191)
    sign_outgoing(tx, key, link_id=1)
    frame = m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(tx)
    assert first_frame_signed(key, frame) and first_frame_signed(key, frame + b"\x00junk")
    assert not first_frame_signed(other, frame)
    assert not first_frame_signed(key, frame[:-1]) and not first_frame_signed(key, b"")
    tampered = bytearray(frame)
    tampered[12] ^= 1
    assert not first_frame_signed(key, bytes(tampered))
    assert not first_frame_signed(key, m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(m.MAVLink(None)))


def test_session_keys_are_built_and_parsed_in_one_place():
    from wire.link import SessionKey

    cfg = LinkConfig(prefix="lbdsil", session="s1")
    for key, want in (
        (cfg.vehicle_in(3), SessionKey("vehicle_in", 3)),
        (cfg.vehicle_out(12), SessionKey("vehicle_out", 12)),
        (cfg.vehicle_fleet(1), SessionKey("vehicle_fleet", 1)),
        (cfg.runtime_status(4), SessionKey("runtime_status", 4)),
        (cfg.clock_key(), SessionKey("clock")),
        (cfg.metrics_key(), SessionKey("metrics")),
    ):
        assert cfg.parse_key(key) == want, key
    assert cfg.vehicle_in() == "lbdsil/s1/uav/*/mav/in" and cfg.runtime_status() == "lbdsil/s1/runtime/*/status"
    for foreign in (
        "lbdsil/s2/uav/3/mav/in",
        "other/s1/clock",
        "lbdsil/s1/uav/x/mav/in",
        "lbdsil/s1/uav/3/mav/up",
        "lbdsil/s1/uav/3/mav/in/extra",
        "lbdsil/s1/runtime/-1/status",
        "lbdsil/s1/uav/9999999/mav/in",
        "lbdsil/s1",
        "",
        "lbdsil/s1/clock/x",
    ):
        assert cfg.parse_key(foreign) is None, foreign
