"""The typed control messages (the clock, the runtimes' reports, the world's slot metrics): round trips,
versions, a refusal naming each bad field, size bounds."""

import json
import math
import re

import pytest

from wire.messages import MESSAGE_VERSION, ClockTick, MessageError, RuntimeReport
from wire.metrics_message import MAX_RUNTIMES, MAX_SENSORS, MAX_UAVS, SensorMetrics, SlotMetrics, UavMetrics
from world_model.metrics import EPISODE_KEYS, EpisodeStats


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
        "replanning": False,
    }
    assert RuntimeReport.from_status(_status(slot=-1)).slot == -1  # before its first decision
    # re-planning after a loss (a lockstep world waits for it); a report without it is not
    assert RuntimeReport.from_status(_status(replanning=True)).replanning
    old = report.encode()
    del old["replanning"]
    assert RuntimeReport.decode(old) == report


@pytest.mark.parametrize(
    "change, names",
    [
        ({"phase": None}, "runtime status.phase"),
        ({"slot": -2}, "runtime status.slot"),
        ({"targets_sent": "41"}, "runtime status.targets_sent"),
        ({"rejected_replay": -1}, "runtime status.rejected_replay"),
        ({"replanning": 1}, "runtime status.replanning: 1 is not true or false"),
        ({"v": 0}, "version 0"),
    ],
)
def test_a_bad_status_is_refused_naming_the_field(change, names):
    with pytest.raises(MessageError, match=names):
        RuntimeReport.from_status(_status(**change))


def test_a_report_nested_in_a_document_decodes_without_a_version_of_its_own():
    report = RuntimeReport("mission", 40, 41, 0, 3, 1, 0, 7)
    assert RuntimeReport.decode(json.loads(json.dumps(report.encode()))) == report
    with pytest.raises(MessageError, match=r"^metrics\.runtimes\[2\]\.targets_sent: -1"):
        RuntimeReport.decode(report.encode() | {"targets_sent": -1}, "metrics.runtimes[2]")
    with pytest.raises(MessageError, match=r"^runtime report: not a JSON object"):
        RuntimeReport.decode(["mission"])


def _slot_metrics(n_uav: int = 3, n_sensor: int = 4) -> SlotMetrics:
    episode = EpisodeStats(
        peak_aoi_s=60.0,
        mean_aoi_s=21.5,
        dead_uavs=0,
        collisions=1,
        geofence_refusals=2,
        min_battery_fraction=0.8,
        energy_used_j=1.5e5,
        energy_received_j=2.0e4,
        sensors_never_collected=1,
    )
    uavs = tuple(
        UavMetrics(
            sysid=u + 1,
            mode="GUIDED" if u else "RTL",
            armed=True,
            alt_m=30.0,
            battery_fraction=0.9 - 0.1 * u,
            pos_m=(10.0 * u, -5.25),
            charging=u == 0,
            alive=True,
            target_m=(1.5, 2.5) if u else None,
        )
        for u in range(n_uav)
    )
    sensors = SensorMetrics(
        x_m=tuple(float(k) for k in range(n_sensor)),
        y_m=tuple(-float(k) for k in range(n_sensor)),
        age_s=tuple(10.0 * k for k in range(n_sensor)),
        ok=tuple(k != 1 for k in range(n_sensor)),
    )
    runtimes = {1: RuntimeReport("mission", 6, targets_sent=7), 3: RuntimeReport("startup", -1)}
    return SlotMetrics(7, 70.0, episode, 30.0, 13.3, uavs, sensors, runtimes)


def test_slot_metrics_survive_json_in_the_documents_shape_with_its_version():
    m = _slot_metrics()
    doc = json.loads(json.dumps(m.encode()))
    assert list(doc) == ["v", "slot", "sim_time_s", *EPISODE_KEYS, "max_age_s", "mean_age_s", "uavs", "sensors", "runtimes"]
    assert doc["v"] == MESSAGE_VERSION and doc["peak_aoi_s"] == 60.0 and doc["episode_return"] is None
    assert doc["uavs"][1] == {
        "sysid": 2,
        "mode": "GUIDED",
        "armed": True,
        "alt_m": 30.0,
        "battery_fraction": 0.8,
        "pos_m": [10.0, -5.25],
        "charging": False,
        "alive": True,
        "target_m": [1.5, 2.5],
    }
    assert doc["sensors"] == {
        "x_m": [0.0, 1.0, 2.0, 3.0],
        "y_m": [-0.0, -1.0, -2.0, -3.0],
        "age_s": [0.0, 10.0, 20.0, 30.0],
        "ok": [True, False, True, True],
    }
    assert doc["runtimes"]["1"]["targets_sent"] == 7 and set(doc["runtimes"]) == {"1", "3"}
    back = SlotMetrics.decode(doc)
    assert back == m and back.runtimes[3].slot == -1 and back.uavs[0].target_m is None
    doc["uavs"][0]["alt_m"] = 30  # JSON may drop the ".0"
    assert SlotMetrics.decode(doc).uavs[0].alt_m == 30.0


def test_a_document_without_a_version_is_read_only_where_allowed():
    doc = _slot_metrics().encode()
    del doc["v"]
    with pytest.raises(MessageError, match=r"^metrics: version None, this build reads 1"):
        SlotMetrics.decode(doc)
    assert SlotMetrics.decode(doc, allow_unversioned=True) == _slot_metrics()  # an old recording
    with pytest.raises(MessageError, match=r"^metrics: version 2"):
        SlotMetrics.decode(doc | {"v": 2}, allow_unversioned=True)


