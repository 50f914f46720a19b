"""The policy-runtime process: the `PolicyRuntime` of one UAV (or several) behind a MAVLink link.

Transports: Zenoh (the SIL session's keys, the world's clock drives the decisions) or MAVLink over
UDP (`--mavlink udpin:HOST:PORT`, a real autopilot, ArduPilot/PX4 SITL or the world's GCS bridge;
decisions follow the vehicle's own time_boot_ms). Either way one `Pilot` (`policy_runtime.pilot`)
per vehicle flies the startup, mission and failsafe sequence.

Telemetry in (decoded by `policy_runtime.telemetry`): own LOCAL_POSITION_NED,
LBDSIL_ENERGY_STATUS (BATTERY_STATUS if absent), sensor beacons; teammates' LOCAL_POSITION_NED,
energy, heartbeat and guided target, from their `mav/fleet` keys (`--teammates fleet`, a few
frames per teammate and slot) or their whole streams (`--teammates telemetry`). A bad frame is
counted, never fatal. This module owns the process's loop: the transport, the wall clock, the
status reports and the end.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import sys
import threading
import time

import zenoh

from fleet_brain.mission import MissionPlanner
from wire import dialect
from wire.addresses import parse_udp
from wire.json_seal import JsonSeal
from wire.link import JSON_ENCODING, FrameLink, Inbox, LinkConfig
from wire.signing import ReplayWindow, Verifier, first_frame_signed, warn_exposure
from world_model import jit

from .mission import Phase
from .pilot import Pilot
from .process_config import RuntimeProcessConfig
from .telemetry import TeammateFeed

log = logging.getLogger(__name__)

RECEIVE_BATCH = 256
"""Samples a process takes in per pass of its loop: between passes every runtime steps (its
heartbeat, the startup and failsafe sequence) and decides, so a process behind its input falls
behind in telemetry, not silent to its autopilots (whose companion-loss failsafe would fire)."""
MAX_CLOCK_SAMPLE_BYTES = 4096

LinkEvent = tuple[str, int, object]
"""("own", sysid, bytes): a sample of vehicle sysid's own stream, for its runtime; ("mates", sysid,
bytes): frames of vehicle sysid for its teammates' runtimes; ("tick", 0, dict | None): the clock."""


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


def run(cfg: RuntimeProcessConfig, stop: threading.Event | None = None, planner: MissionPlanner | None = None) -> list[dict]:
    """Fly until the episode ends (world clock), `stop` is set or max_wall_s passes; returns the
    status of each runtime (one per vehicle of `cfg.vehicles()`). `planner`: plans the mission at
    the start when `cfg.plan` names no plan file (`lbdsil runtime` hands `planning.mission.
    SearchPlanner` in; the runtime never imports the search)."""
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
            return _loop(cfg, _pilots(cfg, udp, "vehicle", planner), udp, stop, started)
        finally:
            udp.close()
    with zenoh.open(cfg.link.zenoh_config()) as session:
        key = cfg.signing_key()
        transport = ZenohTransport(session, cfg.link, cfg.vehicles(), cfg.teammates, key)
        try:
            return _loop(cfg, _pilots(cfg, transport, "world", planner), transport, stop, started)
        finally:
            transport.close()


def _pilots(
    cfg: RuntimeProcessConfig, transport: ZenohTransport | UdpTransport, clock: str, planner: MissionPlanner | None
) -> dict[int, Pilot]:
    m = dialect.load()
    # the teammates' frames are checked with the session key like every frame, once for all runtimes
    key = cfg.signing_key()
    window = ReplayWindow()  # one per process: a frame taken on one key is a replay on all
    feed = TeammateFeed(m, Verifier(key, window) if key else None, fleet_copies=cfg.teammates == "fleet")
    n = len(cfg.vehicles())
    return {k: Pilot(cfg.for_vehicle(k), VehicleChannel(transport, k), clock, feed, n, window, planner) for k in cfg.vehicles()}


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
                        p.handle_tick(item)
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
