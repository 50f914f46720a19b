"""The world around real ArduCopters: each UAV is an ArduCopter SITL process (sil/arducopter.py).

ArduPilot flies the vehicles (its EKF, position controller, modes and failsafes, its own physics
with wind); the world keeps what ArduPilot does not model, through the same `advance_slot` as the
batched env: the LBD beams and charging (eq. 2), the energy ledger (eq. 4 at the vehicle's airspeed:
its ground velocity minus the mean wind), the IoT sensors, collection and AoI, separation and the
metrics. Each slot the ledger's charge goes to ArduPilot's simulated battery (SIM_BATT_VOLTAGE),
so ArduPilot's own battery failsafe acts on it; a UAV whose ledger reaches zero, or that the
scenario's events take out (`events.uav_lost`), has its motors stopped (forced disarm), and the
world answers for it from then on: commands that would fly it again (arming, modes, NAV_* and DO_*,
MISSION_START) are refused with COMMAND_ACK FAILED, position targets and SET_MODE dropped, all
counted (`commands_refused_down`). The other events (sensors failing or appearing, LBD outages)
are the world's own and play as in the emulated world.

The relay, per vehicle: ArduPilot's frames go to the runtimes re-stamped with the world's mission
clock (time_boot_ms: one time base per stream, whatever each SITL's boot time), positions moved
from the vehicle's EKF origin to the session's local frame (LOCAL_POSITION_NED,
POSITION_TARGET_LOCAL_NED), battery_remaining replaced by the ledger's, and signed by the world
when the session signs; frames of messages outside the project's dialect (ArduPilot-only ones)
are not relayed. What the runtimes and the GCS send passes the world's signature check and goes to
the vehicle's ArduCopter unchanged, except SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED,
moved into that vehicle's EKF frame. ArduCopter answers for itself (COMMAND_ACK, STATUSTEXT).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from wire.ardupilot import COMPANION_SYSID_BASE, POSITION_ONLY_MASK, Mode
from wire.frames import Intake, parse_sample
from world_model import Scenario, advance_slot

from .arducopter import (
    EKF_STATUS_REPORT_ID,
    ArduCopterConfig,
    SitlError,
    SitlVehicle,
    resolve_sitl_binary,
    sitl_params,
)
from .world import World, WorldConfig

POSITION_IGNORED = 0b111
"""type_mask bits of SET_POSITION_TARGET_* that leave the position out (x, y, z)."""

FORCE_DISARM = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param 2: disarm even in flight (the ledger says the battery is empty)."""
FAILSAFE_WORDS = ("failsafe", "battery", "fence", "ekf", "crash")
"""STATUSTEXT of ArduPilot's own that the summary lists per vehicle (warnings and worse that name these)."""


class _VehicleView:
    """What `World.metrics` reads of a vehicle (mode, armed, height, target), from ArduPilot's reports."""

    def __init__(self, world: SitlWorld, u: int):
        self.world, self.u = world, u

    @property
    def mode(self):
        return SimpleNamespace(name=self.world.vehicles[self.u].mode_name)

    @property
    def armed(self) -> bool:
        return self.world.vehicles[self.u].report.armed

    @property
    def alt_m(self) -> float:
        return self.world.alt_m[self.u]

    @property
    def target_xy(self) -> np.ndarray | None:
        """The guided target it was handed, x east / y north (the session frame is NED)."""
        t = self.world.guided_target[self.u]
        return None if t is None else np.array([t[1], t[0]])


class _SitlFleet:
    """The fleet as `World` asks about it: which vehicles are armed at the mission altitude."""

    def __init__(self, world: SitlWorld):
        self.world = world
        self.vehicles = [_VehicleView(world, u) for u in range(world.model.n_uav)]

    def at_altitude(self) -> np.ndarray:
        w = self.world
        armed = np.array([sv.report.armed for sv in w.vehicles])
        return armed & (np.abs(w.alt_m - w.scenario.uav.altitude_m) <= w.cfg.autopilot.altitude_tolerance_m)


def sitl_wind(scenario: Scenario, mean_en_mps: np.ndarray | None) -> tuple[tuple[float, float, float], np.ndarray]:
    """The scenario's wind as ArduPilot's SIM_WIND_SPD / SIM_WIND_DIR / SIM_WIND_TURB (speed, the
    direction it blows from, the gust deviation as its turbulence) and the steady air velocity
    (east, north) the ledger subtracts: the episode's draw `mean_en_mps` (B, 2) (its direction
    drawn when `wind.random_direction`), or still air."""
    w = scenario.wind
    if mean_en_mps is None:
        return (0.0, 0.0, 0.0), np.zeros(2)
    en = np.array(mean_en_mps[0], dtype=np.float64)
    from_deg = math.degrees(math.atan2(-en[0], -en[1])) % 360.0 if w.speed_mps > 0 else 0.0
    return (w.speed_mps, from_deg, w.gust_std_mps), en


