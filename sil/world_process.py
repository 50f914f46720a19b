"""The world-model process: runs a `World` against a Zenoh session, paces the clock, records a .tlog.

Clock modes: `lockstep` (a slot runs once every live vehicle at altitude has sent its target for
it, or after `lockstep_timeout_s`), `realtime`, and `x<k>` (k times faster than real time).
Outgoing vehicle traffic can be impaired (drop, latency, jitter; seeded). Every frame that parsed,
in either direction, goes to the .tlog (sil/recordings.py: 8-byte big-endian microsecond timestamp +
frame, as pymavlink writes and mavlogdump.py reads them); input that did not parse goes to a bounded
rejected.log next to it. A bad sample never stops the loop, and a flood of them cannot stall the
clock: each pass of the loop parses incoming samples only within a time budget (`_pass_budget_s`;
in a free-running clock also the idle time until the next sub-step is due), and what is left waits
in the bounded inbox. Every sample is accounted for in the summary's `inbox.mav_in`:
received = parsed + rejected (by cause) + dropped_full + dropped_oversize + queued.
A file that cannot be written (disk full, read-only, not a directory) ends the run with
`RecordingError` naming the path, after saving what it can.
"""

from __future__ import annotations

import copy
import itertools
import logging
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from wire.addresses import parse_clock, parse_udp
from wire.ardupilot import MAX_VEHICLES
from wire.frames import Intake, fleet_state_ids
from wire.json_seal import JsonSeal
from wire.link import JSON_ENCODING, FrameLink, Inbox, LinkConfig
from wire.signing import (
    check_exposure,
    check_session_nonce,
    first_frame_signed,
    is_loopback_host,
    load_key,
    session_key,
    warn_exposure,
)
from world_model import advance_slot
from world_model.checks import check_number
from world_model.scenario import ScenarioRef

from .arducopter import ArduCopterConfig, SitlError
from .gcs_bridge import GcsBridge
from .outbox import Outbox
from .recordings import MetricsLog, RecordingError, RejectedLog, TlogWriter, check_writable, write_json_atomic
from .sitl_world import SitlWorld
from .view import view_layout
from .world import World, WorldConfig
from .world_counters import Ledger, WorldCounters

log = logging.getLogger(__name__)


