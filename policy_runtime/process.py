"""The policy-runtime process of one UAV: `PolicyRuntime` behind a MAVLink link.

Transports: Zenoh (the SIL session's keys, the world's clock drives the decisions) or MAVLink
over UDP (`--mavlink udpin:HOST:PORT`, a real autopilot, ArduPilot/PX4 SITL or the world's GCS
bridge; decisions follow the vehicle's own time_boot_ms). Either way the same loop:

  wait for the heartbeat -> GUIDED, arm, take off to H (skipped if already flying in GUIDED)
  -> mission: every slot one SET_POSITION_TARGET_LOCAL_NED stamped with the slot
  -> the autopilot's failsafe (RTL/LAND) is followed, not fought; GUIDED is asked back once the
     battery is above `resume_fraction` and the vehicle is in the charging area
  -> link lost (no heartbeat) or a restarted world (time going back): forget, start over.

Telemetry in (decoded by `policy_runtime.telemetry`): own LOCAL_POSITION_NED,
LBDSIL_ENERGY_STATUS (BATTERY_STATUS if absent), sensor beacons; teammates' LOCAL_POSITION_NED,
energy, heartbeat and guided target, from their `mav/fleet` keys (`--teammates fleet`, a few
frames per teammate and slot) or their whole streams (`--teammates telemetry`). A bad frame is
counted, never fatal. The startup and failsafe sequence is the state machine of
`policy_runtime.mission`; this module owns the transports, the wall clock and the decisions.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import resource
import socket
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh

from planning.fleet_driver import TEACHER_POLICY, TEACHER_TARGETS
from planning.plan_file import load_cycle_plan, load_plan
from wire import dialect
from wire.addresses import parse_clock, parse_udp
from wire.ardupilot import COMPANION_SYSID_BASE, MAX_COMPANION_VEHICLES, POSITION_ONLY_MASK
from wire.json_seal import JsonSeal
from wire.link import JSON_ENCODING, FrameLink, Inbox, LinkConfig
from wire.signing import (
    ReplayWindow,
    Verifier,
    check_exposure,
    check_session_nonce,
    first_frame_signed,
    keep_time,
    load_key,
    session_key,
    sign_outgoing,
    warn_exposure,
)
from world_model import jit
from world_model.scenario import ScenarioRef

from .artifact import PolicyArtifact, load_artifact
from .fleet_artifact import FleetArtifact, load_fleet_artifact
from .fleet_runtime import FleetRuntime
from .mission import Event, Mission, MissionConfig, Phase
from .planner import PLANNERS, PlannerRuntime, planner_settings
from .runtime import Command, PolicyRuntime, RuntimeConfig
from .spec import PolicySpec
from .telemetry import TeammateFeed, TelemetryDecoder, VehicleState

log = logging.getLogger(__name__)

MAX_CLOCK_SAMPLE_BYTES = 4096
RECEIVE_BATCH = 256
"""Samples a process takes in per pass of its loop: between passes every runtime steps (its
heartbeat, the startup and failsafe sequence) and decides, so a process behind its input falls
behind in telemetry, not silent to its autopilots (whose companion-loss failsafe would fire)."""
HEARTBEAT_PERIOD_MS = 1000


@dataclass(frozen=True)
class RuntimeProcessConfig:
    policy: str
    """Path of the .lbdpolicy artifact, or a non-learned policy the runtime computes itself
    (heuristic:cycle, heuristic:tour-targets)."""
    sysid: int
    """MAVLink system id of the vehicle (UAV index + 1)."""
    sysids: tuple[int, ...] = ()
    """Fly several vehicles from this one process (`launch --runtimes-per-process`): their system
    ids, `sysid` first. Each is an independent runtime: its own vehicle keys, signed stream (its
    own system id and link id), replica of the fleet and decision log ('{sysid}' in `log` becomes
    its id); they share the process's Zenoh session and one parse of the teammates' frames
    (`TeammateFeed`). () = `sysid` alone."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Zenoh session and keys (unused with `mavlink`)."""
    mavlink: str = ""
    """'udpin:HOST:PORT': talk MAVLink over UDP (listen there, answer the sender) instead of Zenoh."""
    scenario: ScenarioRef = field(default_factory=lambda: ScenarioRef(path=""))
    """The scenario the vehicle flies: TOML file and overrides (no file = the artifact's own)."""
    allow_scenario_change: bool = False
    """Fly a scenario other than the artifact's (the observation layout must still match)."""
    trusted_key: str = field(default="", metadata={"metavar": "FILE"})
    """Ed25519 public key (PEM): fly the artifact only if it is signed by this key ('' = no
    signature needed)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Estimator, stale-telemetry hold and backend."""
    log: str = ""
    """Decision log (JSON lines) path ('' = none); '{sysid}' in it becomes the vehicle's system id."""
    link_timeout_s: float = 3.0
    """No heartbeat from the vehicle for this long (wall time): link lost."""
    command_retry_s: float = 0.5
    """Resend an unanswered startup command after this long (wall time)."""
    resume_fraction: float = field(default=0.4, metadata={"flag": "--resume-battery"})
    """After a failsafe, ask for GUIDED again once the battery is above this fraction."""
    teammates: str = field(default="fleet", metadata={"choices": ("fleet", "telemetry"), "metavar": "{fleet,telemetry}"})
    """Where teammates' state comes from: "fleet" (their `mav/fleet` keys: the few frames the
    policy reads of each, so a runtime's input grows by ~4 frames per teammate and slot) or
    "telemetry" (every teammate's full stream, as a ground station sees it)."""
    teammate_wait_s: float = 0.25
    """Wall time to wait for the teammates' reports of a slot before deciding without them (in
    an accelerated session at most 30 % of the slot's wall duration)."""
    keep_running: bool = False
    """Stay up after the world's clock reaches the end of the episode (for restarts)."""
    max_wall_s: float = 0.0
    """Stop after this much wall time (0 = no limit)."""
    orphan_timeout_s: float = 60.0
    """Exit when nothing came from the world (telemetry or clock) for this many wall seconds: the
    session is gone (0 = wait forever; never with keep_running, which waits for the next episode)."""
    mavlink_key: str = ""
    """MAVLink2 signing key file (32 raw bytes or 64 hex digits, mode 0600): the runtime signs its
    commands and accepts only telemetry signed with it ('' = no signing)."""
    session_nonce: str = ""
    """32 hex digits given by the launcher: the session's signing key is derived from the key file
    and this nonce (`wire.signing.session_key`), so frames of another session never verify ('' = the
    key file's key as it is, for processes started by hand)."""
    insecure: bool = False
    """Allow unsigned MAVLink (no --mavlink-key) on a non-loopback endpoint (still warned about)."""
    plan: str = field(default="", metadata={"metavar": "FILE"})
    """Fleet policy or `heuristic:cycle`: the mission's tour or fleet plan, planned off the vehicle
    by `lbdsil plan` (refused unless it was planned for this scenario and the policy's target
    settings, or the planner settings this runtime's estimator and wind give); '' = plan it at
    start (seconds with numba)."""
    jit: str = field(default="auto", metadata={"choices": ("auto", "python", "numba"), "metavar": "{auto,python,numba}"})
    """How the world model's loops run (world_model.jit): "python" (numba is never imported: about
    100 MB less memory, decisions up to a millisecond slower), "numba" (compiled, as in the
    simulator) or "auto" (python, unless the runtime plans at start: heuristic:cycle, or a fleet
    policy without `plan`)."""

    def plans_at_start(self) -> bool:
        """Whether the runtime computes a plan before it flies (heuristic:cycle; a fleet policy without `plan`)."""
        if self.plan:
            return False
        spec = PolicySpec.parse(self.policy)
        return spec.is_heuristic or spec.is_fleet

    def jit_mode(self) -> str:
        """The mode `jit` selects: "auto" compiles only when the runtime plans at start (and numba is there)."""
        if self.jit != "auto":
            return self.jit
        return "numba" if self.plans_at_start() and jit.numba_installed() else "python"

    def endpoints(self) -> tuple[str, ...]:
        """Where the runtime's MAVLink travels: the UDP address, or the Zenoh endpoints."""
        return (self.mavlink,) if self.mavlink else self.link.endpoints()  # the --zenoh-config file's too

    def vehicles(self) -> tuple[int, ...]:
        """The system ids this process flies."""
        return self.sysids or (self.sysid,)

    def for_vehicle(self, sysid: int) -> RuntimeProcessConfig:
        """The config of the one runtime of vehicle `sysid` among `vehicles()`."""
        return replace(self, sysid=sysid, sysids=(), log=self.log.replace("{sysid}", str(sysid)))

    def signing_key(self) -> bytes | None:
        """The session's MAVLink signing key (None: no signing)."""
        return session_key(load_key(self.mavlink_key), self.session_nonce) if self.mavlink_key else None

    def validate(self) -> RuntimeProcessConfig:
        for k in self.vehicles():
            if not 1 <= k <= MAX_COMPANION_VEHICLES:
                raise ValueError(
                    f"sysid = {k}: must lie in [1, {MAX_COMPANION_VEHICLES}] (the runtime's own "
                    f"system id is {COMPANION_SYSID_BASE} + sysid)"
                )
        if self.sysids:
            if self.sysids[0] != self.sysid:
                raise ValueError(f"sysids = {list(self.sysids)}: must start with sysid = {self.sysid}")
            if len(set(self.sysids)) != len(self.sysids):
                raise ValueError(f"sysids = {list(self.sysids)}: a vehicle is named twice")
            if len(self.sysids) > 1 and self.mavlink:
                raise ValueError(f"sysids = {list(self.sysids)}: a --mavlink UDP link flies one vehicle")
            if len(self.sysids) > 1 and self.log and "{sysid}" not in self.log:
                raise ValueError(f"log = {self.log!r}: with several sysids it needs '{{sysid}}' (one decision log per runtime)")
        self.scenario.validate()
        if self.mavlink:
            parse_udp(self.mavlink, "mavlink", "udpin")
        else:
            self.link.validate()
        self.runtime.validate()
        for name in ("link_timeout_s", "command_retry_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be > 0")
        if not (math.isfinite(self.orphan_timeout_s) and self.orphan_timeout_s >= 0):
            raise ValueError(f"orphan_timeout_s = {self.orphan_timeout_s}: must be a finite number of seconds >= 0")
        if not 0 <= self.resume_fraction <= 1:
            raise ValueError(f"resume_fraction = {self.resume_fraction}: must lie in [0, 1]")
        check_exposure(self.endpoints(), self.mavlink_key, self.insecure)
        if self.mavlink_key:
            load_key(self.mavlink_key)  # a missing, open or malformed key fails here, not in flight
        check_session_nonce(self.session_nonce)
        if self.trusted_key:
            if PolicySpec.parse(self.policy).is_heuristic:
                raise ValueError(f"trusted_key = {self.trusted_key!r}: policy {self.policy} is no artifact to verify")
            from .artifact_signing import load_public_key

            load_public_key(self.trusted_key)
        if self.plan:
            if not (self.policy == TEACHER_POLICY or self.policy in PLANNERS or PolicySpec.parse(self.policy).is_fleet):
                raise ValueError(
                    f"plan = {self.plan!r}: only a fleet policy, {TEACHER_POLICY} or "
                    f"{', '.join(PLANNERS)} flies a plan file, not {self.policy}"
                )
            if not Path(self.plan).is_file():
                raise ValueError(f"plan = {self.plan!r}: file not found")
        if self.teammates not in ("fleet", "telemetry"):
            raise ValueError(f"teammates = {self.teammates!r}: choose fleet or telemetry")
        if self.jit not in ("auto", *jit.MODES):
            raise ValueError(f"jit = {self.jit!r}: choose auto, {' or '.join(jit.MODES)}")
        if self.jit == "numba" and not jit.numba_installed():
            raise ValueError("jit = 'numba': numba is not installed (pip install \"lbdsil[jit]\")")
        return self