class SitlWorld(World):
    """`World` with real ArduCopters: the same slots, beacons, energy reports and metrics; motion,
    modes and failsafes are ArduPilot's. `start()` launches the SITLs and waits for each to be
    ready to arm; `close()` stops them. `speedup`: the session clock's factor (SITL runs at it)."""

    def __init__(self, scenario: Scenario, cfg: WorldConfig, backend: ArduCopterConfig, speedup: float, workdir: Path):
        super().__init__(scenario, cfg, airborne=False)
        self.backend = backend.validate()
        self.speedup, self.workdir = speedup, Path(workdir)
        # the scenario's wind, flown by ArduPilot's own model (SIM_WIND_SPD / _DIR / _TURB: the gust's
        # deviation as its turbulence); the ledger's airspeed is the ground velocity minus the steady part
        self.wind, self.wind_en = sitl_wind(scenario, self.state.disturbances.wind_mean_mps)
        self.binary = resolve_sitl_binary(backend.sitl_binary)
        n = self.model.n_uav
        self.vehicles: list[SitlVehicle] = []
        self.origin_en = self.pos.copy()  # each vehicle's EKF origin in the local frame (east, north)
        self.alt_m = np.zeros(n)
        self.vel_en = np.zeros((n, 2))
        self.failsafe_events: list[list[dict]] = [[] for _ in range(n)]
        self.superseded_fixes = [0] * n  # older LOCAL_POSITION_NED of a sub-step, not relayed
        self.stopped = np.zeros(n, bool)  # motors stopped by the world (ledger empty, or lost)
        self.refused_down = [0] * n  # frames that would have flown a stopped vehicle again
        self._fwd: dict[tuple[int, int], object] = {}
        self._pending: list[list] = [[] for _ in range(n)]
        self.guided_target: list[tuple[float, float, float] | None] = [None] * n  # (x north, y east, z down), session frame
        self.mission_boot_ms: list[int] | None = None  # each SITL's boot time at slot 0
        self.fleet = _SitlFleet(self)  # (self.mav keeps the emulated fleet only to encode frames)

    # --- life cycle ---------------------------------------------------------------------------------
    def start(self, stop=None) -> None:
        """Start one SITL per UAV and wait until every one is ready to arm (EKF origin, GPS in use,
        pre-arm checks passed), reading ArduPilot's own reports; `SitlError` names a vehicle that
        is not ready in time."""
        sc, ap = self.scenario, self.cfg.autopilot
        try:
            for u in range(self.model.n_uav):
                lat, lon = self.cfg.home.to_geodetic(float(self.pos[u, 0]), float(self.pos[u, 1]))
                params = sitl_params(
                    sc.uav.altitude_m,
                    sc.uav.speed_mps,
                    ap.climb_rate_mps,
                    ap.failsafe_fraction,
                    sc.uav.initial_energy_fraction,
                    COMPANION_SYSID_BASE + u + 1,
                    ap.companion_timeout_s,
                    self.wind,
                    self.backend.cruise_factor,
                )
                self.vehicles.append(
                    SitlVehicle(
                        u,
                        u + 1,
                        self.binary,
                        self.workdir / f"uav{u + 1}",
                        (lat, lon, self.cfg.home.alt_m),
                        self.speedup,
                        params,
                        self.mav.m,
                    )
                )
            for sv in self.vehicles:
                sv.accept(30.0)
            asked = -math.inf
            deadline = time.monotonic() + self.backend.sitl_ready_timeout_s
            while not all(sv.ready for sv in self.vehicles):
                if stop is not None and stop.is_set():
                    return
                for sv in self.vehicles:
                    sv.poll()
                    sv.check_alive(self.backend.sitl_ready_timeout_s)
                if time.monotonic() - asked > 1.0:  # EKF_STATUS_REPORT once a second, asked until it comes
                    for sv in self.vehicles:
                        if sv.report.ekf_flags < 0:
                            sv.command(self.mav.m.MAV_CMD_SET_MESSAGE_INTERVAL, float(EKF_STATUS_REPORT_ID), 1e6)
                    asked = time.monotonic()
                if time.monotonic() > deadline:
                    late = next(sv for sv in self.vehicles if not sv.ready)
                    r = late.report
                    raise SitlError(
                        late._why(
                            f"was not ready to arm within {self.backend.sitl_ready_timeout_s:g} s "
                            f"(GPS fix {r.gps_fix}, EKF flags {r.ekf_flags:#x}, "
                            f"pre-arm {'ok' if r.prearm_ok else 'failing'})"
                        )
                    )
                time.sleep(0.01)
            m = self.mav.m
            for u, sv in enumerate(self.vehicles):
                lat, lon, _ = sv.report.origin or (0.0, 0.0, 0.0)
                self.origin_en[u] = self.cfg.home.to_local(lat, lon)
                sv.command(m.MAV_CMD_REQUEST_MESSAGE, float(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
                sv.first_boot = (sv.report.boot_ms, time.monotonic())
            self._update_state()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for sv in self.vehicles:
            sv.close()

    def idle(self) -> None:
        """Read what the ArduCopters say while the process waits: before the first slot their state
        only (nothing of it is relayed), afterwards kept for the next `step` to relay."""
        for u, sv in enumerate(self.vehicles):
            msgs = sv.poll()
            if self.mission_boot_ms is not None:
                self._pending[u] += msgs
            sv.check_alive(self.backend.sitl_silence_timeout_s)
        self._update_state()

    def sitl_elapsed_s(self) -> float:
        """Simulated time every ArduCopter has flown since the mission started (the slowest one's)."""
        if self.mission_boot_ms is None:
            return 0.0
        return min((sv.report.boot_ms - b0) / 1000.0 for sv, b0 in zip(self.vehicles, self.mission_boot_ms, strict=True))

    def can_step(self) -> bool:
        """The world's clock follows ArduPilot's: a sub-step runs once every SITL has flown through it
        (a SITL that falls behind its --speedup on a busy machine slows the session, not its physics)."""
        return self.mission_boot_ms is None or self.now_s + self.dt_s <= self.sitl_elapsed_s() + 1e-6

    # --- what the runtimes and the GCS send -------------------------------------------------------
    def receive(self, u: int, data: bytes, verified: bool = False, intake: Intake | None = None) -> list[bytes]:
        """Frames for vehicle u, checked like the emulated vehicle's (signature, addressee), then
        handed to its ArduCopter; ArduCopter's answers come with the next `step`."""
        m, link, sv = self.mav.m, self.mav.links[u], self.vehicles[u]
        msgs, bad = parse_sample(
            link.parser, m, data, None if verified else link.verifier, intake, known_only=True, speaker=link.speaker
        )
        link.stats.bad_frames += bad
        if link.verifier is not None:
            link.stats.take_rejections(link.verifier.rejected)
        replies = []
        for msg in msgs:
            link.stats.received += 1
            if getattr(msg, "target_system", None) not in (None, 0, u + 1):
                link.stats.foreign += 1
                continue
            t = msg.get_type()
            if self.stopped[u] and _flies(m, msg):  # down for good: the world answers for it
                self.refused_down[u] += 1
                if t in ("COMMAND_LONG", "COMMAND_INT"):
                    replies.append(
                        self.mav._ack(u, msg.command, m.MAV_RESULT_FAILED, msg.get_srcSystem(), msg.get_srcComponent())
                    )
                continue
            if t.startswith("SET_POSITION_TARGET_"):
                self.mav.last_target_ms[u] = msg.time_boot_ms
            if t == "SET_POSITION_TARGET_LOCAL_NED" and msg.coordinate_frame == m.MAV_FRAME_LOCAL_NED:
                if not msg.type_mask & POSITION_IGNORED:
                    self.guided_target[u] = (float(msg.x), float(msg.y), float(msg.z))
                east, north = self.origin_en[u]
                msg.x, msg.y = float(msg.x - north), float(msg.y - east)
                sv.send(self._forward_pack(msg))
            else:
                sv.send(bytes(msg.get_msgbuf()))
        return replies

    def _forward_pack(self, msg) -> bytes:
        """A changed frame re-encoded as its sender's (same ids and sequence number; unsigned: the
        SITL link is the vehicle's own wire)."""
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        enc = self._fwd.get(key)
        if enc is None:
            enc = self._fwd[key] = self.mav.m.MAVLink(None, srcSystem=key[0], srcComponent=key[1])
        enc.seq = msg.get_seq()
        return msg.pack(enc)

    # --- time -----------------------------------------------------------------------------------
    def step(self) -> dict[int, list[bytes]]:
        """One sub-step: relay what each ArduCopter said, take its state; at the slot boundary run the
        physics slot on the real positions and airspeeds, then the ledger's battery to ArduPilot."""
        n = self.model.n_uav
        if self.mission_boot_ms is None:
            self.mission_boot_ms = [sv.report.boot_ms for sv in self.vehicles]
        out: dict[int, list[bytes]] = {u: [] for u in range(n)}
        stamp_ms = int(round((self.now_s + self.dt_s) * 1000))  # the time this sub-step ends
        for u, sv in enumerate(self.vehicles):
            msgs, self._pending[u] = self._pending[u] + sv.poll(), []
            # every frame of a sub-step carries its end time: of two fixes (SITL's 10 Hz beats
            # against the sub-steps) only the newer is true then; the older, so stamped, reads as a
            # jump of v dt to a runtime's gate (a quarter of all fixes refused on a calm mission)
            fixes = [i for i, msg in enumerate(msgs) if msg.get_type() == "LOCAL_POSITION_NED"]
            for i in fixes[:-1]:
                msgs[i] = None
            self.superseded_fixes[u] += max(len(fixes) - 1, 0)
            for msg in msgs:
                if msg is None:
                    continue
                frame = self._relay(u, msg, stamp_ms)
                if frame is not None:
                    out[u].append(frame)
            sv.check_alive(self.backend.sitl_silence_timeout_s)
        self._update_state()
        self.speed_sum += np.hypot(*(self.vel_en - self.wind_en).T)
        self.substep += 1
        if self.substep == self.cfg.substeps:
            flying = self.fleet.at_altitude()
            was_alive = self.state.uav_alive[0].copy()
            ev = advance_slot(
                self.model, self.state, self.pos[None], (self.speed_sum / self.cfg.substeps)[None], flying=flying[None]
            )
            self.episode.add_slot(self.model, self.state, ev)
            self.trajectory_m.append(self.pos.copy())
            self.speed_sum[:] = 0.0
            self.substep = 0
            self.charging = (ev.charging_lbd[0], ev.received_power_w[0], self._lbd_distance(ev.charging_lbd[0]))
            cap = self.scenario.uav.capacity_j
            m = self.mav.m
            for u, sv in enumerate(self.vehicles):
                if was_alive[u] and not self.state.uav_alive[0, u] and not self.stopped[u]:
                    self.stopped[u] = True
                    sv.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
                    lost = bool(self.state.uav_lost[0, u])
                    text = (
                        "vehicle lost (scenario event): motors stopped"
                        if lost
                        else "battery empty (energy ledger): motors stopped"
                    )
                    self.events.append((u, text))
                    out[u].append(self.mav.statustext(u, text, m.MAV_SEVERITY_CRITICAL))
                elif not self.stopped[u]:
                    sv.set_battery(float(self.state.uav_energy_j[0, u] / cap))
                out[u] += self._beacons(u) + self._guided_target(u, stamp_ms) + [self._energy(u)]
        return out

    def _guided_target(self, u: int, stamp_ms: int) -> list[bytes]:
        """POSITION_TARGET_LOCAL_NED of the guided target the world handed vehicle u, once per slot
        while it flies GUIDED. ArduCopter streams no POSITION_TARGET_LOCAL_NED, and its
        POSITION_TARGET_GLOBAL_INT held, in the runs checked, a point within a few metres of home at
        ground altitude, not the destination: without this the teammates' runtimes never learn where
        a vehicle flies (0 reported targets adopted, and in 6 m/s of wind their replicas' guesses
        drifted apart: 116 re-decisions per runtime, a sensor left unserved for 437 s)."""
        target, sv = self.guided_target[u], self.vehicles[u]
        if target is None or not sv.report.armed or sv.report.mode != Mode.GUIDED:
            return []
        m = self.mav.m
        msg = m.MAVLink_position_target_local_ned_message(
            stamp_ms & 0xFFFFFFFF, m.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, *target, 0, 0, 0, 0, 0, 0, 0, 0
        )
        return [self.mav._pack(u, msg)]

    def _update_state(self) -> None:
        """Positions (east, north) in the local frame, heights and ground velocities from ArduPilot."""
        for u, sv in enumerate(self.vehicles):
            x_n, y_e, z_d = sv.report.pos_ned_m
            vx, vy, _ = sv.report.vel_ned_mps
            if not self.stopped[u]:
                self.pos[u] = (self.origin_en[u, 0] + y_e, self.origin_en[u, 1] + x_n)
            self.alt_m[u] = -z_d
            self.vel_en[u] = (vy, vx)

    def _relay(self, u: int, msg, stamp_ms: int) -> bytes | None:
        """ArduPilot's frame as the runtimes get it (None: the world's own business, not relayed)."""
        m, t = self.mav.m, msg.get_type()
        if msg.get_srcSystem() != u + 1:
            return None
        if t == "COMMAND_ACK" and msg.target_system == self.vehicles[u].encoder.srcSystem:
            return None  # the answer to the world's own request
        if t == "PARAM_VALUE" and _text(msg.param_id) == "SIM_BATT_VOLTAGE":
            return None  # the world's battery update, echoed
        if hasattr(msg, "time_boot_ms"):
            msg.time_boot_ms = stamp_ms & 0xFFFFFFFF
        east, north = self.origin_en[u]
        if t == "LOCAL_POSITION_NED" or (t == "POSITION_TARGET_LOCAL_NED" and msg.coordinate_frame == m.MAV_FRAME_LOCAL_NED):
            msg.x, msg.y = float(msg.x + north), float(msg.y + east)
        elif t in ("BATTERY_STATUS", "SYS_STATUS"):
            frac = float(self.state.uav_energy_j[0, u] / self.scenario.uav.capacity_j)
            msg.battery_remaining = int(round(100 * frac))
        elif t == "STATUSTEXT" and msg.severity <= m.MAV_SEVERITY_WARNING:
            text = _text(msg.text)
            if any(w in text.lower() for w in FAILSAFE_WORDS):
                self.failsafe_events[u].append({"sim_time_s": round(self.now_s, 2), "text": text})
                self.events.append((u, "ArduPilot: " + text))
        return self.mav._pack(u, msg)

    # --- what the emulated World did differently ------------------------------------------------------
    def snapshot(self) -> dict[int, list[bytes]]:
        return {u: self._beacons(u, every=True) + [self._energy(u)] for u in range(self.model.n_uav)}

    def _telemetry(self, u: int) -> list[bytes]:
        return []  # ArduPilot's own telemetry is relayed instead

    def heartbeats(self) -> dict[int, list[bytes]]:
        return {}  # ArduPilot's own (and its clock is never held)

    def waiting_for(self, starting: tuple[int, ...] | list[int] = ()) -> list[int]:
        return []  # no lockstep with ArduPilot's clock

    def sitl_report(self) -> dict:
        """The summary's `arducopter` block: version, wind, per vehicle its failsafe events and pace."""
        vehicles = []
        for u, sv in enumerate(self.vehicles):
            boot0, wall0 = sv.first_boot
            wall = time.monotonic() - wall0
            factor = (sv.report.boot_ms - boot0) / 1000.0 / wall if wall > 0 and boot0 >= 0 else math.nan
            # (first_boot: when it was ready; the pace is ArduPilot's own simulated time over wall time)
            vehicles.append(
                {
                    "sysid": u + 1,
                    "mode": sv.mode_name,
                    "armed": sv.report.armed,
                    "failsafe_events": self.failsafe_events[u],
                    "frames_in": sv.frames_in,
                    "frames_not_in_dialect": sv.unknown_frames,
                    "fixes_superseded": self.superseded_fixes[u],
                    "sitl_time_factor": round(factor, 3),
                    "motors_stopped_by_ledger": bool(self.stopped[u]),
                    "commands_refused_down": self.refused_down[u],
                    "last_statustext": list(sv.texts)[-5:],
                }
            )
        speed, from_deg, turb = self.wind
        return {
            "version": next((sv.report.version for sv in self.vehicles if sv.report.version), ""),
            "binary": str(self.binary),
            "speedup": self.speedup,
            "wind": {"speed_mps": speed, "from_deg": from_deg, "turbulence": turb},
            "vehicles": vehicles,
        }


def _text(value) -> str:
    return value if isinstance(value, str) else bytes(value).decode(errors="replace").rstrip("\0")


def _flies(m, msg) -> bool:
    """Whether a frame would make a vehicle fly (arm, change mode, take off, move): what a stopped
    vehicle is refused. Disarming, requests and parameters pass."""
    t = msg.get_type()
    if t.startswith("SET_POSITION_TARGET_") or t in ("SET_MODE", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL"):
        return True  # (sticks too: ArduCopter arms on a rudder stick held right)
    if t not in ("COMMAND_LONG", "COMMAND_INT"):
        return False
    if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
        return msg.param1 != 0
    return msg.command < 300 or msg.command == m.MAV_CMD_MISSION_START  # NAV_*, CONDITION_*, DO_*, PREFLIGHT_*
