"""Differential conformance: scripted MAVLink conversations played against a real ArduCopter SITL and
against the emulated vehicle, through the same pymavlink client code, and the difference of what a
ground station or a companion computer would see.

A `Link` is one vehicle seen by a ground station (system 255, component 190): `send` a message,
`pump` simulated seconds and get what the vehicle said meanwhile. `SitlLink` drives one ArduCopter
SITL (`sil.arducopter.SitlVehicle`) at a speedup; `EmulatedLink` one emulated vehicle (`sil.world.World`,
stepped in process). A case is a function of a `Client` (the conversation) returning its
observations: COMMAND_ACK results, modes, armed states, parameter types and echoes, mission replies,
message rates, coarse motion. Each case starts from a vehicle on the ground, disarmed, in STABILIZE
(the SITL lands between cases; the emulation starts a new world); cases that need one in the air
take off themselves. `run_suite` plays every case on both and returns
`{"cases": N, "match": M, "deliberate": [...], "mismatch": [...]}`; `DELIBERATE` lists the differences
kept on purpose, with the reason (docs/protocol.md, "Conformance").
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from tempfile import TemporaryDirectory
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
                if msg.get_type() == "PARAM_VALUE" and _text(msg.param_id) == name:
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


def _text(value) -> str:
    return (value.decode(errors="replace") if isinstance(value, bytes) else str(value)).rstrip("\0")


@dataclass
class Case:
    name: str
    run: Callable[[Client], dict]
    doc: str = ""
    fresh_after: bool = False
    """The case leaves what only a reboot clears (ArduCopter latches a battery failsafe): the next
    case gets a new vehicle."""


CASES: list[Case] = []


def case(fn: Callable[[Client], dict]) -> Callable[[Client], dict]:
    CASES.append(Case(fn.__name__, fn, (fn.__doc__ or "").strip()))
    return fn


def _variant(name: str, doc: str, play: Callable[[Client], dict]) -> None:
    """One conversation of a family that differs in one argument, registered under its own name."""
    CASES.append(Case(name, play, doc))


# --- the conversations -------------------------------------------------------------------------------
@case
def heartbeat_on_the_ground(c: Client) -> dict:
    """The vehicle's HEARTBEAT before anything is asked: type, autopilot, mode, armed, state."""
    c.pump(2.0)
    hb = c.latest("HEARTBEAT")
    m = c.m
    return {
        "type": int(hb.type),
        "autopilot": int(hb.autopilot),
        "mode": c.mode(),
        "armed": c.armed(),
        "custom_mode_flag": bool(hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        "system_status": int(hb.system_status),
    }


@case
def guided_by_do_set_mode(c: Client) -> dict:
    ack = c.set_mode(Mode.GUIDED)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@case
def unknown_mode_number(c: Client) -> dict:
    ack = c.command(c.m.MAV_CMD_DO_SET_MODE, c.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 42)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@case
def arm_and_disarm_on_the_ground(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    arm = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.pump(1.0)
    armed = c.armed()
    disarm = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    c.pump(1.0)
    return {"arm": arm, "armed": armed, "disarm": disarm, "armed_after": c.armed()}


@case
def takeoff_in_guided(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M)
    reached = c.wait_for(lambda: c.alt_m() >= ALT_M - 0.5, 40.0)
    return {"ack": ack, "reached": reached, "mode": c.mode(), "armed": c.armed()}


@case
def takeoff_not_armed(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    return {"ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M)}


@case
def disarm_in_the_air(c: Client) -> dict:
    flying = c.take_off()
    ack = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    c.pump(1.0)
    return {"flying": flying, "ack": ack, "armed": c.armed()}


@case
def unknown_command(c: Client) -> dict:
    return {"ack": c.command(31999)}


@case
def command_to_another_system(c: Client) -> dict:
    """A COMMAND_LONG addressed to system 42: not this vehicle's, so no answer."""
    return {"ack": c.command(c.m.MAV_CMD_DO_SET_MODE, 1, int(Mode.LOITER), target=42, wait_s=1.0), "mode": c.mode()}


@case
def rtl_and_land_from_the_air(c: Client) -> dict:
    flying = c.take_off()
    rtl = c.set_mode(Mode.RTL)
    c.pump(1.0)
    mode_rtl = c.mode()
    land = c.set_mode(Mode.LAND)
    c.pump(1.0)
    mode_land = c.mode()
    landed = c.wait_for(lambda: not c.armed(), 60.0, 0.5)
    return {
        "flying": flying,
        "rtl": rtl,
        "mode_rtl": mode_rtl,
        "land": land,
        "mode_land": mode_land,
        "disarmed_on_landing": landed,
    }


def _mode_from_the_air(c: Client, mode: Mode) -> dict:
    flying = c.take_off()
    ack = c.set_mode(mode)
    c.pump(1.0)
    return {"flying": flying, "ack": ack, "mode": c.mode()}


_variant(
    "brake_from_the_air", "BRAKE once flying: accepted, and the vehicle holds.", partial(_mode_from_the_air, mode=Mode.BRAKE)
)


@case
def guided_local_ned_target(c: Client) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED (position only), 20 m north: the vehicle moves most of the way."""
    flying = c.take_off()
    start = c.latest("LOCAL_POSITION_NED")
    m = c.m
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, start.x + 20.0, start.y, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_north_m": round(end.x - start.x) // 5 * 5, "mode": c.mode()}


@case
def guided_target_outside_guided(c: Client) -> dict:
    """A position target in LOITER/BRAKE is ignored."""
    c.take_off()
    c.set_mode(Mode.BRAKE)
    start = c.latest("LOCAL_POSITION_NED")
    m = c.m
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, start.x + 20.0, start.y, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(5.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"mode": c.mode(), "moved_m": round(math.hypot(end.x - start.x, end.y - start.y))}


@case
def change_speed(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)}


@case
def change_altitude(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_ALTITUDE, ALT_M + 5.0, c.m.MAV_FRAME_GLOBAL_RELATIVE_ALT)}


@case
def takeoff_altitude_nan(c: Client) -> dict:
    c.set_mode(Mode.GUIDED)
    c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan)
    c.pump(3.0)
    return {"ack": ack, "climbing": c.alt_m() > 0.5}


@case
def param_read_by_name(c: Client) -> dict:
    p = c.param("WPNAV_SPEED")
    return {
        "answered": p is not None,
        "type": None if p is None else int(p.param_type),
        "value": None if p is None else round(p.param_value),
    }


@case
def param_read_rtl_alt(c: Client) -> dict:
    """RTL_ALT (cm, an ArduCopter name MAVSDK and QGC read)."""
    p = c.param("RTL_ALT")
    return {"answered": p is not None, "type": None if p is None else int(p.param_type)}


@case
def param_read_sysid(c: Client) -> dict:
    p = c.param("MAV_SYSID")
    return {"answered": p is not None, "value": None if p is None else round(p.param_value)}


@case
def param_read_unknown(c: Client) -> dict:
    return {"answered": c.param("NO_SUCH_PARAM", wait_s=1.5) is not None}


@case
def param_set_and_echo(c: Client) -> dict:
    before = c.param("WPNAV_SPEED")
    p = c.param_set("WPNAV_SPEED", 600.0)
    back = c.param("WPNAV_SPEED")
    if before is not None:
        c.param_set("WPNAV_SPEED", before.param_value)  # as it was, for the next case
    return {"echo": None if p is None else round(p.param_value), "read_back": None if back is None else round(back.param_value)}


@case
def param_set_unknown(c: Client) -> dict:
    return {"answered": c.param_set("NO_SUCH_PARAM", 1.0, wait_s=1.5) is not None}


@case
def param_list_count(c: Client) -> dict:
    c.link.send(c.m.MAVLink_param_request_list_message(1, 1))
    got = c.pump(3.0)
    values = [x for x in got if x.get_type() == "PARAM_VALUE"]
    return {"answered": bool(values), "count_consistent": len({int(x.param_count) for x in values}) == 1}


@case
def request_autopilot_version(c: Client) -> dict:
    m = c.m
    ack = c.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.pump(1.0)
    v = c.latest("AUTOPILOT_VERSION")
    return {
        "ack": ack,
        "sent": v is not None,
        "mission_int": v is not None and bool(v.capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT),
    }


@case
def message_interval_attitude(c: Client) -> dict:
    """SET_MESSAGE_INTERVAL ATTITUDE at 4 Hz: the rate then measured over 5 s (rounded to 1 Hz)."""
    m = c.m
    ack = c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 250_000)
    c.pump(1.0)
    got = c.pump(5.0)
    n = sum(1 for x in got if x.get_type() == "ATTITUDE")
    c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 0)  # its default again
    return {"ack": ack, "rate_hz": round(n / 5.0)}


@case
def mission_clear_and_count(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    got = c.pump(1.0)
    ack = next((x for x in got if x.get_type() == "MISSION_ACK"), None)
    c.link.send(m.MAVLink_mission_request_list_message(1, 1, 0))
    got = c.pump(1.0)
    count = next((x for x in got if x.get_type() == "MISSION_COUNT"), None)
    return {"clear_ack": None if ack is None else int(ack.type), "count": None if count is None else int(count.count)}


@case
def mission_upload_asks_for_items(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, 2, 0))
    got = c.pump(1.0)
    req = next((x for x in got if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")), None)
    return {"request": None if req is None else req.get_type(), "seq": None if req is None else int(req.seq)}


@case
def timesync_is_answered(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_timesync_message(0, 123456789))
    got = c.pump(1.0)
    reply = next((x for x in got if x.get_type() == "TIMESYNC" and x.ts1 == 123456789), None)
    return {"answered": reply is not None}


@case
def streams_on_the_ground(c: Client) -> dict:
    """Which common messages arrive within 3 s without asking."""
    got = c.pump(3.0)
    kinds = {x.get_type() for x in got}
    wanted = (
        "HEARTBEAT",
        "SYS_STATUS",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "ATTITUDE",
        "GPS_RAW_INT",
        "BATTERY_STATUS",
        "EXTENDED_SYS_STATE",
        "SYSTEM_TIME",
        "HOME_POSITION",
        "VFR_HUD",
        "ALTITUDE",
        "POSITION_TARGET_GLOBAL_INT",
        "MISSION_CURRENT",
    )
    return {k: k in kinds for k in wanted}


@case
def param_read_rtl_alt_m(c: Client) -> dict:
    """RTL_ALT_M: the name MAVSDK-Python 4.1's get_return_to_launch_altitude asks for."""
    return {"answered": c.param("RTL_ALT_M", wait_s=1.5) is not None}


@case
def param_types_of_integers(c: Client) -> dict:
    out = {}
    for name in ("FENCE_ENABLE", "MAV_SYSID", "RTL_ALT"):
        p = c.param(name)
        out[name] = None if p is None else int(p.param_type)
    return out


@case
def param_set_out_of_range(c: Client) -> dict:
    """WPNAV_SPEED 9000 cm/s, above its documented range: what the echo says."""
    before = c.param("WPNAV_SPEED")
    p = c.param_set("WPNAV_SPEED", 9000.0)
    if before is not None:
        c.param_set("WPNAV_SPEED", before.param_value)
    return {"answered": p is not None, "echo_is_the_request": p is not None and round(p.param_value) == 9000}


@case
def param_set_integer_typed(c: Client) -> dict:
    before = c.param("RTL_ALT")
    p = c.param_set("RTL_ALT", 3000.0)
    if before is not None:
        c.param_set("RTL_ALT", before.param_value)
    return {"echo": None if p is None else round(p.param_value), "type": None if p is None else int(p.param_type)}


@case
def mode_by_set_mode_message(c: Client) -> dict:
    """The deprecated SET_MODE message (QGroundControl's older path)."""
    m = c.m
    c.link.send(m.MAVLink_set_mode_message(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED)))
    c.pump(1.0)
    return {"mode": c.mode()}


@case
def mode_by_command_int(c: Client) -> dict:
    ack = c.command_int(c.m.MAV_CMD_DO_SET_MODE, 0, c.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED))
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


_variant(
    "loiter_from_the_air",
    "LOITER once flying (no RC: ArduCopter descends with the throttle at rest).",
    partial(_mode_from_the_air, mode=Mode.LOITER),
)


@case
def takeoff_outside_guided(c: Client) -> dict:
    """NAV_TAKEOFF in STABILIZE (disarmed): refused."""
    return {"ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M), "mode": c.mode()}


@case
def takeoff_when_flying(c: Client) -> dict:
    flying = c.take_off()
    return {"flying": flying, "ack": c.command(c.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M + 10.0)}


@case
def reposition_by_command_int(c: Client) -> dict:
    """COMMAND_INT DO_REPOSITION 20 m north of where it hovers (GLOBAL_RELATIVE_ALT_INT)."""
    m = c.m
    flying = c.take_off()
    pos = c.latest("GLOBAL_POSITION_INT")
    start = c.latest("LOCAL_POSITION_NED")
    lat = pos.lat + round(20.0 / 111_320.0 * 1e7)
    ack = c.command_int(
        m.MAV_CMD_DO_REPOSITION, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, math.nan, x=lat, y=pos.lon, z=ALT_M
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "ack": ack, "moved_north_m": round(end.x - start.x) // 5 * 5}


@case
def guided_global_int_target(c: Client) -> dict:
    """SET_POSITION_TARGET_GLOBAL_INT (position only), 20 m east."""
    m = c.m
    flying = c.take_off()
    pos = c.latest("GLOBAL_POSITION_INT")
    start = c.latest("LOCAL_POSITION_NED")
    lon = pos.lon + int(round(20.0 / (111_320.0 * math.cos(math.radians(pos.lat / 1e7))) * 1e7))
    c.link.send(
        m.MAVLink_set_position_target_global_int_message(
            0, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, pos.lat, lon, ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(10.0)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_east_m": round(end.y - start.y) // 5 * 5}


@case
def velocity_target_local_ned(c: Client) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED with a velocity only, 2 m/s north for 3 s."""
    m = c.m
    flying = c.take_off()
    start = c.latest("LOCAL_POSITION_NED")
    for _ in range(6):
        c.link.send(
            m.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
            )
        )
        c.pump(0.5)
    end = c.latest("LOCAL_POSITION_NED")
    return {"flying": flying, "moved_north_m": round((end.x - start.x) / 5.0) * 5}


@case
def auto_without_a_mission(c: Client) -> dict:
    """AUTO while disarmed on the ground, no mission: entered (it waits)."""
    ack = c.set_mode(Mode.AUTO)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode()}


@case
def mission_start_on_the_ground(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_MISSION_START, 0, 0)}


def _download_count(c: Client, kind: int) -> dict:
    c.link.send(c.m.MAVLink_mission_request_list_message(1, 1, kind))
    got = c.pump(1.0)
    count = next((x for x in got if x.get_type() == "MISSION_COUNT"), None)
    return {"answered": count is not None, "type": None if count is None else int(count.mission_type)}


def _home_position(c: Client, cmd: str, params: tuple[str, ...] = ()) -> dict:
    """`cmd`, `params`: names in the dialect (the client's module is not known at import)."""
    before = len(c.heard)
    ack = c.command(getattr(c.m, cmd), *(float(getattr(c.m, p)) for p in params))
    c.pump(1.0)
    return {"ack": ack, "sent": any(x.get_type() == "HOME_POSITION" for x in c.heard[before:])}


for _kind, _what in ((1, "fence"), (2, "rally")):
    _variant(
        f"{_what}_download_count",
        f"MISSION_REQUEST_LIST for the {_what} (type {_kind}): its MISSION_COUNT.",
        partial(_download_count, kind=_kind),
    )
_variant(
    "request_home_position",
    "REQUEST_MESSAGE HOME_POSITION: acknowledged and sent.",
    partial(_home_position, cmd="MAV_CMD_REQUEST_MESSAGE", params=("MAVLINK_MSG_ID_HOME_POSITION",)),
)
_variant(
    "get_home_position_command",
    "The older MAV_CMD_GET_HOME_POSITION: acknowledged and sent.",
    partial(_home_position, cmd="MAV_CMD_GET_HOME_POSITION"),
)


@case
def request_unknown_message(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_REQUEST_MESSAGE, 60000)}


@case
def message_interval_off(c: Client) -> dict:
    """SET_MESSAGE_INTERVAL -1 (off) for GLOBAL_POSITION_INT: none in the next 3 s."""
    m = c.m
    ack = c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1)
    c.pump(1.0)
    got = c.pump(3.0)
    c.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0)  # its default again
    return {"ack": ack, "streaming": any(x.get_type() == "GLOBAL_POSITION_INT" for x in got)}


@case
def condition_yaw_in_the_air(c: Client) -> dict:
    flying = c.take_off()
    return {"flying": flying, "ack": c.command(c.m.MAV_CMD_CONDITION_YAW, 90, 30, 1, 0)}


@case
def land_on_the_ground(c: Client) -> dict:
    """LAND mode while disarmed on the ground."""
    ack = c.set_mode(Mode.LAND)
    c.pump(1.0)
    return {"ack": ack, "mode": c.mode(), "armed": c.armed()}


def _upload(c: Client, items: list[tuple[int, int, float, float, float]], kind: int = 0) -> dict:
    """MISSION_COUNT, then each item as asked (MISSION_ITEM_INT, frame GLOBAL_RELATIVE_ALT_INT):
    (command, param1, lat deg, lon deg, alt); what was asked and the first MISSION_ACK's type. An
    upload that ends in an error is tried once more, as a ground station does (`_retried`, not
    compared): ArduCopter SITL on a loaded machine has answered a valid fence upload with ERROR."""
    first = _upload_once(c, items, kind)
    if first["ack"] in (None, 0):
        return first
    c.pump(1.0)
    return _upload_once(c, items, kind) | {"_retried": first}


def _upload_once(c: Client, items: list[tuple[int, int, float, float, float]], kind: int) -> dict:
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, len(items), kind))
    asked, ack = [], None
    for _ in range(4 * len(items) + 4):
        got = c.pump(0.2)
        for x in got:
            if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and x.seq < len(items):
                asked.append(int(x.seq))
                cmd, p1, lat, lon, alt = items[x.seq]
                c.link.send(
                    m.MAVLink_mission_item_int_message(
                        1,
                        1,
                        x.seq,
                        m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        cmd,
                        0,
                        1,
                        p1,
                        0,
                        0,
                        0,
                        int(round(lat * 1e7)),
                        int(round(lon * 1e7)),
                        alt,
                        kind,
                    )
                )
            elif x.get_type() == "MISSION_ACK" and ack is None:
                # the first ack is the upload's: on a loaded machine ArduCopter re-asks for an item
                # (after 1 s of its time, 0.1 s at x10), the item then goes twice, and the second one,
                # arriving after the upload ended, gets an ERROR ack of its own
                ack = int(x.type)
        if ack is not None:
            break
    return {"asked": sorted(set(asked)), "ack": ack}


def _home(c: Client) -> tuple[float, float]:
    pos = c.latest("GLOBAL_POSITION_INT")
    return pos.lat / 1e7, pos.lon / 1e7


@case
def mission_upload_and_download(c: Client) -> dict:
    """Three items (takeoff, waypoint 30 m north, RTL) up, then the count and item commands back."""
    m = c.m
    lat, lon = _home(c)
    up = _upload(
        c,
        [
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0),
            (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M),
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat + 30.0 / 111_320.0, lon, ALT_M),
            (m.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0.0, 0.0, 0.0),
        ],
    )
    c.link.send(m.MAVLink_mission_request_list_message(1, 1, 0))
    count = next((x for x in c.pump(1.0) if x.get_type() == "MISSION_COUNT"), None)
    commands = []
    for seq in range(count.count if count is not None else 0):
        c.link.send(m.MAVLink_mission_request_int_message(1, 1, seq, 0))
        item = next((x for x in c.pump(0.5) if x.get_type() == "MISSION_ITEM_INT"), None)
        commands.append(None if item is None else int(item.command))
    c.link.send(m.MAVLink_mission_ack_message(1, 1, 0, 0))
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return up | {"count": None if count is None else int(count.count), "commands": commands}


