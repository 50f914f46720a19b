"""The runtime's mission state machine: startup, the autopilot's failsafes (followed, then taken back)
and the operator's authority (a ground station's mode change is never undone by the runtime)."""

from __future__ import annotations

import math
import time

import numpy as np

from policy_runtime.mission import Event, Mission, MissionConfig, Phase
from policy_runtime.telemetry import TelemetryDecoder, VehicleState
from sil.world import World, WorldConfig
from tests.conftest import make_scenario
from wire import dialect
from wire.ardupilot import Mode

H = 80.0


def vehicle(mode: Mode | None, alt_m: float = H, armed: bool = True, battery: float = 0.9, **flags) -> VehicleState:
    v = VehicleState(
        mode=None if mode is None else int(mode),
        armed=armed,
        alt_m=alt_m,
        battery_fraction=battery,
        last_heartbeat_s=time.monotonic(),
    )
    for name, value in flags.items():
        setattr(v, name, value)
    return v


def in_mission() -> Mission:
    mission = Mission(MissionConfig(H, command_retry_s=0.5))
    mission.on_heartbeat()
    assert mission.step(vehicle(Mode.GUIDED), time.monotonic()) == (None, Event.MISSION)
    return mission


def steps(mission: Mission, v: VehicleState, seconds: float = 30.0) -> list:
    """Commands the mission sends over `seconds` of (pretended) wall time, every 0.1 s, acks answered."""
    sent, t0 = [], time.monotonic()
    for k in range(int(seconds * 10)):
        v.last_heartbeat_s = t0 + k * 0.1
        cmd, _ = mission.step(v, t0 + k * 0.1)
        if cmd is not None:
            sent.append(cmd.name)
            mission.sent(cmd, t0 + k * 0.1)
            mission.on_ack(cmd.command, v)
    return sent


def test_startup_from_the_ground_is_guided_arm_takeoff_then_the_mission():
    mission = Mission(MissionConfig(H))
    now = time.monotonic()
    assert mission.step(vehicle(None, alt_m=0.0, armed=False), now) == (None, None)  # no heartbeat yet
    mission.on_heartbeat()
    names = []
    for v in (vehicle(Mode.STABILIZE, 0.0, False), vehicle(Mode.GUIDED, 0.0, False), vehicle(Mode.GUIDED, 0.0)):
        cmd, _ = mission.step(v, now)
        names.append(cmd.name)
        mission.on_ack(cmd.command, v)
    assert names == ["guided", "arm", "takeoff"]
    assert mission.step(vehicle(Mode.GUIDED, 40.0), now) == (None, None)  # climbing
    assert mission.step(vehicle(Mode.GUIDED), now) == (None, Event.MISSION) and mission.flying(vehicle(Mode.GUIDED))


def test_an_accepted_ack_advances_the_startup_at_once_and_only_the_pending_commands_ack_counts():
    """GUIDED -> arm -> takeoff within 0.2 s of wall time, with no HEARTBEAT in between (ArduPilot
    ACKs DO_SET_MODE and ARM once done); the ACK of another command moves nothing."""
    mission = Mission(MissionConfig(H, command_retry_s=0.5))
    mission.on_heartbeat()
    v, now = vehicle(Mode.STABILIZE, 0.0, False), time.monotonic()
    cmd, _ = mission.step(v, now)
    mission.sent(cmd, now)
    mission.on_ack("MAV_CMD_COMPONENT_ARM_DISARM", v)  # not the answer to DO_SET_MODE
    assert mission.step(v, now + 0.1) == (None, None) and v.mode == Mode.STABILIZE and not v.armed
    mission.on_ack("MAV_CMD_DO_SET_MODE", v)
    assert v.mode == Mode.GUIDED
    names = [cmd.name]
    for k in (1, 2):
        cmd, _ = mission.step(v, now + 0.1 * k)
        names.append(cmd.name)
        mission.sent(cmd, now + 0.1 * k)
        mission.on_ack(cmd.command, v)
    assert names == ["guided", "arm", "takeoff"] and v.armed


