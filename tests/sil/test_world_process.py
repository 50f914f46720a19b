"""The world process on a real Zenoh loopback session: a MAVLink client flies a vehicle, lockstep
parity over the link, and the .tlog parses with pymavlink."""

import threading
import time

import numpy as np
import pytest
import zenoh
from pymavlink import mavutil

from sil.world import WorldConfig
from sil.world_process import WorldProcessConfig, parse_clock, run
from tests.conftest import PAPER_TOML, InThread, make_scenario
from wire import dialect
from wire.link import FrameLink, Inbox, LinkConfig, free_tcp_port
from world_model import ACTION_DIRECTIONS, BatchedEnv
from world_model.scenario import ScenarioRef


class WorldThread(InThread):
    """Runs sil.world_process.run in a thread; always stopped and joined."""

    def __init__(self, cfg):
        self.stop = threading.Event()
        self.result = {}
        self.thread = threading.Thread(target=lambda: self.result.update(run(cfg, self.stop)), daemon=True)


def client(port, session):
    cfg = LinkConfig(connect=(f"tcp/127.0.0.1:{port}",), session=session)
    return cfg, zenoh.open(cfg.zenoh_config())


def collect(inbox, m, until, timeout_s=10.0):
    rx = m.MAVLink(None)
    msgs, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for _, data in inbox.drain():
            msgs += rx.parse_buffer(data) or []
        if until(msgs):
            return msgs
        time.sleep(0.005)
    raise AssertionError(f"timed out; saw {sorted({x.get_type() for x in msgs})}")


def handshake(link, ccfg, inboxes, m, tx, timeout_s=10.0):
    """Until every vehicle ACKs a harmless command, both directions of the routes are up."""
    rx = m.MAVLink(None)
    pending, deadline = set(range(len(inboxes))), time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline:
        for u in pending:
            ping = m.MAVLink_command_long_message(
                u + 1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0
            ).pack(tx)
            link.publish(ccfg.vehicle_in(u + 1), ping)
        time.sleep(0.05)
        for u in list(pending):
            msgs = [x for _, d in inboxes[u].drain() for x in (rx.parse_buffer(d) or [])]
            if any(x.get_type() == "COMMAND_ACK" for x in msgs):
                pending.discard(u)
    assert not pending, f"no answer from vehicles {sorted(pending)}"


def test_clock_parsing():
    assert (parse_clock("lockstep"), parse_clock("realtime"), parse_clock("x50")) == (0.0, 1.0, 50.0)
    with pytest.raises(ValueError, match="clock 'fast'"):
        parse_clock("fast")
    # every clock the world takes is one its ticks can carry (the runtimes refuse longer names)
    from wire.messages import ClockTick

    longest = "x2.5" + "0" * 12
    assert ClockTick.decode(ClockTick(0, 0.0, longest).encode()).clock == longest and parse_clock(longest) == 2.5
    with pytest.raises(ValueError, match="16 characters at most"):
        parse_clock(longest + "0")


def test_the_clock_mode_picks_the_pacing_once():
    """lockstep holds a slot's first sub-step while a target is missing, up to its timeout (then
    counts it); realtime and x<k> never hold, and parse input in a tenth of a sub-step's wall time."""
    from sil.world_clock import FreeRunningClock, LockstepClock, make_clock
    from sil.world_counters import WorldCounters

    class Waiting:  # a world at a slot boundary whose vehicle 0 has not sent its target
        substep = 0

        def waiting_for(self, expected):
            return [0]

    counters = WorldCounters()
    lockstep = make_clock("lockstep", 0.25, 0.05, counters)
    assert isinstance(lockstep, LockstepClock) and lockstep.budget_s == 0.005
    assert lockstep.hold(Waiting(), [0]) and counters.lockstep_timeouts == 0
    time.sleep(0.06)
    assert not lockstep.hold(Waiting(), [0]) and counters.lockstep_timeouts == 1
    # a vehicle whose runtime says it re-plans is waited for up to replan_wait_s instead (asked
    # only once the normal timeout has run out), one counted wait per slot
    asked = []

    def replanning(who=frozenset({0})):
        asked.append(1)
        return who

    patient = make_clock("lockstep", 0.25, 0.05, counters, replan_wait_s=0.2)
    assert patient.hold(Waiting(), [0], replanning) and not asked
    time.sleep(0.06)
    assert patient.hold(Waiting(), [0], replanning) and patient.hold(Waiting(), [0], replanning)
    assert len(asked) == 2 and counters.replan_waits == 1 and counters.lockstep_timeouts == 1
    time.sleep(0.15)
    assert not patient.hold(Waiting(), [0], replanning) and counters.lockstep_timeouts == 2
    # a runtime that does not say so is not waited for past the timeout
    assert patient.hold(Waiting(), [0], lambda: frozenset({1}))
    time.sleep(0.06)
    assert not patient.hold(Waiting(), [0], lambda: frozenset({1})) and counters.lockstep_timeouts == 3
    assert counters.replan_waits == 1

    for mode, speed, budget_s in (("realtime", 1.0, 0.005), ("x10", 10.0, 0.0025), ("x1000", 1000.0, 0.0005)):
        clock = make_clock(mode, 0.25, 0.05, counters)
        assert isinstance(clock, FreeRunningClock) and clock.speed == speed and clock.budget_s == pytest.approx(budget_s)
        assert not clock.hold(Waiting(), [0])
    assert list(counters.as_dict())[:8] == [
        "frames_in",
        "frames_out",
        "samples_out",
        "fleet_frames_out",
        "dropped",
        "bad_samples",
        "lockstep_timeouts",
        "handler_errors",
    ]


