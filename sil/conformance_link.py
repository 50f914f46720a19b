"""The harness of the differential conformance suite (`sil.conformance`): the vehicle a ground station
talks to, on either side, and the conversation's client.

A `Link` is one vehicle seen by a ground station (system 255, component 190): `send` a message,
`pump` simulated seconds and get what the vehicle said meanwhile. `SitlLink` drives one ArduCopter
SITL (`sil.arducopter.SitlVehicle`) at a speedup; `EmulatedLink` one emulated vehicle (`sil.world.World`,
stepped in process). A case is a function of a `Client` (the conversation) returning its
observations; each family of cases keeps its own `Family` list, in the order its cases are defined.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wire import dialect
from wire.ardupilot import Mode

GCS_SYSID, GCS_COMPID = 255, 190
COMPANION_SYSID = 191  # the emulation's companion of vehicle 1 (policy_runtime: 190 + sysid)
BATTERY_LOW = 0.15  # both sides' battery failsafe level, as a fraction of capacity (RTL below it)
ALT_M = 10.0


class Link:
    """One vehicle as a ground station sees it."""

    m: Any
    sysid: int = 1

    def send(self, msg) -> None:
        raise NotImplementedError

    def pump(self, sim_s: float) -> list:
        """Let `sim_s` simulated seconds pass; what the vehicle sent meanwhile."""
        raise NotImplementedError

    def reset(self) -> None:
        """On the ground, disarmed, in STABILIZE, before each case."""

    def send_as_companion(self, msg) -> None:
        """`msg` from the vehicle's companion computer (system COMPANION_SYSID, component
        ONBOARD_COMPUTER), whose heartbeat arms the companion-loss failsafe."""
        raise NotImplementedError

    def set_battery(self, fraction: float) -> None:
        """The battery's charge becomes `fraction` of its capacity (and stays there)."""
        raise NotImplementedError

    def companion_failsafe(self, timeout_s: float) -> None:
        """Arm (timeout > 0) or disarm (0) the failsafe that returns home when the companion falls silent."""
        raise NotImplementedError

    @property
    def alive(self) -> bool:
        return True

    def close(self) -> None:
        pass


