"""Emulated autopilots: command rules, motion at the scenario speed, geofence, failsafe, parity."""

import numpy as np
import pytest

from sil.autopilot import AutopilotConfig, Fleet
from tests.conftest import make_scenario
from wire.ardupilot import Landed, Mode
from world_model import ACTION_DIRECTIONS, BatchedEnv, WorldModel, WorldState, advance_slot


def fleet(*extra):
    sc = make_scenario(*extra)
    return Fleet(WorldModel.from_scenario(sc)), sc


def test_arm_guided_takeoff_and_fly_at_the_scenario_speed():
    f, sc = fleet()
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    assert not f.takeoff(0, 80.0, p[0]).ok  # not armed
    assert f.arm(0, True, p[0]).ok
    assert f.takeoff(0, 80.0, p[0]).reason == "takeoff needs GUIDED mode"
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.takeoff(0, 80.0, p[0]).ok
    assert f.vehicles[0].landed == Landed.TAKEOFF
    assert f.goto(0, np.array([100.0, 0.0])).ok  # kept; flown once at altitude
    for _ in range(40):  # 80 m at 2.5 m/s: 32 s
        p = f.move(p, 1.0)
    v = f.vehicles[0]
    assert v.alt_m == 80.0 and v.landed == Landed.IN_AIR and f.at_altitude().tolist() == [True, False, False, False]
    assert f.goto(0, np.array([101.0, 0.0])).ok
    start = p[0].copy()
    p = f.move(p, 1.0)
    assert np.hypot(*(p[0] - start)) == pytest.approx(5.0) and v.speed_mps == pytest.approx(5.0)
    for _ in range(30):
        p = f.move(p, 0.5)
    assert p[0].tolist() == [101.0, 0.0]  # arrives exactly, no overshoot


def test_command_refusals_name_the_reason():
    f, sc = fleet()
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    assert f.set_mode(1, 42, p[1]).reason == "unknown mode 42"
    f.start_airborne(p)
    assert f.goto(1, np.array([600.0, 0.0])).reason == "geofence: target outside the flight area"
    assert f.goto(1, np.array([np.nan, 0.0])).reason == "target is not a finite position"
    assert f.arm(1, False, p[1]).reason == "cannot disarm in the air"
    f.set_mode(1, Mode.LOITER, p[1])
    assert "need GUIDED mode" in f.goto(1, np.array([10.0, 0.0])).reason


def test_battery_failsafe_switches_to_rtl_into_the_charging_area():
    f, sc = fleet()
    p = np.array([[450.0, 0.0], [0, 1], [0, -1], [-1, 0]])
    f.start_airborne(p)
    energy = np.array([0.1, 0.6, 0.6, 0.6]) * sc.uav.capacity_j
    events = f.after_slot(p, energy, np.ones(4, dtype=bool))
    assert events == [(0, "battery failsafe: RTL to the charging area")]
    v = f.vehicles[0]
    assert v.mode == Mode.RTL and v.failsafe
    assert v.target_xy.tolist() == pytest.approx([230.0, 0.0])  # R_c - margin, toward the site
    assert f.set_mode(0, Mode.GUIDED, p[0]).reason == "battery failsafe active"
    assert f.after_slot(p, energy, np.array([False, True, True, True])) == [(0, "battery exhausted: vehicle down")]
    assert f.vehicles[0].dead and f.goto(0, np.zeros(2)).reason == "vehicle is out of energy"


def test_rtl_point_inside_the_area_is_the_current_position():
    f, _ = fleet()
    assert f.rtl_point(np.array([10.0, 20.0])).tolist() == [10.0, 20.0]


def test_config_validation():
    with pytest.raises(ValueError, match="failsafe_fraction = 1.5"):
        AutopilotConfig(failsafe_fraction=1.5).validate()


