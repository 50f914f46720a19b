"""The ArduCopter backend: configuration and refusals, then a real ArduCopter SITL behind the world.

The SITL tests find the binary at ../shared/sitl/arducopter (or $LBDSIL_SITL_BINARY) and skip with
one line when it is absent.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from sil.arducopter import ArduCopterConfig, resolve_sitl_binary, sitl_params
from sil.telemetry import battery_voltage_v
from sil.world import WorldConfig
from sil.world_process import WorldProcessConfig
from tests.conftest import make_scenario
from world_model.scenario import ScenarioRef

SCENARIO = str(Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml")


def sitl_binary() -> str:
    try:
        return str(resolve_sitl_binary())
    except ValueError as exc:
        pytest.skip(f"no ArduCopter SITL binary here ({exc})")


# --- configuration (no binary needed) -------------------------------------------------------------
def test_the_scenarios_wind_becomes_arducopters():
    from sil.sitl_world import sitl_wind
    from world_model.disturbance import draw
    from world_model.dynamics import WorldModel

    sc = make_scenario("wind.speed_mps=6.0", "wind.from_deg=270.0", "wind.gust_std_mps=1.5")
    (speed, from_deg, turb), en = sitl_wind(sc, draw(WorldModel.from_scenario(sc), 1, 0).wind_mean_mps)
    assert (speed, turb) == (6.0, 1.5) and from_deg == pytest.approx(270.0)
    np.testing.assert_allclose(en, (6.0, 0.0), atol=1e-12)  # from the west: the air moves east
    # a random direction is the episode's draw, the same the env flies
    sc = make_scenario("wind.speed_mps=4.0", "wind.random_direction=true")
    mean = draw(WorldModel.from_scenario(sc), 1, 5).wind_mean_mps
    (speed, from_deg, _), en = sitl_wind(sc, mean)
    rad = math.radians(from_deg)
    np.testing.assert_allclose(en, (-4.0 * math.sin(rad), -4.0 * math.cos(rad)), atol=1e-9)
    assert sitl_wind(make_scenario(), None) == ((0.0, 0.0, 0.0), pytest.approx(np.zeros(2)))


def test_missing_or_unusable_binary_is_named(tmp_path, monkeypatch):
    monkeypatch.delenv("LBDSIL_SITL_BINARY", raising=False)
    missing = tmp_path / "nope" / "arducopter"
    with pytest.raises(ValueError, match=f"{missing}.*does not exist"):
        resolve_sitl_binary(str(missing))
    plain = tmp_path / "arducopter"
    plain.write_text("#!/bin/sh\n")
    plain.chmod(0o644)
    with pytest.raises(ValueError, match=f"{plain}.*not executable"):
        resolve_sitl_binary(str(plain))
    monkeypatch.setenv("LBDSIL_SITL_BINARY", str(missing))
    with pytest.raises(ValueError, match="LBDSIL_SITL_BINARY"):
        ArduCopterConfig(autopilot="arducopter").validate()


def test_refusals():
    with pytest.raises(ValueError, match="autopilot 'px4'"):
        ArduCopterConfig(autopilot="px4").validate()
    with pytest.raises(ValueError, match="sitl_ready_timeout_s"):
        ArduCopterConfig(sitl_ready_timeout_s=0).validate()
    binary = sitl_binary()
    backend = ArduCopterConfig(autopilot="arducopter", sitl_binary=binary)
    with pytest.raises(ValueError, match="lockstep is not available with --autopilot arducopter"):
        WorldProcessConfig(clock="lockstep", vehicles=backend).validate()
    with pytest.raises(ValueError, match="airborne is not available"):
        WorldProcessConfig(clock="x5", airborne=True, vehicles=backend).validate()
    WorldProcessConfig(clock="x5", vehicles=backend).validate()


def test_sitl_parameters_carry_the_scenario():
    p = sitl_params(
        altitude_m=80.0,
        speed_mps=5.0,
        climb_mps=2.5,
        failsafe_fraction=0.15,
        initial_fraction=0.6,
        companion_sysid=191,
        companion_timeout_s=5.0,
        wind=(6.0, 270.0, 1.0),
    )
    assert p["WPNAV_SPEED"] == 500.0 and p["RTL_ALT"] == 8000.0 and p["RTL_ALT_FINAL"] == 8000.0
    # 4 cells, 3.5 V empty, 4.2 V full: 15 % -> 14.42 V, 60 % -> 15.68 V, 5 % -> 14.14 V
    assert p["BATT_LOW_VOLT"] == pytest.approx(14.42) and p["SIM_BATT_VOLTAGE"] == pytest.approx(15.68)
    assert p["BATT_CRT_VOLT"] == pytest.approx(14.14)
    assert p["BATT_LOW_MAH"] == 0 and p["BATT_FS_LOW_ACT"] == 2  # voltage only; low -> RTL
    assert p["MAV_GCS_SYSID"] == 191 and p["FS_GCS_ENABLE"] == 1 and p["FS_GCS_TIMEOUT"] == 5.0
    assert (p["SIM_WIND_SPD"], p["SIM_WIND_DIR"], p["SIM_WIND_TURB"]) == (6.0, 270.0, 1.0)
    off = sitl_params(80.0, 5.0, 2.5, 0.0, 0.6, 191, 0.0, (0.0, 0.0, 0.0))
    assert off["BATT_LOW_VOLT"] == 0 and off["FS_GCS_ENABLE"] == 0
    fast = sitl_params(80.0, 5.0, 2.5, 0.15, 0.6, 191, 5.0, (0.0, 0.0, 0.0), cruise_factor=1.06)
    assert fast["WPNAV_SPEED"] == pytest.approx(530.0) and fast["RTL_SPEED"] == 500.0  # the cruise only
    with pytest.raises(ValueError, match="cruise_factor = 0.9"):
        ArduCopterConfig(cruise_factor=0.9).validate()


def test_the_runtimes_lead_their_targets_only_on_arducopter_and_budget_the_scenarios_wind(tmp_path):
    """The launcher derives the lead from the vehicle: v t_d + v^2 / 2 WPNAV_ACCEL (5 + 25/5 m); the
    emulated autopilot gets none. The guard's wind is the scenario's (speed + one gust deviation),
    taken by every runtime's guard from the scenario itself (no runtime setting)."""
    from fleet_brain.safety import EnergyGuard, EnergyGuardConfig
    from sil.launch import SESSION_WORLD, LaunchConfig, runtime_config
    from world_model.dynamics import WorldModel
    from world_model.physics import worst_wind_j_per_m

    policy = str(Path(SCENARIO).parents[1] / "policies" / "fleet_mappo_tm.lbdpolicy")
    backend = ArduCopterConfig(autopilot="arducopter", sitl_binary=sitl_binary())
    assert sitl_params(80.0, 5.0, 2.5, 0.15, 0.6, 191, 5.0, (0.0, 0.0, 0.0))["WPNAV_ACCEL"] == 250.0
    windy = ("wind.speed_mps=6.0", "wind.from_deg=270.0", "wind.gust_std_mps=2.0")
    for vehicles, lead in ((backend, 10.0), (ArduCopterConfig(), 0.0)):
        world = replace(SESSION_WORLD, vehicles=vehicles)
        cfg = LaunchConfig(scenario=ScenarioRef(SCENARIO, windy), clock="x5", policy=policy, world=world)
        r = runtime_config(cfg, "tcp/127.0.0.1:7447", 1, tmp_path).runtime
        assert (r.waypoints, r.target_lead_m, r.guard_wind_mps) == ("target", pytest.approx(lead), 0.0)
    sc = make_scenario(*windy)
    guard = EnergyGuard(EnergyGuardConfig(), WorldModel.from_scenario(sc))
    assert guard.j_per_m == worst_wind_j_per_m(5.0, 8.0, sc.rotor, 12.0)


