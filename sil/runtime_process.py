"""The policy-runtime process of one UAV: `PolicyRuntime` behind a MAVLink link.

Transports: Zenoh (the SIL session's keys, the world's clock drives the decisions) or MAVLink
over UDP (`--mavlink udp:HOST:PORT`, a real autopilot, ArduPilot/PX4 SITL or the world's GCS
bridge; decisions follow the vehicle's own time_boot_ms). Either way the same loop:

  wait for the heartbeat -> GUIDED, arm, take off to H (skipped if already flying in GUIDED)
  -> mission: every slot one SET_POSITION_TARGET_LOCAL_NED stamped with the slot
  -> the autopilot's failsafe (RTL/LAND) is followed, not fought; GUIDED is asked back once the
     battery is above `resume_fraction` and the vehicle is in the charging area
  -> link lost (no heartbeat) or a restarted world (time going back): forget, start over.

Telemetry in: own LOCAL_POSITION_NED, LBDSIL_ENERGY_STATUS (BATTERY_STATUS if absent), sensor
beacons; teammates' LOCAL_POSITION_NED and energy. A bad frame is counted, never fatal.
"""

from __future__ import annotations

import json
import math
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from policy_runtime.artifact import load_artifact
from policy_runtime.fleet import FleetRuntime
from policy_runtime.fleet_artifact import is_fleet_artifact, load_fleet_artifact
from policy_runtime.planner import PlannerRuntime
from policy_runtime.runtime import Command, PolicyRuntime, RuntimeConfig
from world_model import load_scenario

from . import dialect
from .link import JSON_ENCODING, FrameLink, Inbox, LinkConfig
from .mavio import new_parser, parse_sample
from .world_process import parse_udp

_OUT_RE = re.compile(r"/uav/(\d+)/mav/out$")
GUIDED, RTL, LAND = 4, 6, 9
GCS_SYSID = 190          # our own MAVLink system id base: 190 + UAV sysid stays below 255 for 64 UAVs


@dataclass(frozen=True)
class RuntimeProcessConfig:
    policy: str
    """Path of the .lbdpolicy artifact, or a planner the runtime computes itself (heuristic:cycle)."""
    sysid: int
    """MAVLink system id of the vehicle (UAV index + 1)."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Zenoh session and keys (unused with `mavlink`)."""
    mavlink: str = ""
    """'udp:HOST:PORT': talk MAVLink over UDP (listen there, answer the sender) instead of Zenoh."""
    scenario: str = ""
    """Scenario TOML the vehicle flies ('' = the artifact's own)."""
    overrides: tuple[str, ...] = ()
    """Scenario --set overrides."""
    allow_scenario_change: bool = False
    """Fly a scenario other than the artifact's (the observation layout must still match)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Estimator, stale-telemetry hold and backend."""
    log: str = ""
    """Decision log (JSON lines) path ('' = none)."""
    link_timeout_s: float = 3.0
    """No heartbeat from the vehicle for this long (wall time): link lost."""
    command_retry_s: float = 0.5
    """Resend an unanswered startup command after this long (wall time)."""
    resume_fraction: float = 0.4
    """After a failsafe, ask for GUIDED again once the battery is above this fraction."""
    teammate_wait_s: float = 0.25
    """Wall time to wait for the teammates' reports of a slot before deciding without them (in
    an accelerated session at most 30 % of the slot's wall duration)."""
    exit_at_end: bool = True
    """Stop when the world's clock reaches the end of the episode."""
    max_wall_s: float = 0.0
    """Stop after this much wall time (0 = no limit)."""

    def validate(self) -> "RuntimeProcessConfig":
        if not 1 <= self.sysid <= 64:
            raise ValueError(f"sysid = {self.sysid}: must lie in [1, 64]")
        if self.mavlink:
            parse_udp(self.mavlink)
        else:
            self.link.validate()
        self.runtime.validate()
        for name in ("link_timeout_s", "command_retry_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be > 0")
        if not 0 <= self.resume_fraction <= 1:
            raise ValueError(f"resume_fraction = {self.resume_fraction}: must lie in [0, 1]")
        return self


