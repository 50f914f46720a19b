"""The MAVLink face of the emulated autopilots: telemetry out, commands in, for one world.

No I/O and no clock: the world process passes the simulated time and the bytes it received
for a vehicle, and publishes the frames returned. Speaks the common dialect the way ArduCopter
does (mode numbers, HEARTBEAT flags, COMMAND_ACK), plus the lbdsil dialect's sensor beacons and
charging status. Bad input never raises: malformed frames, bad CRCs and messages for another
system are counted and dropped; invalid commands get a COMMAND_ACK with a failure result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wire import dialect
from wire.frames import new_parser, parse_sample
from wire.signing import Rejections, Verifier, keep_time, sign_outgoing

from .autopilot import Fleet, Landed, Mode

EARTH_RADIUS_M = 6378137.0
COMPONENT = 1
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "BATTERY_STATUS": 1.0, "GLOBAL_POSITION_INT": 0.1,
    "LOCAL_POSITION_NED": 0.1, "EXTENDED_SYS_STATE": 1.0, "HOME_POSITION": 5.0, "LBDSIL_CHARGING_STATUS": 1.0,
    "POSITION_TARGET_LOCAL_NED": 1.0,
}
# POSITION_TARGET_LOCAL_NED reports the guided target as ArduCopter does: position only
_TARGET_POSITION_ONLY = 0b0000110111111000
MIN_INTERVAL_US = 10_000
"""Fastest telemetry interval a client may ask for (100 Hz)."""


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


def battery_voltage_v(fraction: float, cells: int = 4) -> float:
    """Linear LiPo model: 3.5 V per cell empty, 4.2 V full."""
    return cells * (3.5 + 0.7 * min(max(fraction, 0.0), 1.0))


@dataclass
class LinkStats:
    received: int = 0
    bad_frames: int = 0          # CRC errors, truncated or unparseable bytes
    foreign: int = 0             # valid frames addressed to another system
    unknown_commands: int = 0
    rejected_commands: int = 0
    geofence_refusals: int = 0   # position targets outside the flight area (also in rejected_commands)
    rejected_unsigned: int = 0   # signing on: frames without a signature
    rejected_bad_signature: int = 0
    rejected_replay: int = 0     # signed with the key, but a timestamp already seen (or too old)


@dataclass
class VehicleLink:
    """Per-vehicle MAVLink encoder/parser state and message schedule."""

    sysid: int
    mav: object
    parser: object
    intervals_s: dict[str, float]
    last_sent_s: dict[str, float] = field(default_factory=dict)
    stats: LinkStats = field(default_factory=LinkStats)
    verifier: Verifier | None = None
    """Signing on: checks what the vehicle receives (None = unsigned input accepted)."""


class MavlinkFleet:
    """MAVLink encoding/decoding for every vehicle of a `Fleet` (system ids 1..U, component 1)."""

    def __init__(self, fleet: Fleet, home: Home = Home(), intervals_s: dict[str, float] | None = None):
        self.m = dialect.load()
        self.fleet, self.home = fleet, home
        self.links = []
        for u in range(len(fleet.vehicles)):
            mav = self.m.MAVLink(None, srcSystem=u + 1, srcComponent=COMPONENT)
            parser = new_parser(self.m)
            self.links.append(VehicleLink(u + 1, mav, parser, dict(DEFAULT_INTERVALS_S | (intervals_s or {}))))
        sc = fleet.model.scenario
        self.params = {
            "WPNAV_SPEED": sc.uav.speed_mps * 100.0, "RTL_ALT": sc.uav.altitude_m * 100.0,
            "FENCE_RADIUS": sc.area.radius_m, "BATT_LOW_PCT": fleet.cfg.failsafe_fraction * 100.0,
            "BATT_CAPACITY_J": sc.uav.capacity_j, "LBD_RADIUS": sc.laser.charging_radius_m,
            # ArduPilot's altitude fence (default 100 m), never below the mission altitude
            "FENCE_ALT_MAX": max(100.0, 1.5 * sc.uav.altitude_m),
        }
        self._pending_requests: set[tuple[int, str]] = set()
        # time_boot_ms stamp of the latest position target per vehicle, accepted or not (lockstep)
        self.last_target_ms = [-1] * len(fleet.vehicles)

    def enable_signing(self, key: bytes) -> None:
        """Sign every frame the vehicles send and accept only frames signed with `key`. Each
        vehicle signs as link id = its system id, so its stream is its own on a shared network."""
        for link in self.links:
            sign_outgoing(link.mav, key, link_id=link.sysid)
            link.verifier = Verifier(key)

    @property
    def signing(self) -> bool:
        return any(link.verifier is not None for link in self.links)

    def rejections(self) -> Rejections:
        """Frames refused by the signature check, summed over the vehicles."""
        total = Rejections()
        for link in self.links:
            if link.verifier is not None:
                r = link.verifier.rejected
                total.unsigned += r.unsigned
                total.bad_signature += r.bad_signature
                total.replay += r.replay
        return total

    # --- helpers --------------------------------------------------------------------------------
    def _pack(self, u: int, msg) -> bytes:
        keep_time(self.links[u].mav)
        return msg.pack(self.links[u].mav)

    def _ack(self, u: int, command: int, result: int, target_system: int = 0) -> bytes:
        return self._pack(u, self.m.MAVLink_command_ack_message(command, result, 0, 0, target_system, 0))

    def statustext(self, u: int, text: str, severity: int | None = None) -> bytes:
        sev = self.m.MAV_SEVERITY_WARNING if severity is None else severity
        return self._pack(u, self.m.MAVLink_statustext_message(sev, text.encode()[:50], 0, 0))

    # --- telemetry ------------------------------------------------------------------------------
    def telemetry(self, u: int, now_s: float, pos_xy: np.ndarray, energy_j: float, received_w: float,
                  lbd: int, lbd_distance_m: float, force: tuple[str, ...] = ()) -> list[bytes]:
        """Frames due for vehicle u at simulated time now_s (plus any in `force`)."""
        link, v = self.links[u], self.fleet.vehicles[u]
        sc = self.fleet.model.scenario
        ms = int(now_s * 1000) & 0xFFFFFFFF
        out = []
        frac = energy_j / sc.uav.capacity_j
        for name in list(link.intervals_s) + [n for n in force if n not in link.intervals_s]:
            interval = link.intervals_s.get(name, 0.0)
            last = link.last_sent_s.get(name)
            due = interval > 0 and (last is None or now_s - last >= interval - 1e-9)
            if not (due or name in force):
                continue
            link.last_sent_s[name] = now_s
            out.append(self._pack(u, self._message(name, v, ms, pos_xy, frac, received_w, lbd, lbd_distance_m)))
        return out

    def _message(self, name, v, ms, pos_xy, frac, received_w, lbd, lbd_distance_m):
        m, sc = self.m, self.fleet.model.scenario
        x_east, y_north = float(pos_xy[0]), float(pos_xy[1])
        if name == "HEARTBEAT":
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
            state = m.MAV_STATE_POWEROFF if v.dead else (m.MAV_STATE_CRITICAL if v.failsafe else
                                                         (m.MAV_STATE_ACTIVE if v.armed else m.MAV_STATE_STANDBY))
            return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, base, int(v.mode),
                                               state, 3)
        if name == "SYS_STATUS":
            volt_mv = int(battery_voltage_v(frac) * 1000)
            return m.MAVLink_sys_status_message(0, 0, 0, 0, volt_mv, -1, int(round(frac * 100)), 0, 0, 0, 0, 0, 0)
        if name == "BATTERY_STATUS":
            volt_mv = int(battery_voltage_v(frac) * 1000)
            charge = (m.MAV_BATTERY_CHARGE_STATE_CHARGING if received_w > 0 else
                      m.MAV_BATTERY_CHARGE_STATE_CRITICAL if frac < self.fleet.cfg.failsafe_fraction else
                      m.MAV_BATTERY_CHARGE_STATE_OK)
            used_hj = int((1.0 - frac) * sc.uav.capacity_j / 100.0)       # hJ, as the message defines
            return m.MAVLink_battery_status_message(0, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO, 32767,
                                                    [volt_mv] + [65535] * 9, -1, -1, used_hj,
                                                    int(round(frac * 100)), 0, charge)
        if name == "GLOBAL_POSITION_INT":
            lat, lon = self.home.to_geodetic(x_east, y_north)
            return m.MAVLink_global_position_int_message(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.home.alt_m + v.alt_m) * 1000)),
                int(round(v.alt_m * 1000)), 0, 0, int(round(-v.climb_mps * 100)), 65535)
        if name == "LOCAL_POSITION_NED":
            return m.MAVLink_local_position_ned_message(ms, y_north, x_east, -v.alt_m, 0.0, 0.0, -v.climb_mps)
        if name == "POSITION_TARGET_LOCAL_NED":
            t = v.target_xy if v.target_xy is not None else pos_xy
            return m.MAVLink_position_target_local_ned_message(ms, m.MAV_FRAME_LOCAL_NED, _TARGET_POSITION_ONLY,
                                                               float(t[1]), float(t[0]),
                                                               -float(v.target_alt_m if v.target_alt_m is not None
                                                                      else v.alt_m), 0, 0, 0, 0, 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, int(v.landed))
        if name == "HOME_POSITION":
            return m.MAVLink_home_position_message(int(round(self.home.lat_deg * 1e7)), int(round(self.home.lon_deg * 1e7)),
                                                   int(round(self.home.alt_m * 1000)), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0)
        if name == "LBDSIL_CHARGING_STATUS":
            inside = bool(np.min(np.hypot(*(self.fleet.model.site_pos_m[:, :2] - pos_xy).T))
                          <= sc.laser.charging_radius_m)
            return m.MAVLink_lbdsil_charging_status_message(ms, int(lbd), float(received_w), float(lbd_distance_m),
                                                            int(inside))
        if name == "AUTOPILOT_VERSION":
            caps = (m.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | m.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            return m.MAVLink_autopilot_version_message(caps, (4 << 24) | (5 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                       0, 0, v.index + 1, [0] * 18)
        raise ValueError(f"no telemetry message {name!r}")

    def beacon(self, u: int, now_s: float, sensor_id: int, pos_xy: np.ndarray, age_s: float, status: int,
               source: int) -> bytes:
        ms = int(now_s * 1000) & 0xFFFFFFFF
        return self._pack(u, self.m.MAVLink_lbdsil_sensor_beacon_message(
            ms, sensor_id, float(pos_xy[1]), float(pos_xy[0]), float(age_s), status, source))

    # --- commands -------------------------------------------------------------------------------
    def handle(self, u: int, data: bytes, now_s: float, pos_xy: np.ndarray, verified: bool = False) -> list[bytes]:
        """Parse bytes sent to vehicle u and act on them; returns the reply frames. `verified`: the
        signatures were checked by whoever handed the bytes on (the GCS bridge with its own key).

        Each call is one transport sample holding whole frames: the parser starts clean, so a
        corrupt or truncated sample cannot swallow the frames of the next one.
        """
        link = self.links[u]
        msgs, bad = parse_sample(link.parser, self.m, data, None if verified else link.verifier)
        link.stats.bad_frames += bad
        if link.verifier is not None:
            r = link.verifier.rejected
            link.stats.rejected_unsigned, link.stats.rejected_bad_signature = r.unsigned, r.bad_signature
            link.stats.rejected_replay = r.replay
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
        m, t = self.m, msg.get_type()
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(u, msg, now_s, pos_xy)
        if t.startswith("SET_POSITION_TARGET_"):
            self.last_target_ms[u] = msg.time_boot_ms
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.coordinate_frame != m.MAV_FRAME_LOCAL_NED or not all(map(math.isfinite, (msg.x, msg.y))):
                self.links[u].stats.rejected_commands += 1
                return [self.statustext(u, "position target rejected: LOCAL_NED x/y required")]
            alt = -msg.z if math.isfinite(msg.z) and msg.z < 0 else None
            if alt is not None and alt > self.params["FENCE_ALT_MAX"]:
                return self._reject(u, f"target: {alt:.4g} m above FENCE_ALT_MAX {self.params['FENCE_ALT_MAX']:.0f}")
            res = self.fleet.goto(u, np.array([msg.y, msg.x]), alt)
            return [] if res.ok else self._reject(u, res.reason)
        if t == "SET_POSITION_TARGET_GLOBAL_INT":
            x, y = self.home.to_local(msg.lat_int / 1e7, msg.lon_int / 1e7)
            res = self.fleet.goto(u, np.array([x, y]), msg.alt if msg.alt > 0 else None)
            return [] if res.ok else self._reject(u, res.reason)
        if t == "SET_MODE":   # the legacy message MAVProxy and QGroundControl send; ACKed like ArduPilot does
            if not msg.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return [self._ack(u, m.MAVLINK_MSG_ID_SET_MODE, m.MAV_RESULT_UNSUPPORTED, msg.get_srcSystem())]
            res = self.fleet.set_mode(u, int(msg.custom_mode), pos_xy)
            ack = self._ack(u, m.MAVLINK_MSG_ID_SET_MODE, m.MAV_RESULT_ACCEPTED if res.ok else m.MAV_RESULT_DENIED,
                            msg.get_srcSystem())
            return [ack] if res.ok else [ack, self.statustext(u, res.reason)]
        if t == "PARAM_REQUEST_LIST":
            return [self._param(u, name, i) for i, name in enumerate(self.params)]
        if t == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            names = list(self.params)
            name = names[msg.param_index] if 0 <= msg.param_index < len(names) else name.rstrip("\x00")
            return [self._param(u, name, names.index(name))] if name in self.params else []
        if t == "PARAM_SET":
            name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")).rstrip("\x00")
            if name not in self.params:
                return []
            return [self._param(u, name, list(self.params).index(name))]   # read-only: echo the value in force
        if t == "MISSION_REQUEST_LIST":
            return [self._pack(u, m.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                                   m.MAV_MISSION_TYPE_MISSION))]
        return []

    def _reject(self, u: int, reason: str) -> list[bytes]:
        self.links[u].stats.rejected_commands += 1
        self.links[u].stats.geofence_refusals += reason.startswith("geofence")
        return [self.statustext(u, reason)]

    def _param(self, u: int, name: str, index: int) -> bytes:
        return self._pack(u, self.m.MAVLink_param_value_message(name.encode(), float(self.params[name]),
                                                                 self.m.MAV_PARAM_TYPE_REAL32, len(self.params), index))

    def _command(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        """Every COMMAND_LONG/INT gets a COMMAND_ACK, also one whose fields no check foresaw."""
        try:
            return self._command_checked(u, msg, now_s, pos_xy)
        except (ValueError, OverflowError, TypeError, KeyError, IndexError) as exc:
            self.links[u].stats.rejected_commands += 1
            return [self._ack(u, msg.command, self.m.MAV_RESULT_DENIED, msg.get_srcSystem()),
                    self.statustext(u, f"command {msg.command}: bad field ({type(exc).__name__})")]

    def _deny(self, u: int, cmd: int, src: int, reason: str) -> list[bytes]:
        self.links[u].stats.rejected_commands += 1
        return [self._ack(u, cmd, self.m.MAV_RESULT_DENIED, src), self.statustext(u, reason)]

    def _command_checked(self, u: int, msg, now_s: float, pos_xy: np.ndarray) -> list[bytes]:
        m, f = self.m, self.fleet
        cmd, src = msg.command, msg.get_srcSystem()
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_LONG":
            p += [msg.param5, msg.param6, msg.param7]
        else:
            p += [msg.x / 1e7 if msg.frame in (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) else msg.x,
                  msg.y / 1e7 if msg.frame in (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) else msg.y,
                  msg.z]
        if any(isinstance(x, float) and math.isnan(x) for x in p[:1]) and cmd != m.MAV_CMD_DO_REPOSITION:
            return [self._ack(u, cmd, m.MAV_RESULT_DENIED, src)]
        extra: list[bytes] = []
        alt_max = self.params["FENCE_ALT_MAX"]
        if cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            res = f.arm(u, p[0] > 0.5, pos_xy)
        elif cmd == m.MAV_CMD_NAV_TAKEOFF:
            if math.isinf(p[6]) or p[6] > alt_max:
                return self._deny(u, cmd, src, f"takeoff: {p[6]:.4g} m above FENCE_ALT_MAX {alt_max:.0f}")
            alt = p[6] if math.isfinite(p[6]) and p[6] > 0 else f.mission_alt_m
            res = f.takeoff(u, alt, pos_xy)
        elif cmd == m.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return self._deny(u, cmd, src, "set mode: mode is not a finite number")
            res = f.set_mode(u, int(p[1]), pos_xy) if int(p[0]) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
            if res is None:
                return [self._ack(u, cmd, m.MAV_RESULT_UNSUPPORTED, src)]
        elif cmd == m.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = f.rtl(u, pos_xy)
        elif cmd == m.MAV_CMD_NAV_LAND:
            res = f.set_mode(u, Mode.LAND, pos_xy)
        elif cmd == m.MAV_CMD_DO_REPOSITION:
            if not (math.isfinite(p[4]) and math.isfinite(p[5])):
                return [self._ack(u, cmd, m.MAV_RESULT_DENIED, src)]
            if math.isfinite(p[6]) and p[6] > alt_max:
                return self._deny(u, cmd, src, f"reposition: {p[6]:.4g} m above FENCE_ALT_MAX {alt_max:.0f}")
            x, y = self.home.to_local(p[4], p[5])
            if f.vehicles[u].mode != Mode.GUIDED and f.vehicles[u].landed == Landed.IN_AIR:
                f.set_mode(u, Mode.GUIDED, pos_xy)
            res = f.goto(u, np.array([x, y]), p[6] if math.isfinite(p[6]) and p[6] > 0 else None)
        elif cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = m.mavlink_map[int(p[0])].msgname if int(p[0]) in m.mavlink_map else None
            if name is None or (name not in self.links[u].intervals_s and name != "AUTOPILOT_VERSION"):
                return [self._ack(u, cmd, m.MAV_RESULT_UNSUPPORTED, src)]
            us = p[1]
            if not math.isfinite(us) or 0 < us < MIN_INTERVAL_US:
                return self._deny(u, cmd, src, f"interval {us:.4g} us: at least {MIN_INTERVAL_US} us")
            if us < 0 and name == "HEARTBEAT":   # a vehicle without heartbeats is lost to every client
                return self._deny(u, cmd, src, "HEARTBEAT cannot be turned off")
            self.links[u].intervals_s[name] = (DEFAULT_INTERVALS_S.get(name, 0.0) if us == 0 else
                                               0.0 if us < 0 else us / 1e6)
            return [self._ack(u, cmd, m.MAV_RESULT_ACCEPTED, src)]
        elif cmd in (m.MAV_CMD_REQUEST_MESSAGE, m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = m.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(p[0])
            name = m.mavlink_map[msg_id].msgname if msg_id in m.mavlink_map else None
            if name not in set(DEFAULT_INTERVALS_S) | {"AUTOPILOT_VERSION"}:
                return [self._ack(u, cmd, m.MAV_RESULT_UNSUPPORTED, src)]
            self._pending_requests.add((u, name))
            return [self._ack(u, cmd, m.MAV_RESULT_ACCEPTED, src)]
        else:
            self.links[u].stats.unknown_commands += 1
            return [self._ack(u, cmd, m.MAV_RESULT_UNSUPPORTED, src)]
        if not res.ok:
            self.links[u].stats.rejected_commands += 1
            extra.append(self.statustext(u, res.reason))
        return [self._ack(u, cmd, m.MAV_RESULT_ACCEPTED if res.ok else m.MAV_RESULT_DENIED, src)] + extra

    def take_requests(self, u: int) -> tuple[str, ...]:
        """Messages requested with REQUEST_MESSAGE since the last call, to send once now."""
        mine = tuple(sorted(n for v, n in self._pending_requests if v == u))
        self._pending_requests = {(v, n) for v, n in self._pending_requests if v != u}
        return mine
