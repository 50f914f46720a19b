"""The world's clock under a flood of bad input on mav/in: tick jitter, memory, and where every sample went.

`lbdsil world` runs as its own process (clock x4 by default, vehicles airborne, a .tlog and a
summary); this process listens on loopback, timestamps every clock sample it hears, and after a
quiet phase publishes bad input at a fixed rate for a while: random bytes, MAVLink frames with a
flipped byte or cut short, crafted slow-to-parse runs of frame starts, oversize samples and samples
for a vehicle that does not exist. Reported: jitter of the interval between clock ticks against the
nominal one (quiet and flooded), the world's RSS growth, its inbox ledger (received = parsed +
rejected + dropped + queued) and whether its .tlog still holds only whole records. Before the quiet
phase a few oversize samples prime zenoh's receive path, whose one-time ~20 MB is reported apart
(`rss_mb.zenoh_first_large_sample`) from the growth under the flood.
Run with `lbdsil bench flood --clock x4 --rate 20000 --flood-seconds 10`.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from benchmarks.fuzz import KEY, Fuzzer
from benchmarks.processes import start_cli, stop
from sil.recordings import check_tlog
from wire import dialect
from wire.addresses import parse_clock
from wire.link import LinkConfig, free_tcp_port
from world_model.scenario import ScenarioRef

POOL_SIZE = 4096


def bad_input_pool(n_uav: int, seed: int = 0) -> list[tuple[int, bytes]]:
    """(sysid, payload) samples of bad input; sysid 99 is a vehicle that does not exist."""
    m = dialect.load()
    tx = m.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = np.random.default_rng(seed)
    valid = [
        m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx),
        m.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b110111111000, 10.0, 10.0, -80.0, 0, 0, 0, 0, 0, 0, 0, 0
        ).pack(tx),
    ]
    slow = (b"\xfd\x09" + bytes(8)) * 200  # 2 kB of frame starts: ~0.5 ms to parse
    oversize = bytes(rng.integers(0, 256, 70_000, dtype=np.uint8))
    pool = []
    for i in range(POOL_SIZE):
        sysid = 1 + i % n_uav
        r = rng.random()
        if r < 0.55:
            data = rng.integers(0, 256, int(rng.integers(1, 301)), dtype=np.uint8).tobytes()
        elif r < 0.75:
            frame = bytearray(valid[i % 2])
            frame[int(rng.integers(1, len(frame)))] ^= 0xFF  # bad CRC (or a bad header)
            data = bytes(frame)
        elif r < 0.85:
            frame = valid[i % 2]
            data = frame[: int(rng.integers(1, len(frame)))]  # cut short
        elif r < 0.90:
            sysid, data = 99, b"\xfd\x01" + bytes(10)
        elif r < 0.99:
            data = slow
        else:
            data = oversize
        pool.append((sysid, data))
    return pool


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _jitter(ticks: list[tuple[float, int]], nominal_s: float, start: float, end: float) -> dict:
    """|interval - nominal| between consecutive clock samples that arrived within [start, end)."""
    errors = [
        abs((t1 - t0) - nominal_s * (s1 - s0)) * 1e3
        for (t0, s0), (t1, s1) in itertools.pairwise(ticks)
        if start <= t0 and t1 < end and s1 > s0
    ]
    if not errors:
        return {"ticks": 0, "jitter_p50_ms": None, "jitter_p99_ms": None, "jitter_max_ms": None}
    a = np.array(errors)
    return {
        "ticks": len(errors),
        "jitter_p50_ms": round(float(np.percentile(a, 50)), 2),
        "jitter_p99_ms": round(float(np.percentile(a, 99)), 2),
        "jitter_max_ms": round(float(a.max()), 2),
    }


class _RssWatcher:
    """Samples a process's RSS every 0.1 s on a thread of its own: (monotonic time, MB)."""

    def __init__(self, pid: int):
        self.pid, self.samples = pid, []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while not self._done.wait(0.1):
            v = _rss_mb(self.pid)
            if v is not None:
                self.samples.append((time.monotonic(), v))

    def stop(self) -> None:
        self._done.set()
        self._thread.join(5)


