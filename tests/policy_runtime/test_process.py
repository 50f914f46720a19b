"""The runtime process's handling of the world's clock: unsigned JSON, believed only as far as the
vehicle's own telemetry agrees; a bad sample is counted, never fatal, never a reset."""

from __future__ import annotations

import pytest

from policy_runtime.mission import Phase
from policy_runtime.pilot import Pilot
from policy_runtime.process_config import RuntimeProcessConfig
from tests.conftest import ROOT
from wire.messages import MESSAGE_VERSION, ClockTick, RuntimeReport

POLICY = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")


class _NoTransport:
    def send(self, frame: bytes) -> None:
        raise AssertionError("nothing is sent in these tests")

    def inbox_counters(self) -> dict[str, int]:
        return {}


@pytest.fixture(scope="module")
def pilot():
    return Pilot(RuntimeProcessConfig(policy=POLICY, sysid=1), _NoTransport(), clock="world")


def test_bad_or_implausible_clock_samples_are_counted_and_change_nothing(pilot):
    pilot.restart("test")
    resets = pilot.counters["resets"]
    ok = {"v": MESSAGE_VERSION, "slot": 0, "sim_time_s": 0.0, "clock": "lockstep"}
    bad = [
        None,
        [],
        ok | {"slot": float("inf")},
        ok | {"slot": float("nan")},
        ok | {"slot": "3"},
        ok | {"slot": True},
        ok | {"slot": 10**12},
        ok | {"slot": -1},
        ok | {"slot": 2, "clock": "fast"},
        ok | {"v": 2},  # another version of the message
        {"slot": 2, "clock": "lockstep"},  # no version, no time
        ok | {"slot": 600},  # the end, while the vehicle's own time says slot -1
        ok | {"slot": 5},
    ]  # far ahead of the vehicle's time
    before = pilot.counters["bad_clock"]
    for tick in bad:
        pilot.handle_tick(tick)
    assert pilot.counters["bad_clock"] - before == len(bad)
    assert not pilot.ended and pilot.tick_slot == -1 and pilot.counters["resets"] == resets
    assert pilot.phase == Phase.WAIT_HEARTBEAT


def test_a_clock_the_vehicle_agrees_with_is_followed(pilot):
    pilot.restart("test")
    before = pilot.counters["bad_clock"]
    pilot.handle_tick(ClockTick(0, 0.0, "x20").encode())
    assert pilot.tick_slot == 0 and pilot.wait_s == pytest.approx(min(0.25, 0.3 * 1.0 / 20))
    pilot.v.last_time_ms = 41_000  # the vehicle's telemetry is at slot 41
    pilot.handle_tick(ClockTick(42, 42.0, "lockstep").encode())
    assert pilot.tick_slot == 42
    pilot.v.decided_slot = 42
    pilot.handle_tick(ClockTick(3, 3.0, "lockstep").encode())  # the clock went back: ignored, no reset
    assert pilot.tick_slot == 42 and pilot.counters["bad_clock"] - before == 1
    pilot.v.last_time_ms = 599_000
    pilot.handle_tick(ClockTick(600, 600.0, "lockstep").encode())
    assert pilot.ended


def test_the_status_a_pilot_publishes_is_what_the_world_reads_as_its_report(pilot):
    pilot.restart("test")
    pilot.counters["targets_sent"], pilot.counters["rejected_replay"] = 7, 2
    status = pilot.status()
    report = RuntimeReport.from_status(status)
    assert status["v"] == MESSAGE_VERSION
    resets = pilot.counters["resets"]
    assert report == RuntimeReport(phase=pilot.phase.value, slot=-1, targets_sent=7, resets=resets, rejected_replay=2)


def test_peak_rss_is_the_runtimes_own_not_its_launchers():
    """A runtime started by a large process reports its own peak resident set: getrusage's
    ru_maxrss keeps the parent's size across fork + exec on Linux, VmHWM does not."""
    import subprocess
    import sys

    ballast = b"\x01" * (600 * 2**20)  # this process: 600 MB more, resident
    code = "from policy_runtime.pilot import peak_rss_mb; print(peak_rss_mb())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    own = float(out.stdout.strip())
    assert 20 < own < 400, own  # the imports of a runtime: ~100 MB, never the parent's 600+
    assert len(ballast) == 600 * 2**20


def _fixes(pilot, stamps_ms):
    """LOCAL_POSITION_NED frames of vehicle 1 with these time_boot_ms, parsed as the runtime parses them."""
    m = pilot.m
    tx, rx = m.MAVLink(None, srcSystem=1, srcComponent=1), m.MAVLink(None)
    return [rx.parse_char(m.MAVLink_local_position_ned_message(int(t), 10.0, 20.0, -80.0, 0, 0, 0).pack(tx)) for t in stamps_ms]


