"""The world-model process: runs a `World` against a Zenoh session (`WorldServer`), paces the clock,
records a .tlog; `run` is its entry point and `WorldProcessConfig` (sil/world_config.py) its settings.

Clock modes: `lockstep` (a slot runs once every live vehicle at altitude has sent its target for
it, or after `lockstep_timeout_s`), `realtime`, and `x<k>` (k times faster than real time).
Outgoing vehicle traffic can be impaired (drop, latency, jitter; seeded). Every frame that parsed,
in either direction, goes to the .tlog (sil/recordings.py: 8-byte big-endian microsecond timestamp +
frame, as pymavlink writes and mavlogdump.py reads them); input that did not parse goes to a bounded
rejected.log next to it. A bad sample never stops the loop, and a flood of them cannot stall the
clock: each pass of the loop parses incoming samples only within a time budget (the clock's
`budget_s`, sil/world_clock.py; a free-running clock also parses in the idle time until the next
sub-step is due), and what is left waits in the bounded inbox. Every sample is accounted for in
the summary's `inbox.mav_in`: received = parsed + rejected (by cause) + dropped_full + dropped_oversize + queued.
A file that cannot be written (disk full, read-only, not a directory) ends the run with
`RecordingError` naming the path, after saving what it can.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from wire.addresses import parse_clock
from wire.ardupilot import MAX_VEHICLES
from wire.frames import Intake, fleet_state_ids
from wire.json_seal import JsonSeal
from wire.link import JSON_ENCODING, FrameLink, Inbox
from wire.messages import ClockTick, MessageError, RuntimeReport
from wire.signing import first_frame_signed, load_key, warn_exposure
from world_model import advance_slot
from world_model.scenario import Scenario

from .arducopter import SitlError
from .gcs_bridge import GcsBridge
from .outbox import Outbox
from .recordings import MetricsLog, RecordingError, RejectedLog, TlogWriter, check_writable, write_json_atomic
from .sitl_world import SitlWorld
from .view import view_layout
from .world import World
from .world_clock import make_clock
from .world_config import WorldProcessConfig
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
HELD_HEARTBEAT_S = 1.0
"""Wall seconds between the vehicles' heartbeats while a lockstep slot waits (ArduPilot beats at 1 Hz)."""
REPLAN_CLAIM_FRESH_S = 2.0
"""A runtime's claim to be re-planning counts while its status is this recent (it publishes one every
0.25 s): the last status of a runtime that died re-planning, or stopped, holds no slot up."""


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
        return WorldServer(cfg, scenario, world, stop).run()
    finally:
        if isinstance(world, SitlWorld):
            world.close()


def _sitl_dir(cfg: WorldProcessConfig) -> str:
    if cfg.sitl_dir:
        return cfg.sitl_dir
    near = cfg.summary or cfg.tlog
    return os.path.join(os.path.dirname(os.path.abspath(near)), "sitl") if near else tempfile.mkdtemp(prefix="lbdsil-sitl-")


