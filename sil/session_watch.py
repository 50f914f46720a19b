"""What a session launcher watches while the session flies: the world's sealed metrics (the status
view in the terminal) and its recording (the session view), and its children's exits."""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from wire.json_seal import JsonSeal
from wire.link import FrameLink, Inbox, LinkConfig
from wire.messages import MessageError, RuntimeReport
from wire.metrics_message import SlotMetrics

from .children import Proc
from .view import RecordingTail, ViewServer


def decode_metrics(doc) -> SlotMetrics | None:
    """A metrics sample as the world sent it, or None if it is not one (another version, a field
    missing or of the wrong type or size: `wire.metrics_message`)."""
    try:
        return SlotMetrics.decode(doc)
    except MessageError:
        return None


def render_status(metrics: SlotMetrics | None, runtimes: dict[int, RuntimeReport]) -> str:
    if metrics is None:
        return "waiting for the world ..."
    ep = metrics.episode
    lines = [
        f"slot {metrics.slot:>4}  peak AoI {ep.peak_aoi_s:6.1f} s  mean AoI {ep.mean_aoi_s:6.1f} s"
        f"  oldest {metrics.max_age_s:6.1f} s  dead {ep.dead_uavs}  collisions {ep.collisions}"
    ]
    for v in metrics.uavs:
        rt = runtimes.get(v.sysid)
        lines.append(
            f"  UAV {v.sysid}: {v.mode:<9} battery {v.battery_fraction:6.1%}  "
            f"pos ({v.pos_m[0]:7.1f}, {v.pos_m[1]:7.1f}) m  alt {v.alt_m:5.1f} m"
            f"{'  charging' if v.charging else '          '}  runtime {rt.phase if rt else '-'}"
        )
    return "\n".join(lines)


@dataclass
class Watch:
    """What the launcher saw while the session flew."""

    metrics: SlotMetrics | None = None
    """The world's last metrics that verified and decoded."""
    statuses: dict[int, RuntimeReport] = field(default_factory=dict)
    """Each runtime's last report, as the world's metrics carry it."""
    bad_metrics: int = 0
    """Samples on the metrics key that did not verify or decode (counted, never fatal)."""
    gone: dict[int, float] = field(default_factory=dict)
    """Vehicle -> wall seconds after the start when its runtime process ended."""
    failure: str = ""


def watch_session(
    status_every_s: float,
    link: LinkConfig,
    seal_key: bytes,
    world: Proc,
    runtimes: dict[int, Proc],
    started: float,
    view: ViewServer | None,
    tail: RecordingTail,
    stop: threading.Event,
) -> Watch:
    """Follow the session until the world ends, `stop` is set or a runtime fails before the start:
    the world's sealed metrics for the status view, the recording for the session view."""
    w = Watch()
    with zenoh.open(link.zenoh_config()) as session:  # opened only after every spawn
        fl = FrameLink(session, link)
        inbox = Inbox()
        fl.subscribe(link.metrics_key(), inbox)
        seal = JsonSeal(seal_key)  # the world's metrics, sealed with the session key
        last_view = 0.0
        try:
            while not stop.is_set() and world.running:
                for key_expr, data in inbox.drain():
                    doc = seal.open(key_expr, data)
                    named = link.parse_key(key_expr)
                    m = decode_metrics(doc) if doc is not None and named is not None and named.kind == "metrics" else None
                    if m is not None:
                        w.metrics = m
                        w.statuses.update(m.runtimes)
                    else:  # unsigned JSON from anyone on the network: counted, never fatal
                        w.bad_metrics += 1
                for sysid, p in runtimes.items():
                    if not p.running and sysid not in w.gone:
                        w.gone[sysid] = time.monotonic() - started
                        if p.p.returncode != 0 and w.metrics is None:  # it never flew: fail fast
                            w.failure = f"runtime {sysid} exited with rc {p.p.returncode} before the session started: {p.error()}"
                if w.failure:
                    break
                if view is not None:  # from the world's recording: every slot, none lost on the way
                    for doc in tail.read():
                        view.state.push(doc)
                now = time.monotonic()
                if status_every_s and now - last_view >= status_every_s:
                    lines = render_status(w.metrics, w.statuses) + (f"\nview: {view.url}" if view is not None else "")
                    if sys.stdout.isatty():
                        sys.stdout.write("\x1b[2J\x1b[H" + lines + "\n")
                    else:
                        print(lines, flush=True)
                    last_view = now
                time.sleep(0.05)
        finally:
            fl.close()
    return w
