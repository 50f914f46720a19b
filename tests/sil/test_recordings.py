"""What the world leaves on disk and how it takes input in: a .tlog of whole records only, a bounded
rejected.log, atomic JSON, budgeted and counted ingestion, and a real world process killed mid-run."""

import errno
import json
import os
import signal
import time

import numpy as np
import pytest
from pymavlink import mavutil

from sil.recordings import RecordFile, RecordingError, RejectedLog, TlogWriter, check_tlog, check_writable, write_json_atomic
from tests.integration.procs import Procs, wait_for
from wire import dialect
from wire.frames import Intake, new_parser, parse_sample
from wire.link import Inbox, free_tcp_port
from wire.signing import Verifier


@pytest.fixture(scope="module")
def m():
    return dialect.load()


def heartbeat(m, sysid=1) -> bytes:
    return m.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3).pack(m.MAVLink(None, srcSystem=sysid, srcComponent=1))


def test_the_inbox_hands_out_at_most_max_items_and_accounts_for_every_sample():
    box = Inbox(maxlen=5, max_bytes=10_000, max_sample_bytes=100)
    for i in range(8):
        box.push(("k", bytes([i]) * 10))
    box.push(("k", b"x" * 101))  # oversize
    assert box.reject_oversize(5000) and not box.reject_oversize(100)  # counted without a copy
    assert [d[0] for _, d in box.drain(max_items=2)] == [3, 4]  # the oldest that were kept
    assert box.queued() == 3 and box.drain(max_items=0) == []
    acc = box.accounting()
    assert acc == {"received": 10, "taken": 2, "queued": 3, "max_queued": 5, "dropped_full": 3, "dropped_oversize": 2}
    assert acc["received"] == acc["taken"] + acc["queued"] + acc["dropped_full"] + acc["dropped_oversize"]
    assert len(box.drain()) == 3 and box.queued() == 0
    box.push(("k", b"y" * 60))
    box.push(("k", b"z" * 60))  # the byte bound still holds after partial drains
    assert box.drain(max_items=1) == [("k", b"y" * 60)] and box._bytes == 60


def test_an_intake_keeps_the_frames_that_parsed_and_names_the_cause_of_the_rest(m):
    parser, good = new_parser(m), heartbeat(m)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    cases = {good + bytes(bad_crc): (1, "bad_crc"), good[:7]: (0, "truncated"), b"\x00\x01\x02": (0, "bad_prefix")}
    for data, (n_ok, cause) in cases.items():
        intake = Intake()
        msgs, bad = parse_sample(parser, m, data, intake=intake)
        assert len(msgs) == len(intake.accepted) == n_ok and bad >= 1 and intake.cause == cause, data.hex()
    assert Intake(accepted=[good]).cause is None
    # a frame of an unknown message id: pymavlink passes it on unchecked; known_only refuses it
    unknown = bytearray(good)
    unknown[7:10] = (53999).to_bytes(3, "little")
    intake = Intake()
    assert parse_sample(parser, m, bytes(unknown), intake=intake, known_only=True) == ([], 1)
    assert intake.cause == "unknown_message" and intake.rejected[0][1] == bytes(unknown)
    assert len(parse_sample(parser, m, bytes(unknown))[0]) == 1  # default: as before
    intake = Intake()  # signing: the verifier's cause
    assert parse_sample(parser, m, good, Verifier(os.urandom(32)), intake) == ([], 0) and intake.cause == "unsigned"
    assert intake.accepted == [] and intake.rejected == [("unsigned", good)]


