"""Real ArduCopter SITL vehicles behind the world: one process per UAV, its MAVLink link, its state.

`ArduCopterConfig` is the backend choice (`--autopilot emulated|arducopter`, `--sitl-binary`; the
wind is the scenario's `[wind]`, set as SIM_WIND_* by `sil.sitl_world`). `SitlVehicle` starts one
ArduCopter SITL (ArduPilot's own firmware built for the host:
EKF3, position controller, modes, failsafes, its built-in multicopter physics) in a scratch
directory and talks to it over one TCP connection that the SITL opens to us (`--serial0
tcpclient:127.0.0.1:PORT`): every other serial port is off, so the SITL listens on no TCP port.
What it reports (position, velocity, mode, armed state, STATUSTEXT) is read here; the world
(`sil/sitl_world.py`) relays it to the runtimes and keeps the physics ArduPilot does not model.

The battery: ArduPilot's simulated battery voltage (SIM_BATT_VOLTAGE, set by the world once per
slot) follows the world's energy ledger through `battery_voltage_v`, and its voltage failsafe
(BATT_LOW_VOLT / BATT_CRT_VOLT, mAh thresholds off) is set at the same fractions as the emulated
autopilot's, so ArduPilot's own battery failsafe acts on the ledger's charge.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import shutil
import signal
import socket
import subprocess
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from wire.ardupilot import Mode
from wire.frames import new_parser
from world_model.motion import guided_lead_m

from .telemetry import battery_voltage_v

SITL_BINARY_ENV = "LBDSIL_SITL_BINARY"
"""Environment variable naming the ArduCopter SITL binary (when --sitl-binary is not given)."""
AUTOPILOTS = ("emulated", "arducopter")
EKF_STATUS_REPORT_ID = 193
"""ArduPilot's EKF_STATUS_REPORT (ardupilotmega.xml, outside the project's dialect): its flags are read
from the raw frame, since EXTRA3 streams it once a second whatever was lost before."""
EKF_READY_FLAGS = 0x01 | 0x02 | 0x10  # EKF_ATTITUDE, EKF_VELOCITY_HORIZ, EKF_POS_HORIZ_ABS
EKF_CONST_POS_MODE = 0x80
EKF_USING_GPS = "is using GPS"
"""What EKF3 says (STATUSTEXT "EKF3 IMU0 is using GPS") once its position is absolute: EKF_STATUS_REPORT
is an ArduPilot-only message, outside the project's dialect."""
WORLD_SYSID, WORLD_COMPID = 253, 240
"""The world's own MAVLink identity on each SITL link (battery updates, requests): not a ground station's
(QGroundControl and MAVProxy are 255, MAVSDK 245), whose acknowledgements the world must relay."""
TEXT_LINES_KEPT = 12
"""STATUSTEXT lines kept per vehicle (an error names the last ones)."""
WPNAV_ACCEL_MPSS = 2.5
"""ArduCopter's horizontal acceleration limit in GUIDED and AUTO (WPNAV_ACCEL; its default, set
explicitly by `sitl_params` so that the runtimes' lead is derived from what the vehicle flies)."""
BATTERY_CRITICAL_FRACTION = 0.05
"""ArduPilot's critical battery level (BATT_CRT_VOLT; action LAND) as a fraction of capacity."""


def checkout_sitl_binary() -> Path:
    """`../shared/sitl/arducopter` next to this checkout (where the project ships it)."""
    return Path(__file__).resolve().parents[2] / "shared" / "sitl" / "arducopter"


def resolve_sitl_binary(path: str = "") -> Path:
    """The SITL binary: `path`, else $LBDSIL_SITL_BINARY, else the checkout's; a clear error naming
    the path when it is missing or not executable."""
    chosen = path or os.environ.get(SITL_BINARY_ENV, "") or str(checkout_sitl_binary())
    p = Path(chosen)
    source = "--sitl-binary" if path else (SITL_BINARY_ENV if os.environ.get(SITL_BINARY_ENV) else "the checkout's")
    if not p.is_file():
        raise ValueError(
            f"ArduCopter SITL binary {p} ({source}) does not exist: give --sitl-binary PATH or set {SITL_BINARY_ENV}"
        )
    if not os.access(p, os.X_OK):
        raise ValueError(f"ArduCopter SITL binary {p} ({source}) is not executable")
    return p


