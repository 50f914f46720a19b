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

from .children import Proc
from .view import RecordingTail, ViewServer, view_frame


def metrics_ok(doc) -> bool:
    """A metrics sample the status view and the session view can show (`sil.view.view_frame` checks
    it field by field), with a runtimes table of int keys."""
    try:
        view_frame(doc)
    except ValueError:
        return False
    rts = doc.get("runtimes", {})
    return isinstance(rts, dict) and all(isinstance(k, str) and k.isdigit() and isinstance(v, dict) for k, v in rts.items())


def render_status(metrics: dict | None, runtimes: dict[int, dict]) -> str:
    if not metrics:
        return "waiting for the world ..."
    lines = [
        f"slot {metrics['slot']:>4}  peak AoI {metrics['peak_aoi_s']:6.1f} s  mean AoI {metrics['mean_aoi_s']:6.1f} s"
        f"  oldest {metrics['max_age_s']:6.1f} s  dead {metrics['dead_uavs']}  collisions {metrics['collisions']}"
    ]
    for v in metrics["uavs"]:
        rt = runtimes.get(v["sysid"], {})
        lines.append(
            f"  UAV {v['sysid']}: {v['mode']:<9} battery {v['battery_fraction']:6.1%}  "
            f"pos ({v['pos_m'][0]:7.1f}, {v['pos_m'][1]:7.1f}) m  alt {v['alt_m']:5.1f} m"
            f"{'  charging' if v['charging'] else '          '}  runtime {rt.get('phase', '-')}"
        )
    return "\n".join(lines)


@dataclass
class Watch:
    """What the launcher saw while the session flew."""

    metrics: dict | None = None
    """The world's last metrics document that verified."""
    statuses: dict[int, dict] = field(default_factory=dict)
    """Each runtime's last status, as the world's metrics carry it."""
    bad_metrics: int = 0
    """Samples on the metrics key that did not verify or parse (counted, never fatal)."""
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
                    if doc is not None and named is not None and named.kind == "metrics" and metrics_ok(doc):
                        w.metrics = doc
                        w.statuses.update({int(k): v for k, v in doc.get("runtimes", {}).items()})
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