LinkEvent = tuple[str, int, object]
"""("own", sysid, bytes): a sample of vehicle sysid's own stream, for its runtime; ("mates", sysid,
bytes): frames of vehicle sysid for its teammates' runtimes; ("tick", 0, dict | None): the clock."""


def peak_rss_mb() -> float:
    """This process's peak resident set size (Linux VmHWM). Not getrusage's ru_maxrss: Linux keeps
    that across fork + exec, so a runtime started by a large launcher would report the launcher's
    size, not its own."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except (OSError, ValueError, IndexError):
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


class ZenohTransport:
    """The Zenoh side of the runtimes of one process: each vehicle's own stream and commands, and
    one subscription to the teammates' state for all of them."""

    def __init__(
        self,
        session: zenoh.Session,
        cfg: LinkConfig,
        sysids: tuple[int, ...],
        teammates: str = "fleet",
        mavlink_key: bytes | None = None,
    ):
        self.cfg, self.sysids = cfg, tuple(sysids)
        self.seal = JsonSeal(mavlink_key)
        """The session key's JSON seal: in a signed session a clock sample is believed only sealed."""
        self.link = FrameLink(session, cfg)
        self.clock_key = cfg.clock_key()
        # signed session: a keyless flood displaces only what is not signed (frames) or sealed (the clock)
        self.inbox = Inbox(screen=self._screen if mavlink_key else None)
        self._key = mavlink_key or b""
        self.own_keys = {cfg.vehicle_out(k): k for k in self.sysids}
        self.own_is_teammates = teammates == "telemetry"
        """A vehicle's own stream is also its teammates' input (their whole telemetry)."""
        self.own_key_per_vehicle = True
        """Each vehicle's key carries that vehicle's frames only: another system's frame on it is
        foreign (a replay of a teammate's signed frames onto this vehicle's key) and left out; each
        teammate's `mav/fleet` key carries only the world's copies of that teammate's frames."""
        if teammates == "fleet":  # own vehicles' streams, everybody's fleet state
            for key in self.own_keys:
                self.link.subscribe(key, self.inbox)
            self.link.subscribe(cfg.vehicle_fleet(), self.inbox)
        else:
            self.link.subscribe(cfg.vehicle_out(), self.inbox)
        self.link.subscribe(cfg.clock_key(), self.inbox)

    def _screen(self, item: tuple) -> bool:
        key, data = item
        return self.seal.authentic(key, data) if key == self.clock_key else first_frame_signed(self._key, data)

    def receive(self, max_samples: int | None = None) -> list[LinkEvent]:
        """Events in arrival order (see `LinkEvent`), at most `max_samples` (the rest stay queued)."""
        events: list[LinkEvent] = []
        for key, data in self.inbox.drain(max_samples):
            if key == self.clock_key:
                # a clock sample is a small (sealed) JSON object; anything else is counted as a bad clock
                events.append(("tick", 0, self.seal.open(key, data) if len(data) <= MAX_CLOCK_SAMPLE_BYTES else None))
            elif key in self.own_keys:
                events.append(("own", self.own_keys[key], data))
            elif (named := self.cfg.parse_key(key)) is not None and named.kind in ("vehicle_out", "vehicle_fleet"):
                events.append(("mates", named.sysid, data))
        return events

    def send(self, sysid: int, frame: bytes) -> None:
        self.link.publish(self.cfg.vehicle_in(sysid), frame)

    def inbox_counters(self) -> dict[str, int]:
        return self.inbox.counters() | {"max_queued": self.inbox.max_queued}  # how far the loop fell behind

    def status(self, sysid: int, doc: dict) -> None:
        key = self.cfg.runtime_status(sysid)
        self.link.publish(key, self.seal.seal(key, doc), JSON_ENCODING)

    def close(self) -> None:
        self.link.close()