@dataclass(frozen=True)
class ArduCopterConfig:
    autopilot: str = field(default="emulated", metadata={"choices": AUTOPILOTS})
    """What flies each UAV: the world's emulated autopilot, or one real ArduCopter SITL process per
    UAV (no lockstep: ArduPilot's physics keeps its own time)."""
    sitl_binary: str = field(default="", metadata={"metavar": "PATH"})
    """ArduCopter SITL binary ('' = $LBDSIL_SITL_BINARY, else ../shared/sitl/arducopter of the checkout)."""
    sitl_ready_timeout_s: float = 120.0
    """Wall seconds to wait for every ArduCopter's EKF and pre-arm checks before giving up."""
    sitl_silence_timeout_s: float = 5.0
    """Wall seconds without a frame from an ArduCopter (once it was ready) that end the session."""
    cruise_factor: float = 1.06
    """WPNAV_SPEED = v x this. ArduCopter's position controller accelerates out of every turn and
    rounds it on jerk-limited S-curves, so its mean ground speed stays below its cruise and a
    schedule planned at v falls behind over the mission; 6 % more makes up the mean (docs/results.md,
    "Design rules, measured"). The energy ledger charges the airspeed actually flown (eq. 4). 1 = cruise at v."""

    def validate(self) -> ArduCopterConfig:
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot {self.autopilot!r}: one of {', '.join(AUTOPILOTS)}")
        if self.autopilot == "arducopter":
            resolve_sitl_binary(self.sitl_binary)
        if not (math.isfinite(self.cruise_factor) and 1.0 <= self.cruise_factor <= 1.5):
            raise ValueError(f"cruise_factor = {self.cruise_factor}: must lie in [1, 1.5] (WPNAV_SPEED = v x it)")
        for name in ("sitl_ready_timeout_s", "sitl_silence_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value}: must be a finite number of seconds > 0")
        return self

    @property
    def arducopter(self) -> bool:
        return self.autopilot == "arducopter"

    def guided_lead_m(self, speed_mps: float, slot_s: float) -> float:
        """How far beyond a guided target the runtimes aim (`RuntimeConfig.target_lead_m`): ArduCopter
        brakes to a stop at each position target, starting v^2 / 2 WPNAV_ACCEL before it, and the next
        target comes up to a slot after the current one is reached. 0 for the emulated autopilot.
        (One ArduCopter over 9 legs of the paper tour, docs/results/arducopter_lead.py: 162 s at no lead,
        146 s at 8 m, 143 s ideal.)"""
        if not self.arducopter:
            return 0.0
        return guided_lead_m(speed_mps, slot_s, WPNAV_ACCEL_MPSS)

    def takeoff_slots(self, altitude_m: float, climb_mps: float, slot_s: float) -> int:
        """Slots from a ground launch's start to the runtimes' first decision at H (what a launch sets
        as `uav.takeoff_slots` for the plan; a runtime at H sooner hovers until then): the climb at
        `climb_mps`, plus the GUIDED / arm / takeoff handshake and the runtimes' own start, which
        differ by process (4 slots on the emulated autopilot: in lockstep the last of four runtimes
        has been seen at H 3 slots after its climb time), plus on ArduCopter its spool-up and the
        jerk-limited end of its climb (6: its vehicles began 5-6 slots after the climb time on the
        paper scenario, docs/results.md)."""
        return math.ceil(altitude_m / climb_mps / slot_s - 1e-9) + (6 if self.arducopter else 4)


