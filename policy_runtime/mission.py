"""The mission state machine of one vehicle: which startup or failsafe command to send, and when.

    WAIT_HEARTBEAT --heartbeat--> STARTUP --GUIDED, armed, at altitude--> MISSION
    STARTUP: DO_SET_MODE GUIDED -> ARM -> NAV_TAKEOFF to H (each resent after command_retry_s);
             a vehicle already flying in another mode is the operator's (or a failsafe's): not taken
    MISSION --the autopilot's failsafe (RTL/LAND)--> FAILSAFE (followed, not fought)
    MISSION --any other change away from GUIDED (a ground station's)--> OPERATOR
    FAILSAFE --GUIDED again at altitude--> MISSION; in RTL at altitude with the battery above
             resume_fraction: ask for GUIDED; the operator switches it to another mode --> OPERATOR
    OPERATOR: nothing is sent until the operator puts the vehicle back into GUIDED --> MISSION
             (STARTUP if it is not flying at altitude: arm, take off or climb to H first)
    any --no heartbeat for link_timeout_s--> LINK_LOST (the process forgets the vehicle)

Operator authority: the runtime takes a vehicle back only from its autopilot's failsafe. A failsafe
is what the vehicle says it is, as ArduPilot does: HEARTBEAT system_status CRITICAL (EMERGENCY,
POWEROFF) while the failsafe holds, and a STATUSTEXT naming the failsafe when it triggers. A
vehicle that left GUIDED without either was switched by an operator: its mode is the operator's
until the operator hands it back with GUIDED, whatever the battery says.

Pure: the process passes in the vehicle's state (from `policy_runtime.telemetry`) and the wall
clock, and sends the command that comes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from wire.ardupilot import CUSTOM_MODE_ENABLED, Mode

from .telemetry import VehicleState

AIRBORNE_M = 0.5
"""Above this height a vehicle is flying (and a takeoff is no longer asked for)."""


class Phase(str, Enum):
    WAIT_HEARTBEAT = "wait-heartbeat"
    STARTUP = "startup"
    MISSION = "mission"
    FAILSAFE = "failsafe"
    OPERATOR = "operator"
    LINK_LOST = "link-lost"
    STOPPED = "stopped"


class Event(str, Enum):
    """What a `Mission.step` reports besides a command (the process counts and logs them)."""

    LINK_LOST = "link lost"
    MISSION = "mission"
    FAILSAFE = "failsafe"
    OPERATOR = "operator"
    HANDED_BACK = "handed back"
    RESUME = "resume"


@dataclass(frozen=True)
class MavCommand:
    """A COMMAND_LONG to send: its log name, MAV_CMD and params."""

    name: str
    command: str
    params: tuple[float, ...]


@dataclass(frozen=True)
class MissionConfig:
    altitude_m: float
    """Mission altitude H (from the scenario)."""
    link_timeout_s: float = 3.0
    """No heartbeat for this long (wall time): link lost."""
    command_retry_s: float = 0.5
    """Resend an unanswered command after this long (wall time)."""
    resume_fraction: float = 0.4
    """After a failsafe, ask for GUIDED again once the battery is above this fraction."""
    altitude_tolerance_m: float = 0.5
    """Within this of H the vehicle counts as at altitude."""


class Mission:
    def __init__(self, cfg: MissionConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.WAIT_HEARTBEAT
        self.pending: tuple[MavCommand, float] | None = None  # (command, sent wall time)
        self.climb_needed = False  # handed back flying, off H: ask for the climb to H (until acknowledged)

    def on_heartbeat(self) -> None:
        if self.phase == Phase.WAIT_HEARTBEAT:
            self.phase = Phase.STARTUP

    def on_ack(self, command: str, v: VehicleState) -> None:
        """An ACCEPTED COMMAND_ACK for `command` (a MAV_CMD name). ArduPilot accepts DO_SET_MODE once
        the mode has changed and ARM once the motors are armed, so the vehicle is taken to be so at
        once and the startup goes on; its next HEARTBEAT (up to a second later) says the same.
        (Waiting for the heartbeat cost 1-2 s per step, and resent every command meanwhile.) The answer
        to an earlier command is not the pending one's."""
        if self.pending is None or self.pending[0].command != command:
            return
        name = self.pending[0].name
        if name == "climb":
            self.climb_needed = False
        elif name in ("guided", "resume"):
            v.mode = int(Mode.GUIDED)
        elif name == "arm":
            v.armed = True
        self.pending = None

    def flying(self, v: VehicleState) -> bool:
        """Decisions are taken (and sent) only in the mission, in GUIDED."""
        return self.phase == Phase.MISSION and v.mode == Mode.GUIDED

    def sent(self, cmd: MavCommand, now_s: float) -> None:
        self.pending = (cmd, now_s)

    def _left_guided(self, v: VehicleState) -> tuple[None, Event]:
        """The vehicle is flying in a mode other than GUIDED: a failsafe's or the operator's."""
        self.pending = None
        if v.failsafe:
            self.phase = Phase.FAILSAFE
            return None, Event.FAILSAFE
        self.phase = Phase.OPERATOR
        return None, Event.OPERATOR

    def step(self, v: VehicleState, now_s: float) -> tuple[MavCommand | None, Event | None]:
        """Supervise the link and advance the startup / failsafe sequence: (command to send, event)."""
        if v.last_heartbeat_s is not None and now_s - v.last_heartbeat_s > self.cfg.link_timeout_s:
            return None, Event.LINK_LOST
        if self.phase in (Phase.WAIT_HEARTBEAT, Phase.LINK_LOST) or v.mode is None:
            return None, None
        at_alt = abs(v.alt_m - self.cfg.altitude_m) <= self.cfg.altitude_tolerance_m
        airborne = v.alt_m >= AIRBORNE_M
        if self.phase == Phase.OPERATOR:
            if v.mode != Mode.GUIDED:
                return None, None
            self.pending = None  # handed back
            if v.armed and at_alt:
                self.phase = Phase.MISSION
                return None, Event.MISSION
            self.phase, self.climb_needed = Phase.STARTUP, v.armed and airborne
            return None, Event.HANDED_BACK
        if self.phase == Phase.STARTUP and v.mode == Mode.GUIDED and v.armed and at_alt:
            self.phase, self.pending = Phase.MISSION, None
            return None, Event.MISSION
        if self.phase == Phase.MISSION and v.mode != Mode.GUIDED:
            return self._left_guided(v)
        if self.phase == Phase.STARTUP and v.mode != Mode.GUIDED and (airborne or v.mode in (Mode.RTL, Mode.LAND)):
            return self._left_guided(v)  # found flying in another mode: not the runtime's to take
        if self.pending and now_s - self.pending[1] < self.cfg.command_retry_s:
            return None, None
        if self.phase == Phase.STARTUP:
            if v.mode != Mode.GUIDED:
                return MavCommand("guided", "MAV_CMD_DO_SET_MODE", (float(CUSTOM_MODE_ENABLED), float(Mode.GUIDED))), None
            if not v.armed:
                return MavCommand("arm", "MAV_CMD_COMPONENT_ARM_DISARM", (1.0,)), None
            if not airborne:
                return MavCommand("takeoff", "MAV_CMD_NAV_TAKEOFF", (0, 0, 0, 0, 0, 0, self.cfg.altitude_m)), None
            if self.climb_needed and not at_alt:
                # handed back at another height: to H where it is (lat = lon = 0: the current position)
                return MavCommand(
                    "climb", "MAV_CMD_DO_REPOSITION", (-1.0, 0.0, 0.0, math.nan, 0.0, 0.0, self.cfg.altitude_m)
                ), None
            self.pending = None  # climbing
        elif self.phase == Phase.FAILSAFE:
            if v.mode == Mode.GUIDED and at_alt:
                self.phase = Phase.MISSION
            elif v.mode not in (Mode.GUIDED, Mode.RTL, Mode.LAND):
                self.phase = Phase.OPERATOR  # the operator took it over from the failsafe
                return None, Event.OPERATOR
            elif v.mode == Mode.RTL and at_alt and v.battery_fraction >= self.cfg.resume_fraction:
                return MavCommand("resume", "MAV_CMD_DO_SET_MODE", (float(CUSTOM_MODE_ENABLED), float(Mode.GUIDED))), Event.RESUME
        return None, None
