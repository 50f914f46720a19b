"""MAVLink face of the emulated autopilots, driven by a pymavlink client encoder."""

import math

import numpy as np
import pytest

from sil.autopilot import Fleet, Mode
from sil.telemetry import battery_voltage_v
from sil.vehicle import Home, MavlinkFleet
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
    assert types >= {
        "SYS_STATUS",
        "BATTERY_STATUS",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "EXTENDED_SYS_STATE",
        "HOME_POSITION",
        "LBDSIL_CHARGING_STATUS",
    }
    bat = next(x for x in msgs if x.get_type() == "BATTERY_STATUS")
    assert bat.battery_remaining == 60 and bat.voltages[0] == int(battery_voltage_v(0.6) * 1000)
    # only what is due is sent again: positions at 10 Hz, heartbeat at 1 Hz
    again = {x.get_type() for x in parse(mf.telemetry(0, 0.1, pos[0], 18000.0, 0.0, -1, math.nan))}
    assert again == {"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}


def test_arm_guided_takeoff_and_position_target(world, gcs):
    mf, pos = world
    m, tx = gcs
    acks = parse(mf.handle(1, command(m, tx, 2, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 80), 0.0, pos[1]))
    assert acks[0].result == m.MAV_RESULT_FAILED and acks[1].get_type() == "STATUSTEXT"
    for frame in (
        command(m, tx, 2, m.MAV_CMD_COMPONENT_ARM_DISARM, 1),
        command(m, tx, 2, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.GUIDED),
        command(m, tx, 2, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 80),
    ):
        (ack,) = parse(mf.handle(1, frame, 0.0, pos[1]))
        assert ack.get_type() == "COMMAND_ACK" and ack.result == m.MAV_RESULT_ACCEPTED and ack.target_system == 255
    v = mf.fleet.vehicles[1]
    assert v.armed and v.mode == Mode.GUIDED and v.target_alt_m == 80.0
    v.alt_m = 80.0
    target = m.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 30.0, 40.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)
    assert mf.handle(1, target, 0.0, pos[1]) == []
    assert v.target_xy.tolist() == [40.0, 30.0]  # NED north/east -> world x east / y north
    fence = m.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 900.0, 0.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)
    (txt,) = parse(mf.handle(1, fence, 0.0, pos[1]))
    assert txt.get_type() == "STATUSTEXT" and "geofence" in txt.text
    stats = mf.links[1].stats
    assert (stats.geofence_refusals, stats.rejected_commands) == (1, 2)  # the takeoff disarmed was refused too
    # a target refused for another reason (not a finite position) is no geofence refusal
    nan = m.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, math.nan, 0.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)
    (txt,) = parse(mf.handle(1, nan, 0.0, pos[1]))
    assert "geofence" not in txt.text and (stats.geofence_refusals, stats.rejected_commands) == (1, 3)


def test_geodetic_round_trip_and_global_target(world, gcs):
    mf, _pos = world
    home = Home()
    lat, lon = home.to_geodetic(123.0, -45.0)
    x, y = home.to_local(lat, lon)
    assert (x, y) == pytest.approx((123.0, -45.0), abs=1e-6)
    gp = next(
        x
        for x in parse(mf.telemetry(0, 0.0, np.array([123.0, -45.0]), 18000.0, 0, -1, 0))
        if x.get_type() == "GLOBAL_POSITION_INT"
    )
    assert (gp.lat, gp.lon) == (round(lat * 1e7), round(lon * 1e7))