def test_guided_waypoints_reproduce_the_batched_env_exactly():
    # the world process loop in miniature: one waypoint of v t_d per slot, 10 sub-steps per slot
    sc = make_scenario("time.episode_slots=120")
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    model = env.model
    w = WorldState.initial(model, env.layouts_for(0))
    f = Fleet(model)
    f.start_airborne(w.uav_pos_m[0])
    rng = np.random.default_rng(4)
    for _ in range(120):
        a = rng.integers(0, 8, size=(1, 4))
        pos = w.uav_pos_m[0]
        for u in range(4):
            f.goto(u, pos[u] + model.step_m * ACTION_DIRECTIONS[a[0, u]])  # refused outside the fence
        p = pos.copy()
        speed = np.zeros(4)
        for _ in range(10):
            p = f.move(p, sc.time.slot_s / 10)
            speed += np.array([v.speed_mps for v in f.vehicles]) / 10  # slot-mean speed for eq. (4)
        advance_slot(model, w, p[None], speed[None], flying=f.at_altitude()[None])
        f.after_slot(w.uav_pos_m[0], w.uav_energy_j[0], w.uav_alive[0])
        res = env.step(a)
        np.testing.assert_array_equal(w.uav_pos_m, env.world.uav_pos_m)
        np.testing.assert_array_equal(w.uav_energy_j, env.world.uav_energy_j)
        np.testing.assert_array_equal(w.sensor_age_s, env.world.sensor_age_s)
    assert w.peak_aoi_s[0] == res.info["peak_aoi_s"][0]


def test_hold_modes_stop_where_the_vehicle_is_and_the_same_mode_changes_nothing():
    f, sc = fleet()
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    f.start_airborne(p)
    for mode in (Mode.BRAKE, Mode.LOITER, Mode.POSHOLD):  # MAVSDK hold(), QGroundControl pause, a pilot
        assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.goto(0, np.array([100.0, 0.0]), 60.0).ok
        p = f.move(p, 1.0)  # under way: 5 m east, 2.5 m down
        assert f.set_mode(0, mode, p[0]).ok
        v = f.vehicles[0]
        held, held_alt = p[0].copy(), v.alt_m
        for _ in range(5):
            p = f.move(p, 1.0)
        assert p[0].tolist() == held.tolist() and v.alt_m == held_alt and v.speed_mps == 0.0, mode
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.goto(0, np.array([100.0, 0.0])).ok
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok  # already GUIDED: the target is kept
    assert f.vehicles[0].target_xy.tolist() == [100.0, 0.0]
    assert "no mission" in f.set_mode(0, Mode.AUTO, p[0]).reason
    assert "not emulated" in f.set_mode(0, 7, p[0]).reason  # CIRCLE
    assert f.set_mode(0, Mode.STABILIZE, p[0]).reason == "STABILIZE in flight: no RC is emulated"


def test_arming_follows_arducopter_modes_and_the_pre_arm_battery_check():
    f, sc = fleet("uav.initial_energy_fraction=0.1")
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    assert f.arm(0, True, p[0]).reason == "pre-arm: battery below the failsafe level"
    f, sc = fleet()
    for mode in (Mode.LAND, Mode.BRAKE):
        assert f.set_mode(0, mode, p[0]).ok
        assert f.arm(0, True, p[0]).reason == f"arming not allowed in {mode.name}"
    assert f.set_mode(0, Mode.LOITER, p[0]).ok and f.arm(0, True, p[0]).ok
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.takeoff(0, 20.0, p[0]).ok
    for _ in range(10):
        p = f.move(p, 1.0)
    assert f.vehicles[0].alt_m == 20.0 and f.takeoff(0, 30.0, p[0]).reason == "takeoff: already flying"


def test_velocity_targets_fly_for_three_seconds_and_stop_at_the_fence():
    f, sc = fleet("uav.count=1", "uav.start_positions_m=[[490,0]]")
    p = np.array([[490.0, 0.0]])
    f.start_airborne(p)
    assert f.velocity(0, (-2.0, 0.0, 1.0)).ok  # west 2 m/s, climbing 1 m/s
    for _ in range(10):
        p = f.move(p, 0.5)
    v = f.vehicles[0]
    assert p[0].tolist() == pytest.approx([484.0, 0.0]) and v.alt_m == pytest.approx(83.0)  # 3 s, then stopped
    assert v.velocity_cmd is None and v.target_xy.tolist() == pytest.approx([484.0, 0.0])
    assert f.velocity(0, (9.0, 0.0, 0.0)).ok  # east, over the edge: capped at v, held at the fence
    for _ in range(6):
        p = f.move(p, 0.5)
    assert np.hypot(*p[0]) <= sc.area.radius_m and p[0][0] > 495.0
    assert f.velocity(0, (np.nan, 0.0, 0.0)).reason == "velocity target is not finite"