@dataclass
class _Phases:
    """When each phase began (monotonic seconds) and how many bad samples the flood sent."""

    primer_at: float
    """The first oversize primer sample."""
    quiet_start: float
    """The quiet phase, after the primer."""
    flood_start: float
    """The flood."""
    flood_end: float
    """The flood's last sample."""
    sent: int
    """Bad samples sent."""


def _check(scenario: ScenarioRef, clock: str, rate_hz: float, flood_s: float, quiet_s: float, pool: str):
    """The scenario and the nominal wall seconds per clock tick; ValueError for settings that cannot run."""
    if pool not in ("bad", "fuzz"):
        raise ValueError(f"pool = {pool!r}: choose bad or fuzz")
    speed = parse_clock(clock)
    if speed <= 0:
        raise ValueError(f"clock = {clock!r}: the flood benchmark needs a free-running clock (realtime or x<k>)")
    if not (0 < flood_s <= 600 and 0 < rate_hz <= 1e6):
        raise ValueError("flood_s must lie in (0, 600] and rate_hz in (0, 1e6]")
    sc = scenario.load()
    nominal_s = sc.time.slot_s / speed
    if quiet_s + flood_s + 2.0 > sc.time.episode_slots * nominal_s:
        raise ValueError(
            f"quiet {quiet_s:g} s + flood {flood_s:g} s: longer than the episode at {clock} "
            f"({sc.time.episode_slots * nominal_s:g} s wall)"
        )
    return sc, nominal_s


def _world_args(scenario: ScenarioRef, clock: str, port: int, session: str, tmp: Path, key_file: Path | None) -> list[str]:
    """`lbdsil world`, airborne, connecting to this process's listener; .tlog and summary in `tmp`."""
    return [
        "world",
        "--scenario",
        scenario.path,
        *[a for o in scenario.overrides for a in ("--set", o)],
        "--clock",
        clock,
        "--airborne",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--session",
        session,
        "--tlog",
        str(tmp / "flood.tlog"),
        "--summary",
        str(tmp / "summary.json"),
        *(["--mavlink-key", str(key_file)] if key_file else []),
    ]


def _flood(pubs: dict, next_sample, rate_hz: float, flood_s: float, quiet_s: float) -> _Phases:
    """The primer, the quiet phase, then `next_sample()` published at `rate_hz` for `flood_s`."""
    # zenoh's receiving side takes ~20 MB once, after its first few large samples: a primer
    # of oversize ones keeps that one-time library cost (reported apart) out of the growth
    # the flood causes
    time.sleep(0.5)
    primer_at = time.monotonic()
    for _ in range(5):
        pubs[1].put(bytes(70_000))
        time.sleep(0.1)
    quiet_start = time.monotonic()
    time.sleep(quiet_s)
    flood_start = time.monotonic()
    chunk = max(1, int(rate_hz / 1000))  # a chunk per millisecond
    sent = 0
    while time.monotonic() < flood_start + flood_s:
        for _ in range(chunk):
            sysid, data = next_sample()
            pubs[sysid].put(data)
        sent += chunk
        ahead = flood_start + sent / rate_hz - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    return _Phases(primer_at, quiet_start, flood_start, time.monotonic(), sent)