def test_message_interval_request_message_params_and_mission(world, gcs):
    mf, pos = world
    m, tx = gcs
    (ack,) = parse(
        mf.handle(0, command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500000), 0.0, pos[0])
    )
    assert ack.result == m.MAV_RESULT_ACCEPTED and mf.links[0].intervals_s["GLOBAL_POSITION_INT"] == 0.5
    (ack,) = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_ACCEPTED
    forced = mf.take_requests(0)
    assert forced == ("AUTOPILOT_VERSION",)
    ver = next(x for x in parse(mf.telemetry(0, 0.0, pos[0], 1, 0, -1, 0, force=forced)) if x.get_type() == "AUTOPILOT_VERSION")
    assert ver.capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    # a hash and a uid a ground station can show, each vehicle its own (they were zero)
    assert len(bytes(ver.flight_custom_version)) == 8 and int(bytes(ver.flight_custom_version), 16) > 0
    other = next(
        x
        for x in parse(mf.telemetry(1, 0.0, pos[1], 1, 0, -1, 0, force=("AUTOPILOT_VERSION",)))
        if x.get_type() == "AUTOPILOT_VERSION"
    )
    assert ver.uid != 0 and other.uid not in (0, ver.uid) and list(ver.uid2) != list(other.uid2)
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
        mf.handle(0, good[: int(rng.integers(1, len(good)))], 0.0, pos[0])  # truncated
    assert mf.links[0].stats.bad_frames > 600  # noise, bit flips and truncations: ~900 bad samples
    before_bad = mf.links[0].stats.bad_frames
    mf.handle(0, good[:10], 0.0, pos[0])
    assert mf.links[0].stats.bad_frames == before_bad + 1
    before = mf.links[0].stats.foreign
    assert mf.handle(0, command(m, tx, 3, m.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0, pos[0]) == []
    assert mf.links[0].stats.foreign == before + 1
    (ack,) = parse(mf.handle(0, command(m, tx, 1, 31999), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_UNSUPPORTED
    ack, why = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, math.nan), 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_FAILED and "not a number" in why.text


def test_command_int_reposition_to_a_geodetic_point(world, gcs):
    mf, pos = world
    m, tx = gcs
    mf.fleet.start_airborne(pos)
    lat, lon = mf.home.to_geodetic(60.0, -80.0)
    frame = m.MAVLink_command_int_message(
        1,
        1,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        m.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        0,
        0,
        math.nan,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        80.0,
    ).pack(tx)
    (ack,) = parse(mf.handle(0, frame, 0.0, pos[0]))
    assert ack.command == m.MAV_CMD_DO_REPOSITION and ack.result == m.MAV_RESULT_ACCEPTED
    assert mf.fleet.vehicles[0].target_xy.tolist() == pytest.approx([60.0, -80.0], abs=0.02)  # 1e-7 deg grid
    lat, lon = mf.home.to_geodetic(900.0, 0.0)
    frame = m.MAVLink_command_int_message(
        1,
        1,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        m.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        0,
        0,
        math.nan,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        80.0,
    ).pack(tx)
    ack, txt = parse(mf.handle(0, frame, 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_FAILED and "geofence" in txt.text


def test_global_int_target_and_param_read_set(world, gcs):
    mf, pos = world
    m, tx = gcs
    mf.fleet.start_airborne(pos)
    lat, lon = mf.home.to_geodetic(-120.0, 45.0)
    frame = m.MAVLink_set_position_target_global_int_message(
        0,
        1,
        1,
        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        0b110111111000,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        80.0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    ).pack(tx)
    assert mf.handle(0, frame, 0.0, pos[0]) == []
    assert mf.fleet.vehicles[0].target_xy.tolist() == pytest.approx([-120.0, 45.0], abs=0.02)
    (p,) = parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1).pack(tx), 0.0, pos[0]))
    assert (p.param_id, p.param_value, p.param_index) == ("WPNAV_SPEED", 500.0, 0)
    (p,) = parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"", 2).pack(tx), 0.0, pos[0]))
    assert p.param_id == "FENCE_RADIUS" and p.param_value == 500.0
    # a set out of range is answered with the value in force, unchanged, and why
    p, txt = parse(mf.handle(0, m.MAVLink_param_set_message(1, 1, b"FENCE_RADIUS", 900.0, 9).pack(tx), 0.0, pos[0]))
    assert p.param_value == 500.0 and mf.params["FENCE_RADIUS"] == 500.0 and "FENCE_RADIUS" in txt.text
    (txt,) = parse(mf.handle(0, m.MAVLink_param_request_read_message(1, 1, b"NOPE", -1).pack(tx), 0.0, pos[0]))
    assert txt.get_type() == "STATUSTEXT" and "unknown parameter NOPE" in txt.text