def test_lockstep_parity_over_zenoh_and_tlog(tmp_path):
    port = free_tcp_port()
    T = 30
    overrides = (f"time.episode_slots={T}",)
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), tuple(overrides)),
        clock="lockstep",
        airborne=True,
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="lp"),
        world=WorldConfig(substeps=4),
        tlog=str(tmp_path / "s.tlog"),
    )
    sc = make_scenario(*overrides)
    env = BatchedEnv(sc, 1)
    env.reset(0)
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=200, srcComponent=1)
    rng = np.random.default_rng(2)
    ccfg, session = client(port, "lp")
    with session, WorldThread(wcfg) as wt:
        link = FrameLink(session, ccfg)
        inboxes = {u: Inbox() for u in range(4)}
        clock = Inbox()
        for u in range(4):
            link.subscribe(ccfg.vehicle_out(u + 1), inboxes[u])
        link.subscribe(ccfg.key("clock"), clock)
        handshake(link, ccfg, inboxes, m, tx)
        for slot in range(T):
            a = rng.integers(0, 8, size=(1, 4))
            for u in range(4):
                x, y = env.world.uav_pos_m[0, u] + env.model.step_m * ACTION_DIRECTIONS[a[0, u]]
                frame = m.MAVLink_set_position_target_local_ned_message(
                    int(slot * 1000), u + 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, y, x, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
                ).pack(tx)
                link.publish(ccfg.vehicle_in(u + 1), frame)
            env.step(a)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # wait for the world's clock to pass this slot
                ticks = [int(__import__("json").loads(d)["slot"]) for _, d in clock.drain()]
                if ticks and max(ticks) >= slot + 1:
                    break
                time.sleep(0.002)
        link.close()
    res = wt.result
    assert res["slots"] == T and res["lockstep_timeouts"] == 0
    assert res["peak_aoi_s"] == float(env.world.peak_aoi_s[0])
    assert res["mean_aoi_s"] == pytest.approx(float(env.world.mean_aoi_s()[0]), rel=0, abs=1e-12)
    # the tlog holds every frame and parses with pymavlink
    log = mavutil.mavlink_connection(str(tmp_path / "s.tlog"), dialect="common")
    counts: dict[str, int] = {}
    while (msg := log.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    assert counts["SET_POSITION_TARGET_LOCAL_NED"] == 4 * T  # what the client sent
    assert counts["HEARTBEAT"] == 4 * (T + 1)  # 1 Hz per vehicle, T s, plus the start snapshot
    assert counts["GLOBAL_POSITION_INT"] == 4 * (T * 4 + 1)  # 10 Hz asked, capped by the 4 sub-steps per slot
    assert sum(counts.values()) <= res["tlog_frames"]  # custom-dialect frames come on top


def test_gcs_bridge_pymavlink_client_arms_takes_off_and_flies(tmp_path):
    """... and the .tlog holds each of its commands before the COMMAND_ACK that answers it."""
    from wire.link import free_tcp_port as free_port

    udp_port = free_port()  # a free port number; the GCS listens on it over UDP
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=255, dialect="common")
    try:
        wcfg = WorldProcessConfig(
            scenario=ScenarioRef(str(PAPER_TOML), ("uav.count=1", "uav.start_positions_m=[[0,0]]")),
            clock="x40",
            gcs=f"udpout:127.0.0.1:{udp_port}",
            tlog=str(tmp_path / "gcs.tlog"),
            link=LinkConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), session="gcs"),
        )
        with WorldThread(wcfg):
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
            assert hb is not None and hb.get_srcSystem() == 1 and hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
            gcs.target_system, gcs.target_component = 1, 1
            gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
            gcs.mav.set_mode_send(1, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED, as MAVProxy does
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack.command == mavutil.mavlink.MAVLINK_MSG_ID_SET_MODE and ack.result == 0
            gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 80)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
            deadline = time.monotonic() + 20
            alt = 0.0
            while time.monotonic() < deadline and alt < 79.5:
                gp = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
                alt = gp.relative_alt / 1000.0
            assert alt >= 79.5
            gcs.mav.set_position_target_local_ned_send(
                0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, 0.0, 100.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
            )
            first = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            while abs(first.y) < 1.0:  # skip samples from before the target arrived
                first = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            later = first
            while later.time_boot_ms < first.time_boot_ms + 4000:
                later = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            v = (later.y - first.y) / ((later.time_boot_ms - first.time_boot_ms) / 1000.0)
            assert v == pytest.approx(5.0, rel=0.05)  # flies east at the scenario speed
    finally:
        gcs.close()
    log = mavutil.mavlink_connection(str(tmp_path / "gcs.tlog"), dialect="common")
    asked, order = set(), []
    while (msg := log.recv_match(type=["COMMAND_LONG", "SET_MODE", "COMMAND_ACK"])) is not None:
        if msg.get_type() == "COMMAND_ACK":
            order.append(("ack", msg.command, msg.command in asked))
        else:
            cmd = msg.command if msg.get_type() == "COMMAND_LONG" else mavutil.mavlink.MAVLINK_MSG_ID_SET_MODE
            asked.add(cmd)
            order.append(("asked", cmd, True))
    acks = [o for o in order if o[0] == "ack"]
    assert len(acks) == 3 and all(after for _, _, after in acks), order