MAV_IN_MAX_SAMPLE_BYTES = 64 * 1024
"""Largest sample accepted on mav/in (a UDP datagram's size): parsing one costs at most ~25 ms even
when it is crafted to be slow, so no single sample can hold the clock up for long."""
MAV_IN_MAX_BYTES = 4 << 20
MAV_IN_MAXLEN = 4096
"""mav/in holds at most this many samples and bytes while the loop is busy (then the oldest go)."""
STATUS_MAX_SAMPLE_BYTES = 16 * 1024
STATUS_PER_TICK = 64
"""Runtime status samples read per clock tick (the rest wait for the next tick)."""
GCS_DATAGRAMS_PER_PASS = 64
LOCKSTEP_PASS_BUDGET_S = 0.005
"""Lockstep: wall time one pass of the loop may spend parsing input (it then checks the slot)."""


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
    """Path of the telemetry log ('' = none): every frame that parsed, in and out."""
    metrics_log: str = ""
    """Path of the metrics recording ('' = none): a header line (the area, LBDs and fleet size),
    then each slot's metrics document as published, one JSON line each (`lbdsil view` replays it)."""
    rejected_log: str = ""
    """Where input that did not parse is logged, one line per sample, at most 4 MB ('' = rejected.log
    next to the tlog; none without a tlog)."""
    gcs: str = ""
    """Ground-station bridge 'udpout:HOST:PORT': all vehicle traffic is sent there as MAVLink over UDP,
    and what comes back is handed to the vehicles ('' = none)."""
    wait_for: tuple[int, ...] = field(default=(), metadata={"metavar": "SYSIDS"})
    """System ids of policy runtimes to wait for (their status key) before the first slot, so
    that none of them misses the start; the launcher passes every UAV. In lockstep, t = 0 also waits
    (up to lockstep_timeout_s) until each of their vehicles on the ground has its takeoff under way."""
    start_timeout_s: float = 60.0
    """Give up waiting for `wait_for` after this many wall seconds and start anyway."""
    summary: str = ""
    """Write the summary (with the trajectory) as JSON to this path at the end ('' = none)."""
    mavlink_key: str = ""
    """MAVLink2 signing key file (32 raw bytes or 64 hex digits, mode 0600): every frame the world
    sends is signed, and the vehicles accept only frames signed with it ('' = no signing)."""
    session_nonce: str = ""
    """32 hex digits given by the launcher: the session's signing key is derived from the key file
    and this nonce (`wire.signing.session_key`), so frames of another session never verify ('' = the
    key file's key as it is, for processes started by hand)."""
    insecure: bool = False
    """Allow unsigned MAVLink (no --mavlink-key) on a non-loopback endpoint (still warned about)."""
    gcs_accept_any: bool = False
    """GCS bridge: hand on datagrams from any sender, not only from the --gcs HOST:PORT."""
    gcs_key: str = ""
    """GCS bridge: key file of the GCS (MAVProxy: SHA-256 of its signing passphrase). Only GCS
    frames signed with it reach the vehicles, and what the bridge sends the GCS is signed with it
    ('' = GCS frames are checked like any other, with --mavlink-key if given)."""
    gcs_beacons: bool = False
    """GCS bridge: send the ground station the lbdsil messages too (LBDSIL_SENSOR_BEACON, most of the
    vehicles' traffic, and the charging and energy reports: ids no ground station knows; a runtime
    flying over `--mavlink udpin:` through the bridge needs them; the Zenoh runtimes always get them)."""
    gcs_unsigned: bool = False
    """GCS bridge: in a signed session, hand the vehicles the ground station's unsigned frames as
    trusted (a local MAVSDK or QGroundControl cannot sign). Only for a GCS on loopback, refused for
    any other address, and counted in the summary (`gcs.unsigned_trusted`)."""
    vehicles: ArduCopterConfig = field(default_factory=ArduCopterConfig)
    """What flies the UAVs: the emulated autopilot or real ArduCopter SITL processes (sil/arducopter.py)."""
    sitl_dir: str = ""
    """ArduCopter: where each SITL's scratch directory (eeprom, logs, its output) goes ('' = sitl/ next to
    the summary or tlog, else a temporary directory)."""

    def signing_key(self) -> bytes | None:
        """The session's MAVLink signing key (None: no signing)."""
        return session_key(load_key(self.mavlink_key), self.session_nonce) if self.mavlink_key else None

    def validate(self) -> WorldProcessConfig:
        parse_clock(self.clock)
        self.vehicles.validate()
        if self.vehicles.arducopter and parse_clock(self.clock) == 0.0:
            raise ValueError(
                "clock lockstep is not available with --autopilot arducopter: ArduPilot's physics keeps "
                "its own time (use --clock realtime or x<k>)"
            )
        if self.vehicles.arducopter and self.airborne:
            raise ValueError(
                "airborne is not available with --autopilot arducopter: a real ArduCopter starts on the "
                "ground (its runtime arms it and takes off)"
            )
        self.scenario.validate()
        dynamics = self.scenario.load().dynamics.model
        if self.vehicles.arducopter and dynamics != "kinematic":
            raise ValueError(
                f"dynamics.model = {dynamics!r} models the emulated autopilot: with --autopilot "
                "arducopter, ArduCopter's own physics flies the vehicles"
            )
        self.link.validate()
        check_exposure(self.link.listen + self.link.connect, self.mavlink_key, self.insecure)
        if self.mavlink_key:
            load_key(self.mavlink_key)  # a missing, open or malformed key fails here, not mid-run
        check_session_nonce(self.session_nonce)
        self.world.validate()
        if self.gcs:
            parse_udp(self.gcs, "gcs", "udpout")
        if self.gcs_key:
            if not self.gcs:
                raise ValueError("gcs_key needs a GCS bridge (--gcs udpout:HOST:PORT)")
            load_key(self.gcs_key)
        if self.gcs_unsigned:
            if not self.gcs or self.gcs_key:
                raise ValueError("gcs_unsigned needs a GCS bridge (--gcs udpout:HOST:PORT) and no --gcs-key")
            if not is_loopback_host(parse_udp(self.gcs, "gcs", "udpout")[0]) or self.gcs_accept_any:
                raise ValueError(
                    f"gcs_unsigned: the GCS {self.gcs} is not on loopback (or --gcs-accept-any is "
                    "given): unsigned commands are trusted only from this host's own ground station"
                )
        check_number("start_timeout_s", self.start_timeout_s, 0, low_open=True)
        check_number("lockstep_timeout_s", self.lockstep_timeout_s, 0, low_open=True)
        check_number("duration_s", self.duration_s, 0)
        check_number("drop_rate", self.drop_rate, 0, 1)
        if self.drop_rate == 1:
            raise ValueError("drop_rate = 1: must be < 1 (every frame lost)")
        check_number("latency_s", self.latency_s, 0)
        check_number("jitter_s", self.jitter_s, 0)
        return self