def test_commands_out_of_limits_are_denied_with_a_reason_and_every_command_is_acked(world, gcs):
    mf, pos = world
    m, tx = gcs

    def reply(frame):
        msgs = parse(mf.handle(0, frame, 0.0, pos[0]))
        acks = [x for x in msgs if x.get_type() == "COMMAND_ACK"]
        texts = [x.text for x in msgs if x.get_type() == "STATUSTEXT"]
        return acks, texts

    fence = mf.params["FENCE_ALT_MAX"]
    assert fence == 120.0  # 1.5 x the paper's 80 m mission altitude, above ArduPilot's default 100 m
    for frame, why in (
        (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e9), "above FENCE_ALT_MAX 120"),
        (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.inf), "above FENCE_ALT_MAX"),
        (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan), "altitude nan m is not above"),
        (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -1e9), "altitude -1e+09 m is not above"),
        (command(m, tx, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -math.inf), "altitude -inf m is not above"),
        (command(m, tx, 1, m.MAV_CMD_DO_SET_MODE, 1, math.nan), "mode is not a finite number"),
        (command(m, tx, 1, m.MAV_CMD_DO_SET_MODE, math.inf, 4), "mode is not a finite number"),
        (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_HEARTBEAT, -1), "cannot be turned off"),
        (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10), "at least 10000 us"),
        (command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, math.nan), "at least 10000 us"),
    ):
        acks, texts = reply(frame)
        assert [a.result for a in acks] == [m.MAV_RESULT_FAILED] and any(why in t for t in texts), (why, texts)
    v = mf.fleet.vehicles[0]
    assert v.target_alt_m is None and v.mode == Mode.STABILIZE  # nothing happened
    # heartbeats still flow; an interval of 100 Hz is fine
    acks, _ = reply(command(m, tx, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000))
    assert acks[0].result == m.MAV_RESULT_ACCEPTED
    assert any(x.get_type() == "HEARTBEAT" for x in parse(mf.telemetry(0, 5.0, pos[0], 18000.0, 0.0, -1, math.nan)))
    # a guided target above the fence is refused (in GUIDED: outside it targets are ignored, as ArduCopter does)
    frame = m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 0, 0, -500, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)
    assert reply(frame) == ([], []) and mf.links[0].stats.ignored_targets == 1
    mf.fleet.start_airborne(pos)
    _, texts = reply(frame)
    assert any("geofence" in t and "above FENCE_ALT_MAX" in t for t in texts)


def _airborne(mf, pos):
    mf.fleet.start_airborne(pos)
    for v in mf.fleet.vehicles:
        v.heading_deg = 0.0
    return pos.copy()


def _one(msgs, kind):
    return next(x for x in msgs if x.get_type() == kind)