def test_a_ground_launch_plans_the_tour_for_the_autopilots_takeoff(tmp_path):
    """From the ground, a policy that plans the fleet's mission (tour or cycle) plans it for the slot its
    runtimes begin: ceil(H / climb / slot) + the handshake = 32 + 4 (emulated) or + 6 (ArduCopter) on
    the paper scenario; airborne, a policy without a plan, or the user's own value: unchanged. An airborne
    launch with takeoff_slots set is refused (it flies from t = 0)."""
    from sil.launch import SESSION_WORLD, LaunchConfig, planned_for_the_ground

    policy = str(Path(SCENARIO).parents[1] / "policies" / "fleet_mappo_tm.lbdpolicy")
    assert ArduCopterConfig().takeoff_slots(80.0, 2.5, 1.0) == 36
    assert ArduCopterConfig(autopilot="arducopter").takeoff_slots(80.0, 2.5, 1.0) == 38
    assert ArduCopterConfig().takeoff_slots(81.0, 2.5, 2.0) == 17 + 4  # 16.2 slots of climb
    backend = ArduCopterConfig(autopilot="arducopter", sitl_binary=sitl_binary())
    for vehicles, slots in ((ArduCopterConfig(), 36), (backend, 38)):
        for pol in (policy, "heuristic:tour-targets", "heuristic:cycle"):
            world = replace(SESSION_WORLD, vehicles=vehicles)
            cfg = LaunchConfig(scenario=ScenarioRef(SCENARIO, ("sensors.count=30",)), policy=pol, world=world)
            got = planned_for_the_ground(cfg.validate()).scenario
            assert got.overrides == ("sensors.count=30", f"uav.takeoff_slots={slots}")
            assert got.load().uav.takeoff_slots == slots
    unchanged = [
        LaunchConfig(scenario=ScenarioRef(SCENARIO), policy=policy, world=replace(SESSION_WORLD, airborne=True)),
        LaunchConfig(scenario=ScenarioRef(SCENARIO), policy=policy.replace("fleet_", "paper_")),
        LaunchConfig(scenario=ScenarioRef(SCENARIO, ("uav.takeoff_slots=40",)), policy=policy),
    ]
    for cfg in unchanged:
        assert planned_for_the_ground(cfg.validate()) == cfg
    with pytest.raises(ValueError, match="takeoff_slots = 40 with airborne"):
        airborne = replace(SESSION_WORLD, airborne=True)
        LaunchConfig(scenario=ScenarioRef(SCENARIO, ("uav.takeoff_slots=40",)), policy=policy, world=airborne).validate()


