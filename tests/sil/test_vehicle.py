"""MAVLink face of the emulated autopilots, driven by a pymavlink client encoder."""

import math

import numpy as np
import pytest

from sil.autopilot import Fleet, Mode
from sil.vehicle import Home, MavlinkFleet, battery_voltage_v
from tests.conftest import make_scenario
from wire import dialect
from world_model import WorldModel


@pytest.fixture
def world():
    sc = make_scenario()
    fleet = Fleet(WorldModel.from_scenario(sc))
    return MavlinkFleet(fleet), np.array(sc.uav.start_positions_m, dtype=np.float64)


@pytest.fixture
def gcs():
    m = dialect.load()
    return m, m.MAVLink(None, srcSystem=255, srcComponent=190)


def parse(frames):
    rx = dialect.load().MAVLink(None)
    return [msg for f in frames for msg in (rx.parse_buffer(f) or [])]


def command(m, tx, target, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return m.MAVLink_command_long_message(target, 1, cmd, 0, *p).pack(tx)


def test_heartbeat_speaks_arducopter(world):
    mf, pos = world
    msgs = parse(mf.telemetry(0, 0.0, pos[0], 18000.0, 0.0, -1, math.nan))
    hb = next(x for x in msgs if x.get_type() == "HEARTBEAT")
    m = dialect.load()
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 0 and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    types = {x.get_type() for x in msgs}
    assert types >= {"SYS_STATUS", "BATTERY_STATUS", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
                     "EXTENDED_SYS_STATE", "HOME_POSITION", "LBDSIL_CHARGING_STATUS"}
    bat = next(x for x in msgs if x.get_type() == "BATTERY_STATUS")
    assert bat.battery_remaining == 60 and bat.voltages[0] == int(battery_voltage_v(0.6) * 1000)
    # only what is due is sent again: positions at 10 Hz, heartbeat at 1 Hz
    again = {x.get_type() for x in parse(mf.telemetry(0, 0.1, pos[0], 18000.0, 0.0, -1, math.nan))}
    assert again == {"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}


def test_arm_guided_takeoff_and_position_target(world, gcs):
    mf, pos = world
    m, tx = gcs
    acks = parse(mf.handle(1, command(m, tx, 2, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 80), 0.0, pos[1]))
    assert acks[0].result == m.MAV_RESULT_DENIED and acks[1].get_type() == "STATUSTEXT"
    for frame in (command(m, tx, 2, m.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                  command(m, tx, 2, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.GUIDED),
                  command(m, tx, 2, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 80)):
        (ack,) = parse(mf.handle(1, frame, 0.0, pos[1]))
        assert ack.get_type() == "COMMAND_ACK" and ack.result == m.MAV_RESULT_ACCEPTED and ack.target_system == 255
    v = mf.fleet.vehicles[1]
    assert v.armed and v.mode == Mode.GUIDED and v.target_alt_m == 80.0
    v.alt_m = 80.0
    target = m.MAVLink_set_position_target_local_ned_message(0, 2, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                             30.0, 40.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    assert mf.handle(1, target, 0.0, pos[1]) == []
    assert v.target_xy.tolist() == [40.0, 30.0]        # NED north/east -> world x east / y north
    fence = m.MAVLink_set_position_target_local_ned_message(0, 2, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                            900.0, 0.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    (txt,) = parse(mf.handle(1, fence, 0.0, pos[1]))
    assert txt.get_type() == "STATUSTEXT" and "geofence" in txt.text


def test_geodetic_round_trip_and_global_target(world, gcs):
    mf, pos = world
    home = Home()
    lat, lon = home.to_geodetic(123.0, -45.0)
    x, y = home.to_local(lat, lon)
    assert (x, y) == pytest.approx((123.0, -45.0), abs=1e-6)
    gp = next(x for x in parse(mf.telemetry(0, 0.0, np.array([123.0, -45.0]), 18000.0, 0, -1, 0))
              if x.get_type() == "GLOBAL_POSITION_INT")
    assert (gp.lat, gp.lon) == (round(lat * 1e7), round(lon * 1e7))


def test_message_interval_request_message_params_and_mission(world, gcs):
    mf, pos = world
    m, tx = gcs
    (ack,) = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL,
                                        m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500000), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_ACCEPTED and mf.links[0].intervals_s["GLOBAL_POSITION_INT"] == 0.5
    (ack,) = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                             0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_ACCEPTED
    forced = mf.take_requests(0)
    assert forced == ("AUTOPILOT_VERSION",)
    ver = next(x for x in parse(mf.telemetry(0, 0.0, pos[0], 1, 0, -1, 0, force=forced))
               if x.get_type() == "AUTOPILOT_VERSION")
    assert ver.capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    params = parse(mf.handle(0, m.MAVLink_param_request_list_message(1, 1).pack(tx), 0.0, pos[0]))
    assert {p.param_id for p in params} == set(mf.params) and all(p.param_count == len(mf.params) for p in params)
    (count,) = parse(mf.handle(0, m.MAVLink_mission_request_list_message(1, 1, 0).pack(tx), 0.0, pos[0]))
    assert count.get_type() == "MISSION_COUNT" and count.count == 0


def test_bad_input_is_counted_never_raised(world, gcs):
    mf, pos = world
    m, tx = gcs
    rng = np.random.default_rng(0)
    good = command(m, tx, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    for _ in range(300):
        noise = rng.integers(0, 256, size=int(rng.integers(1, 80)), dtype=np.uint8).tobytes()
        mf.handle(0, noise, 0.0, pos[0])
        mutated = bytearray(good)
        mutated[int(rng.integers(0, len(good)))] ^= 1 << int(rng.integers(0, 8))
        mf.handle(0, bytes(mutated), 0.0, pos[0])
        mf.handle(0, good[: int(rng.integers(1, len(good)))], 0.0, pos[0])   # truncated
    assert mf.links[0].stats.bad_frames > 600      # noise, bit flips and truncations: ~900 bad samples
    before_bad = mf.links[0].stats.bad_frames
    mf.handle(0, good[:10], 0.0, pos[0])
    assert mf.links[0].stats.bad_frames == before_bad + 1
    before = mf.links[0].stats.foreign
    assert mf.handle(0, command(m, tx, 3, m.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0, pos[0]) == []
    assert mf.links[0].stats.foreign == before + 1
    (ack,) = parse(mf.handle(0, command(m, tx, 1, 31999), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_UNSUPPORTED
    (ack,) = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, math.nan), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_DENIED


def test_command_int_reposition_to_a_geodetic_point(world, gcs):
    mf, pos = world
    m, tx = gcs
    mf.fleet.start_airborne(pos)
    lat, lon = mf.home.to_geodetic(60.0, -80.0)
    frame = m.MAVLink_command_int_message(1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_CMD_DO_REPOSITION, 0, 0,
                                          -1, 0, 0, math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                          80.0).pack(tx)
    (ack,) = parse(mf.handle(0, frame, 0.0, pos[0]))
    assert ack.command == m.MAV_CMD_DO_REPOSITION and ack.result == m.MAV_RESULT_ACCEPTED
    assert mf.fleet.vehicles[0].target_xy.tolist() == pytest.approx([60.0, -80.0], abs=0.02)   # 1e-7 deg grid
    lat, lon = mf.home.to_geodetic(900.0, 0.0)
    frame = m.MAVLink_command_int_message(1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_CMD_DO_REPOSITION, 0, 0,
                                          -1, 0, 0, math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                          80.0).pack(tx)
    ack, txt = parse(mf.handle(0, frame, 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_DENIED and "geofence" in txt.text


def test_global_int_target_and_param_read_set(world, gcs):
    mf, pos = world
    m, tx = gcs
    mf.fleet.start_airborne(pos)
    lat, lon = mf.home.to_geodetic(-120.0, 45.0)
    frame = m.MAVLink_set_position_target_global_int_message(
        0, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, int(round(lat * 1e7)), int(round(lon * 1e7)),
        80.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    assert mf.handle(0, frame, 0.0, pos[0]) == []
    assert mf.fleet.vehicles[0].target_xy.tolist() == pytest.approx([-120.0, 45.0], abs=0.02)
    (p,) = parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1).pack(tx), 0.0, pos[0]))
    assert (p.param_id, p.param_value, p.param_index) == ("WPNAV_SPEED", 500.0, 0)
    (p,) = parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"", 2).pack(tx), 0.0, pos[0]))
    assert p.param_id == "FENCE_RADIUS" and p.param_value == 500.0
    # parameters are read-only: a set is answered with the value in force
    (p,) = parse(mf.handle(0, m.MAVLink_param_set_message(1, 1, b"FENCE_RADIUS", 900.0, 9).pack(tx), 0.0, pos[0]))
    assert p.param_value == 500.0 and mf.params["FENCE_RADIUS"] == 500.0
    assert parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"NOPE", -1).pack(tx), 0.0, pos[0])) == []


def test_commands_out_of_limits_are_denied_with_a_reason_and_every_command_is_acked(world, gcs):
    mf, pos = world
    m, tx = gcs

    def reply(frame):
        msgs = parse(mf.handle(0, frame, 0.0, pos[0]))
        acks = [x for x in msgs if x.get_type() == "COMMAND_ACK"]
        texts = [x.text for x in msgs if x.get_type() == "STATUSTEXT"]
        return acks, texts
    fence = mf.params["FENCE_ALT_MAX"]
    assert fence == 120.0          # 1.5 x the paper's 80 m mission altitude, above ArduPilot's default 100 m
    for frame, why in (
            (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e9), "above FENCE_ALT_MAX 120"),
            (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.inf), "above FENCE_ALT_MAX"),
            (command(m, tx, 1, m.MAV_CMD_DO_SET_MODE, 1, math.nan), "mode is not a finite number"),
            (command(m, tx, 1, m.MAV_CMD_DO_SET_MODE, math.inf, 4), "mode is not a finite number"),
            (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_HEARTBEAT, -1), "cannot be turned off"),
            (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10),
             "at least 10000 us"),
            (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, math.nan),
             "at least 10000 us")):
        acks, texts = reply(frame)
        assert [a.result for a in acks] == [m.MAV_RESULT_DENIED] and any(why in t for t in texts), (why, texts)
    v = mf.fleet.vehicles[0]
    assert v.target_alt_m is None and v.mode == Mode.STABILIZE     # nothing happened
    # heartbeats still flow; an interval of 100 Hz is fine
    acks, _ = reply(command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000))
    assert acks[0].result == m.MAV_RESULT_ACCEPTED
    assert any(x.get_type() == "HEARTBEAT" for x in parse(mf.telemetry(0, 5.0, pos[0], 18000.0, 0.0, -1, math.nan)))
    # a guided target above the fence is refused
    frame = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                            0, 0, -500, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    _, texts = reply(frame)
    assert any("above FENCE_ALT_MAX" in t for t in texts)