def test_telemetry_a_ground_station_expects_velocity_heading_gps_attitude_hud_time():
    sc = make_scenario()
    fleet = Fleet(WorldModel.from_scenario(sc))
    mf = MavlinkFleet(fleet, gps_noise_m=2.0, epoch_unix_us=1_700_000_000_000_000)
    pos = _airborne(mf, np.array(sc.uav.start_positions_m, dtype=np.float64))
    assert fleet.goto(0, pos[0] + np.array([100.0, 0.0])).ok  # east at 5 m/s
    for _ in range(4):  # turns at 60 deg/s: east within 2 s
        pos = fleet.move(pos, 0.5)
    msgs = parse(mf.telemetry(0, 2.0, pos[0], 18000.0, 0.0, -1, math.nan))
    m = mf.m
    gp = _one(msgs, "GLOBAL_POSITION_INT")
    assert (gp.vx, gp.vy, gp.vz, gp.hdg) == (0, 500, 0, 9000)  # cm/s north, east, down; cdeg
    lp = _one(msgs, "LOCAL_POSITION_NED")
    assert (lp.vx, lp.vy, lp.vz) == (0.0, 5.0, 0.0)
    gps = _one(msgs, "GPS_RAW_INT")
    assert (gps.fix_type, gps.satellites_visible, gps.vel, gps.cog) == (m.GPS_FIX_TYPE_3D_FIX, 12, 500, 9000)
    assert (gps.lat, gps.lon, gps.alt) == (gp.lat, gp.lon, gp.alt)  # the same (noisy) fix
    assert gps.h_acc == round(2.0 * math.sqrt(2) * 1000)  # radial 1-sigma of --gps-noise 2 m
    att = _one(msgs, "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2) and att.roll == att.pitch == 0.0
    hud = _one(msgs, "VFR_HUD")
    assert (hud.groundspeed, hud.heading, hud.alt) == (5.0, 90, pytest.approx(568.0)) and 0 < hud.throttle <= 100
    assert _one(msgs, "SYSTEM_TIME").time_unix_usec == 1_700_000_000_000_000 + 2_000_000
    sys_status = _one(msgs, "SYS_STATUS")
    bits = (
        m.MAV_SYS_STATUS_SENSOR_GPS
        | m.MAV_SYS_STATUS_GEOFENCE
        | m.MAV_SYS_STATUS_SENSOR_BATTERY
        | m.MAV_SYS_STATUS_PREARM_CHECK
        | m.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | m.MAV_SYS_STATUS_SENSOR_3D_MAG
    )
    for field_ in ("present", "enabled", "health"):
        assert getattr(sys_status, f"onboard_control_sensors_{field_}") & bits == bits, field_
    # below the failsafe level: the battery and the pre-arm check are unhealthy; a failsafe says CRITICAL
    fleet.after_slot(pos, np.full(4, 0.1 * sc.uav.capacity_j), np.ones(4, dtype=bool))
    msgs = parse(mf.telemetry(0, 3.0, pos[0], 3000.0, 0.0, -1, math.nan, force=("HEARTBEAT",)))
    health = _one(msgs, "SYS_STATUS").onboard_control_sensors_health
    assert not health & m.MAV_SYS_STATUS_SENSOR_BATTERY and not health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert health & m.MAV_SYS_STATUS_SENSOR_GPS and health & m.MAV_SYS_STATUS_GEOFENCE
    assert _one(msgs, "HEARTBEAT").system_status == m.MAV_STATE_CRITICAL and fleet.vehicles[0].mode == Mode.RTL


def test_every_frame_of_a_vehicle_gets_the_next_sequence_number(world, gcs):
    mf, pos = world
    m, tx = gcs
    frames = (
        mf.telemetry(0, 0.0, pos[0], 18000.0, 0.0, -1, math.nan)
        + [mf.statustext(0, "hello")]
        + mf.handle(0, command(m, tx, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0, pos[0])
        + [mf.beacon(0, 0.0, 3, pos[0], 1.0, 0, 0)]
    )
    assert [x.get_seq() for x in parse(frames)] == list(range(len(frames)))
    assert parse(mf.telemetry(1, 0.0, pos[1], 18000.0, 0.0, -1, math.nan))[0].get_seq() == 0  # a link per vehicle


def test_timesync_is_answered_and_mavlink1_is_taken_and_answered_in_mavlink2(world, gcs):
    mf, pos = world
    m, tx = gcs
    (ts,) = parse(mf.handle(0, m.MAVLink_timesync_message(0, 123456789).pack(tx), 2.5, pos[0]))
    assert (ts.tc1, ts.ts1) == (2_500_000_000, 123456789)  # the vehicle's boot time in ns, the request echoed
    assert mf.handle(0, m.MAVLink_timesync_message(5, 1).pack(tx), 2.5, pos[0]) == []  # an answer: not for us
    v1 = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    (reply,) = mf.handle(0, v1.pack(tx, force_mavlink1=True), 0.0, pos[0])
    assert reply[0] == 0xFD and parse([reply])[0].result == m.MAV_RESULT_ACCEPTED
    assert mf.links[0].stats.mavlink1 == 1
    # a command for a camera or gimbal of this system is not the autopilot's to answer
    camera = m.MAVLink_command_long_message(1, 100, m.MAV_CMD_REQUEST_MESSAGE, 0, 259, 0, 0, 0, 0, 0, 0).pack(tx)
    assert mf.handle(0, camera, 0.0, pos[0]) == [] and mf.links[0].stats.other_component == 1


def test_position_targets_in_every_frame_a_ground_station_sends(world, gcs):
    mf, pos = world
    m, tx = gcs
    pos = _airborne(mf, pos)
    v = mf.fleet.vehicles[0]
    here = pos[0]

    def local(frame, x, y, z, mask=0b110111111000, **kw):
        f = dict(vx=0.0, vy=0.0, vz=0.0, yaw=0.0)
        f.update(kw)
        return mf.handle(
            0,
            m.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, frame, mask, x, y, z, f["vx"], f["vy"], f["vz"], 0, 0, 0, f["yaw"], 0
            ).pack(tx),
            0.0,
            here,
        )

    def global_(frame, north_m, alt, mask=0b110111111000):
        lat, lon = mf.home.to_geodetic(0.0, north_m)
        return mf.handle(
            0,
            m.MAVLink_set_position_target_global_int_message(
                0, 1, 1, frame, mask, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0, 0, 0, 0, 0, 0, 0, 0
            ).pack(tx),
            0.0,
            here,
        )

    assert local(m.MAV_FRAME_LOCAL_OFFSET_NED, 10.0, 20.0, -5.0) == []  # from here, NED axes
    assert v.target_xy.tolist() == pytest.approx((here + [20.0, 10.0]).tolist()) and v.target_alt_m == 85.0
    v.heading_deg = 90.0  # nose east
    assert local(m.MAV_FRAME_BODY_OFFSET_NED, 10.0, 0.0, 0.0) == []  # 10 m forward = 10 m east
    assert v.target_xy.tolist() == pytest.approx((here + [10.0, 0.0]).tolist()) and v.target_alt_m == 80.0
    assert local(m.MAV_FRAME_BODY_NED, 0.0, 5.0, 0.0) == []  # 5 m right = 5 m south
    assert v.target_xy.tolist() == pytest.approx((here + [0.0, -5.0]).tolist())
    assert local(m.MAV_FRAME_LOCAL_NED, 30.0, 40.0, -60.0, mask=0b100111111000, yaw=math.pi) == []
    assert v.target_xy.tolist() == [40.0, 30.0] and v.target_alt_m == 60.0 and v.yaw_target_deg == pytest.approx(180.0)
    for frame, alt, want in (
        (m.MAV_FRAME_GLOBAL_INT, 568.0, 80.0),
        (m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 60.0, 60.0),
        (m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 50.0, 50.0),
        (m.MAV_FRAME_GLOBAL, 538.0, 50.0),
    ):
        assert global_(frame, 100.0, alt) == [] and v.target_alt_m == pytest.approx(want), frame
        assert v.target_xy.tolist() == pytest.approx([0.0, 100.0], abs=0.02)
    (txt,) = parse(global_(m.MAV_FRAME_GLOBAL_INT, 100.0, 80.0))  # 80 m AMSL: under the ground at 488 m
    assert "at or below the ground" in txt.text
    # a velocity alone is flown (for 3 s unless renewed); an acceleration alone and an unknown frame are refused
    assert local(m.MAV_FRAME_LOCAL_NED, 0, 0, 0, mask=0b110111000111, vx=2.0, vy=-1.0, vz=-0.5) == []
    assert v.velocity_cmd == (-1.0, 2.0, 0.5)
    (txt,) = parse(local(m.MAV_FRAME_LOCAL_NED, 0, 0, 0, mask=0b110000111111))
    assert "acceleration" in txt.text
    (txt,) = parse(local(m.MAV_FRAME_MISSION, 1.0, 1.0, -80.0))
    assert "frame 2 not supported" in txt.text
    assert parse(local(m.MAV_FRAME_MISSION, 1.0, 1.0, -80.0)) == []  # said once a second, not 20 times


def test_goto_location_as_mavsdk_sends_it_and_the_geofence_refuses_only_what_is_outside(world, gcs):
    mf, pos = world
    m, tx = gcs
    pos = _airborne(mf, pos)
    v = mf.fleet.vehicles[0]
    assert mf.fleet.set_mode(0, Mode.BRAKE, pos[0]).ok

    def reposition(north_m, alt, flags=1, frame=None, east_m=0.0):
        lat, lon = mf.home.to_geodetic(east_m, north_m)
        msg = m.MAVLink_command_int_message(
            1,
            1,
            m.MAV_FRAME_GLOBAL_INT if frame is None else frame,
            m.MAV_CMD_DO_REPOSITION,
            0,
            0,
            math.nan,
            flags,
            math.nan,
            0.0,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            alt,
        )
        return parse(mf.handle(0, msg.pack(tx), 0.0, pos[0]))

    # outside the flight area (500 m): refused, and the mode is left alone
    ack, txt = reposition(600.0, 568.0)
    assert ack.result == m.MAV_RESULT_FAILED and "geofence" in txt.text and v.mode == Mode.BRAKE
    # Action.goto_location(47.3986403, 8.545594, 568, 0): 100 m north, 80 m above home, GUIDED by the flag
    (ack,) = reposition(100.0, 568.0)
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.mode == Mode.GUIDED
    assert v.target_xy.tolist() == pytest.approx([0.0, 100.0], abs=0.02) and v.target_alt_m == pytest.approx(80.0)
    assert v.yaw_target_deg == 0.0
    (ack,) = reposition(450.0, 20.0, flags=0, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)  # inside, near the edge
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.target_alt_m == 20.0
    ack, txt = reposition(100.0, 568.0 + 200.0)
    assert ack.result == m.MAV_RESULT_FAILED and "FENCE_ALT_MAX" in txt.text
    # a COMMAND_LONG's location is relative to home (ArduPilot's conversion); lat = lon = 0: where it is
    long = command(m, tx, 1, m.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, 0.0, 0.0, 35.0)
    (ack,) = parse(mf.handle(0, long, 0.0, pos[0]))
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.target_xy.tolist() == pos[0].tolist() and v.target_alt_m == 35.0
    (ack,) = reposition(-80.0, 548.0, frame=m.MAV_FRAME_GLOBAL, east_m=40.0)  # QGroundControl's "Go to location"
    assert ack.result == m.MAV_RESULT_ACCEPTED and v.target_alt_m == pytest.approx(60.0)
    assert v.target_xy.tolist() == pytest.approx([40.0, -80.0], abs=0.02)
    qgc_alt = m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, m.MAV_FRAME_LOCAL_OFFSET_NED, 0xFFF8, 0, 0, -15.0, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)
    assert mf.handle(0, qgc_alt, 0.0, pos[0]) == []  # QGroundControl's "change altitude"
    assert v.target_xy.tolist() == pos[0].tolist() and v.target_alt_m == 95.0
    assert mf.fleet.set_mode(0, Mode.LOITER, pos[0]).ok
    ack, txt = reposition(100.0, 568.0, flags=0)  # no change-mode flag outside GUIDED
    assert ack.result == m.MAV_RESULT_FAILED and "GUIDED" in txt.text and v.mode == Mode.LOITER


