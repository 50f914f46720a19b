"""The mission state machine of one vehicle: which startup or failsafe command to send, and when.

    WAIT_HEARTBEAT --heartbeat--> STARTUP --GUIDED, armed, at altitude--> MISSION
    STARTUP: DO_SET_MODE GUIDED -> ARM -> NAV_TAKEOFF to H (each resent after command_retry_s)
    MISSION --autopilot switches to RTL/LAND--> FAILSAFE (followed, not fought)
    FAILSAFE --GUIDED again at altitude--> MISSION; in RTL at altitude with the battery above
             resume_fraction: ask for GUIDED
    any --no heartbeat for link_timeout_s--> LINK_LOST (the process forgets the vehicle)

Pure: the process passes in the vehicle's state (from `policy_runtime.telemetry`) and the wall
clock, and sends the command that comes back.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from wire.ardupilot import CUSTOM_MODE_ENABLED, Mode

from .telemetry import VehicleState


class Phase(str, Enum):
    WAIT_HEARTBEAT = "wait-heartbeat"
    STARTUP = "startup"
    MISSION = "mission"
    FAILSAFE = "failsafe"
    LINK_LOST = "link-lost"
    STOPPED = "stopped"


class Event(str, Enum):
    """What a `Mission.step` reports besides a command (the process counts and logs them)."""

    LINK_LOST = "link lost"
    MISSION = "mission"
    FAILSAFE = "failsafe"
    RESUME = "resume"


@dataclass(frozen=True)
class Command:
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
        self.pending: tuple[str, float] | None = None     # (command name, sent wall time)

    def on_heartbeat(self) -> None:
        if self.phase == Phase.WAIT_HEARTBEAT:
            self.phase = Phase.STARTUP

    def on_ack(self) -> None:
        self.pending = None

    def flying(self, v: VehicleState) -> bool:
        """Decisions are taken (and sent) only in the mission, in GUIDED."""
        return self.phase == Phase.MISSION and v.mode == Mode.GUIDED

    def sent(self, cmd: Command, now_s: float) -> None:
        self.pending = (cmd.name, now_s)

    def step(self, v: VehicleState, now_s: float) -> tuple[Command | None, Event | None]:
        """Supervise the link and advance the startup / failsafe sequence: (command to send, event)."""
        if v.last_heartbeat_s is not None and now_s - v.last_heartbeat_s > self.cfg.link_timeout_s:
            return None, Event.LINK_LOST
        if self.phase in (Phase.WAIT_HEARTBEAT, Phase.LINK_LOST) or v.mode is None:
            return None, None
        at_alt = abs(v.alt_m - self.cfg.altitude_m) <= self.cfg.altitude_tolerance_m
        if self.phase == Phase.STARTUP and v.mode == Mode.GUIDED and v.armed and at_alt:
            self.phase, self.pending = Phase.MISSION, None
            return None, Event.MISSION
        if self.pending and now_s - self.pending[1] < self.cfg.command_retry_s:
            return None, None
        if self.phase == Phase.STARTUP:
            if v.mode not in (Mode.GUIDED, Mode.RTL, Mode.LAND):
                return Command("guided", "MAV_CMD_DO_SET_MODE", (float(CUSTOM_MODE_ENABLED), float(Mode.GUIDED))), None
            if v.mode == Mode.GUIDED and not v.armed:
                return Command("arm", "MAV_CMD_COMPONENT_ARM_DISARM", (1.0,)), None
            if v.mode == Mode.GUIDED and v.alt_m < 0.5:
                return Command("takeoff", "MAV_CMD_NAV_TAKEOFF", (0, 0, 0, 0, 0, 0, self.cfg.altitude_m)), None
            if v.mode in (Mode.RTL, Mode.LAND):
                self.phase = Phase.FAILSAFE
            else:
                self.pending = None      # climbing
        elif self.phase == Phase.MISSION and v.mode in (Mode.RTL, Mode.LAND):
            self.phase = Phase.FAILSAFE
            return None, Event.FAILSAFE
        elif self.phase == Phase.FAILSAFE:
            if v.mode == Mode.GUIDED and at_alt:
                self.phase = Phase.MISSION
            elif v.mode == Mode.RTL and at_alt and v.battery_fraction >= self.cfg.resume_fraction:
                return Command("resume", "MAV_CMD_DO_SET_MODE", (float(CUSTOM_MODE_ENABLED), float(Mode.GUIDED))), Event.RESUME
        return None, None