def _pass_budget_s(speed: float, substep_s: float) -> float:
    """Wall time one pass of the loop may always spend parsing input: a tenth of a sub-step's wall
    time (0.5 to 5 ms); a free-running clock parses in its idle time before each sub-step too."""
    if speed == 0.0:
        return LOCKSTEP_PASS_BUDGET_S
    return min(max(0.1 * substep_s / speed, 0.0005), 0.005)


def _percentiles_ms(values_s: list[float]) -> dict:
    if not values_s:
        return {"p50": None, "p99": None, "max": None}
    a = np.array(values_s) * 1e3
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
    }


def _clock_stats(clock_wall: dict[int, float], t0: float, slot_s: float, substep_s: float, speed: float) -> dict:
    """How evenly the clock ticked (free-running clocks): |interval between consecutive ticks - the
    nominal one|, and how late each tick went out after its slot's last sub-step was due."""
    doc: dict = {"ticks": len(clock_wall)}
    if speed > 0:
        slots = sorted(clock_wall)
        nominal_s = slot_s / speed
        errors = [abs(clock_wall[b] - clock_wall[a] - nominal_s * (b - a)) for a, b in itertools.pairwise(slots)]
        late = [max(clock_wall[k] - (t0 + (k * slot_s - substep_s) / speed), 0.0) for k in slots if k > 0]
        doc |= {
            "nominal_interval_ms": round(nominal_s * 1e3, 3),
            "interval_error_ms": _percentiles_ms(errors),
            "late_ms": _percentiles_ms(late),
        }
    return doc


def run(cfg: WorldProcessConfig, stop: threading.Event | None = None) -> dict:
    """Run the world until the episode (or duration) ends or `stop` is set; returns a summary.
    Raises `RecordingError` (with the summary as `.summary`) when an output could not be written:
    the run stops there, the .tlog ends on its last whole record, and the summary is still written
    if its own path allows."""
    cfg.validate()
    scenario = cfg.scenario.load()
    if scenario.uav.count > MAX_VEHICLES:
        raise ValueError(
            f"uav.count = {scenario.uav.count}: a session holds at most {MAX_VEHICLES} vehicles (one MAVLink system id each)"
        )
    speed = parse_clock(cfg.clock)
    stop = stop or threading.Event()
    if cfg.summary:
        check_writable(cfg.summary)  # fail now, not after the session
    if cfg.vehicles.arducopter:
        world: World = SitlWorld(scenario, cfg.world, cfg.vehicles, speed, Path(_sitl_dir(cfg)))
        world.start(stop)  # EKFs ready before the mission clock starts
    else:
        world = World(scenario, cfg.world, airborne=cfg.airborne)
    try:
        return _run(cfg, scenario, world, speed, stop)
    finally:
        if isinstance(world, SitlWorld):
            world.close()


def _sitl_dir(cfg: WorldProcessConfig) -> str:
    if cfg.sitl_dir:
        return cfg.sitl_dir
    near = cfg.summary or cfg.tlog
    return os.path.join(os.path.dirname(os.path.abspath(near)), "sitl") if near else tempfile.mkdtemp(prefix="lbdsil-sitl-")