@case
def mission_set_current(c: Client) -> dict:
    m = c.m
    lat, lon = _home(c)
    _upload(
        c,
        [
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0),
            (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M),
            (m.MAV_CMD_NAV_WAYPOINT, 0, lat + 30.0 / 111_320.0, lon, ALT_M),
        ],
    )
    ack = c.command(m.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    current = c.latest("MISSION_CURRENT", c.pump(1.5))
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return {"ack": ack, "current": None if current is None else int(current.seq)}


@case
def mission_set_current_beyond_the_mission(c: Client) -> dict:
    m = c.m
    lat, lon = _home(c)
    _upload(c, [(m.MAV_CMD_NAV_WAYPOINT, 0, lat, lon, 0.0), (m.MAV_CMD_NAV_TAKEOFF, 0, 0.0, 0.0, ALT_M)])
    ack = c.command(m.MAV_CMD_DO_SET_MISSION_CURRENT, 9)
    c.link.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    c.pump(0.5)
    return {"ack": ack}


def _upload_and_clear(c: Client, kind: int, item: Callable[[Client, float, float], tuple]) -> dict:
    lat, lon = _home(c)
    up = _upload(c, [item(c, lat, lon)], kind=kind)
    c.link.send(c.m.MAVLink_mission_clear_all_message(1, 1, kind))
    c.pump(0.5)
    return up


_variant(
    "fence_upload",
    "An inclusion circle of 300 m round home as the fence (MISSION_TYPE_FENCE): asked and acknowledged, then cleared.",
    lambda c: _upload_and_clear(c, 1, lambda c, lat, lon: (c.m.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 300.0, lat, lon, 0.0)),
)
_variant(
    "rally_upload",
    "A rally point 50 m north of home at 20 m (MISSION_TYPE_RALLY): asked and acknowledged, then cleared.",
    lambda c: _upload_and_clear(c, 2, lambda c, lat, lon: (c.m.MAV_CMD_NAV_RALLY_POINT, 0, lat + 50.0 / 111_320.0, lon, 20.0)),
)


@case
def mission_item_out_of_sequence(c: Client) -> dict:
    """During an upload of two items, item 1 sent before item 0 was asked for: the vehicle keeps asking for 0."""
    m = c.m
    c.link.send(m.MAVLink_mission_count_message(1, 1, 2, 0))
    c.pump(0.3)
    c.link.send(
        m.MAVLink_mission_item_int_message(
            1, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, ALT_M, 0
        )
    )
    got = c.pump(1.0)
    asked = sorted({int(x.seq) for x in got if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")})
    acks = [int(x.type) for x in got if x.get_type() == "MISSION_ACK"]
    c.pump(8.0)  # let the upload time out
    return {"still_asks_for_0": 0 in asked, "acks": acks}


@case
def param_read_by_index(c: Client) -> dict:
    m = c.m
    c.link.send(m.MAVLink_param_request_read_message(1, 1, b"", 0))
    got = c.pump(1.5)
    p = next((x for x in got if x.get_type() == "PARAM_VALUE"), None)
    return {"answered": p is not None, "index": None if p is None else int(p.param_index)}


@case
def change_speed_not_a_number(c: Client) -> dict:
    c.take_off()
    return {"ack": c.command(c.m.MAV_CMD_DO_CHANGE_SPEED, 1, math.nan, -1)}


@case
def message_interval_unknown_message(c: Client) -> dict:
    return {"ack": c.command(c.m.MAV_CMD_SET_MESSAGE_INTERVAL, 60000, 1_000_000)}


@case
def request_autopilot_capabilities(c: Client) -> dict:
    m = c.m
    before = len(c.heard)
    ack = c.command(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    c.pump(1.0)
    return {"ack": ack, "sent": any(x.get_type() == "AUTOPILOT_VERSION" for x in c.heard[before:])}


@case
def a_gcs_heartbeat_gets_no_reply(c: Client) -> dict:
    m = c.m
    c.pump(0.5)
    c.link.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3))
    got = c.pump(1.0)
    return {"acks": sum(1 for x in got if x.get_type() == "COMMAND_ACK"), "mode": c.mode()}


@case
def command_resent_with_confirmation(c: Client) -> dict:
    """The same DO_SET_MODE sent again with confirmation 1 (a GCS's retry): acknowledged again."""
    m = c.m
    first = c.set_mode(Mode.GUIDED)
    c.link.send(
        m.MAVLink_command_long_message(
            1, 1, m.MAV_CMD_DO_SET_MODE, 1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(Mode.GUIDED), 0, 0, 0, 0, 0
        )
    )
    again = c._ack(m.MAV_CMD_DO_SET_MODE, 2.0)
    c.pump(1.0)
    return {"first": first, "again": again, "mode": c.mode()}


@case
def arm_in_stabilize_without_rc(c: Client) -> dict:
    """Arming in STABILIZE with no RC: what the vehicle says."""
    ack = c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.pump(1.0)
    armed = c.armed()
    if armed:
        c.command(c.m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    return {"ack": ack, "armed": armed}


# --- failsafes ----------------------------------------------------------------------------------------
def _failsafe(fn: Callable[[Client], dict]) -> Callable[[Client], dict]:
    """A case that leaves a vehicle only a reboot clears (`Case.fresh_after`)."""
    CASES.append(Case(fn.__name__, fn, (fn.__doc__ or "").strip(), fresh_after=True))
    return fn


def _after_failsafe(c: Client, within_s: float, since: int) -> dict:
    """Watch for `within_s`: the first mode the vehicle left GUIDED for, whether a STATUSTEXT came
    since the failsafe's cause (`since`: the length of `c.heard` then), and what the HEARTBEAT then
    says of its state."""
    m, t, left = c.m, 0.0, None
    before = since
    while t < within_s and left is None:
        c.pump(0.5)
        t += 0.5
        if c.mode() != "GUIDED":
            left = c.mode()
    c.pump(2.0)
    hb = c.latest("HEARTBEAT")
    return {
        "mode": left or c.mode(),
        "armed": c.armed(),
        "critical": hb is not None and hb.system_status == m.MAV_STATE_CRITICAL,
        "said_why": any(x.get_type() == "STATUSTEXT" for x in c.heard[before:]),
    }


@case
def companion_never_heard_is_no_failsafe(c: Client) -> dict:
    """The companion-loss failsafe armed, but no companion ever heard: the vehicle stays in GUIDED.
    (Before `companion_loss_in_guided`: once ArduCopter has heard the companion, its failsafe is live.)"""
    c.link.companion_failsafe(5.0)
    c.pump(0.5)
    if not c.take_off():
        return {"took_off": False}
    out = _after_failsafe(c, 8.0, len(c.heard))
    c.link.companion_failsafe(0.0)
    return out


@case
def companion_loss_in_guided(c: Client) -> dict:
    """Hovering in GUIDED with the companion-loss failsafe armed (5 s), the companion computer's
    heartbeats stop after 3 s: the vehicle returns home within the timeout and a second or two."""
    m = c.m

    def companion_speaks(beats: int) -> None:
        for _ in range(beats):
            c.link.send_as_companion(
                m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3)
            )
            c.pump(0.5)

    c.link.companion_failsafe(5.0)
    c.pump(0.5)
    if not c.take_off():
        return {"took_off": False}
    companion_speaks(6)
    silent = _after_failsafe(c, 12.0, len(c.heard))
    companion_speaks(4)  # it comes back: ArduCopter clears its failsafe only then (or arms no more)
    c.link.companion_failsafe(0.0)
    return silent


def _fence_circle(c: Client, radius_m: float, enable: bool) -> None:
    c.param_set("FENCE_RADIUS", radius_m)
    c.param_set("FENCE_ENABLE", 1.0 if enable else 0.0)


@case
def guided_target_beyond_the_fence(c: Client) -> dict:
    """The circular fence at 50 m round home enabled, a GUIDED target 100 m north: how far north the
    vehicle is after 20 s (to 10 m) and the mode."""
    m = c.m
    if not c.take_off():
        return {"took_off": False}
    _fence_circle(c, 50.0, True)
    c.pump(1.0)
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 100.0, 0.0, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.pump(20.0)
    pos = c.latest("LOCAL_POSITION_NED")
    out = {"mode": c.mode(), "north_m": None if pos is None else round(pos.x / 10.0) * 10}
    _fence_circle(c, 300.0, False)
    return out


@case
def fence_enabled_while_outside(c: Client) -> dict:
    """Flown 80 m north with the fence off, then the 50 m circle enabled: the breach's action."""
    m = c.m
    if not c.take_off():
        return {"took_off": False}
    c.link.send(
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 80.0, 0.0, -ALT_M, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.wait_for(lambda: (p := c.latest("LOCAL_POSITION_NED")) is not None and p.x > 78.0, 40.0)
    since = len(c.heard)
    _fence_circle(c, 50.0, True)
    out = _after_failsafe(c, 10.0, since)
    _fence_circle(c, 300.0, False)
    return out


# the last case: ArduCopter latches a battery failsafe until it reboots
@_failsafe
def battery_failsafe_in_guided(c: Client) -> dict:
    """Hovering in GUIDED, the battery falls to 10 % (below the 15 % failsafe level, above the
    critical 5 %): the vehicle returns home (RTL), says why, and its HEARTBEAT says CRITICAL."""
    if not c.take_off():
        return {"took_off": False}
    since = len(c.heard)
    c.link.set_battery(0.10)
    return _after_failsafe(c, 10.0, since)


# --- running -------------------------------------------------------------------------------------------
DELIBERATE: dict[str, str] = {
    "takeoff_altitude_nan.*": "ArduCopter SITL aborts (SIGABRT) on a NAV_TAKEOFF to NaN metres; the emulation "
    "refuses it with FAILED and a STATUSTEXT, as it refuses any bad altitude",
    "change_speed_not_a_number.*": "ArduCopter SITL aborts (SIGABRT) on a DO_CHANGE_SPEED to NaN m/s; the "
    "emulation refuses it with FAILED and a STATUSTEXT",
    "mission_upload_asks_for_items.request": "the emulation asks for items with MISSION_REQUEST_INT, as the "
    "MAVLink mission protocol says; ArduCopter still sends the "
    "deprecated MISSION_REQUEST. MAVSDK, MAVProxy and QGroundControl "
    "answer either with MISSION_ITEM_INT",
    "streams_on_the_ground.EXTENDED_SYS_STATE": "streamed at 1 Hz unasked, so that a ground station that never "
    "asks for it (MAVProxy's status) shows the landed state; "
    "ArduCopter sends it only once asked",
    "streams_on_the_ground.HOME_POSITION": "streamed every 5 s unasked (the home a ground station draws); "
    "ArduCopter sends it on request and when it changes",
    "param_set_out_of_range.echo_is_the_request": "the emulation refuses a value outside the parameter's range "
    "(it flies the value) and echoes the value in force with a "
    "STATUSTEXT saying why; ArduCopter stores whatever it is sent",
}
"""case.key (or case.*) -> why the emulation differs on purpose (docs/protocol.md, "Conformance")."""


@dataclass
class Outcome:
    case: str
    sitl: dict = field(default_factory=dict)
    emulated: dict = field(default_factory=dict)
    error: str = ""

    def differences(self) -> list[str]:
        keys = sorted(k for k in set(self.sitl) | set(self.emulated) if not k.startswith("_"))
        return [k for k in keys if self.sitl.get(k) != self.emulated.get(k)]


def play(make_link: Callable[[], Link], cases: list[Case]) -> dict[str, dict]:
    """Each case on a link from `make_link`, reset before it; its observations. A vehicle that dies
    (a SITL process that aborts) is a finding, `{"vehicle_died": True, "error": ...}`, and the next
    case gets a new one; a case that cannot run otherwise records `{"error": ...}`."""
    out: dict[str, dict] = {}
    link: Link | None = None
    try:
        for c in cases:
            try:
                if link is None:
                    link = make_link()
                link.reset()
                client = Client(link)
                out[c.name] = c.run(client)
                # what the vehicle said meanwhile, for people reading the report (not compared)
                out[c.name]["_texts"] = [_text(x.text) for x in client.heard if x.get_type() == "STATUSTEXT"]
                if c.fresh_after:
                    link.close()
                    link = None
            except Exception as exc:  # a finding, not a crash of the suite
                out[c.name] = {"error": f"{type(exc).__name__}: {exc}"}
                if link is not None and not link.alive:
                    out[c.name]["vehicle_died"] = True
                    link.close()
                    link = None
    finally:
        if link is not None:
            link.close()
    return out


def compare(sitl: dict[str, dict], emulated: dict[str, dict]) -> dict:
    match, deliberate, mismatch = 0, [], []
    for name in sitl:
        o = Outcome(name, sitl[name], emulated.get(name, {}))
        diffs = o.differences()
        why = {d: DELIBERATE.get(f"{name}.{d}") or DELIBERATE.get(f"{name}.*") for d in diffs}
        kept = [d for d in diffs if why[d]]
        rest = [d for d in diffs if d not in kept]
        for d in kept:
            deliberate.append({"case": name, "key": d, "sitl": o.sitl.get(d), "emulated": o.emulated.get(d), "why": why[d]})
        for d in rest:
            mismatch.append({"case": name, "key": d, "sitl": o.sitl.get(d), "emulated": o.emulated.get(d)})
        if not rest:
            match += 1
    return {"cases": len(sitl), "match": match, "deliberate": deliberate, "mismatch": mismatch}


def run_suite(binary: Path, speedup: float = 10.0, names: list[str] | None = None) -> dict:
    """Every case (or those `names`) on one ArduCopter SITL and on the emulated vehicle; the comparison
    and both sides' observations."""
    cases = [c for c in CASES if names is None or c.name in names]
    with TemporaryDirectory(prefix="lbdsil-conformance-") as tmp:
        boots = iter(range(1000))
        sitl = play(lambda: SitlLink(binary, Path(tmp) / f"sitl-{next(boots)}", speedup), cases)
    emulated = play(EmulatedLink, cases)
    return compare(sitl, emulated) | {"observations": {"sitl": sitl, "emulated": emulated}}