def test_world_process_survives_garbage_on_the_link():
    port = free_tcp_port()
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML)),
        clock="x10",
        duration_s=30.0,
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="junk"),
    )
    ccfg, session = client(port, "junk")
    rng = np.random.default_rng(1)
    with session, WorldThread(wcfg) as wt:
        link = FrameLink(session, ccfg)
        inbox = Inbox()
        link.subscribe(ccfg.vehicle_out(1), inbox)
        # connected once heartbeats flow (the client may have opened before the world listened)
        assert collect(inbox, dialect.load(), lambda ms: any(x.get_type() == "HEARTBEAT" for x in ms))
        for i in range(200):
            link.publish(ccfg.vehicle_in(1 + i % 4), rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
            link.publish(ccfg.key("uav", "99", "mav", "in"), b"\xfd\x01")  # no such vehicle
            time.sleep(0.001)
        assert collect(inbox, dialect.load(), lambda ms: sum(x.get_type() == "HEARTBEAT" for x in ms) >= 2)
        wt.thread.join(timeout=20)
        link.close()
    res = wt.result
    assert res["slots"] == 30 and res["bad_samples"] > 0
    assert sum(v["bad_frames"] for v in res["link"].values()) > 0 and res["handler_errors"] == 0


def test_a_full_disk_ends_the_run_with_the_path_and_a_tlog_of_whole_records(tmp_path, monkeypatch):
    import errno
    import json
    import os

    from sil.recordings import RecordingError, check_tlog

    real_write, calls = os.write, []

    def filling_disk(fd, data):  # the fourth batch only half fits, then nothing does
        calls.append(len(data))
        if len(calls) < 4:
            return real_write(fd, data)
        if len(calls) == 4:
            return real_write(fd, bytes(data[: len(data) // 2 + 3]))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("sil.recordings.os.write", filling_disk)
    tlog, summary = tmp_path / "s.tlog", tmp_path / "summary.json"
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), ("uav.count=1", "uav.start_positions_m=[[0,0]]")),
        clock="x100",
        duration_s=60.0,
        airborne=True,
        tlog=str(tlog),
        summary=str(summary),
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), session="full"),
    )
    with pytest.raises(RecordingError, match=f"cannot write {tlog}: No space left on device") as exc:
        run(wcfg)
    st = check_tlog(str(tlog))
    assert st["whole"] and st["records"] == exc.value.summary["tlog_frames"] > 0
    doc = json.loads(summary.read_text())  # what could be saved was saved
    assert doc["error"] == str(exc.value) and doc["sim_time_s"] < 60.0 and doc["recordings"]["tlog"]["lost"] > 0