def test_a_stray_vehicle_time_neither_resets_the_runtime_nor_moves_its_clock(pilot):
    """Junk with random time_boot_ms among the vehicle's frames (an unsigned link) is left out and
    counted; a real jump (a restarted world: three frames in a row on a new timeline) still resets."""
    import random

    pilot.restart("test")
    resets = pilot.counters["resets"]
    ignored = pilot.counters.get("time_jumps_ignored", 0)
    rng = random.Random(5)
    stamps = []
    for k in range(100):  # 10 s of fixes at 10 Hz, a junk frame after each
        stamps += [100_000 + 100 * k, rng.choice([rng.randrange(0, 98_000), rng.randrange(140_000, 2**32)])]
    for msg in _fixes(pilot, stamps):
        pilot.telemetry.handle(1, msg)
    assert pilot.counters["resets"] == resets and pilot.v.last_time_ms == 109_900
    assert pilot.counters["time_jumps_ignored"] - ignored == 100
    for msg in _fixes(pilot, [200, 300]):  # the world restarted: two frames are not enough ...
        pilot.telemetry.handle(1, msg)
    assert pilot.counters["resets"] == resets and pilot.v.last_time_ms == 109_900
    for msg in _fixes(pilot, [400]):  # ... the third is
        pilot.telemetry.handle(1, msg)
    assert pilot.counters["resets"] == resets + 1 and pilot.v.last_time_ms == 400


def test_a_teammates_signed_frames_replayed_onto_this_vehicles_key_are_left_out(tmp_path):
    """Vehicle 2's genuinely signed frames put on vehicle 1's key (a replay across keys by a peer
    without the key) are foreign there: left out and counted, not taken for the teammate. A fleet
    key carries only the world's copies (signed as FLEET_LINK_ID) of its own vehicle's frames; one
    replay window spans the process's keys."""
    from policy_runtime.telemetry import TeammateFeed
    from wire import dialect
    from wire.signing import FLEET_LINK_ID, ReplayWindow, Verifier, create_key_file, sign_outgoing

    class _Channel:
        own_key_per_vehicle = True

        def send(self, frame: bytes) -> None:
            pass

    key_path = tmp_path / "k"
    key = create_key_file(key_path)
    m = dialect.load()
    window = ReplayWindow()
    feed = TeammateFeed(m, Verifier(key, window))
    pilot = Pilot(
        RuntimeProcessConfig(policy=POLICY, sysid=1, mavlink_key=str(key_path)),
        _Channel(),
        clock="world",
        feed=feed,
        window=window,
    )
    assert pilot.telemetry.verifier is not None and pilot.telemetry.verifier.window is window

    def signed_fixes(sysid, stamps, link_id=None):
        tx = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
        sign_outgoing(tx, key, link_id=sysid if link_id is None else link_id)
        return b"".join(m.MAVLink_local_position_ned_message(t, 1.0, 2.0, -80.0, 0, 0, 0).pack(tx) for t in stamps)

    assert pilot.handle_sample(signed_fixes(2, range(0, 1000, 100))) == []
    assert pilot.counters["rejected_foreign"] == 10 and 1 not in pilot.telemetry.mate_pos
    own = signed_fixes(1, range(0, 500, 100))
    assert len(pilot.handle_sample(own)) == 5 and pilot.v.last_time_ms == 400
    assert feed.parse(own, sysid=1) == []  # the vehicle's own stream is no fleet copy
    assert feed.parse(signed_fixes(2, [100]), sysid=2) == []  # neither is a teammate's
    assert feed.counters["rejected_foreign"] == 6
    copies = signed_fixes(2, [200, 300], link_id=FLEET_LINK_ID)
    assert feed.parse(copies, sysid=3) == [] and feed.counters["rejected_foreign"] == 8
    assert len(feed.parse(copies, sysid=2)) == 2
    assert feed.parse(copies, sysid=2) == [] and feed.counters["rejected_replay"] == 2
    assert pilot.handle_sample(own) == [] and pilot.counters["rejected_replay"] == 5


def test_a_decision_log_line_takes_numpy_values_and_names_what_the_fleet_decided():
    """The decision log is written in the control loop: a field that happens to be a numpy integer
    (a replica's index, a target read from an array) is written as its number, never raised."""
    import json

    import numpy as np

    from policy_runtime.pilot import decision_record
    from policy_runtime.runtime import Command

    cmd = Command(
        7,
        "move",
        np.array([1.23456, -2.0]),
        80.0,
        np.int64(3),
        "policy",
        decided="served",
        fleet_target=np.int64(12),
        rule_target=12,
        mates_deciding=((np.int64(2), np.int64(40)),),
    )
    row = json.loads(decision_record(cmd, 7.0, 0.51234, 812.345))
    assert row == {
        "slot": 7,
        "t_s": 7.0,
        "kind": "move",
        "action": 3,
        "reason": "policy",
        "target_m": [1.2346, -2.0],
        "battery_fraction": 0.5123,
        "latency_us": 812.3,
        "decided": "served",
        "fleet_target": 12,
        "rule_target": 12,
        "mates_deciding": [[2, 40]],
    }
    plain = json.loads(decision_record(Command(8, "hold", None, 80.0, None, "takeoff"), 8.0, float("nan"), 1.0))
    assert plain["target_m"] is None and plain["battery_fraction"] is None and "decided" not in plain