def test_a_short_write_is_cut_back_to_the_last_whole_record(tmp_path, monkeypatch, m):
    path = str(tmp_path / "s.tlog")
    tlog = TlogWriter(path, start_wall_s=1.7e9)
    frame = heartbeat(m)
    for i in range(3):
        tlog.write(float(i), frame)
    tlog.flush()
    real_write, calls = os.write, []

    def full_disk(fd, data):
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data[: len(data) // 2 + 5]))  # the disk fills mid-batch
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("sil.recordings.os.write", full_disk)
    for i in range(3, 9):
        tlog.write(float(i), frame)
    with pytest.raises(RecordingError, match=r"cannot write .*s\.tlog: No space left on device \(ENOSPC\)") as exc:
        tlog.flush()
    assert exc.value.errno == errno.ENOSPC and exc.value.path == path
    tlog.write(9.0, frame)  # after the error: counted as lost, not written
    tlog.close()
    st, rec = check_tlog(path), 8 + len(frame)
    assert st["whole"] and st["records"] == 3 + 3 == tlog.frames and st["bytes"] == 6 * rec
    assert tlog.stats()["lost"] == 4 and "ENOSPC" in tlog.stats()["error"]
    assert st["first_us"] == int(1.7e9 * 1e6) and st["last_us"] == int(1.7e9 * 1e6) + 5_000_000
    log = mavutil.mavlink_connection(path, dialect="common")
    assert [log.recv_match().get_type() for _ in range(6)] == ["HEARTBEAT"] * 6 and log.recv_match() is None


def test_check_tlog_finds_where_the_framing_breaks(tmp_path, m):
    path = tmp_path / "x.tlog"
    good = (1).to_bytes(8, "big") + heartbeat(m)
    path.write_bytes(good * 2 + good[:11])
    assert check_tlog(str(path)) | {"first_us": 0} == {
        "records": 2,
        "bytes": 2 * len(good) + 11,
        "whole": False,
        "broken_at": 2 * len(good),
        "first_us": 0,
        "last_us": 1,
    }
    path.write_bytes(b"")
    assert check_tlog(str(path))["whole"]


def test_the_rejected_log_is_one_line_per_sample_and_bounded(tmp_path):
    log = RejectedLog(str(tmp_path / "rejected.log"), max_bytes=300)
    for i in range(20):
        log.add(1.25 * i, "lbdsil/s/uav/1/mav/in", "bad_crc", bytes(range(64)))
    log.close()
    lines = (tmp_path / "rejected.log").read_text().splitlines()
    assert len(lines) == log.lines < 20 and log.lines + log.not_logged == 20
    assert os.path.getsize(tmp_path / "rejected.log") <= 300
    assert lines[1] == "1.250 lbdsil/s/uav/1/mav/in bad_crc len=64 " + bytes(range(32)).hex()
    assert RejectedLog("").stats()["path"] is None


def test_json_is_written_atomically_and_failures_name_the_path(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    write_json_atomic(str(path), {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1} and os.listdir(tmp_path) == ["summary.json"]
    assert oct(path.stat().st_mode & 0o777) == "0o644"

    def no_space(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("sil.recordings.os.fsync", no_space)
    with pytest.raises(RecordingError, match="summary.json: No space left on device"):
        write_json_atomic(str(path), {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1} and os.listdir(tmp_path) == ["summary.json"]  # old one kept
    monkeypatch.undo()
    plain = tmp_path / "plain"
    plain.write_text("")
    for bad in (plain / "summary.json", tmp_path / "missing" / "summary.json"):
        with pytest.raises(RecordingError, match=str(bad)):
            write_json_atomic(str(bad), {})
        with pytest.raises(RecordingError, match=str(bad)):
            check_writable(str(bad))
        with pytest.raises(RecordingError, match=str(bad)):
            RecordFile(str(bad))


def _world(procs: Procs, name: str, tmp_path, clock: str = "x20"):
    out = tmp_path / name
    out.mkdir()
    args = [
        "world",
        "--clock",
        clock,
        "--airborne",
        "--listen",
        f"tcp/127.0.0.1:{free_tcp_port()}",
        "--session",
        name,
        "--tlog",
        str(out / "s.tlog"),
        "--summary",
        str(out / "summary.json"),
    ]
    return procs.start(name, args), out


def _assert_readable(out, started_s: float) -> int:
    """The tlog reads to its end with pymavlink, with timestamps of this session; summary.json is
    absent or complete. Returns the number of records."""
    tlog = out / "s.tlog"
    st = check_tlog(str(tlog)) if tlog.exists() else {"records": 0, "whole": True}
    assert st["whole"], st
    if st["records"]:
        log = mavutil.mavlink_connection(str(tlog), dialect="common")
        n, stamps = 0, []
        while n <= st["records"] and (msg := log.recv_match()) is not None:
            assert msg.get_type() != "BAD_DATA"
            stamps.append(msg._timestamp)
            n += 1
        assert n == st["records"]
        # sim time on the session's start: within the run's wall time plus the simulated span
        assert started_s - 5 <= min(stamps) and max(stamps) <= time.time() + 3600
    names = os.listdir(out)
    assert [n for n in names if n.startswith("summary")] in ([], ["summary.json"]), names
    if "summary.json" in names:
        json.loads((out / "summary.json").read_text())
    return st["records"]


def test_a_world_killed_at_any_point_leaves_a_readable_tlog_and_no_partial_summary(tmp_path):
    started = time.time()
    with Procs(tmp_path) as procs:
        early, early_out = _world(procs, "early", tmp_path)
        late, late_out = _world(procs, "late", tmp_path)
        time.sleep(0.3)
        procs.stop(early, signal.SIGKILL)  # while it starts
        # a few simulated seconds on the tlog (flushed once per simulated second), then the kill
        wait_for(
            lambda: (
                (late_out / "s.tlog").exists()
                and check_tlog(str(late_out / "s.tlog"))["last_us"] is not None
                and check_tlog(str(late_out / "s.tlog"))["last_us"] - check_tlog(str(late_out / "s.tlog"))["first_us"]
                >= 3_000_000
            ),
            30,
            "3 simulated seconds in the tlog",
        )
        assert late.poll() is None
        assert procs.stop(late, signal.SIGKILL) == -signal.SIGKILL
    assert _assert_readable(early_out, started) >= 0
    assert _assert_readable(late_out, started) > 100
    assert not (late_out / "summary.json").exists()


def test_world_cli_names_an_unwritable_output_in_one_line(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("")
    with Procs(tmp_path) as procs:
        p = procs.start(
            "bad",
            [
                "world",
                "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--session",
                "bad",
                "--tlog",
                str(plain / "s.tlog"),
                "--duration",
                "1",
            ],
        )
        assert p.wait(60) == 1
    err = (tmp_path / "bad.log").read_text().strip().splitlines()
    assert err == [f"lbdsil world: error: cannot write {plain / 's.tlog'}: Not a directory (ENOTDIR)"], err


def test_bad_input_pool_is_all_refused(m):
    from benchmarks.flood import bad_input_pool

    parser = new_parser(m)
    pool = bad_input_pool(4)
    for sysid, data in pool[:1000]:
        assert sysid == 99 or parse_sample(parser, m, data, known_only=True)[0] == [], data[:16].hex()
    assert len({d for _, d in pool}) > 500 and np.mean([s == 99 for s, _ in pool]) < 0.1