def test_the_guided_waypoint_mission_item_of_mavproxy_and_mission_planner(world, gcs):
    mf, pos = world
    m, tx = gcs
    pos = _airborne(mf, pos)
    v = mf.fleet.vehicles[0]
    lat, lon = mf.home.to_geodetic(-50.0, 60.0)

    def item(current, alt, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd=m.MAV_CMD_NAV_WAYPOINT):
        return parse(
            mf.handle(
                0,
                m.MAVLink_mission_item_int_message(
                    1, 1, 0, frame, cmd, current, 0, 0, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), alt
                ).pack(tx),
                0.0,
                pos[0],
            )
        )

    (ack,) = item(2, 70.0)
    assert ack.get_type() == "MISSION_ACK" and ack.type == m.MAV_MISSION_ACCEPTED
    assert v.target_xy.tolist() == pytest.approx([-50.0, 60.0], abs=0.02) and v.target_alt_m == 70.0
    (ack,) = item(3, 45.0)  # change the altitude only
    assert ack.type == m.MAV_MISSION_ACCEPTED and v.target_alt_m == 45.0
    float_item = m.MAVLink_mission_item_message(
        1, 1, 0, m.MAV_FRAME_GLOBAL, m.MAV_CMD_NAV_WAYPOINT, 2, 0, 0, 0, 0, 0, lat, lon, 548.0
    ).pack(tx)
    (ack,) = parse(mf.handle(0, float_item, 0.0, pos[0]))
    assert ack.type == m.MAV_MISSION_ACCEPTED and v.target_alt_m == pytest.approx(60.0)
    mf.fleet.set_mode(0, Mode.LOITER, pos[0])
    ack, txt = item(2, 70.0)
    assert ack.type == m.MAV_MISSION_ERROR and "needs GUIDED" in txt.text
    ack, txt = item(0, 70.0)  # an upload's item without a MISSION_COUNT
    assert ack.type == m.MAV_MISSION_ERROR and "no upload in progress" in txt.text