def test_a_read_only_summary_path_at_the_end_still_leaves_the_whole_tlog(tmp_path, monkeypatch):
    import errno
    import os
    import tempfile

    from sil.recordings import RecordingError, check_tlog

    real_mkstemp, calls = tempfile.mkstemp, []

    def read_only_later(*args, **kwargs):  # the start-up probe passes, the summary at the end does not
        calls.append(1)
        if len(calls) > 1:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        return real_mkstemp(*args, **kwargs)

    monkeypatch.setattr("sil.recordings.tempfile.mkstemp", read_only_later)
    tlog, summary = tmp_path / "s.tlog", tmp_path / "summary.json"
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), ("uav.count=1", "uav.start_positions_m=[[0,0]]")),
        clock="x100",
        duration_s=5.0,
        tlog=str(tlog),
        summary=str(summary),
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), session="ro"),
    )
    with pytest.raises(RecordingError, match=f"cannot write {summary}: Read-only file system \\(EROFS\\)") as exc:
        run(wcfg)
    assert exc.value.summary["sim_time_s"] == 5.0 and not summary.exists()
    st = check_tlog(str(tlog))
    assert st["whole"] and st["records"] == exc.value.summary["tlog_frames"] > 0


def test_a_flood_of_bad_input_neither_stalls_the_clock_nor_reaches_the_tlog(tmp_path):
    """Bad samples on mav/in as fast as a thread can publish them, with a few good commands among
    them: the clock keeps its ticks (p99 within one tick), every sample is accounted for, the tlog
    holds whole records of frames that parsed (the good commands among them) and rejected.log the rest."""
    import json

    from benchmarks.flood import bad_input_pool
    from sil.recordings import check_tlog

    port = free_tcp_port()
    tlog = tmp_path / "s.tlog"
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), ("uav.count=2", "uav.start_positions_m=[[0,0],[20,0]]")),
        clock="x4",
        duration_s=24.0,
        airborne=True,
        tlog=str(tlog),
        summary=str(tmp_path / "summary.json"),
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="flood"),
    )
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=255, srcComponent=190)
    good = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, m.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0).pack(
        tx
    )
    pool = [(s if s == 99 else 1 + s % 2, d) for s, d in bad_input_pool(2)]
    ccfg, session = client(port, "flood")
    sent = good_sent = 0
    with session, WorldThread(wcfg) as wt:
        pubs = {s: session.declare_publisher(ccfg.vehicle_in(s)) for s in (1, 2, 99)}
        clock = Inbox()
        FrameLink(session, ccfg).subscribe(ccfg.key("clock"), clock)
        deadline = time.monotonic() + 15
        while not clock.drain() and time.monotonic() < deadline:
            time.sleep(0.01)
        start = time.monotonic()
        while time.monotonic() - start < 4.0 and wt.thread.is_alive():
            for sysid, data in pool[sent % len(pool) : sent % len(pool) + 50]:
                pubs[sysid].put(data)
                sent += 1
            if sent % 1000 < 50:
                pubs[1].put(good)
                good_sent += 1
            time.sleep(0.001)
        wt.thread.join(timeout=30)
        for pub in pubs.values():
            pub.undeclare()
    res = wt.result
    assert res["sim_time_s"] == 24.0 and res["handler_errors"] == 0 and sent > 10_000
    ticks = res["clock"]
    assert ticks["ticks"] >= 24 and ticks["interval_error_ms"]["p99"] <= ticks["nominal_interval_ms"]
    box = res["inbox"]["mav_in"]
    assert box["received"] == (
        box["parsed"] + sum(box["rejected"].values()) + box["dropped_full"] + box["dropped_oversize"] + box["queued"]
    )
    assert box["rejected"]["unknown_vehicle"] > 0 and box["rejected"]["bad_crc"] > 0 and box["dropped_oversize"] > 0
    assert 0 < box["parsed"] <= good_sent  # only the good commands parsed
    st = check_tlog(str(tlog))
    assert st["whole"] and st["records"] == res["tlog_frames"]
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    counts: dict[str, int] = {}
    for _ in range(st["records"] + 1):
        msg = log.recv_match()
        if msg is None:
            break
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    assert sum(counts.values()) == st["records"] and "BAD_DATA" not in counts
    assert counts["COMMAND_LONG"] == box["parsed"] and counts["COMMAND_ACK"] == box["parsed"]
    assert not any(
        t.startswith("UNKNOWN_") and t not in ("UNKNOWN_53100", "UNKNOWN_53101", "UNKNOWN_53102") for t in counts
    )  # the dialect's own messages, nothing else
    rejected = res["recordings"]["rejected_log"]
    lines = (tmp_path / "rejected.log").read_text().splitlines()
    assert len(lines) == rejected["lines"] > 0 and rejected["lines"] + rejected["not_logged"] >= sum(box["rejected"].values())
    assert all(len(line.split(" ")) >= 5 for line in lines[:100])
    assert json.loads((tmp_path / "summary.json").read_text())["inbox"]["mav_in"] == box