_DELETE = object()


@pytest.mark.parametrize(
    "path, value, names",
    [
        (("v",), 0, "metrics: version 0"),
        (("slot",), -1, "metrics.slot: -1"),
        (("slot",), 2.0, "metrics.slot"),
        (("sim_time_s",), math.inf, "metrics.sim_time_s: inf"),
        (("sim_time_s",), -1.0, "metrics.sim_time_s: -1.0 is not a finite number >= 0"),
        (("peak_aoi_s",), "60", "metrics.peak_aoi_s: '60'"),
        (("peak_aoi_s",), None, "metrics.peak_aoi_s: None"),  # a figure of every episode
        (("episode_return",), "x", "metrics.episode_return: 'x'"),  # optional, but a number when there
        (("dead_uavs",), 1.0, "metrics.dead_uavs: 1.0 is not an integer"),
        (("collisions",), _DELETE, "metrics.collisions: missing"),
        (("max_age_s",), True, "metrics.max_age_s: True"),
        (("uavs",), {}, "metrics.uavs: not a list"),
        (("uavs", 0), "x", "metrics.uavs[0]: not a JSON object"),
        (("uavs", 1, "pos_m"), [1.0], "metrics.uavs[1].pos_m: [1.0] is not [x, y]"),
        (("uavs", 1, "pos_m", 0), math.nan, "metrics.uavs[1].pos_m[0]: nan"),
        (("uavs", 1, "target_m"), "here", "metrics.uavs[1].target_m"),
        (("uavs", 2, "target_m"), _DELETE, "metrics.uavs[2].target_m: missing"),
        (("uavs", 0, "armed"), 1, "metrics.uavs[0].armed: 1 is not true or false"),
        (("uavs", 0, "mode"), "", "metrics.uavs[0].mode"),
        (("uavs", 0, "mode"), "M" * 33, "metrics.uavs[0].mode"),
        (("uavs", 0, "sysid"), 0, "metrics.uavs[0].sysid: 0"),
        (("uavs", 0, "sysid"), 255, "metrics.uavs[0].sysid: 255 is above 254"),
        (("uavs", 2, "sysid"), 2, "metrics.uavs[2].sysid: 2 is listed twice"),
        (("uavs", 1, "battery_fraction"), 10**400, "metrics.uavs[1].battery_fraction"),
        (("sensors",), _DELETE, "metrics.sensors: missing"),
        (("sensors", "y_m"), [1.0], "metrics.sensors.y_m: not a list of 4"),
        (("sensors", "ok"), [True], "metrics.sensors.ok: not a list of 4"),
        (("sensors", "ok", 1), 0, "metrics.sensors.ok[1]: 0"),
        (("sensors", "age_s", 3), "old", "metrics.sensors.age_s[3]: 'old'"),
        (("runtimes",), [], "metrics.runtimes: not an object"),
        (("runtimes", "01"), {}, "metrics.runtimes: key '01'"),
        (("runtimes", "0"), {}, "metrics.runtimes: key '0'"),
        (("runtimes", "255"), {}, "metrics.runtimes: key '255'"),
        (("runtimes", "9" * 5000), {}, "metrics.runtimes: key '999"),  # no int() of 5000 digits
        (("runtimes", "3", "slot"), -2, "metrics.runtimes[3].slot: -2"),
        (("runtimes", "1", "phase"), None, "metrics.runtimes[1].phase"),
    ],
)
def test_bad_slot_metrics_are_refused_naming_the_field(path, value, names):
    doc = json.loads(json.dumps(_slot_metrics().encode()))
    node = doc
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    with pytest.raises(MessageError, match="^" + re.escape(names)):
        SlotMetrics.decode(doc)


def test_slot_metrics_are_bounded_in_uavs_sensors_and_runtimes():
    m = _slot_metrics(n_uav=MAX_UAVS, n_sensor=MAX_SENSORS)
    runtimes = {str(k): RuntimeReport("mission", 1).encode() for k in range(1, MAX_RUNTIMES + 1)}
    doc = m.encode() | {"runtimes": runtimes}
    back = SlotMetrics.decode(doc)  # at the bounds: read
    assert len(back.uavs) == MAX_UAVS == 254 and len(back.sensors.ok) == MAX_SENSORS and len(back.runtimes) == MAX_RUNTIMES
    more_uavs = doc | {"uavs": doc["uavs"] + [doc["uavs"][0]]}
    with pytest.raises(MessageError, match=rf"^metrics\.uavs: not a list of at most {MAX_UAVS} \({MAX_UAVS + 1}\)"):
        SlotMetrics.decode(more_uavs)
    more_sensors = doc | {"sensors": {k: v + v[:1] for k, v in doc["sensors"].items()}}
    with pytest.raises(MessageError, match=rf"^metrics\.sensors\.x_m: not a list of at most {MAX_SENSORS}"):
        SlotMetrics.decode(more_sensors)
    more_runtimes = doc | {"runtimes": runtimes | {"1000": runtimes["1"]}}
    with pytest.raises(MessageError, match=rf"^metrics\.runtimes: not an object of at most {MAX_RUNTIMES}"):
        SlotMetrics.decode(more_runtimes)