STREAM_REQUEST_S = 1.0
"""A direct link without own position for this long (wall s): ask the autopilot for its streams again."""


class UdpTransport:
    """MAVLink over UDP as a ground station does it: listen on HOST:PORT, answer the last sender."""

    own_is_teammates = True  # one stream: the vehicle's and whatever else the peer sends
    own_key_per_vehicle = False

    def __init__(self, target: str, sysid: int):
        host, port = parse_udp(target, "mavlink", "udpin")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.peer = None
        self.sysid = sysid

    def receive(self, max_samples: int | None = None) -> list[LinkEvent]:
        events: list[LinkEvent] = []
        while max_samples is None or len(events) < max_samples:
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except OSError:  # nothing waiting (BlockingIOError) or a transient error
                break
            events.append(("own", self.sysid, data))
        return events

    def send(self, sysid: int, frame: bytes) -> None:
        if self.peer is not None:
            with contextlib.suppress(OSError):
                self.sock.sendto(frame, self.peer)

    def inbox_counters(self) -> dict[str, int]:
        return {}

    def status(self, sysid: int, doc: dict) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


class VehicleChannel:
    """One runtime's own side of its process's transport: its commands and its status."""

    def __init__(self, transport: ZenohTransport | UdpTransport, sysid: int):
        self.transport, self.sysid = transport, sysid

    def send(self, frame: bytes) -> None:
        self.transport.send(self.sysid, frame)

    def status(self, doc: dict) -> None:
        self.transport.status(self.sysid, doc)

    def inbox_counters(self) -> dict[str, int]:
        return self.transport.inbox_counters()

    @property
    def own_key_per_vehicle(self) -> bool:
        return self.transport.own_key_per_vehicle