# --- a real ArduCopter behind the world -------------------------------------------------------------
def _decode(m, frames: list[bytes]) -> list:
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    return [x for f in frames for x in (parser.parse_buffer(f) or []) if x.get_type() != "BAD_DATA"]


@dataclass
class _Flight:
    """What a flight to the targets heard and reached."""

    heard: list = field(default_factory=list)
    """LOCAL_POSITION_NED, BATTERY_STATUS and POSITION_TARGET_LOCAL_NED, as the runtimes hear them."""
    acks: list[tuple[int, int]] = field(default_factory=list)
    """(command, result) of every COMMAND_ACK."""
    reached: list = field(default_factory=list)
    """(world seconds, position) at each target reached."""
    volts: list[tuple[float, float]] = field(default_factory=list)
    """(ArduPilot's battery voltage, the ledger's charge fraction) at every BATTERY_STATUS."""
    phase: str = "guided"
    """guided, arm, takeoff, first, second: where the flight is."""


class _Runtime:
    """Sends to the world's vehicle 1 as a policy runtime does (system 191, the companion)."""

    def __init__(self, world):
        self.world, self.m = world, world.mav.m
        self.tx = self.m.MAVLink(None, srcSystem=191, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER)

    def send(self, msg) -> None:
        self.world.receive(0, msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256

    def command(self, cmd: int, *params: float) -> None:
        self.send(self.m.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params)))))

    def goto(self, east: float, north: float) -> None:
        m = self.m
        self.send(
            m.MAVLink_set_position_target_local_ned_message(
                self.world.slot_stamp_ms(),
                1,
                1,
                m.MAV_FRAME_LOCAL_NED,
                0b110111111000,
                north,
                east,
                -20.0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )


def _fly_to(world, targets: list[tuple[float, float]], capacity_j: float, timeout_s: float = 90.0) -> _Flight:
    """GUIDED, armed, taken off (each command again every second until the vehicle shows it), then
    flown to the first and the second target (east, north; session frame), each until within 1 m."""
    m, rt, f = world.mav.m, _Runtime(world), _Flight()
    t0, sent = time.monotonic(), -1e9
    while time.monotonic() - t0 < timeout_s and len(f.reached) < len(targets):
        while not world.can_step():
            time.sleep(0.001)
            world.idle()
        msgs = _decode(m, world.step()[0])
        f.heard += [x for x in msgs if x.get_type() in ("LOCAL_POSITION_NED", "BATTERY_STATUS", "POSITION_TARGET_LOCAL_NED")]
        f.acks += [(x.command, x.result) for x in msgs if x.get_type() == "COMMAND_ACK"]
        r = world.vehicles[0].report
        if world.substep == 0:  # the companion's heartbeat, once a slot
            rt.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        retry = time.monotonic() - sent > 1.0  # as the runtime does: again until the vehicle shows it
        before = f.phase
        if f.phase == "guided" and r.mode == 4:
            f.phase = "arm"
        elif f.phase == "arm" and r.armed:
            f.phase = "takeoff"
        elif f.phase == "takeoff" and not r.armed:  # ArduCopter disarms a landed vehicle after 10 s
            f.phase = "arm"
        if f.phase != before:
            sent = -1e9  # the next command at once
        if f.phase == "guided" and retry:
            rt.command(m.MAV_CMD_DO_SET_MODE, 1, 4)
            sent = time.monotonic()
        elif f.phase == "arm" and retry:
            rt.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            sent = time.monotonic()
        elif f.phase == "takeoff" and retry and world.alt_m[0] < 1.0:
            rt.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20)
            sent = time.monotonic()
        elif f.phase == "takeoff" and world.fleet.at_altitude()[0]:
            rt.goto(*targets[0])
            f.phase = "first"
        elif f.phase in ("first", "second") and np.hypot(*(world.pos[0] - targets[len(f.reached)])) < 1.0:
            f.reached.append((world.now_s, world.pos[0].copy()))
            if f.phase == "first":
                rt.goto(*targets[1])
            f.phase = "second"
        for x in msgs:
            if x.get_type() == "BATTERY_STATUS":
                f.volts.append((x.voltages[0] / 1000.0, float(world.state.uav_energy_j[0, 0] / capacity_j)))
    return f


