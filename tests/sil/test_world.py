"""The emulated world over MAVLink, in-process: lockstep parity with the batched env, failsafe."""

import numpy as np
import pytest

from sil.autopilot import Mode
from sil.world import World, WorldConfig
from tests.conftest import make_scenario
from wire import dialect
from world_model import ACTION_DIRECTIONS, BatchedEnv


def parse_all(frames):
    rx = dialect.load().MAVLink(None)
    return [m for f in frames for m in (rx.parse_buffer(f) or [])]


def target_frame(m, tx, sysid, slot_ms, north, east, alt):
    return m.MAVLink_set_position_target_local_ned_message(
        slot_ms, sysid, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, north, east, -alt, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(tx)


def send_moves(world, m, tx, actions, step_m):
    """Each UAV's runtime waypoint for its compass move: its (here exact) position + v t_d * direction,
    over the wire as float32."""
    for u in range(actions.shape[1]):
        x, y = world.state.uav_pos_m[0, u] + step_m * ACTION_DIRECTIONS[actions[0, u]]
        world.receive(u, target_frame(m, tx, u + 1, world.slot_stamp_ms(), y, x, 80.0))


def test_scripted_actions_over_mavlink_reproduce_the_batched_env():
    sc = make_scenario("time.episode_slots=80")
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    world = World(sc, WorldConfig(substeps=10), airborne=True)
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=200, srcComponent=1)
    rng = np.random.default_rng(9)
    step_m = env.model.step_m
    while not world.done:
        actions = rng.integers(0, 8, size=(1, 4))
        assert world.waiting_for() == [0, 1, 2, 3]
        send_moves(world, m, tx, actions, step_m)
        assert world.waiting_for() == []
        for _ in range(10):
            world.step()
        res = env.step(actions)
        # float32 waypoints are snapped to the compass moves: the trajectory is bit-identical
        np.testing.assert_array_equal(world.state.uav_pos_m, env.world.uav_pos_m)
        np.testing.assert_array_equal(world.state.uav_energy_j, env.world.uav_energy_j)
        np.testing.assert_array_equal(world.state.sensor_age_s, env.world.sensor_age_s)
    assert world.state.peak_aoi_s[0] == res.info["peak_aoi_s"][0]


def test_battery_follows_eq_4_outside_and_eq_2_inside():
    from world_model import physics

    sc = make_scenario(
        "uav.count=1", "uav.start_positions_m=[[400,0]]", "sensors.count=1", "sensors.positions_m=[[-450,0]]"
    )  # no sensor nearby: no reception energy
    world = World(sc, WorldConfig(substeps=4), airborne=True)
    e0 = world.state.uav_energy_j[0, 0]
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=200, srcComponent=1)
    world.receive(0, target_frame(m, tx, 1, 0, 0.0, 350.0, 80.0))  # 50 m west: 10 slots at 5 m/s
    for _ in range(4 * 10):
        world.step()
    p5 = float(physics.propulsion_power_w(5.0, sc.rotor))
    assert world.state.uav_energy_j[0, 0] == pytest.approx(e0 - 10 * p5, rel=1e-12)
    world.receive(0, target_frame(m, tx, 1, 10000, 0.0, 100.0, 80.0))  # into the beam
    for _ in range(4 * 60):
        world.step()
    e1 = world.state.uav_energy_j[0, 0]
    for _ in range(4 * 5):  # hover at (100, 0) for 5 slots
        world.step()
    gain = physics.laser_power_w(np.hypot(100.0, 80.0), sc.laser) - physics.propulsion_power_w(0.0, sc.rotor)
    assert world.state.uav_energy_j[0, 0] == pytest.approx(e1 + 5 * gain, rel=1e-12)


def test_battery_falls_outside_and_rises_inside_and_failsafe_brings_it_home():
    sc = make_scenario(
        "uav.count=1", "uav.start_positions_m=[[400,0]]", "uav.initial_energy_fraction=0.17", "time.episode_slots=200"
    )
    world = World(sc, WorldConfig(substeps=5), airborne=True)
    e0 = world.state.uav_energy_j[0, 0]
    texts = []
    for _ in range(5 * 60):
        out = world.step()
        texts += [x.text for x in parse_all(out[0]) if x.get_type() == "STATUSTEXT"]
    v = world.fleet.vehicles[0]
    assert any("battery failsafe" in t for t in texts)
    assert v.mode == Mode.RTL and world.state.uav_pos_m[0, 0, 0] < 400.0
    assert world.state.uav_energy_j[0, 0] < e0  # flew outside the beam
    for _ in range(5 * 60):
        world.step()
    assert np.hypot(*world.state.uav_pos_m[0, 0]) <= 250.0
    e_in = world.state.uav_energy_j[0, 0]
    for _ in range(5 * 10):
        world.step()
    assert world.state.uav_energy_j[0, 0] > e_in  # charging inside R_c, eq. (2)


