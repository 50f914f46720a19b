"""Zenoh link on loopback: real sessions, explicit endpoints, no multicast, always closed."""

import time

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
        time.sleep(0.3)                     # let the subscription reach the other peer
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


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "mesh"}, "mode = 'mesh'"),
    ({"listen": ("127.0.0.1:7447",)}, "expected <proto>/<address>"),
    ({"session": "a/b"}, "session = 'a/b'"),
    ({"mode": "client"}, "client mode needs at least one connect endpoint"),
])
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
    box.push(("k", b"x" * (MAX_SAMPLE_BYTES + 1)))          # one oversize sample (e.g. 14 MB from a peer)
    for i in range(6):
        box.push(("k", bytes([i]) * 300))                    # 6 x 300 B into 1000 B: the oldest go
    got = box.drain()
    assert [d[0] for _, d in got] == [3, 4, 5]
    assert box.counters() == {"dropped_full": 3, "dropped_oversize": 1}
    assert 1 + 6 == len(got) + sum(box.counters().values())  # every sample accounted for
    for i in range(6):
        box.push(("k", b"%d" % i))                           # the sample count bound
    assert len(box.drain()) == 4 and box.dropped == 5