def test_an_operator_mode_change_is_never_undone_until_the_operator_hands_back_guided():
    mission = in_mission()
    rtl = vehicle(Mode.RTL, battery=0.9)  # no CRITICAL heartbeat, no failsafe text: the operator's RTL
    assert mission.step(rtl, time.monotonic()) == (None, Event.OPERATOR) and mission.phase == Phase.OPERATOR
    assert steps(mission, rtl) == []  # at altitude, battery full: still nothing (was: GUIDED 9.5 s later)
    assert steps(mission, vehicle(Mode.BRAKE)) == [] and steps(mission, vehicle(Mode.LAND, alt_m=0.0)) == []
    assert not mission.flying(vehicle(Mode.LOITER))
    assert mission.step(vehicle(Mode.GUIDED), time.monotonic()) == (None, Event.MISSION)
    assert mission.flying(vehicle(Mode.GUIDED))
    # any other mode out of the mission is the operator's too (LOITER, POSHOLD, ...)
    assert mission.step(vehicle(Mode.LOITER), time.monotonic()) == (None, Event.OPERATOR)


def test_a_failsafe_is_followed_and_taken_back_once_charged_unless_the_operator_takes_over():
    mission = in_mission()
    rtl = vehicle(Mode.RTL, battery=0.2, status_failsafe=True)  # HEARTBEAT system_status CRITICAL
    assert mission.step(rtl, time.monotonic()) == (None, Event.FAILSAFE) and mission.phase == Phase.FAILSAFE
    assert steps(mission, rtl, 5.0) == []  # charging: below resume_fraction
    rtl.battery_fraction = 0.5
    assert steps(mission, rtl, 1.0)[:1] == ["resume"]
    mission = in_mission()  # a failsafe told by STATUSTEXT only
    assert mission.step(vehicle(Mode.RTL, failsafe_text=True), time.monotonic()) == (None, Event.FAILSAFE)
    assert mission.step(vehicle(Mode.LOITER, status_failsafe=True), time.monotonic()) == (None, Event.OPERATOR)
    assert steps(mission, vehicle(Mode.RTL, battery=0.9, status_failsafe=True)) == []  # the operator's now


def test_a_vehicle_found_flying_in_another_mode_is_not_taken_and_a_hand_back_climbs_to_h():
    mission = Mission(MissionConfig(H))
    mission.on_heartbeat()
    assert mission.step(vehicle(Mode.LOITER, 30.0), time.monotonic()) == (None, Event.OPERATOR)
    mission = Mission(MissionConfig(H))
    mission.on_heartbeat()
    assert mission.step(vehicle(Mode.RTL, status_failsafe=True), time.monotonic()) == (None, Event.FAILSAFE)
    # handed back in GUIDED at 40 m (a ground station flew it there): climb to H where it is, then the mission
    mission.phase = Phase.OPERATOR
    low = vehicle(Mode.GUIDED, 40.0)
    assert mission.step(low, time.monotonic()) == (None, Event.HANDED_BACK) and mission.phase == Phase.STARTUP
    cmd, _ = mission.step(low, time.monotonic())
    assert cmd.name == "climb" and cmd.command == "MAV_CMD_DO_REPOSITION" and cmd.params[6] == H
    assert cmd.params[4:6] == (0.0, 0.0) and math.isnan(cmd.params[3])  # lat = lon = 0: where it is
    mission.sent(cmd, time.monotonic())
    mission.on_ack(cmd.command, low)
    assert steps(mission, low, 2.0) == []  # asked once
    assert mission.step(vehicle(Mode.GUIDED), time.monotonic()) == (None, Event.MISSION)
    # handed back on the ground after a landing: arm and take off again
    mission.phase = Phase.OPERATOR
    ground = vehicle(Mode.GUIDED, 0.0, armed=False)
    assert mission.step(ground, time.monotonic()) == (None, Event.HANDED_BACK)
    assert steps(mission, ground, 0.1) == ["arm"]


