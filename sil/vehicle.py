"""The MAVLink face of the emulated autopilots: telemetry out, commands in, for one world.

No I/O: the world process passes the simulated time and the bytes it received for a vehicle, and
publishes the frames returned (the one clock reading is the UNIX time at construction, the epoch
SYSTEM_TIME adds the simulated time to, as the .tlog's timestamps do). Speaks the common dialect the
way ArduCopter does (mode numbers, HEARTBEAT flags, SYS_STATUS sensor bits, COMMAND_ACK, guided
targets in every frame a ground station sends, the mission / fence / rally microservice of
`sil.mission`, per-vehicle parameters), plus the lbdsil dialect's sensor beacons and charging status.
Bad input never raises: malformed frames, bad CRCs and messages for another system are counted
and dropped; invalid commands get a COMMAND_ACK with a failure result and a STATUSTEXT saying why.

This module holds the per-vehicle link state, the telemetry schedule and the input path; what each
message does is in the dispatch table of `sil.messages` (commands in `sil.commands`, guided targets
in `sil.guided`, the mission microservice in `sil.mission_link`, parameters in `sil.params`), and the
frames streamed are built by `sil.telemetry`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wire import dialect
from wire.ardupilot import COMPANION_SYSID_BASE
from wire.frames import Intake, new_parser, parse_sample
from wire.signing import Rejections, ReplayWindow, Speaker, Verifier, keep_time, sign_outgoing
from world_model.physics import propulsion_power_w

from . import mission as ms
from . import mission_link, params, telemetry
from .autopilot import Fleet
from .autopilot_state import Refusal
from .commands import handlers_by_id
from .messages import HANDLERS
from .telemetry import DEFAULT_INTERVALS_S

EARTH_RADIUS_M = 6378137.0
COMPONENT = 1
TEXT_REPEAT_S = 1.0
"""A refusal repeated by a stream of targets (MAVSDK's offboard sends 20 a second) is told once per second."""


@dataclass(frozen=True)
class Home:
    """Geodetic origin of the local frame (x east / y north in the world, NED on the wire)."""

    lat_deg: float = field(default=47.397742, metadata={"flag": "--home-lat"})
    """Latitude of the local frame's origin, degrees."""
    lon_deg: float = field(default=8.545594, metadata={"flag": "--home-lon"})
    """Longitude of the local frame's origin, degrees."""
    alt_m: float = field(default=488.0, metadata={"flag": "--home-alt"})
    """Ground altitude above mean sea level at the origin, m."""

    def to_geodetic(self, x_east_m: float, y_north_m: float) -> tuple[float, float]:
        lat = self.lat_deg + math.degrees(y_north_m / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(x_east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        y = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        x = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return x, y


@dataclass
class LinkStats:
    received: int = 0
    bad_frames: int = 0  # CRC errors, truncated or unparseable bytes
    foreign: int = 0  # valid frames addressed to another system
    other_component: int = 0  # addressed to another component of this system (a camera, a gimbal): not ours
    mavlink1: int = 0  # MAVLink1 frames accepted (unsigned links only), answered in MAVLink2
    unknown_commands: int = 0
    rejected_commands: int = 0
    ignored_targets: int = 0  # position targets outside GUIDED: ignored, as ArduCopter does
    geofence_refusals: int = 0  # position targets outside the flight area (also in rejected_commands)
    rejected_unsigned: int = 0  # signing on: frames without a signature
    rejected_bad_signature: int = 0
    rejected_replay: int = 0  # signed with the key, but a timestamp already seen (or too old)
    rejected_foreign: int = 0  # signed with the key under another vehicle's link (moved from its key)

    def take_rejections(self, r: Rejections) -> None:
        self.rejected_unsigned, self.rejected_bad_signature = r.unsigned, r.bad_signature
        self.rejected_replay, self.rejected_foreign = r.replay, r.foreign


@dataclass
class VehicleLink:
    """Per-vehicle MAVLink encoder/parser state and message schedule."""

    sysid: int
    mav: Any
    parser: Any
    intervals_s: dict[str, float]
    last_sent_s: dict[str, float] = field(default_factory=dict)
    stats: LinkStats = field(default_factory=LinkStats)
    verifier: Verifier | None = None
    """Signing on: checks what the vehicle receives (None = unsigned input accepted)."""
    speaker: Speaker | None = None
    """Signing on: the one signing link whose frames this vehicle's key may carry."""


class MavlinkFleet:
    """MAVLink encoding/decoding for every vehicle of a `Fleet` (system ids 1..U, component 1).
    `gps_noise_m`: the std of the noise the world puts on reported positions (GPS_RAW_INT's accuracy);
    `epoch_unix_us`: UNIX time of simulated t = 0 (None: now)."""

    def __init__(
        self,
        fleet: Fleet,
        home: Home = Home(),
        intervals_s: dict[str, float] | None = None,
        gps_noise_m: float = 0.0,
        epoch_unix_us: int | None = None,
    ):
        self.m = dialect.load()
        self.fleet, self.home = fleet, home
        self.gps_noise_m = gps_noise_m
        self.epoch_unix_us = int(time.time() * 1e6) if epoch_unix_us is None else int(epoch_unix_us)
        self.links = []
        for u in range(len(fleet.vehicles)):
            mav = self.m.MAVLink(None, srcSystem=u + 1, srcComponent=COMPONENT)
            parser = new_parser(self.m)
            self.links.append(VehicleLink(u + 1, mav, parser, dict(DEFAULT_INTERVALS_S | (intervals_s or {}))))
        sc = fleet.model.scenario
        self.missions = [ms.MissionStore() for _ in fleet.vehicles]
        self._from_companion = False  # the frame being handled comes from the vehicle's companion
        self._pending_requests: set[tuple[int, str]] = set()
        self.command_handlers = handlers_by_id(self.m)  # MAV_CMD -> its handler (sil/commands.py)
        self.default_intervals_s = DEFAULT_INTERVALS_S
        # time_boot_ms stamp of the latest position target per vehicle, accepted or not (lockstep)
        self.last_target_ms = [-1] * len(fleet.vehicles)
        # simulated time each vehicle last heard its companion computer (None = never): the companion failsafe
        self.companion_s: list[float | None] = [None] * len(fleet.vehicles)
        self._last_text: list[tuple[str, float]] = [("", -math.inf)] * len(fleet.vehicles)
        self._told_data_stream = [False] * len(fleet.vehicles)
        self.sensors = telemetry.sensor_mask(self.m)  # SYS_STATUS's present sensors
        self.hover_w = float(propulsion_power_w(0.0, sc.rotor))  # VFR_HUD's 50 % throttle

    @property
    def params(self) -> dict[str, float]:
        """Vehicle 1's parameters (every vehicle starts with the same values; each keeps its own)."""
        return params.param_values(self.fleet, 0)

    def enable_signing(self, key: bytes) -> None:
        """Sign every frame the vehicles send and accept only frames signed with `key`. Each
        vehicle signs as link id = its system id, so its stream is its own on a shared network;
        what comes in on a vehicle's key must be signed under that link too (its runtime signs so),
        and one replay window spans all vehicles' keys."""
        window = ReplayWindow()
        for link in self.links:
            sign_outgoing(link.mav, key, link_id=link.sysid)
            link.verifier = Verifier(key, window)
            link.speaker = Speaker(link_id=link.sysid)

    @property
    def signing(self) -> bool:
        return any(link.verifier is not None for link in self.links)

    def rejections(self) -> Rejections:
        """Frames refused by the signature check, summed over the vehicles."""
        total = Rejections()
        for link in self.links:
            if link.verifier is not None:
                total.add(link.verifier.rejected)
        return total

    def _pack(self, u: int, msg) -> bytes:
        mav = self.links[u].mav
        keep_time(mav)
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256  # pymavlink counts only in send(): each frame of a vehicle gets the next number
        return frame

    def _ack(self, u: int, command: int, result: int, target_system: int = 0, target_component: int = 0) -> bytes:
        return self._pack(u, self.m.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component))

    def statustext(self, u: int, text: str, severity: int | None = None) -> bytes:
        sev = self.m.MAV_SEVERITY_WARNING if severity is None else severity
        return self._pack(u, self.m.MAVLink_statustext_message(sev, text.encode()[:50], 0, 0))

    def telemetry(
        self,
        u: int,
        now_s: float,
        pos_xy: np.ndarray,
        energy_j: float,
        received_w: float,
        lbd: int,
        lbd_distance_m: float,
        force: tuple[str, ...] = (),
    ) -> list[bytes]:
        """Frames due for vehicle u at simulated time now_s (plus any in `force`). `pos_xy` is the
        reported (noisy) position: GLOBAL_POSITION_INT, LOCAL_POSITION_NED and GPS_RAW_INT agree."""
        link = self.links[u]
        sc = self.fleet.model.scenario
        out = []
        frac = energy_j / sc.uav.capacity_j
        for name in list(link.intervals_s) + [n for n in force if n not in link.intervals_s]:
            interval = link.intervals_s.get(name, 0.0)
            last = link.last_sent_s.get(name)
            due = interval > 0 and (last is None or now_s - last >= interval - 1e-9)
            if not (due or name in force):
                continue
            # a due frame keeps the stream's phase: at 4 Hz on 0.1 s sub-steps 0.3 s + 0.2 s + ..., 4 a
            # second, not one every 0.3 s (3.3 Hz); after a gap, or when sent on request, it counts from now
            keep_phase = due and last is not None and now_s - last < 2 * interval
            link.last_sent_s[name] = last + interval if keep_phase and last is not None else now_s
            msg = telemetry.message(self, u, name, now_s, pos_xy, frac, received_w, lbd, lbd_distance_m)
            out.append(self._pack(u, msg))
        return out

    def beacon(self, u: int, now_s: float, sensor_id: int, pos_xy: np.ndarray, age_s: float, status: int, source: int) -> bytes:
        ms = int(now_s * 1000) & 0xFFFFFFFF
        return self._pack(
            u,
            self.m.MAVLink_lbdsil_sensor_beacon_message(
                ms, sensor_id, float(pos_xy[1]), float(pos_xy[0]), float(age_s), status, source
            ),
        )

    def handle(
        self, u: int, data: bytes, now_s: float, pos_xy: np.ndarray, verified: bool = False, intake: Intake | None = None
    ) -> list[bytes]:
        """Parse bytes sent to vehicle u and act on them; returns the reply frames. `verified`: the
        signatures were checked by whoever handed the bytes on (the GCS bridge with its own key).
        `intake`, if given, receives the raw bytes of the frames that parsed and passed the signature
        check, and the refused pieces with their cause (what the world process records where).

        Each call is one transport sample holding whole frames: the parser starts clean, so a
        corrupt or truncated sample cannot swallow the frames of the next one.
        """
        link = self.links[u]
        msgs, bad = parse_sample(
            link.parser, self.m, data, None if verified else link.verifier, intake, known_only=True, speaker=link.speaker
        )
        link.stats.bad_frames += bad
        if link.verifier is not None:
            link.stats.take_rejections(link.verifier.rejected)
        replies = []
        for msg in msgs:
            link.stats.received += 1
            target = getattr(msg, "target_system", None)
            if target not in (None, 0, link.sysid):
                link.stats.foreign += 1
                continue
            replies += self._dispatch(u, msg, now_s, pos_xy)
        return replies

    def _dispatch(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        m = self.m
        self._from_companion = msg.get_srcComponent() == m.MAV_COMP_ID_ONBOARD_COMPUTER and msg.get_srcSystem() in (
            u + 1,
            COMPANION_SYSID_BASE + u + 1,
        )  # this vehicle's companion
        if self._from_companion:
            self.companion_s[u] = now_s
            self.fleet.companion_heard(u)
        stats = self.links[u].stats
        if msg.get_msgbuf()[:1] == b"\xfe":
            # ArduPilot on a MAVLink2 link takes MAVLink1 too (never signed: refused when signing is on) and
            # answers in MAVLink2; the GCS bridge answers a MAVLink1-only ground station in MAVLink1
            stats.mavlink1 += 1
        if getattr(msg, "target_component", 0) not in (0, COMPONENT):
            stats.other_component += 1  # for a camera or gimbal of this system: the autopilot stays quiet
            return []
        handler = HANDLERS.get(msg.get_type())
        return [] if handler is None else handler(self, u, msg, now_s, pos_xy)

    def _reject(self, u: int, reason: str, now_s: float | None = None, kind: Refusal = Refusal.OTHER) -> list[bytes]:
        """A refused guided target: counted, and told by STATUSTEXT (once per TEXT_REPEAT_S for a repeat)."""
        self.links[u].stats.rejected_commands += 1
        self.links[u].stats.geofence_refusals += kind is Refusal.GEOFENCE
        if now_s is not None:
            text, when = self._last_text[u]
            if text == reason and now_s - when < TEXT_REPEAT_S:
                return []
            self._last_text[u] = (reason, now_s)
        return [self.statustext(u, reason)]

    def tick(self, u: int, now_s: float) -> list[bytes]:
        """Once per sub-step: an upload's re-requests and time-outs, and what AUTO did (MISSION_CURRENT,
        MISSION_ITEM_REACHED, STATUSTEXT)."""
        out = mission_link.mission_out(self, u, self.missions[u].tick(now_s))
        v = self.fleet.vehicles[u]
        notices, v.notices = v.notices, []
        for kind, value in notices:
            if kind == "reached":
                out.append(self._pack(u, self.m.MAVLink_mission_item_reached_message(int(value))))
            elif kind == "current":
                msg = telemetry.message(self, u, "MISSION_CURRENT", now_s, np.zeros(2), 0.0, 0.0, -1, math.nan)
                out.append(self._pack(u, msg))
            else:
                text = str(value)
                out.append(
                    self.statustext(
                        u, text[:50], self.m.MAV_SEVERITY_WARNING if text.startswith("geofence") else self.m.MAV_SEVERITY_INFO
                    )
                )
        return out

    def _cruise(self, u: int) -> float | None:
        """The speed of a guided target: WPNAV_SPEED for a ground station's, the scenario speed (None) for the
        companion's, whose per-slot targets are the env's moves of v t_d (lockstep parity)."""
        return None if self._from_companion else self.fleet.vehicles[u].tuning.wpnav_speed_mps

    def take_requests(self, u: int) -> tuple[str, ...]:
        """Messages requested with REQUEST_MESSAGE since the last call, to send once now."""
        mine = tuple(sorted(n for v, n in self._pending_requests if v == u))
        self._pending_requests = {(v, n) for v, n in self._pending_requests if v != u}
        return mine
