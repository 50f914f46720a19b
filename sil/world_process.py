"""The world-model process: runs a `World` against a Zenoh session, paces the clock, records a .tlog.

Clock modes: `lockstep` (a slot runs once every live vehicle at altitude has sent its target for
it, or after `lockstep_timeout_s`), `realtime`, and `x<k>` (k times faster than real time).
Outgoing vehicle traffic can be impaired (drop, latency, jitter; seeded). Every frame in either
direction goes to the .tlog (8-byte big-endian microsecond timestamp + frame, as pymavlink
writes and mavlogdump.py reads them). A bad sample never stops the loop.
"""

from __future__ import annotations

import heapq
import json
import os
import re
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from wire import dialect
from wire.addresses import parse_clock, parse_udp
from wire.frames import new_parser, parse_sample
from wire.link import JSON_ENCODING, FrameLink, Inbox, LinkConfig
from wire.signing import Signer, Verifier, check_exposure, load_key, warn_exposure
from world_model.scenario import ScenarioRef, check_number

from .world import World, WorldConfig

_SYSID_RE = re.compile(r"/uav/(\d+)/mav/in$")
_RUNTIME_RE = re.compile(r"/runtime/(\d+)/status$")



class GcsBridge:
    """MAVLink over UDP to one ground station: vehicle frames out, GCS datagrams in. Only datagrams
    from the configured peer (HOST:PORT) are handed on unless `accept_any`: the socket listens on
    every interface for a remote GCS, and anyone could otherwise command the vehicles through it.
    With a GCS `key`, only frames signed with it are handed on (`verified`: the vehicles need not
    check them again) and every frame sent to the GCS is signed with it."""

    def __init__(self, target: str, accept_any: bool = False, key: bytes | None = None):
        self.addr = parse_udp(target, "gcs")
        host = self.addr[0]
        try:
            self.peer = (socket.gethostbyname(host), self.addr[1])   # as recvfrom reports the sender
        except OSError:          # not resolvable (yet): compare with the name as given
            self.peer = self.addr
        self.accept_any = accept_any
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = self.received = self.errors = self.rejected_peer = self.bad_frames = 0
        self.signer: Signer | None = None
        self.verifier: Verifier | None = None
        if key is not None:
            self.m = dialect.load()
            self.parser = new_parser(self.m)
            self.signer, self.verifier = Signer(self.m, key), Verifier(key)

    @property
    def verified(self) -> bool:
        return self.verifier is not None

    @property
    def port(self) -> int:
        """The bridge's own UDP port (where the GCS's replies must come from its peer address)."""
        return self.sock.getsockname()[1]

    def send(self, frame: bytes) -> None:
        if self.signer is not None:
            frame = self.signer.sign(frame)
        try:
            self.sock.sendto(frame, self.addr)
            self.sent += 1
        except OSError:           # no GCS listening yet: keep running
            self.errors += 1

    def receive(self) -> list[bytes]:
        out = []
        while True:
            try:
                data, sender = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                self.errors += 1
                return out
            if not self.accept_any and sender[:2] != self.peer:
                self.rejected_peer += 1
                continue
            self.received += 1
            if self.verifier is not None:     # keep only the frames signed with the GCS key
                msgs, bad = parse_sample(self.parser, self.m, data, self.verifier)
                self.bad_frames += bad
                data = b"".join(bytes(msg.get_msgbuf()) for msg in msgs)
                if not data:
                    continue
            out.append(data)

    def summary(self) -> dict:
        doc = {"sent": self.sent, "received": self.received, "errors": self.errors, "rejected_peer": self.rejected_peer}
        if self.verifier is not None:
            doc |= {"signing": True, "bad_frames": self.bad_frames, **self.verifier.rejected.as_dict()}
        return doc

    def close(self) -> None:
        self.sock.close()