def sitl_params(
    altitude_m: float,
    speed_mps: float,
    climb_mps: float,
    failsafe_fraction: float,
    initial_fraction: float,
    companion_sysid: int,
    companion_timeout_s: float,
    wind: tuple[float, float, float],
    cruise_factor: float = 1.0,
) -> dict[str, float]:
    """ArduCopter parameters that make a SITL vehicle fly the scenario: its cruise (WPNAV_SPEED = v x
    `cruise_factor`, `ArduCopterConfig.cruise_factor`), climb rate, RTL to home at H and hover there
    (the start positions lie in the charging area), the ledger's battery and failsafe levels, the
    companion failsafe on the runtime's heartbeat, telemetry rates, wind. ArduPilot's units: cm,
    cm/s, V."""
    speed, from_deg, turb = wind
    params = {
        "WPNAV_SPEED": speed_mps * cruise_factor * 100.0,
        "WPNAV_ACCEL": WPNAV_ACCEL_MPSS * 100.0,
        "WPNAV_SPEED_UP": climb_mps * 100.0,
        "WPNAV_SPEED_DN": climb_mps * 60.0,
        "RTL_ALT": altitude_m * 100.0,
        "RTL_ALT_FINAL": altitude_m * 100.0,
        "RTL_SPEED": speed_mps * 100.0,
        "RTL_LOIT_TIME": 0.0,
        "FENCE_ENABLE": 0.0,  # the flight area is the world's constraint (f), checked there
        "SIM_BATT_VOLTAGE": battery_voltage_v(initial_fraction),
        "BATT_CAPACITY": 5000.0,
        "BATT_LOW_MAH": 0.0,
        "BATT_CRT_MAH": 0.0,
        "BATT_LOW_TIMER": 2.0,
        "BATT_LOW_VOLT": battery_voltage_v(failsafe_fraction) if failsafe_fraction > 0 else 0.0,
        "BATT_CRT_VOLT": battery_voltage_v(BATTERY_CRITICAL_FRACTION) if failsafe_fraction > 0 else 0.0,
        "BATT_FS_LOW_ACT": 2.0,
        "BATT_FS_CRT_ACT": 1.0,  # low: RTL, critical: LAND (ArduCopter's numbers)
        "MOT_BAT_VOLT_MAX": battery_voltage_v(1.0),
        "MOT_BAT_VOLT_MIN": battery_voltage_v(0.0),
        "MAV_GCS_SYSID": float(companion_sysid),
        "FS_GCS_ENABLE": 1.0 if companion_timeout_s > 0 else 0.0,
        "FS_GCS_TIMEOUT": max(companion_timeout_s, 2.0),
        # stream rates of the world's link (SERIAL0 is MAVLink channel 1: MAV1_*, formerly SR0_*), in Hz of SITL time
        "MAV1_EXT_STAT": 2.0,
        "MAV1_POSITION": 10.0,
        "MAV1_EXTRA1": 4.0,
        "MAV1_EXTRA2": 2.0,
        "MAV1_EXTRA3": 1.0,
        "MAV1_RAW_SENS": 0.0,
        "MAV1_RC_CHAN": 0.0,
        "MAV1_RAW_CTRL": 0.0,
        "MAV1_ADSB": 0.0,
        "MAV1_PARAMS": 10.0,
        "SIM_WIND_SPD": speed,
        "SIM_WIND_DIR": from_deg,
        "SIM_WIND_TURB": turb,
    }
    return params


def sitl_command(
    binary: Path,
    index: int,
    sysid: int,
    home: tuple[float, float, float],
    speedup: float,
    defaults: tuple[Path, ...],
    serial0: str,
    serial1: str = "none",
) -> list[str]:
    """The ArduCopter SITL command line: quad '+' model, wiped parameters, `defaults` files in order,
    MAVLink on `serial0` (e.g. 'tcpclient:127.0.0.1:PORT' or 'udpclient:127.0.0.1:PORT': ArduPilot
    connects out, so it listens on no TCP port) and `serial1` ('none' = off; its default, like
    SERIAL2's, is a TCP server on every interface). The RC input (UDP, every interface: SITL has no
    option to bind it elsewhere) takes an ephemeral port (--rc-in-port 0)."""
    return [
        str(binary),
        "--model",
        "+",
        "--speedup",
        f"{speedup:g}",
        "--defaults",
        ",".join(str(p) for p in defaults if p.is_file()),
        "-I",
        str(index),
        "--sysid",
        str(sysid),
        "--home",
        ",".join(f"{v:.9f}" for v in home) + ",0",
        "-w",
        "--serial0",
        serial0,
        "--serial1",
        serial1,
        "--serial2",
        "none",
        "--rc-in-port",
        "0",
    ]


def _pdeathsig_prefix() -> list[str]:
    """`setpriv --pdeathsig KILL --`: the SITL dies with the world, even when the world is SIGKILLed."""
    exe = shutil.which("setpriv")
    return [exe, "--pdeathsig", "KILL", "--"] if exe else []


def _pdeathsig_preexec() -> None:  # fallback without setpriv: the SITLs start before any thread
    ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))


class SitlError(RuntimeError):
    """An ArduCopter SITL process died, stopped answering or never became ready. `summary`: what the
    world process had to say when it stopped (set by it)."""

    summary: dict | None = None