class Pilot:
    """The runtime's side of one vehicle: telemetry (`TelemetryDecoder`), the startup and failsafe
    sequence (`Mission`) and the decisions of the runtime brain, one per slot."""

    def __init__(
        self,
        cfg: RuntimeProcessConfig,
        transport,
        clock: str,
        feed: TeammateFeed | None = None,
        runtimes_in_process: int = 1,
        window: ReplayWindow | None = None,
    ):
        """`transport`: what sends (`send(frame)`, `status(doc)`: a `VehicleChannel`); `feed`: the
        process's shared parse of the teammates' frames (its counters are shown in the status);
        `window`: the process's one replay window (a frame taken on one key is a replay on all), given
        to the feed's verifier too; a window of its own when None."""
        self.cfg, self.tx = cfg, transport
        self.feed, self.runtimes_in_process = feed, runtimes_in_process
        sc = cfg.scenario.load() if cfg.scenario.given else None
        self.artifact: FleetArtifact | PolicyArtifact | None
        self.rt: PlannerRuntime | FleetRuntime | PolicyRuntime
        spec = PolicySpec.parse(cfg.policy)
        if spec.is_heuristic:  # a planner: the plan is computed from the scenario
            if sc is None:
                raise ValueError(f"--policy {cfg.policy} needs --scenario (the plan is computed from it)")
            self.artifact, self.sc = None, sc
            if cfg.policy == TEACHER_POLICY:  # the fleet driver with the tour teacher, any fleet size
                tour = load_plan(cfg.plan, sc, TEACHER_TARGETS) if cfg.plan else None
                self.rt = FleetRuntime(None, sc, cfg.sysid - 1, cfg.runtime, tour=tour)
            else:  # the fleet plan from the plan file (planned once off the vehicle), else computed here
                plan = load_cycle_plan(cfg.plan, sc, planner_settings(cfg.runtime)) if cfg.plan else None
                self.rt = PlannerRuntime(cfg.policy, sc, cfg.sysid - 1, cfg.runtime, plan=plan)
        elif spec.is_fleet:  # the fleet policy flies any scenario in its ranges
            if sc is None:
                raise ValueError(f"--policy {cfg.policy} is a fleet policy: give the mission with --scenario")
            fleet = load_fleet_artifact(cfg.policy, sc, trusted_key=cfg.trusted_key or None)
            self.artifact, self.sc = fleet, sc
            tour = load_plan(cfg.plan, sc, fleet.targets) if cfg.plan else None  # checked against the mission
            self.rt = FleetRuntime(fleet, sc, cfg.sysid - 1, cfg.runtime, tour=tour)
        else:
            flat = load_artifact(
                cfg.policy, sc, allow_scenario_change=cfg.allow_scenario_change, trusted_key=cfg.trusted_key or None
            )
            self.artifact, self.sc = flat, flat.scenario
            self.rt = PolicyRuntime(flat, cfg.sysid - 1, cfg.runtime)
        self.rt.warm_up()  # before we announce ourselves to the world's start gate
        self.m = dialect.load()
        # a system id of its own per companion (190 + the vehicle's), so a ground station tells them apart
        self.mav = self.m.MAVLink(
            None, srcSystem=COMPANION_SYSID_BASE + cfg.sysid, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER
        )
        verifier = None
        if cfg.mavlink_key:
            key = cfg.signing_key()
            if key is None:
                raise ValueError(f"mavlink_key = {cfg.mavlink_key!r}: no signing key in it")
            # link id = the vehicle's sysid: each runtime's signed stream is its own
            sign_outgoing(self.mav, key, link_id=cfg.sysid)
            verifier = Verifier(key, window if window is not None else ReplayWindow())
        self.clock = clock  # "world": clock key ticks; "vehicle": own time_boot_ms
        self.log = open(cfg.log, "a", buffering=1) if cfg.log else None  # noqa: SIM115 (the runtime's life; close())
        self.counters = {
            "frames_in": 0,
            "frames_skipped": 0,
            "bad_frames": 0,
            "targets_sent": 0,
            "commands_sent": 0,
            "heartbeats_sent": 0,
            "resets": 0,
            "failsafes": 0,
            "resumes": 0,
            "operator_takeovers": 0,
            "link_losses": 0,
            "rejected_unsigned": 0,
            "rejected_bad_signature": 0,
            "rejected_replay": 0,
            "rejected_foreign": 0,
            "bad_clock": 0,
        }
        self.latency_us: list[float] = []
        self.U = self.sc.uav.count
        self.telemetry = TelemetryDecoder(
            self.m,
            cfg.sysid,
            self.U,
            self.sc.time.slot_s,
            self.sc.uav.capacity_j,
            self.rt,
            self,
            self.counters,
            verifier,
            own_only=bool(getattr(transport, "own_key_per_vehicle", False)),
        )
        self.mission = Mission(
            MissionConfig(
                self.sc.uav.altitude_m,
                link_timeout_s=cfg.link_timeout_s,
                command_retry_s=cfg.command_retry_s,
                resume_fraction=cfg.resume_fraction,
            )
        )
        self.ended = False
        self.orphaned = False  # the loop gave up on a world that went away
        self.wait_s = cfg.teammate_wait_s
        self._forget()

    @property
    def phase(self) -> Phase:
        return self.mission.phase

    @property
    def v(self) -> VehicleState:
        return self.telemetry.state

    # --- state ----------------------------------------------------------------------------------
    def _forget(self) -> None:
        self.rt.reset()
        self.telemetry.forget()
        self.mission.reset()
        self.tick_slot = -1
        self.tick_wall = 0.0
        self.heartbeat_ms, self.heartbeat_wall = -1, -math.inf  # vehicle time and wall time of our last heartbeat
        self.fix_wall, self.streams_wall = -math.inf, -math.inf  # last own fix; last stream request (wall)

    def restart(self, why: str) -> None:
        self.counters["resets"] += 1
        self.note(f"reset: {why}")
        self._forget()

    def note(self, text: str) -> None:
        if self.log:
            self.log.write(json.dumps({"wall_s": round(time.time(), 3), "event": text}) + "\n")

    # --- inputs (TelemetryDecoder's listener) ---------------------------------------------------
    def handle_sample(self, data: bytes) -> list:
        """One sample of the vehicle's stream (teammates' frames in it count too); the frames accepted."""
        return self.telemetry.handle_sample(data)

    def on_heartbeat(self, first_after_loss: bool) -> None:
        if first_after_loss and self.mission.phase == Phase.LINK_LOST:
            self.restart("link back")
        self.mission.on_heartbeat()

    def on_own_fix(self, t_s: float) -> None:
        self.fix_wall = time.monotonic()
        if self.clock == "vehicle" and not self.v.energy_status:
            self.step()  # a real autopilot: no slot reports, decide on its own clock
            slot = int(math.floor(t_s / self.sc.time.slot_s + 1e-9))
            if slot > self.v.decided_slot:
                self.decide(slot, t_s)

    def on_ack(self, command: int) -> None:
        entry = self.m.enums["MAV_CMD"].get(command)
        if entry is not None:
            self.mission.on_ack(entry.name, self.v)

    def handle_tick(self, tick: dict) -> None:
        """The world's clock: episode end and a fallback trigger if our report of the slot was lost.
        (Ticks and frames come through different subscriptions, so a tick may overtake the slot's
        frames: it never triggers a decision on its own straight away.)

        The clock is unsigned JSON, so a sample is believed only as far as the vehicle's own signed
        telemetry agrees: a slot must be an integer within the episode and at most one slot ahead of
        the vehicle's time; the episode ends only when the vehicle's time has reached it too; a clock
        that goes back is ignored (a restarted world shows in the vehicle's time, which restarts the
        runtime). Anything else is counted in `bad_clock`, never fatal."""
        slot = tick.get("slot") if isinstance(tick, dict) else None
        speed = tick.get("clock", "lockstep") if isinstance(tick, dict) else None
        T = self.sc.time.episode_slots
        try:
            factor = parse_clock(str(speed))
        except ValueError:
            factor = None
        if isinstance(slot, bool) or not isinstance(slot, int) or not 0 <= slot <= T or factor is None:
            self.counters["bad_clock"] += 1
            return
        own = self.telemetry.slot_of(self.v.last_time_ms) if self.v.last_time_ms >= 0 else -1
        if slot >= T:
            if own >= T - 1:
                self.ended = True
            else:
                self.counters["bad_clock"] += 1
            return
        if slot > own + 1 or slot + 1 < self.v.decided_slot:
            self.counters["bad_clock"] += 1
            return
        if slot > self.tick_slot:
            self.tick_slot, self.tick_wall = slot, time.monotonic()
        self.wait_s = (
            self.cfg.teammate_wait_s if factor == 0 else min(self.cfg.teammate_wait_s, 0.3 * self.sc.time.slot_s / factor)
        )

    def poll(self) -> None:
        """Decide for the newest slot once its picture is complete (own report and every
        teammate's), or once waiting longer would eat into the slot."""
        v = self.v
        slot = max(v.boundary_slot, self.tick_slot)
        if slot <= v.decided_slot or slot >= self.sc.time.episode_slots:
            return
        self.step()  # the slot's report may complete the startup
        v = self.v
        if not self.mission.flying(v):
            return
        now = time.monotonic()
        if v.boundary_slot == slot:
            mates = v.mates_at.get(slot, set())
            complete = len(mates) >= self.U - 1
            if not complete and now - v.boundary_wall_s < self.wait_s:
                return
        elif now - self.tick_wall < self.wait_s:
            return  # the tick came first: give our report a moment
        self.decide(slot, slot * self.sc.time.slot_s)
        for k in [k for k in v.mates_at if k <= slot]:
            del v.mates_at[k]

    # --- outputs --------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        keep_time(self.mav)
        self.tx.send(msg.pack(self.mav))

    def _heartbeat(self, now: float) -> None:
        """A companion heartbeat once per second of the vehicle's time (or of wall time while the
        vehicle's time stands still): the autopilot's companion-loss failsafe watches for it."""
        t_ms = self.v.last_time_ms
        if self.v.last_heartbeat_s is None:
            return  # no vehicle yet: nobody to tell
        if (
            t_ms - self.heartbeat_ms >= HEARTBEAT_PERIOD_MS
            or t_ms < self.heartbeat_ms
            or now - self.heartbeat_wall >= HEARTBEAT_PERIOD_MS / 1000
        ):
            m = self.m
            self._send(
                m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3)
            )
            self.heartbeat_ms, self.heartbeat_wall = t_ms, now
            self.counters["heartbeats_sent"] += 1

    def _request_streams(self, now: float) -> None:
        """A real autopilot on a direct link streams only what it is asked for (ArduPilot: nothing on a
        port whose MAVn_* rates are 0): while the vehicle is heard but sends no position, ask for what
        the runtime reads (SET_MESSAGE_INTERVAL, once a second). A SIL world's streams need no asking."""
        if self.clock != "vehicle" or self.v.last_heartbeat_s is None or self.v.energy_status:
            return
        if now - self.fix_wall < STREAM_REQUEST_S or now - self.streams_wall < STREAM_REQUEST_S:
            return
        m = self.m
        for msgid, interval_us in (
            (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000),
            (m.MAVLINK_MSG_ID_BATTERY_STATUS, 1_000_000),
            (m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 1_000_000),
        ):
            self._send(
                m.MAVLink_command_long_message(
                    self.cfg.sysid, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msgid), float(interval_us), 0, 0, 0, 0, 0
                )
            )
        self.streams_wall = now
        self.counters["stream_requests"] = self.counters.get("stream_requests", 0) + 1

    def step(self) -> None:
        """Time-driven part: link supervision, our heartbeat, stream requests on a direct link, the
        startup / failsafe sequence."""
        now = time.monotonic()
        self._heartbeat(now)
        self._request_streams(now)
        cmd, event = self.mission.step(self.v, now)
        if event == Event.LINK_LOST:
            self.counters["link_losses"] += 1
            self.note("link lost")
            self._forget()
            self.mission.phase = Phase.LINK_LOST
            return
        if event == Event.MISSION:
            self.rt.reset_memory()
            self.note("mission")
        elif event == Event.FAILSAFE:
            self.counters["failsafes"] += 1
            self.note(f"autopilot took over (mode {self.v.mode}): following it")
        elif event == Event.RESUME:
            self.counters["resumes"] += 1
        elif event == Event.OPERATOR:
            self.counters["operator_takeovers"] += 1
            self.note(f"operator took the vehicle (mode {self.v.mode}): waiting for GUIDED")
        elif event == Event.HANDED_BACK:
            self.note("operator handed the vehicle back (GUIDED)")
        if cmd is not None:
            p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
            self._send(self.m.MAVLink_command_long_message(self.cfg.sysid, 1, getattr(self.m, cmd.command), 0, *p))
            self.mission.sent(cmd, now)
            self.counters["commands_sent"] += 1

    def decide(self, slot: int, now_s: float) -> None:
        if not self.mission.flying(self.v) or slot <= self.v.decided_slot:
            return
        start = time.perf_counter_ns()
        if slot < self.sc.uav.takeoff_slots:
            # the mission's plan starts the fleet at that slot (a ground launch plans for its takeoff): a
            # vehicle at H sooner holds over its start until then, so the joins keep their planned timing
            here = np.array(self.sc.uav.start_positions_m[self.cfg.sysid - 1], dtype=np.float64)
            cmd = Command(slot, "hold", here, self.sc.uav.altitude_m, None, "takeoff")
        else:
            cmd = self.rt.decide(now_s, slot)
        self.v.decided_slot = slot
        if cmd.target_m is not None:
            self._target(cmd)
        self.latency_us.append((time.perf_counter_ns() - start) / 1000.0)
        if self.log:
            bf = self.v.battery_fraction
            self.log.write(
                json.dumps(
                    {
                        "slot": slot,
                        "t_s": now_s,
                        "kind": cmd.kind,
                        "action": cmd.action,
                        "reason": cmd.reason,
                        "target_m": None if cmd.target_m is None else [round(float(v), 4) for v in cmd.target_m],
                        "battery_fraction": None if math.isnan(bf) else round(bf, 4),
                        "latency_us": round(self.latency_us[-1], 1),
                    }
                    | ({"decided": cmd.decided} if cmd.decided else {})
                )
                + "\n"
            )

    def _target(self, cmd: Command) -> None:
        if cmd.target_m is None:
            return
        x_east, y_north = float(cmd.target_m[0]), float(cmd.target_m[1])
        stamp = int(round(cmd.slot * self.sc.time.slot_s * 1000))
        self._send(
            self.m.MAVLink_set_position_target_local_ned_message(
                stamp,
                self.cfg.sysid,
                1,
                self.m.MAV_FRAME_LOCAL_NED,
                POSITION_ONLY_MASK,
                y_north,
                x_east,
                -cmd.altitude_m,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )
        self.counters["targets_sent"] += 1

    def status(self) -> dict:
        lat = np.array(self.latency_us) if self.latency_us else np.zeros(1)
        bf = self.v.battery_fraction
        return {
            "sysid": self.cfg.sysid,
            "phase": self.phase.value,
            "signing": bool(self.cfg.mavlink_key),
            "orphaned": self.orphaned,
            "mode": self.v.mode,
            "slot": self.v.decided_slot,
            "battery_fraction": None if math.isnan(bf) else round(bf, 4),
            "decision_latency_us": {
                "p50": round(float(np.percentile(lat, 50)), 1),
                "p99": round(float(np.percentile(lat, 99)), 1),
                "samples": len(self.latency_us),
            },
            **self.counters,
            "inbox": self.tx.inbox_counters() if self.tx is not None else {},
            "runtime": self.rt.status(),
            "jit": jit.current_mode(),
            "numba_loaded": jit.numba_loaded(),
            "teammate_feed": dict(self.feed.counters) if self.feed is not None else None,
            # the process's peak, shared by the runtimes it runs
            "peak_rss_mb": peak_rss_mb(),
            "runtimes_in_process": self.runtimes_in_process,
        }

    def close(self) -> None:
        if self.log:
            self.log.close()


def run(cfg: RuntimeProcessConfig, stop: threading.Event | None = None) -> list[dict]:
    """Fly until the episode ends (world clock), `stop` is set or max_wall_s passes; returns the
    status of each runtime (one per vehicle of `cfg.vehicles()`)."""
    cfg.validate()
    jit.use(cfg.jit_mode())  # process-wide, before the first kernel runs (the runtime's warm-up)
    if cfg.jit == "auto" and cfg.plans_at_start() and not jit.numba_installed():
        print(
            f"lbdsil runtime {cfg.sysid}: numba is not installed: planning at start runs as plain Python "
            "(minutes for a fleet tour); plan off the vehicle (lbdsil plan) and pass --plan",
            file=sys.stderr,
        )
    stop = stop or threading.Event()
    started = time.monotonic()
    warn_exposure(f"lbdsil runtime {cfg.sysid}", cfg.endpoints(), cfg.mavlink_key)
    if cfg.mavlink:
        udp = UdpTransport(cfg.mavlink, cfg.sysid)
        try:
            return _loop(cfg, _pilots(cfg, udp, "vehicle"), udp, stop, started)
        finally:
            udp.close()
    with zenoh.open(cfg.link.zenoh_config()) as session:
        key = cfg.signing_key()
        transport = ZenohTransport(session, cfg.link, cfg.vehicles(), cfg.teammates, key)
        try:
            return _loop(cfg, _pilots(cfg, transport, "world"), transport, stop, started)
        finally:
            transport.close()


def _pilots(cfg: RuntimeProcessConfig, transport: ZenohTransport | UdpTransport, clock: str) -> dict[int, Pilot]:
    m = dialect.load()
    # the teammates' frames are checked with the session key like every frame, once for all runtimes
    key = cfg.signing_key()
    window = ReplayWindow()  # one per process: a frame taken on one key is a replay on all
    feed = TeammateFeed(m, Verifier(key, window) if key else None, fleet_copies=cfg.teammates == "fleet")
    n = len(cfg.vehicles())
    return {k: Pilot(cfg.for_vehicle(k), VehicleChannel(transport, k), clock, feed, n, window) for k in cfg.vehicles()}


def _loop(
    cfg: RuntimeProcessConfig,
    pilots: dict[int, Pilot],
    transport: ZenohTransport | UdpTransport,
    stop: threading.Event,
    started: float,
) -> list[dict]:
    last_status = 0.0
    heard = time.monotonic()
    orphan_s = 0.0 if cfg.keep_running else cfg.orphan_timeout_s
    feed = next(iter(pilots.values())).feed
    if feed is None:
        raise RuntimeError("the runtimes of a process share one teammate feed; none was made")
    share_own = transport.own_is_teammates and len(pilots) > 1
    try:
        while not stop.is_set() and not (not cfg.keep_running and all(p.ended for p in pilots.values())):
            if cfg.max_wall_s and time.monotonic() - started > cfg.max_wall_s:
                break
            if orphan_s and time.monotonic() - heard > orphan_s:
                for p in pilots.values():
                    p.orphaned = True
                    p.note(f"nothing from the world for {orphan_s:g} s: session gone, exiting")
                print(f"lbdsil runtime {cfg.sysid}: nothing from the world for {orphan_s:g} s: exiting", file=sys.stderr)
                break
            events = transport.receive(RECEIVE_BATCH)
            for kind, sysid, item in events:
                if kind == "tick":
                    if item is not None:  # only what is believed keeps the world alive: junk on the key does not
                        heard = time.monotonic()
                    for p in pilots.values():
                        p.handle_tick(item)  # type: ignore[arg-type]
                    continue
                if kind == "own":
                    msgs = pilots[sysid].handle_sample(item)  # type: ignore[arg-type]
                    if share_own:  # whole telemetry: a vehicle's stream is its teammates' input too
                        for k, p in pilots.items():
                            if k != sysid:
                                p.telemetry.handle_teammates(msgs)
                else:  # parsed once for every runtime of the process
                    msgs = feed.parse(item, sysid)  # type: ignore[arg-type]
                    for p in pilots.values():
                        p.telemetry.handle_teammates(msgs)
                if msgs:  # frames that parsed and, in a signed session, verified
                    heard = time.monotonic()
            for p in pilots.values():
                p.step()
                p.poll()
            now = time.monotonic()
            if now - last_status > 0.25:  # also tells the world (start gate) that we are here
                for p in pilots.values():
                    p.tx.status(p.status())
                last_status = now
            if not events:
                time.sleep(0.0005)
        return [p.status() for p in pilots.values()]
    finally:
        for k, p in pilots.items():
            try:
                p.tx.status(p.status() | {"phase": Phase.STOPPED.value})
            except Exception:  # a session already closed: the status goes to stderr below anyway
                log.debug("runtime %d: the last status was not published", k, exc_info=True)
            p.close()
            print(f"lbdsil runtime {k}: {json.dumps(p.status())}", file=sys.stderr)