def test_change_speed_heading_and_rtl_climbing_first():
    f, sc = fleet()
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    f.start_airborne(p)
    assert f.set_speed(0, 1, 8.0).ok and f.goto(0, p[0] + np.array([0.0, 100.0])).ok
    p = f.move(p, 1.0)
    v = f.vehicles[0]
    assert v.speed_mps == 8.0 and v.vel_en_mps == (0.0, 8.0) and v.heading_deg == 0.0  # north
    assert f.goto(0, p[0] + np.array([-100.0, 0.0])).ok  # now west
    p = f.move(p, 1.0)
    assert v.heading_deg == 300.0 and v.yaw_rate_dps == -60.0  # turning at 60 deg/s
    p = f.move(p, 1.0)
    assert v.heading_deg == 270.0
    assert f.set_speed(0, 1, 50.0).reason.startswith("change speed: 50 m/s outside")
    assert f.set_speed(0, 1, -2.0).ok and v.speed_limit_mps is None  # back to the default
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.goto(0, np.array([400.0, 0.0]), 40.0).ok
    for _ in range(90):
        p = f.move(p, 1.0)
    assert v.alt_m == 40.0 and p[0].tolist() == [400.0, 0.0]
    assert f.rtl(0, p[0]).ok and v.climb_first  # below the return altitude: climb first
    start = p[0].copy()
    for _ in range(15):
        p = f.move(p, 1.0)
    assert p[0].tolist() == start.tolist() and v.alt_m == pytest.approx(77.5) and v.landed == Landed.IN_AIR
    for _ in range(40):
        p = f.move(p, 1.0)
    assert not v.climb_first and np.hypot(*p[0]) == pytest.approx(230.0)


def test_auto_flies_takeoff_speed_change_waypoints_with_a_hold_and_rtl_then_holds():
    from sil.mission import DO_CHANGE_SPEED, NAV_RETURN_TO_LAUNCH, NAV_TAKEOFF, NAV_WAYPOINT, Step

    f, sc = fleet()
    p = np.array(sc.uav.start_positions_m, dtype=np.float64)
    v = f.vehicles[0]
    steps = [
        Step(1, NAV_TAKEOFF, alt_m=20.0),
        Step(2, DO_CHANGE_SPEED, speed_mps=8.0),
        Step(3, NAV_WAYPOINT, (1.0, 40.0), 20.0, hold_s=2.0),
        Step(4, NAV_WAYPOINT, (41.0, 40.0), None),
        Step(5, NAV_RETURN_TO_LAUNCH),
    ]
    assert f.set_mode(0, Mode.AUTO, p[0]).ok and v.mode == Mode.AUTO  # disarmed: entered, it waits
    assert f.arm(0, True, p[0]).reason and not v.armed  # arming is refused in AUTO
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.arm(0, True, p[0]).ok
    assert f.set_mode(0, Mode.AUTO, p[0]).reason == "AUTO: no mission uploaded"  # armed: a mission is needed
    assert f.arm(0, False, p[0]).ok
    f.set_mission(0, steps, 6, p[0])
    assert f.set_mode(0, Mode.GUIDED, p[0]).ok and f.arm(0, True, p[0]).ok and f.set_mode(0, Mode.AUTO, p[0]).ok
    speeds, at_wp3 = [], 0
    for _ in range(600):
        p = f.move(p, 0.1)
        speeds.append(v.speed_mps)
        at_wp3 += p[0].tolist() == [1.0, 40.0]
        if v.mission_done:
            break
    reached = [n[1] for n in v.notices if n[0] == "reached"]
    # a DO_ item is done at once, never "reached" (ArduCopter's verify_command)
    assert reached == [1, 3, 4, 5] and v.mode == Mode.AUTO and ("text", "mission complete") in v.notices
    assert max(speeds) == pytest.approx(8.0)  # DO_CHANGE_SPEED; RTL at v afterwards
    assert at_wp3 >= 20  # held 2 s at the waypoint
    assert p[0].tolist() == pytest.approx(f.rtl_point(p[0]).tolist()) and v.alt_m == 80.0  # RTL_ALT = H


