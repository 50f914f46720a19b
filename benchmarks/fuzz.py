"""Mutated MAVLink: a seeded generator of damaged, signed frames, and the 10^6-frame parser benchmark.

`Fuzzer` mutates real frames a companion computer sends (signed with a known key, re-signed every
200 samples so that an undamaged frame is fresh once and a replay after): bit flips, truncation,
inserted and overwritten bytes, header fields, splices of several frames, replays, MAVLink1 framing
and plain noise. The fuzz test (tests/sil/test_fuzz.py), `lbdsil bench fuzz` (in-process, the
world's and the runtime's parsers) and `lbdsil bench flood --pool fuzz` (a live world) use it.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable

import numpy as np

from wire import dialect
from wire.signing import sign_outgoing

KEY = bytes(range(32))
"""The benchmark's signing key (not a secret: it only lets the mutated frames be signed)."""
REFRESH_EVERY = 200


def mutate(rng: np.random.Generator, corpus: list[bytes]) -> bytes:
    """One damaged sample made from the frames in `corpus`."""

    def pick() -> bytearray:
        return bytearray(corpus[int(rng.integers(len(corpus)))])

    kind = int(rng.integers(9))
    f = pick()
    if kind == 0:  # flip 1-3 bits
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(len(f)))
            f[i] ^= 1 << int(rng.integers(8))
    elif kind == 1:  # truncated
        f = f[: int(rng.integers(len(f)))]
    elif kind == 2:  # bytes inserted
        i = int(rng.integers(len(f) + 1))
        f[i:i] = rng.bytes(int(rng.integers(1, 40)))
    elif kind == 3:  # a range overwritten
        i = int(rng.integers(len(f)))
        f[i : i + 8] = rng.bytes(8)
    elif kind == 4:  # length, flags or message id
        f[int(rng.choice([1, 2, 3, 7, 8, 9]))] = int(rng.integers(256))
    elif kind == 5:  # several frames, one of them damaged
        parts = [pick() for _ in range(int(rng.integers(2, 5)))]
        j = int(rng.integers(len(parts)))
        parts[j] = parts[j][: int(rng.integers(len(parts[j])))]
        f = bytearray(b"".join(parts))
    elif kind == 6:  # noise
        f = bytearray(rng.bytes(int(rng.integers(0, 300))))
    elif kind == 7:  # a frame twice: the second is a replay
        f = f + f
    else:  # MAVLink1 framing of a v2 frame
        f[0] = 0xFE
    return bytes(f)


def companion_tx(m, sysid: int):
    """The MAVLink sender of vehicle `sysid`'s companion computer, signing with `KEY`."""
    tx = m.MAVLink(None, srcSystem=190 + sysid, srcComponent=m.MAV_COMP_ID_ONBOARD_COMPUTER)
    sign_outgoing(tx, KEY, link_id=sysid)
    return tx


