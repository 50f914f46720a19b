"""The world's outgoing vehicle traffic: recorded and bridged as it is, impaired and batched on the link."""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from wire import dialect
from wire.frames import frame_msgid
from wire.link import FrameLink
from wire.signing import FLEET_LINK_ID, Signer

from .gcs_bridge import GcsBridge
from .recordings import TlogWriter
from .world_counters import WorldCounters


class Outbox:
    """Outgoing vehicle traffic: every frame to the .tlog and the GCS as it is; on the link, the
    frames a vehicle produced in one step travel as one sample (fewer, larger samples), after the
    configured loss (per frame) and delay (per sample). Once per slot, with the slot's boundary
    report (LBDSIL_ENERGY_STATUS), the newest frame of each type a teammate's runtime reads
    (`wire.frames.FLEET_STATE_MESSAGES`) goes, as sent and in its own sample, to the vehicle's
    `mav/fleet` key: a runtime's input then grows by four frames per teammate and slot, not by a
    teammate's whole stream, and its picture at the decision is the one the full stream gives."""

    def __init__(
        self,
        link: FrameLink,
        tlog: TlogWriter,
        gcs: GcsBridge | None,
        counters: WorldCounters,
        *,
        drop_rate: float = 0.0,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        signing_key: bytes | None = None,
        fleet_ids: frozenset[int] = frozenset(),
        boundary_id: int = -1,
        slot_s: float = 1.0,
    ):
        self.link, self.tlog, self.gcs, self.counters = link, tlog, gcs, counters
        self.drop_rate, self.latency_s, self.jitter_s = drop_rate, latency_s, jitter_s
        self.fleet_ids, self.boundary_id, self.slot_s = fleet_ids, boundary_id, slot_s
        self.rng = np.random.default_rng(seed)  # the loss and delay draws
        self.pending: dict[int, list[bytes]] = {}
        self.fleet_latest: dict[int, dict[int, bytes]] = {}  # vehicle -> msgid -> newest frame, in arrival order
        self.fleet_due: set[int] = set()
        self.fleet_sent_s: dict[int, float] = {}
        self.delayed: list[tuple[float, int, str, bytes, int]] = []
        self.seq = 0
        # signed frames must arrive in order (a receiver drops an older timestamp as a replay), so
        # with signing a vehicle's delayed samples keep their order, as on a real radio link
        self.fifo = signing_key is not None
        # the fleet copies are re-signed as a link of their own: moved to a vehicle's key (or back), they never verify
        self.fleet_signer = Signer(dialect.load(), signing_key, FLEET_LINK_ID) if signing_key is not None else None
        self.last_release: dict[str, float] = {}

    def queue(self, u: int, frame: bytes, sim_s: float) -> None:
        self.tlog.write(sim_s, frame)
        if self.gcs is not None:
            self.gcs.send(frame)  # the ground station sees the unimpaired stream
        if self.drop_rate and self.rng.random() < self.drop_rate:
            self.counters.dropped += 1
            return
        self.pending.setdefault(u, []).append(frame)
        msgid = frame_msgid(frame)
        if msgid in self.fleet_ids:
            latest = self.fleet_latest.setdefault(u, {})
            latest.pop(msgid, None)
            latest[msgid] = frame
            # with the slot's boundary report, or at least once per slot (a vehicle that sends none)
            if msgid == self.boundary_id or sim_s - self.fleet_sent_s.get(u, -math.inf) >= self.slot_s:
                self.fleet_due.add(u)
                self.fleet_sent_s[u] = sim_s

    def beat(self, u: int, frame: bytes, sim_s: float) -> None:
        """A frame of vehicle u sent while the clock holds (its heartbeat): recorded and bridged, and
        on the link alone, after the fixed latency and in order, but never dropped or jittered: how
        many go depends on wall time, and the impairments' random draws stay those of the slots, so
        an impaired lockstep session replays the same."""
        self.tlog.write(sim_s, frame)
        if self.gcs is not None:
            self.gcs.send(frame)
        key = self.link.cfg.vehicle_out(u + 1)
        if self.latency_s or self.jitter_s:
            self._delay(key, frame, 1, 0.0)
        else:
            self._publish(key, frame, 1)

    def commit(self) -> None:
        """Turn what each vehicle queued into one sample (and a fleet-state sample when one is due),
        sent now or after the configured delay."""
        link = self.link.cfg
        samples = [(link.vehicle_out(u + 1), frames) for u, frames in self.pending.items()]
        for u in sorted(self.fleet_due):
            copies = list(self.fleet_latest.pop(u, {}).values())
            if self.fleet_signer is not None:
                copies = [self.fleet_signer.sign(f) for f in copies]
            samples.append((link.vehicle_fleet(u + 1), copies))
        delay = self.latency_s or self.jitter_s
        for key, frames in samples:
            if not frames:
                continue
            payload = b"".join(frames)
            if delay:
                self._delay(key, payload, len(frames), self.rng.uniform(0.0, self.jitter_s))
            else:
                self._publish(key, payload, len(frames))
        self.pending.clear()
        self.fleet_due.clear()

    def _delay(self, key: str, payload: bytes, n_frames: int, jitter_s: float) -> None:
        """Publish after the latency plus `jitter_s`; with signing, never before the key's earlier samples."""
        release = time.monotonic() + self.latency_s + jitter_s
        if self.fifo:
            release = self.last_release[key] = max(release, self.last_release.get(key, 0.0))
        heapq.heappush(self.delayed, (release, self.seq, key, payload, n_frames))
        self.seq += 1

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
        if key.endswith("/fleet"):
            self.counters.fleet_frames_out += n_frames
        else:
            self.counters.frames_out += n_frames
        self.counters.samples_out += 1