class ZenohTransport:
    def __init__(self, session: zenoh.Session, cfg: LinkConfig, sysid: int):
        self.cfg, self.sysid = cfg, sysid
        self.link = FrameLink(session, cfg)
        self.inbox = Inbox()
        self.link.subscribe(cfg.key("uav", "*", "mav", "out"), self.inbox)
        self.link.subscribe(cfg.key("clock"), self.inbox)
        self.clock_key = cfg.key("clock")

    def receive(self) -> list[tuple[str, object]]:
        """Events in arrival order: ("frames", bytes) or ("tick", dict)."""
        events = []
        for key, data in self.inbox.drain():
            if key == self.clock_key:
                try:
                    events.append(("tick", json.loads(data)))
                except ValueError:
                    pass
            elif _OUT_RE.search(key):
                events.append(("frames", data))
        return events

    def send(self, frame: bytes) -> None:
        self.link.publish(self.cfg.vehicle_in(self.sysid), frame)

    def status(self, doc: dict) -> None:
        self.link.publish(self.cfg.key("runtime", self.sysid, "status"), json.dumps(doc).encode(), JSON_ENCODING)

    def close(self) -> None:
        self.link.close()


class UdpTransport:
    """MAVLink over UDP as a ground station does it: listen on HOST:PORT, answer the last sender."""

    def __init__(self, target: str):
        host, port = parse_udp(target)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.peer = None

    def receive(self) -> list[tuple[str, object]]:
        events = []
        while True:
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except OSError:             # nothing waiting (BlockingIOError) or a transient error
                break
            events.append(("frames", data))
        return events

    def send(self, frame: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(frame, self.peer)
            except OSError:
                pass

    def status(self, doc: dict) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


class Pilot:
    """The runtime's side of one vehicle: telemetry bookkeeping, the startup sequence, the mission."""

    def __init__(self, cfg: RuntimeProcessConfig, transport, clock: str):
        self.cfg, self.tx = cfg, transport
        sc = load_scenario(cfg.scenario, cfg.overrides) if cfg.scenario else None
        if cfg.policy.startswith("heuristic:"):      # a planner: the plan is computed from the scenario
            if sc is None:
                raise ValueError(f"--policy {cfg.policy} needs --scenario (the plan is computed from it)")
            self.artifact, self.sc = None, sc
            self.rt = PlannerRuntime(cfg.policy, sc, cfg.sysid - 1, cfg.runtime)
        elif is_fleet_artifact(cfg.policy):           # the fleet policy flies any scenario in its ranges
            if sc is None:
                raise ValueError(f"--policy {cfg.policy} is a fleet policy: give the mission with --scenario")
            self.artifact, self.sc = load_fleet_artifact(cfg.policy, sc), sc
            self.rt = FleetRuntime(self.artifact, sc, cfg.sysid - 1, cfg.runtime)
        else:
            self.artifact = load_artifact(cfg.policy, sc, allow_scenario_change=cfg.allow_scenario_change)
            self.sc = self.artifact.scenario
            self.rt = PolicyRuntime(self.artifact, cfg.sysid - 1, cfg.runtime)
        self.rt.warm_up()          # before we announce ourselves to the world's start gate
        self.m = dialect.load()
        self.mav = self.m.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.parser = new_parser(self.m)
        self.clock = clock                  # "world": clock key ticks; "vehicle": own time_boot_ms
        self.log = open(cfg.log, "a", buffering=1) if cfg.log else None
        self.counters = {"frames_in": 0, "bad_frames": 0, "targets_sent": 0, "commands_sent": 0, "resets": 0,
                         "failsafes": 0, "resumes": 0, "link_losses": 0}
        self.latency_us: list[float] = []
        self.U = self.sc.uav.count
        self.mate_pos = {}
        self.mate_energy = {}
        self.mate_alive = {}
        self.phase = "wait-heartbeat"
        self.ended = False
        self.wait_s = cfg.teammate_wait_s
        self._forget()

    # --- state ----------------------------------------------------------------------------------
    def _forget(self) -> None:
        self.rt.reset()
        self.mode = None
        self.armed = False
        self.alt_m = 0.0
        self.last_hb = None
        self.last_time_ms = -1
        self.decided_slot = -1
        self.boundary_slot = -1           # latest slot whose own boundary report (energy status) arrived
        self.boundary_wall = 0.0
        self.tick_slot = -1
        self.tick_wall = 0.0
        self.mates_at: dict[int, set[int]] = {}   # slot -> teammates whose report of it arrived
        self.energy_status = False
        self.battery_fraction = math.nan
        self.pending = None               # (name, sent wall time)
        self.phase = "wait-heartbeat"

    def restart(self, why: str) -> None:
        self.counters["resets"] += 1
        self.note(f"reset: {why}")
        self._forget()

    def note(self, text: str) -> None:
        if self.log:
            self.log.write(json.dumps({"wall_s": round(time.time(), 3), "event": text}) + "\n")

    # --- inputs ---------------------------------------------------------------------------------
    def handle_sample(self, data: bytes) -> None:
        msgs, bad = parse_sample(self.parser, self.m, data)
        self.counters["bad_frames"] += bad
        for msg in msgs:
            self.counters["frames_in"] += 1
            try:
                self.handle(msg.get_srcSystem(), msg)
            except Exception:   # a field no check foresaw: count it, keep flying
                self.counters["bad_frames"] += 1

    def handle(self, sysid: int, msg) -> None:
        t = msg.get_type()
        if not 1 <= sysid <= self.U or msg.get_srcComponent() != 1:
            return
        if sysid != self.cfg.sysid:
            self._teammate(sysid - 1, t, msg)
            return
        if t == "HEARTBEAT":
            if self.last_hb is None and self.phase == "link-lost":
                self.restart("link back")
            self.last_hb = time.monotonic()
            self.mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & self.m.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.phase == "wait-heartbeat":
                self.phase = "startup"
            return
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None:
            if ms + 1500 < self.last_time_ms:        # time went back: the world restarted
                self.restart("vehicle time went back")
            self.last_time_ms = max(self.last_time_ms, ms)
        if t == "LOCAL_POSITION_NED":
            now = ms / 1000.0
            self.alt_m = -float(msg.z)
            self.rt.on_fix(now, [msg.y, msg.x])   # (the emulated autopilot reports no velocity)
            if self.clock == "vehicle" and not self.energy_status:
                self.step()    # a real autopilot: no slot reports, decide on its own clock
                self._maybe_decide_on_vehicle_time(now)
        elif t == "LBDSIL_ENERGY_STATUS":
            self.energy_status = True
            self.battery_fraction = msg.energy / msg.capacity if msg.capacity > 0 else math.nan
            self.rt.on_battery(ms / 1000.0, float(msg.energy))
            # sent once per slot, after the slot's beacons and before its telemetry (one sample):
            # the marker that the slot's own picture is complete once the sample is parsed
            self.boundary_slot = self._slot_of(ms)
            self.boundary_wall = time.monotonic()
        elif t == "BATTERY_STATUS" and not self.energy_status and msg.battery_remaining >= 0:
            self.battery_fraction = msg.battery_remaining / 100.0
            self.rt.on_battery(self.last_time_ms / 1000.0, self.battery_fraction * self.sc.uav.capacity_j)
        elif t == "LBDSIL_SENSOR_BEACON":
            self.rt.on_beacon(ms / 1000.0, int(msg.sensor_id), [msg.y, msg.x], float(msg.age),
                              msg.status == self.m.LBDSIL_SENSOR_STATUS_OK,
                              radio=msg.source == self.m.LBDSIL_BEACON_SOURCE_RADIO)
        elif t == "COMMAND_ACK" and self.pending and msg.result == self.m.MAV_RESULT_ACCEPTED:
            self.pending = None
        elif t == "STATUSTEXT":
            self.note("vehicle: " + (msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")))

    def _slot_of(self, ms: int) -> int:
        return int(round(ms / (self.sc.time.slot_s * 1000.0)))

    def _teammate(self, u: int, t: str, msg) -> None:
        if t == "LOCAL_POSITION_NED":
            self.mate_pos[u] = (msg.time_boot_ms / 1000.0, [msg.y, msg.x])
        elif t == "LBDSIL_ENERGY_STATUS":
            self.mate_energy[u] = float(msg.energy)
            self.mate_alive[u] = bool(msg.alive)
            k = self._slot_of(msg.time_boot_ms)
            if k > self.decided_slot:
                self.mates_at.setdefault(k, set()).add(u)
        elif t == "HEARTBEAT" and msg.system_status == self.m.MAV_STATE_POWEROFF:
            self.mate_alive[u] = False
        elif t == "POSITION_TARGET_LOCAL_NED":     # where the teammate's autopilot is flying to
            self.rt.on_teammate_target(msg.time_boot_ms / 1000.0, u, [msg.y, msg.x])
            return
        else:
            return
        if u in self.mate_pos and u in self.mate_energy:
            t_s, pos = self.mate_pos[u]
            self.rt.on_teammate(t_s, u, pos, self.mate_energy[u], self.mate_alive.get(u, True))

    def handle_tick(self, tick: dict) -> None:
        """The world's clock: episode end, restarts, and a fallback trigger if our report of the
        slot was lost. (Ticks and frames come through different subscriptions, so a tick may
        overtake the slot's frames: it never triggers a decision on its own straight away.)"""
        try:
            slot = int(tick["slot"])
            speed = tick.get("clock", "lockstep")
        except (KeyError, TypeError, ValueError):
            return
        if slot + 1 < self.decided_slot:
            self.restart("world clock went back")
            return
        if slot >= self.sc.time.episode_slots:
            self.ended = True
            return
        if slot > self.tick_slot:
            self.tick_slot, self.tick_wall = slot, time.monotonic()
        m = re.fullmatch(r"x(\d+(?:\.\d+)?)", str(speed))
        factor = float(m.group(1)) if m else (1.0 if speed == "realtime" else 0.0)
        self.wait_s = self.cfg.teammate_wait_s if factor == 0 else min(
            self.cfg.teammate_wait_s, 0.3 * self.sc.time.slot_s / factor)

    def poll(self) -> None:
        """Decide for the newest slot once its picture is complete (own report and every
        teammate's), or once waiting longer would eat into the slot."""
        slot = max(self.boundary_slot, self.tick_slot)
        if slot <= self.decided_slot or slot >= self.sc.time.episode_slots:
            return
        self.step()        # the slot's report may complete the startup
        if self.phase != "mission" or self.mode != GUIDED:
            return
        now = time.monotonic()
        if self.boundary_slot == slot:
            mates = self.mates_at.get(slot, set())
            complete = len(mates) >= self.U - 1
            if not complete and now - self.boundary_wall < self.wait_s:
                return
        elif now - self.tick_wall < self.wait_s:
            return                              # the tick came first: give our report a moment
        self.decide(slot, slot * self.sc.time.slot_s)
        for k in [k for k in self.mates_at if k <= slot]:
            del self.mates_at[k]

    def _maybe_decide_on_vehicle_time(self, now_s: float) -> None:
        slot = int(math.floor(now_s / self.sc.time.slot_s + 1e-9))
        if slot > self.decided_slot:
            self.decide(slot, now_s)

    # --- outputs --------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        self.tx.send(msg.pack(self.mav))

    def _command(self, name: str, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send(self.m.MAVLink_command_long_message(self.cfg.sysid, 1, command, 0, *p))
        self.pending = (name, time.monotonic())
        self.counters["commands_sent"] += 1

    def step(self) -> None:
        """Time-driven part: link supervision and the startup / failsafe sequence."""
        now = time.monotonic()
        if self.last_hb is not None and now - self.last_hb > self.cfg.link_timeout_s:
            self.counters["link_losses"] += 1
            self.note("link lost")
            self._forget()
            self.phase = "link-lost"
            return
        if self.phase in ("wait-heartbeat", "link-lost") or self.mode is None:
            return
        at_alt = abs(self.alt_m - self.sc.uav.altitude_m) <= 0.5
        if self.phase == "startup" and self.mode == GUIDED and self.armed and at_alt:
            self.phase = "mission"
            self.pending = None
            self.rt.reset_memory()
            self.note("mission")
            return
        if self.pending and now - self.pending[1] < self.cfg.command_retry_s:
            return
        if self.phase == "startup":
            if self.mode != GUIDED and self.mode not in (RTL, LAND):
                self._command("guided", self.m.MAV_CMD_DO_SET_MODE, self.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            elif self.mode == GUIDED and not self.armed:
                self._command("arm", self.m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            elif self.mode == GUIDED and self.alt_m < 0.5:
                self._command("takeoff", self.m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.sc.uav.altitude_m)
            elif self.mode in (RTL, LAND):
                self.phase = "failsafe"
            else:
                self.pending = None      # climbing
        elif self.phase == "mission" and self.mode in (RTL, LAND):
            self.phase = "failsafe"
            self.counters["failsafes"] += 1
            self.note(f"autopilot took over (mode {self.mode}): following it")
        elif self.phase == "failsafe":
            if self.mode == GUIDED and at_alt:
                self.phase = "mission"
            elif self.mode == RTL and at_alt and self.battery_fraction >= self.cfg.resume_fraction:
                self.counters["resumes"] += 1
                self._command("resume", self.m.MAV_CMD_DO_SET_MODE, self.m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)

    def decide(self, slot: int, now_s: float) -> None:
        if self.phase != "mission" or self.mode != GUIDED:
            return
        if slot <= self.decided_slot:
            return
        start = time.perf_counter_ns()
        cmd = self.rt.decide(now_s, slot)
        self.decided_slot = slot
        if cmd.target_m is not None:
            self._target(cmd)
        self.latency_us.append((time.perf_counter_ns() - start) / 1000.0)
        if self.log:
            self.log.write(json.dumps({
                "slot": slot, "t_s": now_s, "kind": cmd.kind, "action": cmd.action, "reason": cmd.reason,
                "target_m": None if cmd.target_m is None else [round(float(v), 4) for v in cmd.target_m],
                "battery_fraction": None if math.isnan(self.battery_fraction) else round(self.battery_fraction, 4),
                "latency_us": round(self.latency_us[-1], 1)}) + "\n")

    def _target(self, cmd: Command) -> None:
        x_east, y_north = float(cmd.target_m[0]), float(cmd.target_m[1])
        stamp = int(round(cmd.slot * self.sc.time.slot_s * 1000))
        mask = 0b110111111000            # position only
        self._send(self.m.MAVLink_set_position_target_local_ned_message(
            stamp, self.cfg.sysid, 1, self.m.MAV_FRAME_LOCAL_NED, mask, y_north, x_east, -cmd.altitude_m,
            0, 0, 0, 0, 0, 0, 0, 0))
        self.counters["targets_sent"] += 1

    def status(self) -> dict:
        lat = np.array(self.latency_us) if self.latency_us else np.zeros(1)
        return {"sysid": self.cfg.sysid, "phase": self.phase, "mode": self.mode, "slot": self.decided_slot,
                "battery_fraction": None if math.isnan(self.battery_fraction) else round(self.battery_fraction, 4),
                "decision_latency_us": {"p50": round(float(np.percentile(lat, 50)), 1),
                                        "p99": round(float(np.percentile(lat, 99)), 1), "samples": len(self.latency_us)},
                **self.counters, "runtime": self.rt.status()}

    def close(self) -> None:
        if self.log:
            self.log.close()


def run(cfg: RuntimeProcessConfig, stop: threading.Event | None = None) -> dict:
    """Fly until the episode ends (world clock), `stop` is set or max_wall_s passes; returns the status."""
    cfg.validate()
    stop = stop or threading.Event()
    started = time.monotonic()
    if cfg.mavlink:
        transport = UdpTransport(cfg.mavlink)
        try:
            return _loop(cfg, Pilot(cfg, transport, clock="vehicle"), transport, stop, started)
        finally:
            transport.close()
    with zenoh.open(cfg.link.zenoh_config()) as session:
        transport = ZenohTransport(session, cfg.link, cfg.sysid)
        try:
            return _loop(cfg, Pilot(cfg, transport, clock="world"), transport, stop, started)
        finally:
            transport.close()


def _loop(cfg: RuntimeProcessConfig, pilot: Pilot, transport, stop: threading.Event, started: float) -> dict:
    last_status = 0.0
    try:
        while not stop.is_set() and not (cfg.exit_at_end and pilot.ended):
            if cfg.max_wall_s and time.monotonic() - started > cfg.max_wall_s:
                break
            events = transport.receive()
            for kind, item in events:
                if kind == "tick":
                    pilot.handle_tick(item)
                else:
                    pilot.handle_sample(item)
            pilot.step()
            pilot.poll()
            now = time.monotonic()
            if now - last_status > 0.25:       # also tells the world (start gate) that we are here
                transport.status(pilot.status())
                last_status = now
            if not events:
                time.sleep(0.0005)
        return pilot.status()
    finally:
        try:
            transport.status(pilot.status() | {"phase": "stopped"})
        except Exception:
            pass
        pilot.close()
        print(f"lbdsil runtime {cfg.sysid}: {json.dumps(pilot.status())}", file=sys.stderr)
