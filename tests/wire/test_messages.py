"""The typed control messages: round trips, versions, and a refusal naming each bad field."""

import json

import pytest

from wire.messages import MESSAGE_VERSION, ClockTick, MessageError, RuntimeReport


def test_a_clock_tick_survives_json_and_carries_its_version():
    tick = ClockTick(slot=12, sim_time_s=120.0, clock="x20")
    doc = json.loads(json.dumps(tick.encode()))
    assert doc == {"v": MESSAGE_VERSION, "slot": 12, "sim_time_s": 120.0, "clock": "x20"}
    assert ClockTick.decode(doc) == tick
    assert ClockTick.decode(doc | {"sim_time_s": 3}).sim_time_s == 3.0  # JSON may drop the ".0"


@pytest.mark.parametrize(
    "change, names",
    [
        ({"v": 2}, "version 2"),
        ({"v": None}, "version None"),
        ({"slot": -1}, "clock.slot"),
        ({"slot": True}, "clock.slot"),
        ({"slot": 1.5}, "clock.slot"),
        ({"sim_time_s": float("nan")}, "clock.sim_time_s"),
        ({"sim_time_s": "1"}, "clock.sim_time_s"),
        ({"clock": ""}, "clock.clock"),
        ({"clock": 5}, "clock.clock"),
        ({"clock": "x" * 17}, "clock.clock"),
    ],
)
def test_a_bad_clock_tick_is_refused_naming_the_field(change, names):
    doc = ClockTick(slot=1, sim_time_s=10.0, clock="lockstep").encode() | change
    with pytest.raises(MessageError, match=names):
        ClockTick.decode(doc)


def test_a_tick_without_a_version_or_not_an_object_is_refused():
    with pytest.raises(MessageError, match="version"):
        ClockTick.decode({"slot": 1, "sim_time_s": 1.0, "clock": "lockstep"})
    with pytest.raises(MessageError, match="not a JSON object"):
        ClockTick.decode([1, 2])


def _status(**over):
    doc = {
        "v": MESSAGE_VERSION,
        "sysid": 2,
        "phase": "flying",
        "slot": 40,
        "targets_sent": 41,
        "resets": 0,
        "rejected_unsigned": 3,
        "rejected_bad_signature": 1,
        "rejected_replay": 0,
        "rejected_foreign": 7,
        "mode": "GUIDED",  # the rest of a status is not part of the report
        "decision_latency_us": {"p50": 80.0},
    }
    return doc | over


def test_the_report_of_a_status_is_its_phase_slot_and_counters():
    report = RuntimeReport.from_status(_status())
    assert report == RuntimeReport("flying", 40, 41, 0, 3, 1, 0, 7)
    assert report.encode() == {
        "phase": "flying",
        "slot": 40,
        "targets_sent": 41,
        "resets": 0,
        "rejected_unsigned": 3,
        "rejected_bad_signature": 1,
        "rejected_replay": 0,
        "rejected_foreign": 7,
    }
    assert RuntimeReport.from_status(_status(slot=-1)).slot == -1  # before its first decision


@pytest.mark.parametrize(
    "change, names",
    [
        ({"phase": None}, "runtime status.phase"),
        ({"slot": -2}, "runtime status.slot"),
        ({"targets_sent": "41"}, "runtime status.targets_sent"),
        ({"rejected_replay": -1}, "runtime status.rejected_replay"),
        ({"v": 0}, "version 0"),
    ],
)
def test_a_bad_status_is_refused_naming_the_field(change, names):
    with pytest.raises(MessageError, match=names):
        RuntimeReport.from_status(_status(**change))