def companion_corpus(m, tx, sysid: int) -> list[bytes]:
    """What a companion sends its vehicle, freshly signed."""
    msgs = [
        m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        m.MAVLink_command_long_message(sysid, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
        m.MAVLink_command_long_message(sysid, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 80),
        m.MAVLink_command_long_message(sysid, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 1e5, 0, 0, 0, 0, 0),
        m.MAVLink_set_position_target_local_ned_message(
            1000, sysid, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 10.0, 20.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        m.MAVLink_param_request_list_message(sysid, 1),
        m.MAVLink_mission_request_list_message(sysid, 1, 0),
    ]
    return [msg.pack(tx) for msg in msgs]


class Fuzzer:
    """(sysid, sample) pairs of mutated companion traffic for vehicles 1..n_uav, reproducible by seed;
    `corpus(sysid)` can be replaced (e.g. by a world's telemetry, to fuzz a runtime)."""

    def __init__(self, n_uav: int, seed: int = 0, corpus: Callable[[int], list[bytes]] | None = None):
        self.m = dialect.load()
        self.n_uav, self.rng, self.k = n_uav, np.random.default_rng(seed), 0
        txs = {s: companion_tx(self.m, s) for s in range(1, n_uav + 1)}
        self.corpus = corpus or (lambda sysid: companion_corpus(self.m, txs[sysid], sysid))
        self._corpora: dict[int, list[bytes]] = {}

    def __next__(self) -> tuple[int, bytes]:
        sysid = 1 + self.k % self.n_uav
        if self.k % REFRESH_EVERY < self.n_uav:
            self._corpora[sysid] = self.corpus(sysid)
        self.k += 1
        return sysid, mutate(self.rng, self._corpora[sysid])

    def __iter__(self):
        return self


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_fuzz(frames: int = 1_000_000, seed: int = 0, policy: str = "policies/paper_mappo_tm.lbdpolicy") -> dict:
    """`frames` mutated samples through the world's vehicles (signing on) and as many through a policy
    runtime's telemetry decoder; exceptions that escaped, the ledger and the RSS growth of each."""
    from world_model.scenario import DEFAULT_SCENARIO, ScenarioRef

    if not 1 <= frames <= 10**8:
        raise ValueError(f"frames = {frames}: must lie in [1, 1e8]")
    sc = ScenarioRef(DEFAULT_SCENARIO).load()
    results = [_fuzz_world(sc, frames, seed), _fuzz_runtime(sc, frames, seed, policy)]
    return {"benchmark": "fuzz", "seed": seed, "results": results}


def _fuzz_world(sc, frames: int, seed: int) -> dict:
    """The world's vehicles (signing on): every sample's pieces accepted or rejected, the ledger agreeing."""
    from sil.world import World, WorldConfig
    from wire.frames import Intake

    world = World(sc, WorldConfig(seed=seed), airborne=True)
    world.mav.enable_signing(KEY)
    for _ in range(2 * world.cfg.substeps):  # compiles the physics kernels before RSS is measured
        world.step()
    fuzz = Fuzzer(sc.uav.count, seed)
    escaped = accepted = rejected = empty = traceless = 0
    rss0, t0 = _rss_mb(), time.perf_counter()
    for k in range(frames):
        sysid, data = next(fuzz)
        intake = Intake()
        try:
            world.receive(sysid - 1, data, intake=intake)
        except Exception:
            escaped += 1
        accepted += len(intake.accepted)
        rejected += len(intake.rejected)
        empty += data == b""
        traceless += data != b"" and not (intake.accepted or intake.rejected)
        if k % 500 == 0:
            world.step()
    wall = time.perf_counter() - t0
    links = world.mav.links
    ledger_ok = (
        sum(lk.stats.received for lk in links) == accepted
        and sum(lk.stats.bad_frames for lk in links) + world.mav.rejections().total() == rejected
    )
    return {
        "parser": "world",
        "samples": frames,
        "escaped_exceptions": escaped,
        "frames_accepted": accepted,
        "pieces_rejected": rejected,
        "empty_samples": empty,
        "samples_without_outcome": traceless,
        "ledger_ok": ledger_ok,
        "samples_per_s": round(frames / wall),
        "rss_growth_mb": round(_rss_mb() - rss0, 1),
    }


def _pilot(policy: str):
    """A policy runtime's Pilot on the world's clock, checking signatures with KEY, sending nowhere."""
    import os
    import tempfile

    from policy_runtime.process import Pilot, RuntimeProcessConfig

    class _Sink:
        def send(self, frame: bytes) -> None:
            pass

    with tempfile.TemporaryDirectory() as tmp:
        key = f"{tmp}/key"
        with open(key, "wb") as f:
            f.write(KEY)
        os.chmod(key, 0o600)
        return Pilot(RuntimeProcessConfig(policy=policy, sysid=1, mavlink_key=key), _Sink(), clock="world")


def _fuzz_runtime(sc, frames: int, seed: int, policy: str) -> dict:
    """A runtime's telemetry decoder, on mutated frames of a world's telemetry: every sample leaves a
    trace in its counters."""
    from sil.world import World, WorldConfig

    pilot = _pilot(policy)
    telemetry = World(sc, WorldConfig(seed=seed + 1), airborne=True)
    telemetry.mav.enable_signing(KEY)
    fuzz = Fuzzer(1, seed + 1, corpus=lambda _: [f for frames_ in telemetry.step().values() for f in frames_])
    names = ("frames_in", "frames_skipped", "bad_frames", "rejected_unsigned", "rejected_bad_signature", "rejected_replay")
    escaped = traceless = 0
    before = sum(pilot.counters[k] for k in names)
    rss0, t0 = _rss_mb(), time.perf_counter()
    for _ in range(frames):
        _, data = next(fuzz)
        try:
            pilot.handle_sample(data)
            pilot.step()
            pilot.poll()
        except Exception:
            escaped += 1
        after = sum(pilot.counters[k] for k in names)
        traceless += after == before and data != b""
        before = after
    wall = time.perf_counter() - t0
    result = {
        "parser": "runtime",
        "samples": frames,
        "escaped_exceptions": escaped,
        "samples_without_trace": traceless,
        **{k: pilot.counters[k] for k in names},
        "samples_per_s": round(frames / wall),
        "rss_growth_mb": round(_rss_mb() - rss0, 1),
    }
    pilot.close()
    return result