def bench_flood(
    scenario: ScenarioRef,
    clock: str = "x4",
    rate_hz: float = 20_000.0,
    flood_s: float = 10.0,
    quiet_s: float = 3.0,
    start_timeout_s: float = 60.0,
    pool: str = "bad",
) -> dict:
    """`pool`: "bad" (the pool above) or "fuzz" (`benchmarks.fuzz.Fuzzer`'s mutated, signed companion
    frames, generated as they are sent; the world then signs and checks signatures)."""
    sc, nominal_s = _check(scenario, clock, rate_hz, flood_s, quiet_s, pool)
    port = free_tcp_port()
    session_name = f"flood{port}"
    clink = LinkConfig(listen=(f"tcp/127.0.0.1:{port}",), session=session_name)
    ticks: list[tuple[float, int]] = []
    if pool == "fuzz":
        fuzzer = Fuzzer(sc.uav.count, seed=0)
        next_sample = fuzzer.__next__
        sysids = set(range(1, sc.uav.count + 1)) | {1}
    else:
        samples = bad_input_pool(sc.uav.count)
        next_sample = itertools.cycle(samples).__next__
        sysids = {s for s, _ in samples}
    with tempfile.TemporaryDirectory(prefix="lbdsil-flood-") as tmp_dir, zenoh.open(clink.zenoh_config()) as session:
        tmp = Path(tmp_dir)

        def on_clock(sample: zenoh.Sample) -> None:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                ticks.append((time.monotonic(), int(json.loads(sample.payload.to_bytes())["slot"])))

        sub = session.declare_subscriber(clink.clock_key(), on_clock)
        pubs = {sysid: session.declare_publisher(clink.vehicle_in(sysid)) for sysid in sysids}
        key_file = None
        if pool == "fuzz":
            key_file = tmp / "fuzz.key"
            key_file.write_bytes(KEY)
            key_file.chmod(0o600)
        world = start_cli(_world_args(scenario, clock, port, session_name, tmp, key_file), tmp / "world.log")
        rss = _RssWatcher(world.pid)
        try:
            deadline = time.monotonic() + start_timeout_s
            while len(ticks) < 3 and time.monotonic() < deadline and world.poll() is None:
                time.sleep(0.05)
            if len(ticks) < 3:
                raise RuntimeError(
                    f"the world did not tick within {start_timeout_s:g} s:\n" + (tmp / "world.log").read_text()[-2000:]
                )
            phases = _flood(pubs, next_sample, rate_hz, flood_s, quiet_s)
            time.sleep(1.0)  # the world works off its backlog
        finally:
            stop(world)
            rss.stop()
            sub.undeclare()
            for pub in pubs.values():
                pub.undeclare()
        if world.returncode != 0 or not (tmp / "summary.json").exists():
            raise RuntimeError(f"the world exited with {world.returncode}:\n" + (tmp / "world.log").read_text()[-2000:])
        summary = json.loads((tmp / "summary.json").read_text())
        tlog = check_tlog(str(tmp / "flood.tlog"))
    head = {"benchmark": "flood", "pool": pool, "clock": clock, "scenario": sc.name, "uavs": sc.uav.count}
    return head | _report(summary, tlog, ticks, rss.samples, phases, nominal_s, rate_hz, flood_s, quiet_s)


def _report(
    summary: dict,
    tlog: dict,
    ticks: list,
    rss: list,
    ph: _Phases,
    nominal_s: float,
    rate_hz: float,
    flood_s: float,
    quiet_s: float,
) -> dict:
    """The jitter of each phase, the RSS before and under the flood, the world's inbox ledger."""
    mav_in = summary["inbox"]["mav_in"]
    accounted = mav_in["received"] == (
        mav_in["parsed"]
        + sum(mav_in["rejected"].values())
        + mav_in["dropped_full"]
        + mav_in["dropped_oversize"]
        + mav_in["queued"]
    )
    unprimed = [v for t, v in rss if t < ph.primer_at]
    before = [v for t, v in rss if ph.quiet_start + quiet_s / 2 <= t < ph.flood_start]
    during = [v for t, v in rss if ph.flood_start <= t]
    base = float(np.median(before)) if before else None
    peak = max(during) if during else None
    rejected_log = summary["recordings"]["rejected_log"]
    return {
        "nominal_tick_ms": round(nominal_s * 1e3, 3),
        "rate_target_hz": rate_hz,
        "rate_sent_hz": round(ph.sent / (ph.flood_end - ph.flood_start)),
        "samples_sent": ph.sent,
        "flood_s": flood_s,
        "results": [
            {"phase": "quiet", **_jitter(ticks, nominal_s, ph.quiet_start, ph.flood_start)},
            {"phase": "flood", **_jitter(ticks, nominal_s, ph.flood_start, ph.flood_end)},
        ],
        "rss_mb": {
            "before_flood": round(base, 1) if base else None,
            "peak": round(peak, 1) if peak else None,
            "growth": round(peak - base, 1) if base and peak else None,
            "zenoh_first_large_sample": round(base - unprimed[-1], 1) if base and unprimed else None,
        },
        "world_clock": summary["clock"],
        "inbox": mav_in,
        "accounted": accounted,
        "tlog": {k: tlog[k] for k in ("records", "bytes", "whole")},
        "rejected_log": {k: rejected_log[k] for k in ("lines", "not_logged", "bytes")},
        "slots": summary["slots"],
        "real_time_factor": round(summary["real_time_factor"], 2),
    }