@dataclass(frozen=True)
class WorldProcessConfig:
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Zenoh session and keys."""
    clock: str = "lockstep"
    """lockstep, realtime or x<k>."""
    lockstep_timeout_s: float = 2.0
    """Lockstep: wall seconds to wait for missing targets before running the slot anyway."""
    duration_s: float = 0.0
    """Stop after this much simulated time (0 = at the episode end)."""
    airborne: bool = False
    """Start every vehicle armed in GUIDED at the mission altitude (the batched env's t = 0)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Sub-steps, noise and autopilot settings."""
    drop_rate: float = 0.0
    """Fraction of outgoing vehicle frames dropped."""
    latency_s: float = 0.0
    """Extra wall-clock delay of outgoing vehicle frames."""
    jitter_s: float = 0.0
    """Uniform jitter added to that delay."""
    tlog: str = ""
    """Path of the telemetry log ('' = none)."""
    gcs: str = ""
    """Ground-station bridge 'udp:HOST:PORT': all vehicle traffic is sent there as MAVLink over UDP,
    and what comes back is handed to the vehicles ('' = none)."""
    wait_for: tuple[int, ...] = field(default=(), metadata={"metavar": "SYSIDS"})
    """System ids of policy runtimes to wait for (their status key) before the first slot, so
    that none of them misses the start; the launcher passes every UAV."""
    start_timeout_s: float = 60.0
    """Give up waiting for `wait_for` after this many wall seconds and start anyway."""
    summary: str = ""
    """Write the summary (with the trajectory) as JSON to this path at the end ('' = none)."""
    mavlink_key: str = ""
    """MAVLink2 signing key file (32 raw bytes or 64 hex digits, mode 0600): every frame the world
    sends is signed, and the vehicles accept only frames signed with it ('' = no signing)."""
    insecure: bool = False
    """Allow unsigned MAVLink (no --mavlink-key) on a non-loopback endpoint (still warned about)."""
    gcs_accept_any: bool = False
    """GCS bridge: hand on datagrams from any sender, not only from the --gcs HOST:PORT."""
    gcs_key: str = ""
    """GCS bridge: key file of the GCS (MAVProxy: SHA-256 of its signing passphrase). Only GCS
    frames signed with it reach the vehicles, and what the bridge sends the GCS is signed with it
    ('' = GCS frames are checked like any other, with --mavlink-key if given)."""

    def validate(self) -> "WorldProcessConfig":
        parse_clock(self.clock)
        self.scenario.validate()
        self.link.validate()
        check_exposure(self.link.listen + self.link.connect, self.mavlink_key, self.insecure)
        if self.mavlink_key:
            load_key(self.mavlink_key)       # a missing, open or malformed key fails here, not mid-run
        self.world.validate()
        if self.gcs:
            parse_udp(self.gcs, "gcs")
        if self.gcs_key:
            if not self.gcs:
                raise ValueError("gcs_key needs a GCS bridge (--gcs udp:HOST:PORT)")
            load_key(self.gcs_key)
        check_number("start_timeout_s", self.start_timeout_s, 0, low_open=True)
        check_number("lockstep_timeout_s", self.lockstep_timeout_s, 0, low_open=True)
        check_number("duration_s", self.duration_s, 0)
        check_number("drop_rate", self.drop_rate, 0, 1)
        if self.drop_rate == 1:
            raise ValueError("drop_rate = 1: must be < 1 (every frame lost)")
        check_number("latency_s", self.latency_s, 0)
        check_number("jitter_s", self.jitter_s, 0)
        return self


class TlogWriter:
    def __init__(self, path: str, start_wall_s: float):
        self.f = open(path, "ab") if path else None
        self.start_us = int(start_wall_s * 1e6)
        self.frames = 0

    def write(self, sim_s: float, frame: bytes) -> None:
        if self.f is not None:
            self.f.write(struct.pack(">Q", self.start_us + int(sim_s * 1e6)) + frame)
            self.frames += 1

    def close(self) -> None:
        if self.f is not None:
            self.f.close()


def run(cfg: WorldProcessConfig, stop: threading.Event | None = None) -> dict:
    """Run the world until the episode (or duration) ends or `stop` is set; returns a summary."""
    cfg.validate()
    scenario = cfg.scenario.load()
    world = World(scenario, cfg.world, airborne=cfg.airborne)
    if cfg.mavlink_key:
        world.mav.enable_signing(load_key(cfg.mavlink_key))
    else:
        warn_exposure("lbdsil world", cfg.link.listen + cfg.link.connect, cfg.mavlink_key)
    speed = parse_clock(cfg.clock)
    stop = stop or threading.Event()
    end_s = cfg.duration_s or scenario.time.episode_slots * scenario.time.slot_s
    start_wall = time.time()
    tlog = TlogWriter(cfg.tlog, start_wall)
    stats = {"frames_in": 0, "frames_out": 0, "samples_out": 0, "dropped": 0, "bad_samples": 0,
             "lockstep_timeouts": 0, "handler_errors": 0}
    gcs = GcsBridge(cfg.gcs, cfg.gcs_accept_any, load_key(cfg.gcs_key) if cfg.gcs_key else None) if cfg.gcs else None
    with zenoh.open(cfg.link.zenoh_config()) as session:
        link = FrameLink(session, cfg.link)
        out = Outbox(link, cfg, tlog, gcs, stats)
        inbox = Inbox()
        link.subscribe(cfg.link.key("uav", "*", "mav", "in"), inbox)
        status_inbox = Inbox()
        link.subscribe(cfg.link.key("runtime", "*", "status"), status_inbox)
        stats["runtimes_missing_at_start"] = _wait_for_runtimes(cfg, status_inbox, stop)
        wait_since = None
        clock_wall: dict[int, float] = {}   # slot -> wall time its clock tick went out
        target_delay_s: list[float] = []

        runtime_status: dict[str, dict] = {}

        def tick() -> None:
            """Clock and metrics of the slot that starts now (after the slot's frames). The metrics
            carry the runtimes' latest status too: a peer that only connects to the world (the
            launcher's view) does not hear the runtimes directly."""
            clock_wall[world.slot] = time.monotonic()
            link.publish(cfg.link.key("clock"), json.dumps(
                {"slot": world.slot, "sim_time_s": world.now_s, "clock": cfg.clock}).encode(), JSON_ENCODING)
            for key, data in status_inbox.drain():
                m = _RUNTIME_RE.search(key)
                try:
                    doc = json.loads(data)
                except ValueError:
                    continue
                if m and isinstance(doc, dict):
                    runtime_status[m.group(1)] = {k: doc.get(k) for k in (
                        "phase", "slot", "targets_sent", "resets", "rejected_unsigned", "rejected_bad_signature",
                        "rejected_replay")}
            link.publish(cfg.link.key("metrics"), json.dumps(world.metrics() | {"runtimes": runtime_status}).encode(),
                         JSON_ENCODING)

        def deliver(u: int, data: bytes, verified: bool = False) -> None:
            before = world.mav.last_target_ms[u]
            try:
                replies = world.receive(u, data, verified)
            except Exception:   # a message no check foresaw must not stop the world
                stats["handler_errors"] += 1
                return
            if world.mav.last_target_ms[u] != before and world.mav.last_target_ms[u] == world.slot_stamp_ms() \
                    and world.slot in clock_wall:   # the slot's waypoint: how long after its tick
                target_delay_s.append(time.monotonic() - clock_wall[world.slot])
            for reply in replies:
                out.queue(u, reply, world.now_s)

        def serve_incoming() -> None:
            for data in gcs.receive() if gcs else ():
                tlog.write(world.now_s, data)
                for u in range(world.model.n_uav):   # each vehicle drops what is not for it
                    deliver(u, data, gcs.verified)
            for key, data in inbox.drain():
                m = _SYSID_RE.search(key)
                u = int(m.group(1)) - 1 if m else -1
                if not 0 <= u < world.model.n_uav:
                    stats["bad_samples"] += 1
                    continue
                stats["frames_in"] += 1
                tlog.write(world.now_s, data)
                deliver(u, data)
            out.commit()

        for u, frames in world.snapshot().items():   # the start state, then the first tick
            for frame in frames:
                out.queue(u, frame, world.now_s)
        out.commit()
        tick()
        out.flush()
        t0 = time.monotonic()
        try:
            last_report, reported = time.monotonic(), 0
            while not stop.is_set() and world.now_s < end_s - 1e-9 and not world.done:
                serve_incoming()
                if time.monotonic() - last_report > 5.0:     # bad input: one line per 5 s at most
                    bad = stats["bad_samples"] + world.mav.rejections().total() + sum(
                        lk.stats.bad_frames + lk.stats.foreign + lk.stats.rejected_commands for lk in world.mav.links)
                    if bad > reported:
                        print(f"lbdsil world: {bad - reported} bad or rejected MAVLink inputs in the last 5 s "
                              f"({bad} in all)", file=sys.stderr)
                        reported = bad
                    last_report = time.monotonic()
                if speed == 0.0 and world.substep == 0 and world.waiting_for():
                    wait_since = wait_since or time.monotonic()
                    if time.monotonic() - wait_since < cfg.lockstep_timeout_s:
                        out.flush()
                        time.sleep(0.0005)
                        continue
                    stats["lockstep_timeouts"] += 1
                wait_since = None
                for u, frames in world.step().items():
                    for frame in frames:
                        out.queue(u, frame, world.now_s)
                out.commit()
                if world.substep == 0:
                    tick()
                out.flush()
                # free-running: wait for the wall clock, answering commands meanwhile (low round trip)
                while speed > 0 and not stop.is_set():
                    ahead = world.now_s / speed - (time.monotonic() - t0)
                    if ahead <= 0:
                        break
                    time.sleep(min(ahead, 0.0005))
                    serve_incoming()
                    out.flush()
        finally:
            out.flush(everything=True)
            link.close()
            tlog.close()
            if gcs is not None:
                gcs.close()
    wall = time.time() - start_wall
    delays = np.array(target_delay_s) * 1e6
    summary = {"slots": world.slot, "sim_time_s": world.now_s, "wall_time_s": wall,
               "real_time_factor": world.now_s / wall if wall > 0 else float("inf"),
               **world.episode_stats().to_dict(),
               "events": [{"sysid": u + 1, "text": text} for u, text in world.events],
               "command_latency_us": {"p50": float(np.percentile(delays, 50)) if len(delays) else None,
                                      "p99": float(np.percentile(delays, 99)) if len(delays) else None,
                                      "samples": int(len(delays))},
               "tlog_frames": tlog.frames,
               "inbox": {"mav_in": inbox.counters(), "runtime_status": status_inbox.counters()},
               "link": {u + 1: vars(lk.stats) for u, lk in enumerate(world.mav.links)},
               "gcs": gcs.summary() if gcs else None, **stats,
               "security": {"signing": world.mav.signing, **world.mav.rejections().as_dict()},
               "trajectory_m": np.array(world.trajectory_m).round(6).tolist()}
    if cfg.summary:
        _write_json(cfg.summary, summary)
    return summary


def _write_json(path: str, data: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)   # a reader never sees half a summary


def _wait_for_runtimes(cfg: WorldProcessConfig, inbox: Inbox, stop: threading.Event) -> list[int]:
    """Block until every sysid in cfg.wait_for has published its status (or the timeout); returns
    the ones still missing."""
    missing = set(cfg.wait_for)
    deadline = time.monotonic() + cfg.start_timeout_s
    while missing and not stop.is_set() and time.monotonic() < deadline:
        for key, _ in inbox.drain():
            m = _RUNTIME_RE.search(key)
            if m:
                missing.discard(int(m.group(1)))
        time.sleep(0.01)
    if missing:
        print(f"lbdsil world: starting without runtimes {sorted(missing)} (none heard within "
              f"{cfg.start_timeout_s:g} s)", file=sys.stderr)
    return sorted(missing)


class Outbox:
    """Outgoing vehicle traffic: every frame to the .tlog and the GCS as it is; on the link, the
    frames a vehicle produced in one step travel as one sample (fewer, larger samples), after the
    configured loss (per frame) and delay (per sample)."""

    def __init__(self, link: FrameLink, cfg: WorldProcessConfig, tlog: TlogWriter, gcs: GcsBridge | None,
                 stats: dict):
        self.link, self.cfg, self.tlog, self.gcs, self.stats = link, cfg, tlog, gcs, stats
        self.rng = np.random.default_rng(cfg.world.seed + 1)
        self.pending: dict[int, list[bytes]] = {}
        self.delayed: list[tuple[float, int, str, bytes, int]] = []
        self.seq = 0
        # signed frames must arrive in order (a receiver drops an older timestamp as a replay), so
        # with signing a vehicle's delayed samples keep their order, as on a real radio link
        self.fifo = bool(cfg.mavlink_key)
        self.last_release: dict[str, float] = {}

    def queue(self, u: int, frame: bytes, sim_s: float) -> None:
        self.tlog.write(sim_s, frame)
        if self.gcs is not None:
            self.gcs.send(frame)   # the ground station sees the unimpaired stream
        if self.cfg.drop_rate and self.rng.random() < self.cfg.drop_rate:
            self.stats["dropped"] += 1
            return
        self.pending.setdefault(u, []).append(frame)

    def commit(self) -> None:
        """Turn what each vehicle queued into one sample, sent now or after the configured delay."""
        for u, frames in self.pending.items():
            if not frames:
                continue
            key, payload = self.cfg.link.vehicle_out(u + 1), b"".join(frames)
            if self.cfg.latency_s or self.cfg.jitter_s:
                release = time.monotonic() + self.cfg.latency_s + self.rng.uniform(0.0, self.cfg.jitter_s)
                if self.fifo:
                    release = self.last_release[key] = max(release, self.last_release.get(key, 0.0))
                heapq.heappush(self.delayed, (release, self.seq, key, payload, len(frames)))
                self.seq += 1
            else:
                self._publish(key, payload, len(frames))
        self.pending.clear()

    def flush(self, everything: bool = False) -> None:
        """Publish delayed samples that are due (all of them if `everything`)."""
        if everything:
            self.commit()
        now = time.monotonic()
        while self.delayed and (everything or self.delayed[0][0] <= now):
            _, _, key, payload, n = heapq.heappop(self.delayed)
            self._publish(key, payload, n)

    def _publish(self, key: str, payload: bytes, n_frames: int) -> None:
        self.link.publish(key, payload)
        self.stats["frames_out"] += n_frames
        self.stats["samples_out"] += 1