@dataclass
class VehicleReport:
    """What one ArduCopter last said about itself (its own frame: NED about its EKF origin)."""

    mode: int = -1
    armed: bool = False
    system_status: int = 0
    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin: tuple[float, float, float] | None = None
    """EKF origin (lat deg, lon deg, alt m) from GPS_GLOBAL_ORIGIN."""
    ekf_gps: bool = False
    """EKF3 announced that it uses GPS."""
    ekf_flags: int = -1
    """EKF_STATUS_REPORT flags (-1: none heard yet)."""
    gps_fix: int = 0
    prearm_ok: bool = False
    boot_ms: int = -1
    version: str = ""


class SitlVehicle:
    """One ArduCopter SITL process and its MAVLink link (pymavlink with the project's dialect:
    ArduPilot-only messages, outside common.xml, are not decoded and not relayed)."""

    def __init__(
        self,
        index: int,
        sysid: int,
        binary: Path,
        workdir: Path,
        home: tuple[float, float, float],
        speedup: float,
        params: dict[str, float],
        m,
        defaults: Path | None = None,
        serial1: str = "none",
    ):
        """`serial1`: a second MAVLink port of the SITL (`sitl_command`), e.g. 'udpclient:127.0.0.1:PORT'
        for a ground station that talks to ArduPilot itself; off by default."""
        self.index, self.sysid, self.m = index, sysid, m
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        parm = workdir / "lbdsil.parm"
        parm.write_text("".join(f"{k} {v:.9g}\n" for k, v in params.items()))
        defaults = defaults or binary.parent / "copter.parm"
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        port = self.listener.getsockname()[1]
        cmd = sitl_command(binary, index, sysid, home, speedup, (defaults, parm), f"tcpclient:127.0.0.1:{port}", serial1)
        self.log_path = workdir / "arducopter.log"
        prefix = _pdeathsig_prefix()
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                prefix + cmd,
                cwd=workdir,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=None if prefix else _pdeathsig_preexec,
            )
        self.conn: socket.socket | None = None
        self.parser = new_parser(m)
        self.encoder = m.MAVLink(None, srcSystem=WORLD_SYSID, srcComponent=WORLD_COMPID)
        self.report = VehicleReport()
        self.texts: deque[str] = deque(maxlen=TEXT_LINES_KEPT)
        self.last_frame_wall_s = time.monotonic()
        self.frames_in = self.unknown_frames = self.bytes_in = 0
        self.sent_voltage_v = math.nan
        self.first_boot = (-1, 0.0)  # (boot ms, wall s) of the first frame after ready: SITL's own pace

    # --- link -----------------------------------------------------------------------------------
    def accept(self, timeout_s: float) -> None:
        self.listener.settimeout(timeout_s)
        try:
            self.conn, _ = self.listener.accept()
        except OSError:
            raise SitlError(self._why(f"did not connect within {timeout_s:g} s")) from None
        finally:
            self.listener.close()
        self.conn.setblocking(False)
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.last_frame_wall_s = time.monotonic()

    def poll(self) -> list:
        """Every whole frame received since the last call, decoded (unknown message ids counted, dropped)."""
        if self.conn is None:
            return []
        msgs: list = []
        while True:
            try:
                data = self.conn.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                raise SitlError(self._why(self._exit_or(f"link failed: {exc}"))) from None
            if not data:
                raise SitlError(self._why(self._exit_or("closed its MAVLink link")))
            self.bytes_in += len(data)
            for msg in self.parser.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "BAD_DATA":  # e.g. the SITL's boot text on the port before MAVLink starts
                    continue
                if kind.startswith("UNKNOWN"):  # an ArduPilot-only message
                    self.unknown_frames += 1
                    self._ekf_status(bytes(msg.get_msgbuf()))
                    continue
                msgs.append(msg)
        if msgs:
            self.last_frame_wall_s = time.monotonic()
            self.frames_in += len(msgs)
            for msg in msgs:
                self._take(msg)
        return msgs

    def send(self, frame: bytes) -> None:
        if self.conn is None:
            return
        try:
            self.conn.sendall(frame)
        except BlockingIOError:  # its input buffer is full: ArduPilot is not reading; drop, as a radio would
            pass
        except OSError as exc:
            raise SitlError(self._why(self._exit_or(f"link failed: {exc}"))) from None

    def send_msg(self, msg) -> None:
        """A message from the world's own identity (not a runtime's)."""
        self.send(msg.pack(self.encoder))
        self.encoder.seq = (self.encoder.seq + 1) % 256

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send_msg(self.m.MAVLink_command_long_message(self.sysid, 1, command, 0, *p))

    def set_param(self, name: str, value: float) -> None:
        self.send_msg(self.m.MAVLink_param_set_message(self.sysid, 1, name.encode(), float(value), self.m.MAV_PARAM_TYPE_REAL32))

    def set_battery(self, fraction: float) -> None:
        """ArduPilot's simulated battery voltage for the ledger's charge (sent when it moved by 5 mV)."""
        volts = round(battery_voltage_v(fraction), 3)
        if not abs(volts - self.sent_voltage_v) < 0.005:
            self.set_param("SIM_BATT_VOLTAGE", volts)
            self.sent_voltage_v = volts

    # --- state ----------------------------------------------------------------------------------
    def _ekf_status(self, frame: bytes) -> None:
        """EKF_STATUS_REPORT's flags from a raw MAVLink2 frame of this vehicle (five floats, then the
        uint16 flags; MAVLink2 drops trailing zero bytes of a payload)."""
        if len(frame) < 12 or frame[0] != 0xFD or frame[5] != self.sysid or frame[6] != 1:
            return
        if frame[7] | (frame[8] << 8) | (frame[9] << 16) != EKF_STATUS_REPORT_ID:
            return
        payload = frame[10 : 10 + frame[1]].ljust(22, b"\0")
        self.report.ekf_flags = int.from_bytes(payload[20:22], "little")

    def _take(self, msg) -> None:
        r, t, m = self.report, msg.get_type(), self.m
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
            return
        if hasattr(msg, "time_boot_ms"):
            r.boot_ms = max(r.boot_ms, int(msg.time_boot_ms))
        if t == "HEARTBEAT":
            r.mode, r.system_status = int(msg.custom_mode), int(msg.system_status)
            r.armed = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "LOCAL_POSITION_NED":
            r.pos_ned_m, r.vel_ned_mps = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        elif t == "GPS_GLOBAL_ORIGIN":
            r.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif t == "GPS_RAW_INT":
            r.gps_fix = int(msg.fix_type)
        elif t == "SYS_STATUS":
            r.prearm_ok = bool(msg.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK)
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.texts.append(text)
            r.ekf_gps = r.ekf_gps or EKF_USING_GPS in text
        elif t == "AUTOPILOT_VERSION":
            v = int(msg.flight_sw_version)
            kind = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}.get(v & 0xFF, str(v & 0xFF))
            sha = bytes(msg.flight_custom_version).rstrip(b"\0").decode(errors="replace")
            r.version = f"ArduCopter {v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}-{kind} ({sha})"

    @property
    def ready(self) -> bool:
        """EKF origin set, a 3D fix, the EKF on an absolute position (its status flags, or its word that it
        uses GPS), pre-arm checks passed: ArduPilot would arm in GUIDED now."""
        r = self.report
        if r.ekf_flags >= 0:
            ekf = r.ekf_flags & EKF_READY_FLAGS == EKF_READY_FLAGS and not r.ekf_flags & EKF_CONST_POS_MODE
        else:
            ekf = r.ekf_gps
        return r.origin is not None and r.gps_fix >= 3 and ekf and r.prearm_ok

    @property
    def mode_name(self) -> str:
        try:
            return Mode(self.report.mode).name
        except ValueError:
            return f"MODE_{self.report.mode}"

    def check_alive(self, silence_s: float) -> None:
        """Raise `SitlError` if the process ended or its link went quiet for `silence_s` wall seconds."""
        if self.proc.poll() is not None:
            raise SitlError(self._why(self._exit_or("")))
        if time.monotonic() - self.last_frame_wall_s > silence_s:
            raise SitlError(self._why(f"sent nothing for {silence_s:g} s"))

    def _exit_or(self, what: str) -> str:
        """What happened: the process's exit (a signal as its name) if it ended, else `what`."""
        try:
            code = self.proc.wait(0.5)
        except subprocess.TimeoutExpired:
            return what
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"
        return f"exited with {how}"

    def _why(self, what: str) -> str:
        texts = "; ".join(self.texts) or "no STATUSTEXT"
        return f"ArduCopter SITL of vehicle {self.sysid} {what} (last STATUSTEXT: {texts}; log {self.log_path})"

    def close(self, grace_s: float = 3.0) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        with contextlib.suppress(OSError):
            self.listener.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