def _run(cfg: WorldProcessConfig, scenario, world: World, speed: float, stop: threading.Event) -> dict:
    if cfg.mavlink_key:
        world.mav.enable_signing(cfg.signing_key() or b"")
    else:
        warn_exposure("lbdsil world", cfg.link.listen + cfg.link.connect, cfg.mavlink_key)
    end_s = cfg.duration_s or scenario.time.episode_slots * scenario.time.slot_s
    start_wall = time.time()
    _warm_up(world)
    rejected_path = cfg.rejected_log or (os.path.join(os.path.dirname(cfg.tlog), "rejected.log") if cfg.tlog else "")
    tlog = TlogWriter(cfg.tlog, start_wall)
    try:
        rejected = RejectedLog(rejected_path)
    except RecordingError:
        tlog.close()
        raise
    try:
        metrics_log = MetricsLog(cfg.metrics_log, {"layout": view_layout(scenario)})
    except RecordingError:
        tlog.close()
        rejected.close()
        raise
    stats = WorldCounters()
    mav_in, from_gcs = Ledger(), Ledger()
    seal = JsonSeal(cfg.signing_key())  # clock, metrics, runtime status
    budget_stops = 0  # passes that ended on their budget with samples still queued
    budget_s = _pass_budget_s(speed, world.dt_s)
    failure: RecordingError | SitlError | None = None
    gcs = (
        GcsBridge(
            cfg.gcs,
            cfg.gcs_accept_any,
            load_key(cfg.gcs_key) if cfg.gcs_key else None,
            beacons=cfg.gcs_beacons,
            relay_key=cfg.signing_key(),
            trusted=cfg.gcs_unsigned,
        )
        if cfg.gcs
        else None
    )
    gcs_source = f"gcs:{cfg.gcs}"
    try:
        with zenoh.open(cfg.link.zenoh_config()) as session:
            link = FrameLink(session, cfg.link)
            m = world.mav.m
            out = Outbox(
                link,
                tlog,
                gcs,
                stats,
                drop_rate=cfg.drop_rate,
                latency_s=cfg.latency_s,
                jitter_s=cfg.jitter_s,
                seed=cfg.world.seed + 1,
                signing_key=cfg.signing_key(),
                fleet_ids=fleet_state_ids(m),
                boundary_id=m.MAVLINK_MSG_ID_LBDSIL_ENERGY_STATUS,
                slot_s=world.scenario.time.slot_s,
            )
            signing_key = cfg.signing_key() or b""
            # signed session: a keyless flood on mav/in displaces only unsigned samples, never the runtimes'
            inbox = Inbox(
                maxlen=MAV_IN_MAXLEN,
                max_bytes=MAV_IN_MAX_BYTES,
                max_sample_bytes=MAV_IN_MAX_SAMPLE_BYTES,
                screen=(lambda item: first_frame_signed(signing_key, item[1])) if signing_key else None,
            )
            link.subscribe(cfg.link.vehicle_in(), inbox)
            status_inbox = Inbox(maxlen=1024, max_sample_bytes=STATUS_MAX_SAMPLE_BYTES)
            link.subscribe(cfg.link.runtime_status(), status_inbox)
            stats.runtimes_missing_at_start = _wait_for_runtimes(cfg, status_inbox, stop, world.idle, seal)
            # lockstep from the ground: t = 0 waits for the takeoff of every vehicle whose runtime came
            expected = [s - 1 for s in cfg.wait_for if s not in stats.runtimes_missing_at_start]
            wait_since = None
            clock_wall: dict[int, float] = {}  # slot -> wall time its clock tick went out
            target_delay_s: list[float] = []

            runtime_status: dict[str, dict] = {}

            def tick() -> None:
                """Clock and metrics of the slot that starts now (after the slot's frames). The metrics
                carry the runtimes' latest status too: a peer that only connects to the world (the
                launcher's view) does not hear the runtimes directly."""
                clock_wall[world.slot] = time.monotonic()
                link.publish(
                    cfg.link.clock_key(),
                    seal.seal(cfg.link.clock_key(), {"slot": world.slot, "sim_time_s": world.now_s, "clock": cfg.clock}),
                    JSON_ENCODING,
                )
                for key, data in status_inbox.drain(max_items=STATUS_PER_TICK):
                    named = cfg.link.parse_key(key)
                    doc = seal.open(key, data)  # signed session: only the runtimes' own, sealed
                    if named is not None and named.kind == "runtime_status" and doc is not None:
                        runtime_status[str(named.sysid)] = {
                            k: doc.get(k)
                            for k in (
                                "phase",
                                "slot",
                                "targets_sent",
                                "resets",
                                "rejected_unsigned",
                                "rejected_bad_signature",
                                "rejected_replay",
                                "rejected_foreign",
                            )
                        }
                doc = world.metrics() | {"runtimes": runtime_status}
                link.publish(cfg.link.metrics_key(), seal.seal(cfg.link.metrics_key(), doc), JSON_ENCODING)
                metrics_log.write(doc)

            def deliver(u: int, data: bytes, verified: bool = False, intake: Intake | None = None) -> list | None:
                """Hand a sample to vehicle u; its replies (to be queued once the sample is recorded,
                so the .tlog holds each command before its answer), None if its handler failed."""
                before = world.mav.last_target_ms[u]
                try:
                    replies = world.receive(u, data, verified, intake)
                except Exception:  # a message no check foresaw must not stop the world
                    stats.handler_errors += 1
                    log.debug("vehicle %d: a sample's handler failed", u + 1, exc_info=True)
                    return None
                if (
                    world.mav.last_target_ms[u] != before
                    and world.mav.last_target_ms[u] == world.slot_stamp_ms()
                    and world.slot in clock_wall
                ):  # the slot's waypoint: how long after its tick
                    target_delay_s.append(time.monotonic() - clock_wall[world.slot])
                return [(u, reply) for reply in replies]

            def record(ledger: Ledger, source: str, data: bytes, intake: Intake, cause: str | None = None) -> None:
                """The sample's parsed frames to the .tlog, anything refused to rejected.log, and its count."""
                if cause is None and not intake.accepted:
                    cause = intake.cause or "empty"
                if cause is not None:
                    ledger.reject(cause)
                    rejected.add(world.now_s, source, cause, data)
                    return
                ledger.parsed += 1
                ledger.frames += len(intake.accepted)
                for frame in intake.accepted:
                    tlog.write(world.now_s, frame)
                if intake.rejected:
                    ledger.partial += 1
                    rejected.add(world.now_s, source, str(intake.cause), data, f"partial frames_ok={len(intake.accepted)}")

            def serve_incoming(until: float) -> None:
                """Parse and act on incoming samples until the wall time `until` (monotonic s); what is
                left stays queued for the next pass."""
                nonlocal budget_stops
                for data in gcs.receive(GCS_DATAGRAMS_PER_PASS) if gcs else ():
                    intake, verified = Intake(), gcs is not None and gcs.verified
                    ok, replies = True, []
                    for u in range(world.model.n_uav):  # each vehicle drops what is not for it
                        got = deliver(u, data, verified, intake if u == 0 else None)
                        ok, replies = ok and got is not None, replies + (got or [])
                    record(from_gcs, gcs_source, data, intake, None if ok else "handler_error")
                    for dst, reply in replies:
                        out.queue(dst, reply, world.now_s)
                while time.monotonic() < until:
                    batch = inbox.drain(max_items=1)  # one at a time: the budget is checked per sample
                    if not batch:
                        break
                    key, data = batch[0]
                    named = cfg.link.parse_key(key)
                    u = named.sysid - 1 if named is not None and named.kind == "vehicle_in" else -1
                    if not 0 <= u < world.model.n_uav:
                        stats.bad_samples += 1
                        record(mav_in, key, data, Intake(), "unknown_vehicle")
                        continue
                    intake = Intake()
                    got = deliver(u, data, intake=intake)
                    record(mav_in, key, data, intake, None if got is not None else "handler_error")
                    for dst, reply in got or ():
                        out.queue(dst, reply, world.now_s)
                else:
                    if inbox.queued():
                        budget_stops += 1
                out.commit()

            def save() -> None:
                """Records to disk at least once per simulated (and wall) second."""
                if tlog.due(world.now_s, time.monotonic()):
                    tlog.flush()
                    rejected.flush()
                    metrics_log.flush()

            for u, frames in world.snapshot().items():  # the start state, then the first tick
                for frame in frames:
                    out.queue(u, frame, world.now_s)
            out.commit()
            tick()
            out.flush()
            t0 = time.monotonic()
            try:
                last_report, reported = time.monotonic(), 0
                while not stop.is_set() and world.now_s < end_s - 1e-9 and not world.done:
                    serve_incoming(time.monotonic() + budget_s)
                    save()
                    if time.monotonic() - last_report > 5.0:  # bad input: one line per 5 s at most
                        # (frames for another vehicle are not bad: a GCS talking to one vehicle reaches them all)
                        bad = (
                            stats.bad_samples
                            + world.mav.rejections().total()
                            + sum(lk.stats.bad_frames + lk.stats.rejected_commands for lk in world.mav.links)
                        )
                        if bad > reported:
                            print(
                                f"lbdsil world: {bad - reported} bad or rejected MAVLink inputs in the last 5 s ({bad} in all)",
                                file=sys.stderr,
                            )
                            reported = bad
                        last_report = time.monotonic()
                    if speed == 0.0 and world.substep == 0 and world.waiting_for(expected):
                        wait_since = wait_since or time.monotonic()
                        if time.monotonic() - wait_since < cfg.lockstep_timeout_s:
                            out.flush()
                            time.sleep(0.0005)
                            continue
                        stats.lockstep_timeouts += 1
                    wait_since = None
                    for u, frames in world.step().items():
                        for frame in frames:
                            out.queue(u, frame, world.now_s)
                    out.commit()
                    if world.substep == 0:
                        tick()
                    out.flush()
                    # free-running: wait for the wall clock, answering commands meanwhile (low round trip);
                    # parsing stops when the next sub-step is due, whatever is still queued
                    while speed > 0 and not stop.is_set():
                        due = t0 + world.now_s / speed
                        ahead = due - time.monotonic()
                        if ahead <= 0:
                            break
                        time.sleep(min(ahead, 0.0005))
                        serve_incoming(due)
                        out.flush()
                    while not world.can_step() and not stop.is_set():  # real autopilots set the pace
                        time.sleep(0.0005)
                        world.idle()
                        serve_incoming(time.monotonic() + budget_s)
                        out.flush()
                save()
            except (RecordingError, SitlError) as exc:
                failure = exc
            finally:
                out.flush(everything=True)
                link.close()
                if gcs is not None:
                    gcs.close()
    finally:
        for rec in (tlog, rejected, metrics_log):  # what is in memory goes out, also after an error elsewhere
            try:
                rec.close()
            except RecordingError as exc:
                failure = failure or exc
    stats.frames_in = mav_in.parsed  # samples, as always (the launcher's "messages received")
    wall = time.time() - start_wall
    delays = np.array(target_delay_s) * 1e6
    summary = {
        "slots": world.slot,
        "sim_time_s": world.now_s,
        "wall_time_s": wall,
        "real_time_factor": world.now_s / wall if wall > 0 else float("inf"),
        **world.episode_stats().to_dict(),
        "events": [{"sysid": u + 1, "text": text} for u, text in world.events],
        "command_latency_us": {
            "p50": float(np.percentile(delays, 50)) if len(delays) else None,
            "p99": float(np.percentile(delays, 99)) if len(delays) else None,
            "samples": len(delays),
        },
        "clock": _clock_stats(clock_wall, t0, scenario.time.slot_s, world.dt_s, speed),
        "tlog_frames": tlog.frames,
        "recordings": {"tlog": tlog.stats(), "rejected_log": rejected.stats(), "metrics_log": metrics_log.stats()},
        "inbox": {
            "mav_in": {
                **inbox.accounting(),
                **mav_in.as_dict(),
                "budget_stops": budget_stops,
                "pass_budget_ms": round(budget_s * 1e3, 3),
            },
            "runtime_status": status_inbox.counters(),
        },
        "link": {u + 1: vars(lk.stats) for u, lk in enumerate(world.mav.links)},
        "gcs": gcs.summary() | from_gcs.as_dict() if gcs else None,
        **stats.as_dict(),
        "security": {"signing": world.mav.signing, **world.mav.rejections().as_dict(), "status_rejected": dict(seal.rejected)},
        "error": str(failure) if failure else None,
        "autopilot": cfg.vehicles.autopilot,
        **({"arducopter": world.sitl_report()} if isinstance(world, SitlWorld) else {}),
        "trajectory_m": np.array(world.trajectory_m).round(6).tolist(),
    }
    if cfg.summary:
        try:
            write_json_atomic(cfg.summary, summary)
        except RecordingError as exc:
            failure = failure or exc
    if failure is not None:
        failure.summary = summary
        raise failure
    return summary