def test_the_fleet_state_key_carries_the_newest_frames_a_teammate_reads_once_per_slot(tmp_path):
    """Each vehicle's `mav/fleet` sample comes with its slot's boundary report and holds, as sent,
    the newest frame of each type a teammate's runtime reads: the last frames of those types in
    its `mav/out` stream up to that report's sample, nothing else, at most one per type."""
    from wire.frames import FLEET_STATE_MESSAGES, fleet_state_ids, frame_msgid

    port = free_tcp_port()
    T = 16
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), (f"time.episode_slots={T}",)),
        clock="x4",
        airborne=True,
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="fs"),
        world=WorldConfig(substeps=4),
    )
    m = dialect.load()
    ids = fleet_state_ids(m)
    assert len(ids) == len(FLEET_STATE_MESSAGES) == 4
    energy = m.MAVLINK_MSG_ID_LBDSIL_ENERGY_STATUS
    ccfg, session = client(port, "fs")
    out = {u: Inbox() for u in range(4)}
    fleet = {u: Inbox() for u in range(4)}
    with session:
        link = FrameLink(session, ccfg)
        for u in range(4):
            link.subscribe(ccfg.vehicle_out(u + 1), out[u])
            link.subscribe(ccfg.vehicle_fleet(u + 1), fleet[u])
        with WorldThread(wcfg) as wt:
            deadline = time.monotonic() + 60
            while not wt.result and time.monotonic() < deadline:
                time.sleep(0.05)
        link.close()
    total = 0
    for u in range(4):
        sent = [[bytes(x.get_msgbuf()) for x in (m.MAVLink(None).parse_buffer(d) or [])] for _, d in out[u].drain()]
        copies = [[bytes(x.get_msgbuf()) for x in (m.MAVLink(None).parse_buffer(d) or [])] for _, d in fleet[u].drain()]
        flat = [f for sample in sent for f in sample]
        where = {f: i for i, f in enumerate(flat)}
        checked = 0
        for sample in copies:
            types = [frame_msgid(f) for f in sample]
            assert set(types) <= ids and len(types) == len(set(types)), f"vehicle {u + 1}"
            if not all(f in where for f in sample):
                continue  # its out sample came before the subscription was routed
            # the boundary report is in it; each copy is the newest of its type up to that sample's end
            assert energy in types
            end = max(where[f] for f in sample)
            for f in sample:
                later = [g for g in flat[where[f] + 1 : end + 1] if frame_msgid(g) == frame_msgid(f)]
                assert not later, f"vehicle {u + 1}: a newer frame of that type was left out"
            checked += 1
        assert checked >= T // 2, f"vehicle {u + 1}: {checked} fleet samples checked"
        assert sum(len(c) for c in copies) <= 4 * (T + 2)
        total += sum(len(c) for c in copies)
    assert 0 < total <= wt.result["fleet_frames_out"]
    assert frame_msgid(b"\x00" * 12) == -1