def test_modes_speed_and_the_commands_ground_stations_send(world, gcs):
    mf, pos = world
    m, tx = gcs
    pos = _airborne(mf, pos)
    v = mf.fleet.vehicles[0]

    def reply(*params, cmd=m.MAV_CMD_DO_SET_MODE):
        msgs = parse(mf.handle(0, command(m, tx, 1, cmd, *params), 0.0, pos[0]))
        return msgs[0].result, [x for x in msgs[1:]]

    for mode in (Mode.BRAKE, Mode.POSHOLD, Mode.LOITER, Mode.GUIDED):  # MAVSDK hold() = BRAKE in 4.1
        assert reply(1, mode)[0] == m.MAV_RESULT_ACCEPTED and v.mode == mode
    result, (txt,) = reply(1, Mode.AUTO)
    assert result == m.MAV_RESULT_FAILED and "no mission" in txt.text
    result, (txt,) = reply(1, 1)
    assert result == m.MAV_RESULT_FAILED and "ACRO" in txt.text and "not emulated" in txt.text
    result, (txt,) = reply(1, Mode.STABILIZE)
    assert result == m.MAV_RESULT_FAILED and "in flight" in txt.text
    assert reply(1, 8.0, -1, cmd=m.MAV_CMD_DO_CHANGE_SPEED)[0] == m.MAV_RESULT_ACCEPTED and v.speed_limit_mps == 8.0
    assert reply(1, 99.0, -1, cmd=m.MAV_CMD_DO_CHANGE_SPEED)[0] == m.MAV_RESULT_FAILED
    assert reply(90, 0, 1, 0, cmd=m.MAV_CMD_CONDITION_YAW)[0] == m.MAV_RESULT_ACCEPTED and v.yaw_target_deg == 90.0
    assert reply(0, cmd=m.MAV_CMD_DO_PAUSE_CONTINUE)[0] == m.MAV_RESULT_ACCEPTED and v.paused is not None
    assert reply(1, cmd=m.MAV_CMD_DO_PAUSE_CONTINUE)[0] == m.MAV_RESULT_ACCEPTED and v.paused is None
    assert reply(cmd=m.MAV_CMD_NAV_LOITER_UNLIM)[0] == m.MAV_RESULT_ACCEPTED and v.mode == Mode.LOITER
    assert v.speed_limit_mps is None  # a mode change ends a speed change
    assert reply(cmd=m.MAV_CMD_GET_HOME_POSITION)[0] == m.MAV_RESULT_ACCEPTED and mf.take_requests(0) == ("HOME_POSITION",)
    result, (interval,) = reply(m.MAVLINK_MSG_ID_ATTITUDE, cmd=m.MAV_CMD_GET_MESSAGE_INTERVAL)
    assert result == m.MAV_RESULT_ACCEPTED and interval.interval_us == 250_000
    result, (txt,) = reply(cmd=m.MAV_CMD_DO_SET_HOME)
    assert result == m.MAV_RESULT_UNSUPPORTED and "home" in txt.text
    assert reply(cmd=m.MAV_CMD_REQUEST_PROTOCOL_VERSION) == (m.MAV_RESULT_UNSUPPORTED, [])
    result, (txt,) = reply(0, cmd=m.MAV_CMD_DO_FENCE_ENABLE)  # the uploaded fence off, the area stays
    assert result == m.MAV_RESULT_ACCEPTED and not v.tuning.fence_enable and "flight area stays" in txt.text
    assert reply(1, cmd=m.MAV_CMD_DO_FENCE_ENABLE)[0] == m.MAV_RESULT_ACCEPTED and v.tuning.fence_enable
    assert reply(2, cmd=m.MAV_CMD_DO_FENCE_ENABLE)[0] == m.MAV_RESULT_UNSUPPORTED
    stream = m.MAVLink_request_data_stream_message(1, 1, 0, 4, 1).pack(tx)
    (txt,) = parse(mf.handle(0, stream, 0.0, pos[0]))
    assert "SET_MESSAGE_INTERVAL" in txt.text and mf.handle(0, stream, 0.0, pos[0]) == []  # told once
    rtl = parse(mf.handle(0, command(m, tx, 1, m.MAV_CMD_NAV_RETURN_TO_LAUNCH), 0.0, pos[0]))
    assert rtl[0].result == m.MAV_RESULT_ACCEPTED and v.mode == Mode.RTL