class EmulatedLink(Link):
    """The emulated vehicle: a one-UAV `World` on the scenario, stepped in this process (a new one
    for each case)."""

    def __init__(self, scenario_path: str = "scenarios/paper.toml"):
        from world_model.scenario import ScenarioRef

        self.scenario = ScenarioRef(scenario_path, ("uav.count=1",)).load()
        self.m = dialect.load()
        self.reset()

    def reset(self) -> None:
        from sil.world import World, WorldConfig

        self.world = World(self.scenario, WorldConfig(substeps=10))
        self.tx = self.m.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.companion = self.m.MAVLink(None, srcSystem=COMPANION_SYSID, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.rx = self.m.MAVLink(None)
        self.pending: list = []
        self.battery_j: float | None = None

    def _parse(self, frames: list[bytes]) -> list:
        return [msg for f in frames for msg in (self.rx.parse_buffer(f) or []) if msg.get_type() != "BAD_DATA"]

    def send(self, msg) -> None:
        self._send(msg, self.tx)

    def send_as_companion(self, msg) -> None:
        self._send(msg, self.companion)

    def _send(self, msg, tx) -> None:
        self.pending += self._parse(self.world.receive(0, msg.pack(tx)))
        tx.seq = (tx.seq + 1) % 256

    def set_battery(self, fraction: float) -> None:
        self.battery_j = fraction * self.scenario.uav.capacity_j

    def companion_failsafe(self, timeout_s: float) -> None:
        self.world.fleet.vehicles[0].tuning.companion_timeout_s = timeout_s

    def pump(self, sim_s: float) -> list:
        got, self.pending = self.pending, []
        for _ in range(max(0, round(sim_s / self.world.dt_s))):
            if self.battery_j is not None:  # held there: the charging area would refill it
                self.world.state.uav_energy_j[0, 0] = self.battery_j
            for frames in self.world.step().values():
                got += self._parse(frames)
        return got


class SitlLink(Link):
    """One ArduCopter SITL at `speedup`, its EKF ready, on the ground, disarmed. `serial1`: a second
    MAVLink port of it (`sil.arducopter.sitl_command`), for a client that talks to ArduPilot directly."""

    def __init__(self, binary: Path, workdir: Path, speedup: float = 5.0, ready_timeout_s: float = 120.0, serial1: str = "none"):
        from sil.arducopter import SitlVehicle, sitl_params
        from world_model.scenario import ScenarioRef

        sc = ScenarioRef("scenarios/paper.toml", ("uav.count=1",)).load()
        self.m = dialect.load()
        home = (47.397742, 8.545594, 488.0)
        params = sitl_params(sc.uav.altitude_m, sc.uav.speed_mps, 2.5, BATTERY_LOW, 0.9, COMPANION_SYSID, 0.0, (0.0, 0.0, 0.0))
        if serial1 != "none":  # its streams as on the first port (SERIAL1 is MAVLink channel 2: MAV2_*)
            params |= {"MAV2_" + k[5:]: v for k, v in params.items() if k.startswith("MAV1_")}
        self.vehicle = SitlVehicle(0, 1, binary, workdir, home, speedup, params, self.m, serial1=serial1)
        self.speedup = speedup
        self.tx = self.m.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.companion = self.m.MAVLink(None, srcSystem=COMPANION_SYSID, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.vehicle.accept(30.0)
        deadline = time.monotonic() + ready_timeout_s
        heard: list = []
        while not self.vehicle.ready:
            if time.monotonic() > deadline:
                raise TimeoutError(f"ArduCopter SITL not ready in {ready_timeout_s:g} s: {list(self.vehicle.texts)}")
            heard += self.vehicle.poll()
            time.sleep(0.02)

    def send(self, msg) -> None:
        self.vehicle.send(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256

    def send_as_companion(self, msg) -> None:
        self.vehicle.send(msg.pack(self.companion))
        self.companion.seq = (self.companion.seq + 1) % 256

    def set_battery(self, fraction: float) -> None:
        """SIM_BATT_VOLTAGE: what the world does with the ledger's charge (sil.arducopter)."""
        from sil.telemetry import battery_voltage_v

        self._set_param("SIM_BATT_VOLTAGE", battery_voltage_v(fraction))

    def companion_failsafe(self, timeout_s: float) -> None:
        """ArduCopter's GCS failsafe on the companion's heartbeat (MAV_GCS_SYSID = the companion)."""
        if timeout_s > 0:
            self._set_param("FS_GCS_TIMEOUT", timeout_s)
        self._set_param("FS_GCS_ENABLE", 1.0 if timeout_s > 0 else 0.0)

    def _set_param(self, name: str, value: float) -> None:
        self.send(self.m.MAVLink_param_set_message(1, 1, name.encode(), float(value), self.m.MAV_PARAM_TYPE_REAL32))

    def pump(self, sim_s: float) -> list:
        got: list = []
        start = self.vehicle.report.boot_ms
        deadline = time.monotonic() + 5.0 + 2.0 * sim_s / self.speedup
        while time.monotonic() < deadline:
            got += [msg for msg in self.vehicle.poll() if msg.get_srcSystem() == self.sysid]
            if self.vehicle.report.boot_ms - start >= sim_s * 1000.0:
                break
            time.sleep(0.005)
        return got

    def reset(self) -> None:
        """Land and disarm if it flies, then STABILIZE: one boot serves every case (its EKF takes ~40 s)."""
        c = Client(self)
        if c.armed():
            c.set_mode(Mode.LAND)
            if not c.wait_for(lambda: not c.armed(), 150.0, 0.5):
                raise TimeoutError(f"did not land and disarm in 150 s (last STATUSTEXT: {list(self.vehicle.texts)})")
        c.set_mode(Mode.STABILIZE)
        c.pump(1.0)

    @property
    def alive(self) -> bool:
        return self.vehicle.proc.poll() is None

    def close(self) -> None:
        self.vehicle.close()


class Client:
    """The conversation side: what a ground station sends and reads back."""

    def __init__(self, link: Link):
        self.link, self.m = link, link.m
        self.heard: list = []
        # the vehicle's state is its HEARTBEAT (1 Hz): read nothing of it before one came
        if not self.wait_for(lambda: self.latest("HEARTBEAT") is not None, 3.0, 0.1):
            raise TimeoutError("no HEARTBEAT in 3 s")

    def pump(self, sim_s: float) -> list:
        got = self.link.pump(sim_s)
        self.heard += got
        return got

    def command(self, cmd: int, *params: float, target: int = 1, wait_s: float = 2.0) -> str:
        """COMMAND_LONG; the result name of its COMMAND_ACK ("NO_ACK" if none came in `wait_s`)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.link.send(self.m.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        return self._ack(cmd, wait_s)

    def command_int(
        self, cmd: int, frame: int, *params: float, x: int = 0, y: int = 0, z: float = 0.0, wait_s: float = 2.0
    ) -> str:
        p = list(params) + [0.0] * (4 - len(params))
        self.link.send(self.m.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, *p, x, y, z))
        return self._ack(cmd, wait_s)

    def _ack(self, cmd: int, wait_s: float) -> str:
        t = 0.0
        while t < wait_s:
            for msg in self.pump(0.1):
                if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                    return result_name(self.m, msg.result)
            t += 0.1
        return "NO_ACK"

    def latest(self, kind: str, within: list | None = None):
        for msg in reversed(self.heard if within is None else within):
            if msg.get_type() == kind:
                return msg
        return None

    def wait_for(self, cond: Callable[[], bool], timeout_s: float, step_s: float = 0.2) -> bool:
        t = 0.0
        while t < timeout_s:
            if cond():
                return True
            self.pump(step_s)
            t += step_s
        return cond()

    def mode(self) -> str:
        hb = self.latest("HEARTBEAT")
        if hb is None:
            return "none"
        try:
            return Mode(int(hb.custom_mode)).name
        except ValueError:
            return f"MODE_{hb.custom_mode}"

    def armed(self) -> bool:
        hb = self.latest("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & self.m.MAV_MODE_FLAG_SAFETY_ARMED)

    def set_mode(self, mode: Mode) -> str:
        return self.command(self.m.MAV_CMD_DO_SET_MODE, self.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode))

    def alt_m(self) -> float:
        pos = self.latest("GLOBAL_POSITION_INT")
        return math.nan if pos is None else pos.relative_alt / 1000.0

    def take_off(self, alt_m: float = ALT_M) -> bool:
        """GUIDED, arm, take off to `alt_m` and settle there: whether it got there. Arming and the
        takeoff are retried, as an operator would (ArduCopter refuses both now and then just after a
        landing, while its checks settle)."""
        self.set_mode(Mode.GUIDED)
        for _ in range(5):
            if (
                self.command(self.m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == "ACCEPTED"
                and self.command(self.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m) == "ACCEPTED"
            ):
                break
            self.pump(1.0)
        reached = self.wait_for(lambda: self.alt_m() >= alt_m - 0.5, 40.0)
        self.pump(2.0)
        return reached

    def param(self, name: str, wait_s: float = 2.0):
        """PARAM_REQUEST_READ by name; the PARAM_VALUE (None if none came)."""
        self.link.send(self.m.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        return self._param_reply(name, wait_s)

    def param_set(self, name: str, value: float, wait_s: float = 2.0):
        self.link.send(self.m.MAVLink_param_set_message(1, 1, name.encode(), float(value), self.m.MAV_PARAM_TYPE_REAL32))
        return self._param_reply(name, wait_s)

    def _param_reply(self, name: str, wait_s: float):
        t = 0.0
        while t < wait_s:
            for msg in self.pump(0.1):
                if msg.get_type() == "PARAM_VALUE" and field_text(msg.param_id) == name:
                    return msg
            t += 0.1
        return None


def result_name(m, result: int) -> str:
    names = {
        m.MAV_RESULT_ACCEPTED: "ACCEPTED",
        m.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
        m.MAV_RESULT_DENIED: "DENIED",
        m.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
        m.MAV_RESULT_FAILED: "FAILED",
        m.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
    }
    return names.get(result, f"RESULT_{result}")


def field_text(value) -> str:
    return (value.decode(errors="replace") if isinstance(value, bytes) else str(value)).rstrip("\0")


@dataclass
class Case:
    name: str
    run: Callable[[Client], dict]
    doc: str = ""
    fresh_after: bool = False
    """The case leaves what only a reboot clears (ArduCopter latches a battery failsafe): the next
    case gets a new vehicle."""


class Family(list[Case]):
    """The cases of one family, in the order they are registered."""

    def case(self, fn: Callable[[Client], dict]) -> Callable[[Client], dict]:
        self.append(Case(fn.__name__, fn, (fn.__doc__ or "").strip()))
        return fn

    def variant(self, name: str, doc: str, play: Callable[[Client], dict]) -> None:
        """One conversation of a family that differs in one argument, registered under its own name."""
        self.append(Case(name, play, doc))

    def failsafe(self, fn: Callable[[Client], dict]) -> Callable[[Client], dict]:
        """A case that leaves a vehicle only a reboot clears (`Case.fresh_after`)."""
        self.append(Case(fn.__name__, fn, (fn.__doc__ or "").strip(), fresh_after=True))
        return fn