def test_fleets_beyond_the_mavlink_system_ids_are_refused_naming_the_count():
    """MAVLink's system id is one byte: a world holds at most 254 vehicles, a session with a runtime
    per UAV (system id 190 + the vehicle's) at most 64; both refuse more before anything starts."""
    import json as _json

    from sil.launch import LaunchConfig

    def fleet(n):
        pts = [[float(2 * (k % 20)), float(2 * (k // 20))] for k in range(n)]
        return ScenarioRef(str(PAPER_TOML), (f"uav.count={n}", "uav.start_positions_m=" + _json.dumps(pts).replace(" ", "")))

    with pytest.raises(ValueError, match="uav.count = 255: a session holds at most 254 vehicles"):
        run(WorldProcessConfig(scenario=fleet(255), link=LinkConfig(listen=("tcp/127.0.0.1:1",))))
    with pytest.raises(ValueError, match="uav.count = 65: a session runs one runtime per UAV, at most 64"):
        LaunchConfig(scenario=fleet(65), policy="heuristic:tour-targets").validate()
    LaunchConfig(scenario=fleet(64), policy="heuristic:tour-targets").validate()


def test_a_keyless_peers_runtime_status_does_not_open_a_signed_worlds_start_gate(tmp_path):
    """Signed session, --wait-for 1: fake status samples of runtime 1 from a peer without the key
    (plain, and sealed with another key) are refused and counted; the gate opens only at its
    timeout, naming runtime 1 as missing. A status sealed with the session key opens it."""
    from wire.json_seal import JsonSeal
    from wire.signing import create_key_file

    key_path = tmp_path / "session.key"
    key = create_key_file(key_path)
    for genuine in (False, True):
        port = free_tcp_port()
        wcfg = WorldProcessConfig(
            scenario=ScenarioRef(str(PAPER_TOML), ("time.episode_slots=3",)),
            clock="lockstep",
            airborne=True,
            link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="gate"),
            mavlink_key=str(key_path),
            wait_for=(1,),
            start_timeout_s=3.0,
        )
        ccfg, session = client(port, "gate")
        with session, WorldThread(wcfg) as wt:
            link = FrameLink(session, ccfg)
            status_key = ccfg.key("runtime", 1, "status")
            fake = JsonSeal(bytes(32))
            deadline = time.monotonic() + 30.0
            while wt.thread.is_alive() and time.monotonic() < deadline:
                link.publish(status_key, b'{"phase": "MISSION", "slot": 0}')
                link.publish(status_key, fake.seal(status_key, {"phase": "MISSION", "slot": 0}))
                if genuine:
                    link.publish(status_key, JsonSeal(key).seal(status_key, {"phase": "MISSION", "slot": 0}))
                time.sleep(0.05)
            link.close()
        res = wt.result
        assert res["runtimes_missing_at_start"] == ([] if genuine else [1]), genuine
        if not genuine:
            rej = res["security"]["status_rejected"]
            assert rej["unsigned"] >= 10 and rej["bad_seal"] >= 10 and rej["replay"] == 0


def test_the_recorded_metrics_decode_and_carry_only_this_fleets_runtimes(tmp_path):
    """Every line of metrics.jsonl after the header is a `SlotMetrics`; a runtime's status reaches
    them as its report, while a status on the key of no vehicle of this world (sysid 99) or one
    that is not a status (sysid 2) is counted in bad_status and left out."""
    import json

    from wire.messages import MESSAGE_VERSION, RuntimeReport
    from wire.metrics_message import SlotMetrics

    port = free_tcp_port()
    wcfg = WorldProcessConfig(
        scenario=ScenarioRef(str(PAPER_TOML), ("time.episode_slots=20",)),
        clock="x10",
        airborne=True,
        metrics_log=str(tmp_path / "metrics.jsonl"),
        link=LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session="mstat"),
    )
    status = {"v": MESSAGE_VERSION, "phase": "mission", "slot": 3, "targets_sent": 4}
    status |= {k: 0 for k in ("resets", "rejected_unsigned", "rejected_bad_signature", "rejected_replay", "rejected_foreign")}
    ccfg, session = client(port, "mstat")
    with session, WorldThread(wcfg) as wt:
        link = FrameLink(session, ccfg)
        while wt.thread.is_alive():
            link.publish(ccfg.runtime_status(1), json.dumps(status).encode())
            link.publish(ccfg.runtime_status(99), json.dumps(status).encode())
            link.publish(ccfg.runtime_status(2), json.dumps(status | {"slot": "3"}).encode())
            time.sleep(0.05)
        link.close()
    res = wt.result
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["layout"]["n_uav"] == 4
    slots = [SlotMetrics.decode(json.loads(line)) for line in lines[1:]]
    assert [m.slot for m in slots] == list(range(len(slots))) and slots[-1].slot == res["slots"] == 20
    assert slots[-1].runtimes == {1: RuntimeReport("mission", 3, targets_sent=4)}
    assert len(slots[-1].uavs) == 4 and len(slots[-1].sensors.ok) == 50
    assert res["bad_status"] >= 2
