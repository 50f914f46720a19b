"""Decoding a vehicle's MAVLink telemetry for the policy runtime.

Own frames update the vehicle's state (mode, armed, altitude, battery, the slot boundary marker,
whether a failsafe holds) and feed the runtime brain (fixes, battery, sensor beacons); teammates' frames feed its picture of
the fleet. Frames from other systems than the fleet's vehicles, or from components other than the
autopilot, are ignored. A frame no check foresaw is counted as bad, never fatal.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

from wire.ardupilot import COMPANION_SYSID_BASE, Mode
from wire.frames import keep_frames, new_parser, parse_sample
from wire.signing import FLEET_LINK_ID, Speaker, Verifier

log = logging.getLogger(__name__)

GUIDED_MODE = int(Mode.GUIDED)
RUNTIME_MESSAGES = (
    "HEARTBEAT",
    "LOCAL_POSITION_NED",
    "LBDSIL_ENERGY_STATUS",
    "BATTERY_STATUS",
    "LBDSIL_SENSOR_BEACON",
    "COMMAND_ACK",
    "STATUSTEXT",
    "POSITION_TARGET_LOCAL_NED",
)
"""What a runtime reads of a vehicle's stream; the rest (what a ground station shows: attitude, GPS,
HUD, ...) is left out by its header before any parsing, counted in `frames_skipped`."""


@dataclass
class VehicleState:
    """What the process knows of its own vehicle."""

    mode: int | None = None
    armed: bool = False
    alt_m: float = 0.0
    """Height above ground (LOCAL_POSITION_NED -z)."""
    last_heartbeat_s: float | None = None
    """Wall (monotonic) time of the last heartbeat."""
    last_time_ms: int = -1
    """Newest vehicle time_boot_ms seen."""
    energy_status: bool = False
    """The vehicle sends LBDSIL_ENERGY_STATUS (a SIL world): decisions follow its slot reports."""
    battery_fraction: float = math.nan
    boundary_slot: int = -1
    """Latest slot whose own boundary report (energy status) arrived ..."""
    boundary_wall_s: float = 0.0
    """... and when (monotonic)."""
    mates_at: dict[int, set[int]] = field(default_factory=dict)
    """slot -> teammates whose report of that slot arrived."""
    decided_slot: int = -1
    """Newest slot the process decided (teammates' reports of it or older are not waited for)."""
    status_failsafe: bool = False
    """The last HEARTBEAT's system_status says a failsafe holds (CRITICAL, EMERGENCY) or the vehicle is down."""
    failsafe_text: bool = False
    """A STATUSTEXT naming a failsafe arrived since the vehicle was last seen in GUIDED."""

    @property
    def failsafe(self) -> bool:
        """The vehicle's own word that its autopilot, not an operator, took it out of GUIDED."""
        return self.status_failsafe or self.failsafe_text


BACK_MS = 1500
"""A vehicle time this far behind its newest is a jump back (frames of one sample may come a little out of order)."""
AHEAD_MS = 30_000
"""A vehicle time this far ahead of its newest is a jump ahead (30 s: a long sample gap at x20)."""
JUMP_FRAMES = 3
"""Frames in a row on a new timeline that confirm a jump (a restarted world sends tens per second)."""


class Listener(Protocol):
    """What the decoder tells the process besides the state it keeps."""

    def restart(self, why: str) -> None: ...
    def on_heartbeat(self, first_after_loss: bool) -> None: ...
    def on_own_fix(self, t_s: float) -> None: ...
    def on_ack(self, command: int) -> None: ...
    def note(self, text: str) -> None: ...


class TelemetryDecoder:
    def __init__(
        self,
        m,
        sysid: int,
        n_uav: int,
        slot_s: float,
        capacity_j: float,
        rt,
        listener: Listener,
        counters: dict,
        verifier: Verifier | None = None,
        own_only: bool = False,
    ):
        self.m, self.sysid, self.U = m, sysid, n_uav
        self.slot_s, self.capacity_j = slot_s, capacity_j
        self.rt, self.listener, self.counters = rt, listener, counters
        self.parser = new_parser(m)
        self.wanted = frozenset(int(getattr(m, f"MAVLINK_MSG_ID_{name}")) for name in RUNTIME_MESSAGES)
        self.verifier = verifier
        """Signing on: only frames signed with the key count (refusals by cause in `counters`)."""
        self.own_only = own_only
        """The stream is this vehicle's key: frames of any other system (or, signed, any other
        signing link) on it are left out (`rejected_foreign`); a direct MAVLink link carries
        whatever its peer sends."""
        self.state = VehicleState()
        self._jump_ms, self._jump_frames = -1, 0
        self.mate_pos: dict[int, tuple[float, list]] = {}
        self.mate_energy: dict[int, float] = {}
        self.mate_alive: dict[int, bool] = {}

    def forget(self) -> None:
        """A new vehicle state (restart, link lost); teammates' last reports are kept."""
        self.state = VehicleState()
        self._jump_ms, self._jump_frames = -1, 0

    def _time_jump(self, stamp_ms: int) -> int | None:
        """0: `stamp_ms` is on the vehicle's timeline (at most BACK_MS behind its newest time, at most
        AHEAD_MS ahead); -1 / +1: a jump back / ahead, confirmed by JUMP_FRAMES frames in a row on the
        new timeline (a restarted world, a long link gap); None: a jump not (yet) confirmed, whose
        frame is left out. One frame with a stray time (junk on an unsigned link) neither resets the
        runtime nor moves its clock."""
        last = self.state.last_time_ms
        if last < 0 or last - BACK_MS <= stamp_ms <= last + AHEAD_MS:
            self._jump_frames = 0
            return 0
        if self._jump_frames and self._jump_ms - BACK_MS <= stamp_ms <= self._jump_ms + AHEAD_MS:
            self._jump_frames += 1
        else:
            self._jump_frames = 1
        self._jump_ms = stamp_ms if self._jump_frames == 1 else max(self._jump_ms, stamp_ms)
        if self._jump_frames < JUMP_FRAMES:
            return None
        self._jump_frames = 0
        return -1 if stamp_ms < last else 1

    def slot_of(self, ms: int) -> int:
        return int(round(ms / (self.slot_s * 1000.0)))

    def handle_sample(self, data: bytes) -> list:
        """Parse one sample (checking signatures) and take in its frames; returns the frames accepted."""
        kept = keep_frames(data, self.wanted)
        if kept is not None:
            data, skipped = kept
            self.counters["frames_skipped"] = self.counters.get("frames_skipped", 0) + skipped
        # signed: only the vehicle's own link and system verify on its key (the rest is rejected_foreign)
        speaker = Speaker(link_id=self.sysid, sysid=self.sysid) if self.own_only else None
        msgs, bad = parse_sample(self.parser, self.m, data, self.verifier, speaker=speaker)
        self.counters["bad_frames"] += bad
        if self.verifier is not None:
            self.counters.update(self.verifier.rejected.as_dict())
        elif self.own_only:
            own = [x for x in msgs if x.get_srcSystem() == self.sysid]
            if len(own) < len(msgs):
                self.counters["rejected_foreign"] = self.counters.get("rejected_foreign", 0) + len(msgs) - len(own)
            msgs = own
        for msg in msgs:
            self.counters["frames_in"] += 1
            try:
                self.handle(msg.get_srcSystem(), msg)
            except Exception:  # a field no check foresaw: count it, keep flying
                self.counters["bad_frames"] += 1
                log.debug("own %s refused", msg.get_type(), exc_info=True)
        return msgs

    def handle_teammates(self, msgs: list) -> None:
        """Frames already parsed and checked by a `TeammateFeed` (shared by the runtimes of one
        process): every one of another vehicle is taken in, the own vehicle's are left out."""
        for msg in msgs:
            if msg.get_srcSystem() == self.sysid:
                continue
            self.counters["frames_in"] += 1
            try:
                self.handle(msg.get_srcSystem(), msg)
            except Exception:
                self.counters["bad_frames"] += 1
                log.debug("teammate %d's %s refused", msg.get_srcSystem(), msg.get_type(), exc_info=True)

    def handle(self, sysid: int, msg) -> None:
        t = msg.get_type()
        if not 1 <= sysid <= self.U or msg.get_srcComponent() != 1:
            return
        if sysid != self.sysid:
            self._teammate(sysid - 1, t, msg)
            return
        m, st = self.m, self.state
        if t == "HEARTBEAT":
            self.listener.on_heartbeat(st.last_heartbeat_s is None)
            st = self.state  # (a restart replaces it)
            st.last_heartbeat_s = time.monotonic()
            st.mode = int(msg.custom_mode)
            st.armed = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
            st.status_failsafe = msg.system_status in (m.MAV_STATE_CRITICAL, m.MAV_STATE_EMERGENCY, m.MAV_STATE_POWEROFF)
            if st.mode == GUIDED_MODE:
                st.failsafe_text = False
            return
        stamp = getattr(msg, "time_boot_ms", None)
        if stamp is not None:
            jump = self._time_jump(int(stamp))
            if jump is None:  # off the vehicle's timeline, not (yet) confirmed
                self.counters["time_jumps_ignored"] = self.counters.get("time_jumps_ignored", 0) + 1
                return
            if jump < 0:  # time went back for good: the world restarted
                self.listener.restart("vehicle time went back")
                st = self.state
            st.last_time_ms = max(st.last_time_ms, stamp)
        ms: int = st.last_time_ms if stamp is None else stamp
        if t == "LOCAL_POSITION_NED":
            st.alt_m = -float(msg.z)
            self.rt.on_fix(ms / 1000.0, [msg.y, msg.x])  # (the emulated autopilot reports no velocity)
            self.listener.on_own_fix(ms / 1000.0)
        elif t == "LBDSIL_ENERGY_STATUS":
            st.energy_status = True
            st.battery_fraction = msg.energy / msg.capacity if msg.capacity > 0 else math.nan
            self.rt.on_battery(ms / 1000.0, float(msg.energy))
            # sent once per slot, after the slot's beacons and before its telemetry (one sample):
            # the marker that the slot's own picture is complete once the sample is parsed
            st.boundary_slot = self.slot_of(ms)
            st.boundary_wall_s = time.monotonic()
        elif t == "BATTERY_STATUS" and not st.energy_status and msg.battery_remaining >= 0:
            st.battery_fraction = msg.battery_remaining / 100.0
            self.rt.on_battery(st.last_time_ms / 1000.0, st.battery_fraction * self.capacity_j)
        elif t == "LBDSIL_SENSOR_BEACON":
            self.rt.on_beacon(
                ms / 1000.0,
                int(msg.sensor_id),
                [msg.y, msg.x],
                float(msg.age),
                msg.status == m.LBDSIL_SENSOR_STATUS_OK,
                radio=msg.source == m.LBDSIL_BEACON_SOURCE_RADIO,
            )
        elif (
            t == "COMMAND_ACK"
            and msg.result == m.MAV_RESULT_ACCEPTED
            and getattr(msg, "target_system", 0) in (0, COMPANION_SYSID_BASE + self.sysid)
        ):
            self.listener.on_ack(int(msg.command))  # (not the answer to a ground station's command)
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            if "failsafe" in text.lower():  # e.g. "battery failsafe: RTL ...", as ArduPilot announces them
                st.failsafe_text = True
            self.listener.note("vehicle: " + text)

    def _teammate(self, u: int, t: str, msg) -> None:
        if t == "LOCAL_POSITION_NED":
            self.mate_pos[u] = (msg.time_boot_ms / 1000.0, [msg.y, msg.x])
        elif t == "LBDSIL_ENERGY_STATUS":
            self.mate_energy[u] = float(msg.energy)
            self.mate_alive[u] = bool(msg.alive)
            k = self.slot_of(msg.time_boot_ms)
            if k > self.state.decided_slot:
                self.state.mates_at.setdefault(k, set()).add(u)
        elif t == "HEARTBEAT" and msg.system_status == self.m.MAV_STATE_POWEROFF:
            self.mate_alive[u] = False
        elif t == "POSITION_TARGET_LOCAL_NED":  # where the teammate's autopilot is flying to
            self.rt.on_teammate_target(msg.time_boot_ms / 1000.0, u, [msg.y, msg.x])
            return
        else:
            return
        if u in self.mate_pos and u in self.mate_energy:
            t_s, pos = self.mate_pos[u]
            self.rt.on_teammate(t_s, u, pos, self.mate_energy[u], self.mate_alive.get(u, True))


class TeammateFeed:
    """The teammates' frames parsed and signature-checked once per process, for every runtime it
    runs (`lbdsil runtime --sysids`): K runtimes of one process parse the fleet's state once, not K
    times. Its refusals are counted here (`counters`), shown in each runtime's status."""

    def __init__(self, m, verifier: Verifier | None = None, fleet_copies: bool = True):
        self.m, self.parser, self.verifier = m, new_parser(m), verifier
        self.fleet_copies = fleet_copies
        """The samples are the world's fleet-state copies (`mav/fleet`, signed as FLEET_LINK_ID), not
        the teammates' own streams (`mav/out`, each signed as its vehicle's link)."""
        self._poweroff = m.MAV_STATE_POWEROFF
        self.counters = {"samples": 0, "frames": 0, "bad_frames": 0, "rejected_foreign": 0}

    def parse(self, data: bytes, sysid: int | None = None) -> list:
        """The sample's frames that tell a teammate's runtime anything: a HEARTBEAT only when it
        says the vehicle is down (alive and position come with the other frames). With `sysid`
        (the vehicle whose key the sample came on) only that vehicle's frames, and signed only
        under that key's link: anything else on it was moved from another key (`rejected_foreign`)."""
        speaker = None
        if sysid is not None and self.verifier is not None:
            speaker = Speaker(link_id=FLEET_LINK_ID if self.fleet_copies else sysid, sysid=sysid)
        msgs, bad = parse_sample(self.parser, self.m, data, self.verifier, speaker=speaker)
        if sysid is not None and self.verifier is None:
            own = [x for x in msgs if x.get_srcSystem() == sysid]
            self.counters["rejected_foreign"] += len(msgs) - len(own)
            msgs = own
        self.counters["samples"] += 1
        self.counters["frames"] += len(msgs)
        msgs = [x for x in msgs if x.get_type() != "HEARTBEAT" or x.system_status == self._poweroff]
        self.counters["bad_frames"] += bad
        if self.verifier is not None:
            self.counters.update(self.verifier.rejected.as_dict())
        return msgs