class WorldServer:
    """One run of a `World` on a Zenoh session. It owns the link (the mav/in and runtime status
    inboxes, the outbox), the GCS bridge, the recordings, the counters and the clock (one of
    sil/world_clock.py, chosen from `cfg.clock`); `run` serves the episode and returns the summary."""

    tlog: TlogWriter
    rejected: RejectedLog
    metrics_log: MetricsLog
    link: FrameLink
    out: Outbox
    inbox: Inbox
    """mav/in: the vehicles' input."""
    status_inbox: Inbox
    """The runtimes' status keys."""

    def __init__(self, cfg: WorldProcessConfig, scenario: Scenario, world: World, stop: threading.Event):
        self.cfg, self.scenario, self.world, self.stop = cfg, scenario, world, stop
        self.signing_key = cfg.signing_key()
        self.counters = WorldCounters()
        self.mav_in, self.from_gcs = Ledger(), Ledger()
        self.seal = JsonSeal(self.signing_key)  # clock, metrics, runtime status
        self.clock = make_clock(cfg.clock, world.dt_s, cfg.lockstep_timeout_s, self.counters, cfg.replan_wait_s)
        self.end_s = cfg.duration_s or scenario.time.episode_slots * scenario.time.slot_s
        self.gcs: GcsBridge | None = None
        self.gcs_source = f"gcs:{cfg.gcs}"
        self.expected: list[int] = []
        """Vehicles whose runtime came: in lockstep from the ground, t = 0 waits for their takeoff."""
        self.runtime_status: dict[int, RuntimeReport] = {}  # sysid -> the runtime's latest report
        self.runtime_heard: dict[int, float] = {}  # sysid -> monotonic wall time of that report
        self.target_delay_s: list[float] = []  # each slot's waypoint: wall time after the slot's tick
        self.budget_stops = 0  # passes that ended on their budget with samples still queued
        self.start_wall_s = 0.0
        self._last_report_s, self._bad_reported = 0.0, 0

    def run(self) -> dict:
        """Serve the episode; returns the summary (or raises the failure that ended it, with the
        summary attached)."""
        self._secure()
        self.start_wall_s = time.time()
        _warm_up(self.world)
        self._open_recordings()
        failure: RecordingError | SitlError | None = None
        try:
            self.gcs = self._gcs_bridge()
            with zenoh.open(self.cfg.link.zenoh_config()) as session:
                self._connect(session)
                self._start()
                failure = self._serve()
        finally:
            failure = self._close_recordings(failure)
        return self._finish(failure)

    def _secure(self) -> None:
        """Signed session: the vehicles take only frames signed with its key; else a warning when
        the link is reachable from other hosts."""
        cfg = self.cfg
        if cfg.mavlink_key:
            self.world.mav.enable_signing(self.signing_key or b"")
        else:
            warn_exposure("lbdsil world", cfg.link.listen + cfg.link.connect, cfg.mavlink_key)

    def _open_recordings(self) -> None:
        """The .tlog, rejected.log and metrics recording (each '' = none); if one cannot be
        opened, the ones already open are closed."""
        cfg = self.cfg
        rejected_path = cfg.rejected_log or (os.path.join(os.path.dirname(cfg.tlog), "rejected.log") if cfg.tlog else "")
        self.tlog = TlogWriter(cfg.tlog, self.start_wall_s)
        try:
            self.rejected = RejectedLog(rejected_path)
        except RecordingError:
            self.tlog.close()
            raise
        try:
            self.metrics_log = MetricsLog(cfg.metrics_log, {"layout": view_layout(self.scenario)})
        except RecordingError:
            self.tlog.close()
            self.rejected.close()
            raise

    def _close_recordings(self, failure: RecordingError | SitlError | None) -> RecordingError | SitlError | None:
        """What is in memory goes out, also after an error elsewhere; returns the first failure."""
        for rec in (self.tlog, self.rejected, self.metrics_log):
            try:
                rec.close()
            except RecordingError as exc:
                failure = failure or exc
        return failure

    def _gcs_bridge(self) -> GcsBridge | None:
        cfg = self.cfg
        if not cfg.gcs:
            return None
        return GcsBridge(
            cfg.gcs,
            cfg.gcs_accept_any,
            load_key(cfg.gcs_key) if cfg.gcs_key else None,
            beacons=cfg.gcs_beacons,
            relay_key=self.signing_key,
            trusted=cfg.gcs_unsigned,
        )

    def _connect(self, session: zenoh.Session) -> None:
        cfg, m = self.cfg, self.world.mav.m
        self.link = FrameLink(session, cfg.link)
        self.out = Outbox(
            self.link,
            self.tlog,
            self.gcs,
            self.counters,
            drop_rate=cfg.drop_rate,
            latency_s=cfg.latency_s,
            jitter_s=cfg.jitter_s,
            seed=cfg.world.seed + 1,
            signing_key=self.signing_key,
            fleet_ids=fleet_state_ids(m),
            boundary_id=m.MAVLINK_MSG_ID_LBDSIL_ENERGY_STATUS,
            slot_s=self.scenario.time.slot_s,
        )
        key = self.signing_key or b""
        # signed session: a keyless flood on mav/in displaces only unsigned samples, never the runtimes'
        self.inbox = Inbox(
            maxlen=MAV_IN_MAXLEN,
            max_bytes=MAV_IN_MAX_BYTES,
            max_sample_bytes=MAV_IN_MAX_SAMPLE_BYTES,
            screen=(lambda item: first_frame_signed(key, item[1])) if key else None,
        )
        self.link.subscribe(cfg.link.vehicle_in(), self.inbox)
        self.status_inbox = Inbox(maxlen=1024, max_sample_bytes=STATUS_MAX_SAMPLE_BYTES)
        self.link.subscribe(cfg.link.runtime_status(), self.status_inbox)

    def _start(self) -> None:
        """Wait for the runtimes, send the start state, then the first tick; the clock starts."""
        cfg = self.cfg
        missing = _wait_for_runtimes(cfg, self.status_inbox, self.stop, self.world.idle, self.seal)
        self.counters.runtimes_missing_at_start = missing
        self.expected = [s - 1 for s in cfg.wait_for if s not in missing]
        self._queue(self.world.snapshot())
        self.out.commit()
        self._tick()
        self.out.flush()
        self.clock.start()

    def _serve(self) -> RecordingError | SitlError | None:
        """The loop to the end; a recording or SITL failure ends it and is returned."""
        try:
            self._loop()
        except (RecordingError, SitlError) as exc:
            return exc
        finally:
            self.out.flush(everything=True)
            self.link.close()
            if self.gcs is not None:
                self.gcs.close()
        return None

    def _loop(self) -> None:
        """To the episode's (or duration's) end or `stop`: serve input, save, and run the next
        sub-step when the clock lets it, paced by the clock and by real autopilots."""
        world, stop = self.world, self.stop
        self._last_report_s = self._beat_wall = time.monotonic()
        while not stop.is_set() and world.now_s < self.end_s - 1e-9 and not world.done:
            self._serve_incoming(time.monotonic() + self.clock.budget_s)
            self._save()
            self._report_bad_input()
            if self.clock.hold(world, self.expected, self._replanning):
                self._beat_while_held()
                self.out.flush()
                time.sleep(0.0005)
                continue
            self._step()
            self.clock.pace(world, stop, self._serve_and_flush)
            self._wait_for_autopilots()
        self._save()

    def _beat_while_held(self) -> None:
        """The vehicles' heartbeats at 1 Hz of wall time while the lockstep clock holds a slot."""
        now = time.monotonic()
        if now - self._beat_wall >= HELD_HEARTBEAT_S:
            self._beat_wall = now
            for u, frames in self.world.heartbeats().items():
                for frame in frames:
                    self.out.beat(u, frame, self.world.now_s)

    def _step(self) -> None:
        """One sub-step: its frames go out, after the clock tick when a slot starts."""
        self._beat_wall = time.monotonic()
        self._queue(self.world.step())
        self.out.commit()
        if self.world.substep == 0:
            self._tick()
        self.out.flush()

    def _wait_for_autopilots(self) -> None:
        """Real autopilots set the pace: serve input until they are ready for the next sub-step."""
        while not self.world.can_step() and not self.stop.is_set():
            time.sleep(0.0005)
            self.world.idle()
            self._serve_and_flush(time.monotonic() + self.clock.budget_s)

    def _queue(self, frames_by_vehicle: dict[int, list[bytes]]) -> None:
        for u, frames in frames_by_vehicle.items():
            for frame in frames:
                self.out.queue(u, frame, self.world.now_s)

    def _tick(self) -> None:
        """Clock and metrics of the slot that starts now (after the slot's frames). The metrics carry
        the runtimes' latest status too: a peer that only connects to the world (the launcher's
        view) does not hear the runtimes directly."""
        world, keys = self.world, self.cfg.link
        self.clock.tick_wall_s[world.slot] = time.monotonic()
        clock_doc = ClockTick(slot=world.slot, sim_time_s=world.now_s, clock=self.cfg.clock).encode()
        self.link.publish(keys.clock_key(), self.seal.seal(keys.clock_key(), clock_doc), JSON_ENCODING)
        self._read_runtime_status()
        doc = world.metrics(self.runtime_status).encode()
        self.link.publish(keys.metrics_key(), self.seal.seal(keys.metrics_key(), doc), JSON_ENCODING)
        self.metrics_log.write(doc)

    def _replanning(self) -> frozenset[int]:
        """Vehicles whose runtime's latest status says it is re-planning (the clock asks while a slot
        waits beyond lockstep_timeout_s; the status is otherwise read once per tick)."""
        self._read_runtime_status()
        fresh = time.monotonic() - REPLAN_CLAIM_FRESH_S
        return frozenset(
            sysid - 1
            for sysid, r in self.runtime_status.items()
            if r.replanning and r.phase != "stopped" and self.runtime_heard.get(sysid, -math.inf) >= fresh
        )

    def _read_runtime_status(self) -> None:
        for key, data in self.status_inbox.drain(max_items=STATUS_PER_TICK):
            named = self.cfg.link.parse_key(key)
            doc = self.seal.open(key, data)  # signed session: only the runtimes' own, sealed
            if named is None or named.kind != "runtime_status" or doc is None:
                continue
            try:
                if not 1 <= named.sysid <= self.world.model.n_uav:  # the metrics carry this fleet's runtimes only
                    raise MessageError(f"runtime status: sysid {named.sysid} is no vehicle of this world")
                self.runtime_status[named.sysid] = RuntimeReport.from_status(doc)
                self.runtime_heard[named.sysid] = time.monotonic()
            except MessageError:
                self.counters.bad_status += 1
                log.debug("runtime status on %s refused", key, exc_info=True)

    def _serve_and_flush(self, until: float) -> None:
        self._serve_incoming(until)
        self.out.flush()

    def _serve_incoming(self, until: float) -> None:
        """Parse and act on incoming samples until the wall time `until` (monotonic s); what is left
        stays queued for the next pass."""
        if self.gcs is not None:
            self._serve_gcs(self.gcs)
        self._serve_mav_in(until)
        self.out.commit()

    def _serve_gcs(self, gcs: GcsBridge) -> None:
        for data in gcs.receive(GCS_DATAGRAMS_PER_PASS):
            intake, ok = Intake(), True
            replies: list[tuple[int, bytes]] = []
            for u in range(self.world.model.n_uav):  # each vehicle drops what is not for it
                got = self._deliver(u, data, gcs.verified, intake if u == 0 else None)
                ok, replies = ok and got is not None, replies + (got or [])
            self._record(self.from_gcs, self.gcs_source, data, intake, None if ok else "handler_error")
            for dst, reply in replies:
                self.out.queue(dst, reply, self.world.now_s)

    def _serve_mav_in(self, until: float) -> None:
        n_uav = self.world.model.n_uav
        while time.monotonic() < until:
            batch = self.inbox.drain(max_items=1)  # one at a time: the budget is checked per sample
            if not batch:
                break
            key, data = batch[0]
            named = self.cfg.link.parse_key(key)
            u = named.sysid - 1 if named is not None and named.kind == "vehicle_in" else -1
            if not 0 <= u < n_uav:
                self.counters.bad_samples += 1
                self._record(self.mav_in, key, data, Intake(), "unknown_vehicle")
                continue
            intake = Intake()
            got = self._deliver(u, data, intake=intake)
            self._record(self.mav_in, key, data, intake, None if got is not None else "handler_error")
            for dst, reply in got or ():
                self.out.queue(dst, reply, self.world.now_s)
        else:
            if self.inbox.queued():
                self.budget_stops += 1

    def _deliver(self, u: int, data: bytes, verified: bool = False, intake: Intake | None = None) -> list | None:
        """Hand a sample to vehicle u; its replies (to be queued once the sample is recorded, so the
        .tlog holds each command before its answer), None if its handler failed."""
        world, tick_wall_s = self.world, self.clock.tick_wall_s
        before = world.mav.last_target_ms[u]
        try:
            replies = world.receive(u, data, verified, intake)
        except Exception:  # a message no check foresaw must not stop the world
            self.counters.handler_errors += 1
            log.debug("vehicle %d: a sample's handler failed", u + 1, exc_info=True)
            return None
        if (
            world.mav.last_target_ms[u] != before
            and world.mav.last_target_ms[u] == world.slot_stamp_ms()
            and world.slot in tick_wall_s
        ):  # the slot's waypoint: how long after its tick
            self.target_delay_s.append(time.monotonic() - tick_wall_s[world.slot])
        return [(u, reply) for reply in replies]

    def _record(self, ledger: Ledger, source: str, data: bytes, intake: Intake, cause: str | None = None) -> None:
        """The sample's parsed frames to the .tlog, anything refused to rejected.log, and its count."""
        now_s = self.world.now_s
        if cause is None and not intake.accepted:
            cause = intake.cause or "empty"
        if cause is not None:
            ledger.reject(cause)
            self.rejected.add(now_s, source, cause, data)
            return
        ledger.parsed += 1
        ledger.frames += len(intake.accepted)
        for frame in intake.accepted:
            self.tlog.write(now_s, frame)
        if intake.rejected:
            ledger.partial += 1
            self.rejected.add(now_s, source, str(intake.cause), data, f"partial frames_ok={len(intake.accepted)}")

    def _save(self) -> None:
        """Records to disk at least once per simulated (and wall) second."""
        if self.tlog.due(self.world.now_s, time.monotonic()):
            self.tlog.flush()
            self.rejected.flush()
            self.metrics_log.flush()

    def _report_bad_input(self) -> None:
        """One line on stderr per 5 s at most while bad input comes (frames for another vehicle are
        not bad: a GCS talking to one vehicle reaches them all)."""
        if time.monotonic() - self._last_report_s <= 5.0:
            return
        mav = self.world.mav
        bad = (
            self.counters.bad_samples
            + mav.rejections().total()
            + sum(lk.stats.bad_frames + lk.stats.rejected_commands for lk in mav.links)
        )
        if bad > self._bad_reported:
            print(
                f"lbdsil world: {bad - self._bad_reported} bad or rejected MAVLink inputs in the last 5 s ({bad} in all)",
                file=sys.stderr,
            )
            self._bad_reported = bad
        self._last_report_s = time.monotonic()

    def _finish(self, failure: RecordingError | SitlError | None) -> dict:
        """The summary, written if asked for; a failure is raised with it attached."""
        self.counters.frames_in = self.mav_in.parsed  # samples, as always (the launcher's "messages received")
        summary = self._summary(failure)
        if self.cfg.summary:
            try:
                write_json_atomic(self.cfg.summary, summary)
            except RecordingError as exc:
                failure = failure or exc
        if failure is not None:
            failure.summary = summary
            raise failure
        return summary

    def _summary(self, failure: RecordingError | SitlError | None) -> dict:
        world, gcs = self.world, self.gcs
        wall = time.time() - self.start_wall_s
        delays = np.array(self.target_delay_s) * 1e6
        return {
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
            "clock": self.clock.stats(self.scenario.time.slot_s),
            "tlog_frames": self.tlog.frames,
            "recordings": {
                "tlog": self.tlog.stats(),
                "rejected_log": self.rejected.stats(),
                "metrics_log": self.metrics_log.stats(),
            },
            "inbox": {
                "mav_in": {
                    **self.inbox.accounting(),
                    **self.mav_in.as_dict(),
                    "budget_stops": self.budget_stops,
                    "pass_budget_ms": round(self.clock.budget_s * 1e3, 3),
                },
                "runtime_status": self.status_inbox.counters(),
            },
            "link": {u + 1: vars(lk.stats) for u, lk in enumerate(world.mav.links)},
            "gcs": gcs.summary() | self.from_gcs.as_dict() if gcs else None,
            **self.counters.as_dict(),
            "security": {
                "signing": world.mav.signing,
                **world.mav.rejections().as_dict(),
                "status_rejected": dict(self.seal.rejected),
            },
            "error": str(failure) if failure else None,
            "autopilot": self.cfg.vehicles.autopilot,
            **({"arducopter": world.sitl_report()} if isinstance(world, SitlWorld) else {}),
            "trajectory_m": np.array(world.trajectory_m).round(6).tolist(),
        }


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
