"""What a process counts and drops keeps its traceback at debug (LBDSIL_LOG=debug)."""

import logging

import pytest

from lbdsil.logs import configure_logging
from policy_runtime.telemetry import TelemetryDecoder
from wire import dialect


def test_a_frame_whose_handler_fails_is_counted_and_its_traceback_logged_at_debug(caplog):
    m = dialect.load()
    counters = {"frames_in": 0, "bad_frames": 0}
    decoder = TelemetryDecoder(m, 1, 4, 1.0, 1e5, rt=None, listener=None, counters=counters)

    def broken(sysid, msg):
        raise RuntimeError("a field no check foresaw")

    decoder.handle = broken
    frame = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 4, 3).pack(
        m.MAVLink(None, srcSystem=1, srcComponent=1)
    )
    with caplog.at_level(logging.DEBUG, logger="policy_runtime.telemetry"):
        decoder.handle_sample(frame)
    assert counters["bad_frames"] == 1 and counters["frames_in"] == 1
    (rec,) = [r for r in caplog.records if r.name == "policy_runtime.telemetry"]
    assert rec.levelno == logging.DEBUG and "HEARTBEAT refused" in rec.getMessage()
    assert rec.exc_info and isinstance(rec.exc_info[1], RuntimeError)


def test_the_log_level_comes_from_the_environment_and_a_bad_one_is_named(monkeypatch):
    monkeypatch.setenv("LBDSIL_LOG", "debug")
    configure_logging("test")
    assert logging.getLogger("sil").level == logging.DEBUG and logging.getLogger("numba").getEffectiveLevel() > logging.DEBUG
    monkeypatch.setenv("LBDSIL_LOG", "chatty")
    with pytest.raises(SystemExit, match="LBDSIL_LOG='chatty'"):
        configure_logging("test")
    for package in ("world_model", "planning", "wire", "policy_runtime", "evaluation", "sil", "training", "lbdsil"):
        logging.getLogger(package).setLevel(logging.NOTSET)