# --- the same over MAVLink with the emulated world, in-process --------------------------------
class _Brain:
    """What the decoder feeds a runtime brain: nothing needed here."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


class _Listener:
    def __init__(self, mission: Mission, m):
        self.mission, self.m = mission, m
        self.v = VehicleState()  # the decoder's, once it exists
        self.notes: list[str] = []

    def restart(self, why: str) -> None:
        raise AssertionError(f"restart: {why}")

    def on_heartbeat(self, first_after_loss: bool) -> None:
        self.mission.on_heartbeat()

    def on_own_fix(self, t_s: float) -> None:
        pass

    def on_ack(self, command: int = 0) -> None:
        self.mission.on_ack(self.m.enums["MAV_CMD"][command].name, self.v)

    def note(self, text: str) -> None:
        self.notes.append(text)


def test_over_mavlink_an_operator_rtl_stays_and_a_battery_failsafe_is_taken_back():
    sc = make_scenario("time.episode_slots=300")
    world = World(sc, WorldConfig(substeps=2), airborne=True)
    m = dialect.load()
    mission = Mission(MissionConfig(sc.uav.altitude_m, resume_fraction=0.4))
    listener = _Listener(mission, m)
    decoder = TelemetryDecoder(
        m, 1, sc.uav.count, sc.time.slot_s, sc.uav.capacity_j, _Brain(), listener, {"frames_in": 0, "bad_frames": 0}
    )
    listener.v = decoder.state
    companion = m.MAVLink(None, srcSystem=191, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER)
    gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)
    sent: list[str] = []
    events: list[Event] = []

    def to_vehicle(frame: bytes) -> None:
        for reply in world.receive(0, frame):
            decoder.handle_sample(reply)

    def slot() -> None:
        """One slot: the vehicle's telemetry to the runtime, the runtime's heartbeat and commands back."""
        for _ in range(2):
            for frame in world.step()[0]:
                decoder.handle_sample(frame)
        to_vehicle(
            m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3).pack(
                companion
            )
        )
        cmd, event = mission.step(decoder.state, time.monotonic())
        if event is not None:
            events.append(event)
        if cmd is not None:
            sent.append(cmd.name)
            mission.sent(cmd, time.monotonic())
            p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
            to_vehicle(m.MAVLink_command_long_message(1, 1, getattr(m, cmd.command), 0, *p).pack(companion))

    def operator(mode: Mode) -> None:
        frame = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, int(mode), 0, 0, 0, 0, 0)
        acks = m.MAVLink(None).parse_buffer(world.receive(0, frame.pack(gcs))[0])
        assert next(x.result for x in acks) == world.mav.m.MAV_RESULT_ACCEPTED

    v = world.fleet.vehicles[0]
    for _ in range(3):
        slot()
    assert mission.phase == Phase.MISSION and events == [Event.MISSION]
    operator(Mode.RTL)  # the operator's RTL: the battery is at 60 %
    for _ in range(20):
        slot()
    assert mission.phase == Phase.OPERATOR and v.mode == Mode.RTL and sent == []  # not undone
    operator(Mode.GUIDED)
    slot()
    assert mission.phase == Phase.MISSION and events[-2:] == [Event.OPERATOR, Event.MISSION]
    cap = sc.uav.capacity_j
    world.state.uav_energy_j[0, 0] = 0.14 * cap  # below BATT_LOW_PCT: the autopilot's battery failsafe
    for _ in range(3):
        slot()
    assert v.mode == Mode.RTL and mission.phase == Phase.FAILSAFE and events[-1] == Event.FAILSAFE
    assert decoder.state.status_failsafe and any("battery failsafe" in n for n in listener.notes)
    world.state.uav_energy_j[0, 0] = 0.5 * cap  # charged again
    for _ in range(3):
        slot()
    assert sent == ["resume"] and v.mode == Mode.GUIDED and mission.phase == Phase.MISSION
    assert np.isfinite(decoder.state.battery_fraction)