def test_beacons_report_sensors_in_radio_range():
    sc = make_scenario(
        "uav.count=1", "uav.start_positions_m=[[0,0]]", "sensors.count=3", "sensors.positions_m=[[10,0],[150,0],[300,0]]"
    )
    world = World(sc, WorldConfig(substeps=2, fleet_beacons=False), airborne=True)
    frames = world.step()[0] + world.step()[0]
    beacons = [x for x in parse_all(frames) if x.get_type() == "LBDSIL_SENSOR_BEACON"]
    assert sorted(b.sensor_id for b in beacons) == [0, 1]  # 300 m is out of the 200 m range
    b1 = next(b for b in beacons if b.sensor_id == 1)
    assert (b1.x, b1.y, b1.age) == (0.0, 150.0, 1.0)  # NED: north 0, east 150; 1 s old
    m = world.mav.m
    assert {b.source for b in beacons} == {m.LBDSIL_BEACON_SOURCE_RADIO}
    # with the fleet's age table (the default) the far sensor comes too, marked FLEET
    world = World(sc, WorldConfig(substeps=2), airborne=True)
    msgs = parse_all(world.step()[0] + world.step()[0])
    src = {b.sensor_id: b.source for b in msgs if b.get_type() == "LBDSIL_SENSOR_BEACON"}
    assert src == {0: m.LBDSIL_BEACON_SOURCE_RADIO, 1: m.LBDSIL_BEACON_SOURCE_RADIO, 2: m.LBDSIL_BEACON_SOURCE_FLEET}
    (energy,) = [x for x in msgs if x.get_type() == "LBDSIL_ENERGY_STATUS"]
    assert energy.energy == pytest.approx(world.state.uav_energy_j[0, 0], rel=1e-7)
    assert (energy.capacity, energy.alive, energy.time_boot_ms) == (30000.0, 1, 1000)


def test_fleet_beacons_on_change_keep_every_runtimes_table_exact_with_far_fewer_frames():
    """fleet_beacon_refresh_slots = 10: a vehicle gets a sensor's fleet beacon when it was served
    or changed status, and every 10 slots; aged in between, its table equals the true ages at every
    slot boundary, exactly, with a fraction of the beacons."""
    sc = make_scenario(
        "uav.count=2",
        "uav.start_positions_m=[[0,0],[400,0]]",
        "sensors.count=5",
        "sensors.positions_m=[[5,0],[405,0],[150,150],[-300,0],[0,-350]]",
        "time.episode_slots=60",
    )
    counts = {}
    for k in (1, 10):
        world = World(sc, WorldConfig(substeps=2, fleet_beacon_refresh_slots=k), airborne=True)
        m = world.mav.m
        table = [{}, {}]  # per vehicle: sensor -> (time of report, age then)
        frames = world.snapshot()
        n = 0
        for slot in range(1, 41):
            for u in (0, 1):
                for b in (x for x in parse_all(frames[u]) if x.get_type() == "LBDSIL_SENSOR_BEACON"):
                    table[u][b.sensor_id] = (b.time_boot_ms / 1000.0, b.age)
                    n += b.source == m.LBDSIL_BEACON_SOURCE_FLEET
            t = world.now_s
            for u in (0, 1):  # the runtime's rule: the age at report plus the time since
                seen = {s: a + (t - t0) for s, (t0, a) in table[u].items()}
                assert seen == {s: float(world.state.sensor_age_s[0, s]) for s in range(5)}, (k, slot, u)
            frames = world.step()
            while world.substep:
                more = world.step()
                frames = {u: frames[u] + more[u] for u in frames}
        counts[k] = n
    # sensors 0 and 1 are served every slot (a beacon each time), the other three come every 10 slots
    assert counts == {1: 320, 10: 110}, counts


def test_world_config_validation():
    with pytest.raises(ValueError, match="substeps = 0"):
        WorldConfig(substeps=0).validate()


def test_telemetry_rates_are_configurable():
    sc = make_scenario("uav.count=1", "uav.start_positions_m=[[0,0]]")
    world = World(sc, WorldConfig(substeps=10, rates_hz=(("GLOBAL_POSITION_INT", 2.0), ("HEARTBEAT", 0.0))), airborne=True)
    frames = [f for _ in range(20) for f in world.step()[0]]  # two seconds
    types = [x.get_type() for x in parse_all(frames)]
    assert types.count("GLOBAL_POSITION_INT") == 4 and "HEARTBEAT" not in types
    with pytest.raises(ValueError, match="unknown message 'GPS'"):
        WorldConfig(rates_hz=(("GPS", 1.0),)).validate()