def test_tuning_defaults_change_nothing_and_fence_zones_stop_velocity_targets():
    from sil.mission import Zones

    f, sc = fleet()
    t = f.vehicles[0].tuning
    assert (t.rtl_alt_m, t.failsafe_fraction, t.companion_timeout_s, t.fence_radius_m, t.alt_max_m, t.wpnav_speed_mps) == (
        sc.uav.altitude_m,
        f.cfg.failsafe_fraction,
        f.cfg.companion_timeout_s,
        sc.area.radius_m,
        f.alt_max_m,
        None,
    )
    p = np.zeros((4, 2))
    f.start_airborne(p)
    t.zones = Zones(exclude_circles=((0.0, 15.0, 5.0),))
    assert "exclusion circle" in f.goto(0, np.array([0.0, 15.0])).reason
    assert f.goto(1, np.array([0.0, 15.0])).ok  # another vehicle's fence is its own
    assert f.velocity(0, (0.0, 5.0, 0.0)).ok
    for _ in range(60):
        p = f.move(p, 0.1)
    assert 9.5 < p[0][1] <= 10.0 + 1e-9  # stopped at the circle's edge
    t.fence_enable = False
    assert f.goto(0, np.array([0.0, 15.0])).ok


def test_with_arducopter_dynamics_a_guided_target_is_flown_with_acceleration_and_braking():
    """`dynamics.model = "arducopter"`: the same goto accelerates out of the hover, cruises at v and brakes to a
    stop on the target, later than the kinematic point; switching GUIDED back starts from rest."""
    sc = make_scenario()
    shaped = Fleet(WorldModel.from_scenario(make_scenario("dynamics.model=arducopter")))
    kinematic = Fleet(WorldModel.from_scenario(sc))
    times = {}
    for name, f in (("shaped", shaped), ("kinematic", kinematic)):
        p = np.array(sc.uav.start_positions_m, dtype=np.float64)
        f.start_airborne(p)
        assert f.goto(0, p[0] + [100.0, 0.0]).ok
        speeds, t = [], 0.0
        while np.hypot(*(p[0] - (np.array(sc.uav.start_positions_m[0]) + [100.0, 0.0]))) > 0.05 and t < 60:
            p = f.move(p, 0.1)
            speeds.append(f.vehicles[0].speed_mps)
            t += 0.1
        times[name] = t
        if name == "shaped":
            assert speeds[0] < 0.1 and max(speeds) == pytest.approx(5.0, abs=0.3) and speeds[-1] < 0.5
            assert p[1:].tolist() == np.array(sc.uav.start_positions_m, dtype=np.float64)[1:].tolist()
    assert times["kinematic"] == pytest.approx(20.0, abs=0.11)
    assert 21.0 < times["shaped"] < 27.0
    with pytest.raises(ValueError, match="dynamics.model = 'wobbly'"):
        make_scenario("dynamics.model=wobbly")


def test_a_vehicle_the_fence_closes_round_breaches_and_returns_one_never_inside_is_left_alone():
    """ArduCopter's FENCE_ACTION 1: a vehicle in flight that was inside its fence and is now outside
    (FENCE_RADIUS shrunk under it, or a straight leg across an uploaded exclusion circle) switches to
    RTL with a STATUSTEXT; the conformance suite found ArduCopter doing so (fence_enabled_while_outside)."""
    from sil.mission import Zones

    f, _sc = fleet()
    p = np.array([[80.0, 0.0], [0.0, 1.0], [0.0, -1.0], [-1.0, 0.0]])
    f.start_airborne(p)
    p = f.move(p, 0.1)
    assert all(v.mode == Mode.GUIDED for v in f.vehicles)
    f.vehicles[0].tuning.fence_radius_m = 50.0  # vehicle 0 is 80 m out: breached
    p = f.move(p, 0.1)
    v = f.vehicles[0]
    assert v.mode == Mode.RTL and ("text", "geofence breached (outside the flight area): RTL") in v.notices
    assert [w.mode for w in f.vehicles[1:]] == [Mode.GUIDED] * 3
    # a leg across an exclusion circle: the targets at its ends are allowed, the crossing is a breach
    f.vehicles[1].tuning.zones = Zones(exclude_circles=((0.0, 20.0, 5.0),))
    assert f.goto(1, np.array([0.0, 40.0])).ok
    for _ in range(100):
        p = f.move(p, 0.1)
    assert f.vehicles[1].mode == Mode.RTL and 14.0 < p[1][1] < 16.0 + 5.0
    # never inside (started outside the shrunk fence, hovering): no breach
    g, _ = fleet()
    q = np.array([[80.0, 0.0], [0.0, 1.0], [0.0, -1.0], [-1.0, 0.0]])
    g.vehicles[0].tuning.fence_radius_m = 50.0
    g.start_airborne(q)
    for _ in range(3):
        q = g.move(q, 0.1)
    assert g.vehicles[0].mode == Mode.GUIDED and g.vehicles[0].inside_fence is False