def test_world_flies_a_real_arducopter_to_two_targets(tmp_path):
    """One ArduCopter, started off the session's origin: armed, taken off and flown to two targets
    sent as a runtime sends them (session frame); the runtimes hear it in the session frame on the
    world's clock, and the battery ArduPilot reports follows the ledger, which the beam raises."""
    from sil.sitl_world import SitlWorld

    binary = sitl_binary()
    start = (30.0, -20.0)
    sc = ScenarioRef(
        SCENARIO,
        (
            "uav.count=1",
            f"uav.start_positions_m=[[{start[0]}, {start[1]}]]",
            "uav.altitude_m=20",
            "uav.initial_energy_fraction=0.5",
        ),
    ).load()
    world = SitlWorld(sc, WorldConfig(), ArduCopterConfig(autopilot="arducopter", sitl_binary=binary), 10.0, tmp_path)
    m = world.mav.m
    targets = [(60.0, 10.0), (0.0, 40.0)]
    try:
        world.start()
        np.testing.assert_allclose(world.origin_en[0], start, atol=1.0)  # its EKF origin: where it stands
        np.testing.assert_allclose(world.pos[0], start, atol=1.0)
        flight = _fly_to(world, targets, sc.uav.capacity_j)
        heard, acks, reached, volts = flight.heard, flight.acks, flight.reached, flight.volts
        assert len(reached) == 2, (
            f"reached {len(reached)} of 2 targets (phase {flight.phase}, at {world.pos[0]}, "
            f"ArduPilot said {list(world.vehicles[0].texts)})"
        )
        assert (m.MAV_CMD_DO_SET_MODE, 0) in acks and (m.MAV_CMD_COMPONENT_ARM_DISARM, 0) in acks
        assert (m.MAV_CMD_NAV_TAKEOFF, 0) in acks
        # what the runtimes hear: the session frame (NED: x north, y east) and the world's clock
        fixes = [x for x in heard if x.get_type() == "LOCAL_POSITION_NED"]
        last = fixes[-1]
        assert math.hypot(last.y - targets[1][0], last.x - targets[1][1]) < 1.5
        # the guided target, as the teammates' runtimes read it (ArduCopter sends none in this frame)
        reported = [(x.y, x.x) for x in heard if x.get_type() == "POSITION_TARGET_LOCAL_NED"]
        assert reported and np.allclose(reported[-1], targets[1], atol=1e-3)
        assert any(np.allclose(p, targets[0], atol=1e-3) for p in reported)
        stamps = [x.time_boot_ms for x in fixes]
        assert stamps == sorted(stamps) and stamps[-1] <= int(world.now_s * 1000) + 1
        assert stamps[-1] >= int(world.now_s * 1000) - 200
        # the ledger's charge in ArduPilot's own battery report (voltage) and in battery_remaining
        batt = [x for x in heard if x.get_type() == "BATTERY_STATUS"][-1]
        frac = float(world.state.uav_energy_j[0, 0] / sc.uav.capacity_j)
        assert abs(batt.battery_remaining - 100 * frac) <= 2.0  # (relayed up to a slot or two ago)
        late = [(v, f) for v, f in volts[len(volts) // 2 :]]
        assert all(abs(v - battery_voltage_v(f)) < 0.05 for v, f in late[-3:]), late[-3:]
        # inside R_c the beam charges faster than the vehicle spends: the ledger and the voltage rose
        assert world.episode.energy_received_j[0].sum() > 0
        assert volts[-1][0] > volts[0][0] + 0.01 and volts[-1][1] > 0.5
        report = world.sitl_report()
        assert report["version"].startswith("ArduCopter ") and report["vehicles"][0]["armed"]
    finally:
        world.close()
    assert world.vehicles[0].proc.poll() is not None  # stopped


def test_a_dead_sitl_ends_the_world_naming_the_vehicle(tmp_path):
    from sil.arducopter import SitlError
    from sil.sitl_world import SitlWorld

    binary = sitl_binary()
    sc = ScenarioRef(SCENARIO, ("uav.count=1",)).load()
    world = SitlWorld(
        sc,
        WorldConfig(),
        ArduCopterConfig(autopilot="arducopter", sitl_binary=binary, sitl_silence_timeout_s=1.0),
        10.0,
        tmp_path,
    )
    try:
        world.start()
        world.vehicles[0].proc.kill()
        world.vehicles[0].proc.wait()
        with pytest.raises(SitlError, match=r"vehicle 1 exited with signal SIGKILL \(last STATUSTEXT: .*EKF3"):
            for _ in range(200):
                world.step()
                time.sleep(0.01)
    finally:
        world.close()
    assert os.path.isfile(tmp_path / "uav1" / "arducopter.log")


def test_what_a_stopped_vehicle_is_refused_is_what_would_fly_it():
    """`sil.sitl_world._flies`: arming, modes, sticks, NAV/DO commands, MISSION_START and targets are
    refused to a vehicle the world stopped; disarming, requests, parameters and heartbeats pass."""
    from sil.sitl_world import _flies
    from wire import dialect

    m = dialect.load()

    def cmd(command, p1=0.0):
        return m.MAVLink_command_long_message(1, 1, command, 0, p1, 0, 0, 0, 0, 0, 0)

    refused = [
        cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0),
        cmd(m.MAV_CMD_NAV_TAKEOFF),
        cmd(m.MAV_CMD_DO_SET_MODE, 1.0),
        cmd(m.MAV_CMD_DO_REPOSITION),
        cmd(m.MAV_CMD_MISSION_START),
        m.MAVLink_command_int_message(1, 1, 0, m.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_set_mode_message(1, 1, 4),
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_rc_channels_override_message(1, 1, *[1500] * 8),
        m.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0),
    ]
    passed = [
        cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0),
        cmd(m.MAV_CMD_REQUEST_MESSAGE, 33.0),
        cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 33.0),
        m.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1),
        m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
    ]
    assert [_flies(m, x) for x in refused] == [True] * len(refused)
    assert [_flies(m, x) for x in passed] == [False] * len(passed)