def test_companion_loss_failsafe_rtl_after_fs_comp_timeout_and_the_companion_takes_it_back():
    sc = make_scenario("time.episode_slots=40")
    world = World(sc, WorldConfig(substeps=2), airborne=True)
    m = dialect.load()
    companion = [m.MAVLink(None, srcSystem=190 + u + 1, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER) for u in range(4)]
    gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)

    def heartbeat(tx):
        return m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(tx)

    def run_slot(talking):
        for u in talking:
            world.receive(u, heartbeat(companion[u]))
        world.receive(3, heartbeat(gcs))  # a ground station's heartbeat is not the companion's
        return [f for _ in range(2) for frames in world.step().values() for f in frames]

    run_slot([0, 1, 2])  # UAV 4 never had a companion: never failsafed
    timeout_s = world.fleet.cfg.companion_timeout_s
    assert world.mav.params["FS_COMP_TIMEOUT"] == timeout_s == 5.0
    silent_slots = 0
    while world.fleet.vehicles[0].mode == Mode.GUIDED and silent_slots < 20:
        run_slot([1, 2])  # UAV 1's companion went quiet
        silent_slots += 1
    # heard at t = 0 s; the check after slot k runs at t = k + 1 s: RTL once more than 5 s passed
    assert silent_slots == 5 and world.fleet.vehicles[0].mode == Mode.RTL
    assert [e for e in world.events if e[0] == 0] == [
        (0, "companion failsafe: companion silent for 6 s: RTL to the charging area")
    ]
    assert [v.mode for v in world.fleet.vehicles[1:]] == [Mode.GUIDED] * 3
    assert world.waiting_for() == [1, 2, 3]  # lockstep waits only for GUIDED vehicles
    for _ in range(10):
        run_slot([1, 2])
    assert len([e for e in world.events if e[0] == 0]) == 1  # one failsafe, not one per slot
    # the runtime comes back: it is heard and asks for GUIDED, which is granted (battery fine)
    guided = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, Mode.GUIDED, 0, 0, 0, 0, 0)
    acks = parse_all(world.receive(0, guided.pack(companion[0])))
    assert [(a.command, a.result) for a in acks if a.get_type() == "COMMAND_ACK"] == [
        (m.MAV_CMD_DO_SET_MODE, m.MAV_RESULT_ACCEPTED)
    ]
    assert world.fleet.vehicles[0].mode == Mode.GUIDED and not world.fleet.vehicles[0].companion_lost


def test_lockstep_holds_t0_for_the_takeoff_of_the_vehicles_whose_runtimes_came():
    """From the ground, t = 0 waits for each vehicle of `starting` until its takeoff is accepted
    (GUIDED, armed, NAV_TAKEOFF), not for the others; after t = 0 a climbing vehicle holds nobody up."""
    world = World(make_scenario("time.episode_slots=40"), WorldConfig(substeps=2), airborne=False)
    m = dialect.load()
    companion = m.MAVLink(None, srcSystem=191, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert world.waiting_for() == [] and world.waiting_for([0, 2]) == [0, 2]

    def command(cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        acks = parse_all(world.receive(0, m.MAVLink_command_long_message(1, 1, cmd, 0, *p).pack(companion)))
        assert [(a.command, a.result) for a in acks if a.get_type() == "COMMAND_ACK"] == [(cmd, m.MAV_RESULT_ACCEPTED)]

    command(m.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED)
    command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert world.waiting_for([0, 2]) == [0, 2]  # armed on the ground: no takeoff yet
    command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 80)
    assert world.waiting_for([0, 2]) == [2]
    for _ in range(2):
        world.step()
    assert world.now_s == 1.0 and world.waiting_for([0, 2]) == []  # only t = 0 waits for a takeoff


@pytest.mark.parametrize(
    "overrides",
    [
        ("wind.speed_mps=6.0", "wind.from_deg=250.0", "wind.gust_std_mps=1.0"),
        (
            "events.uav_lost=[[2, 30]]",
            "events.lbd_outages=[[-1, 10, 40]]",
            "events.sensor_failures=3",
            "events.sensor_arrivals=2",
            "events.window_slots=[5, 60]",
        ),
        ("wind.speed_mps=9.0", "wind.from_deg=90.0"),  # headwinds beyond the airspeed limit: slower moves
    ],
)
def test_lockstep_world_flies_the_envs_wind_and_events(overrides):
    """The emulated world draws the episode's wind and events as `env.reset(seed)` does and flies them
    with the same rules: scripted moves over MAVLink give the env's trajectory, batteries and ages."""
    sc = make_scenario("time.episode_slots=70", *overrides)
    env = BatchedEnv(sc, 1)
    env.reset(0)
    world = World(sc, WorldConfig(substeps=10), airborne=True)
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=200, srcComponent=1)
    rng = np.random.default_rng(4)
    step_m = env.model.step_m
    while not world.done:
        actions = rng.integers(0, 8, size=(1, 4))
        send_moves(world, m, tx, actions, step_m)
        for _ in range(10):
            world.step()
        env.step(actions)
        np.testing.assert_allclose(world.state.uav_pos_m, env.world.uav_pos_m, atol=1e-9)
        np.testing.assert_allclose(world.state.uav_energy_j, env.world.uav_energy_j, rtol=1e-12)
        np.testing.assert_array_equal(world.state.sensor_age_s, env.world.sensor_age_s)
        np.testing.assert_array_equal(world.state.uav_alive, env.world.uav_alive)
    stats = world.episode_stats()
    assert stats.peak_aoi_s == env.world.peak_aoi_s[0]
    if "events" in overrides[0]:
        assert stats.lost_uavs == 1 and stats.dead_uavs == 0
        assert (2, "vehicle lost (scenario event): down") in world.events