def _warm_up(world: World) -> None:
    """Run the physics slot once on a copy of the start state (thrown away): its numba kernels
    compile now, not in the first slot on the clock (half a second late otherwise)."""
    advance_slot(
        world.model,
        copy.deepcopy(world.state),
        world.pos[None],
        np.zeros((1, world.model.n_uav)),
        flying=world.fleet.at_altitude()[None],
    )


def _wait_for_runtimes(
    cfg: WorldProcessConfig, inbox: Inbox, stop: threading.Event, idle=lambda: None, seal: JsonSeal | None = None
) -> list[int]:
    """Block until every sysid in cfg.wait_for has published its status (or the timeout); returns
    the ones still missing. `idle` runs meanwhile (real autopilots keep talking). In a signed
    session only a status whose seal verifies counts: a keyless peer cannot open the gate."""
    seal = seal or JsonSeal(None)
    missing = set(cfg.wait_for)
    deadline = time.monotonic() + cfg.start_timeout_s
    while missing and not stop.is_set() and time.monotonic() < deadline:
        for key, data in inbox.drain():
            named = cfg.link.parse_key(key)
            if named is not None and named.kind == "runtime_status" and seal.open(key, data) is not None:
                missing.discard(named.sysid)
        idle()
        time.sleep(0.01)
    if missing:
        print(
            f"lbdsil world: starting without runtimes {sorted(missing)} (none heard within {cfg.start_timeout_s:g} s)",
            file=sys.stderr,
        )
    return sorted(missing)
