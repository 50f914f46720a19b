"""The session view: a web page of the area, the LBDs and their charging radius, the sensors
coloured by age, the fleet (track, battery, mode, target) and the peak / mean AoI over time.

`lbdsil launch --view [HOST:PORT]` serves it live from the world's metrics (one document per
slot, `sil.world.World.metrics`, a `wire.metrics_message.SlotMetrics`) as the world records them;
`lbdsil view SESSION_DIR` replays a finished session from that recording (`metrics.jsonl`,
written by the world: `sil.recordings.MetricsLog`). The
page (`view_page.html`) is one self-contained file, no external assets (it works offline), that
polls `state.json`.

The server is the standard library's `ThreadingHTTPServer` (a page and two JSON documents need no
framework): GET only (any other method 405), the paths `/`, `/state.json?since=N` and
`/layout.json` (anything else 404, a malformed query 400), HTTP/1.0 (one request per
connection, a 10 s socket timeout, at most `MAX_CLIENTS` at once), and on a loopback address only
requests whose Host header names a loopback host (no DNS rebinding). It binds only the address it
is given, loopback by default.
"""

from __future__ import annotations

import ipaddress
import json
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from wire.metrics_message import SlotMetrics

from .recordings import finite

DEFAULT_ADDRESS = "127.0.0.1:8765"
"""Where `--view` without a value serves."""
MAX_CLIENTS = 16
"""Connections served at once; more are closed unanswered (and counted)."""
MAX_BATCH = 2000
"""Slots of history one state.json answer carries (the page asks again from `next`)."""
MAX_HISTORY = 100_000
"""Slots of history kept (the oldest go first)."""
RECORDING = "metrics.jsonl"
"""The metrics recording in a session directory."""
VERSION = 1
"""Of the state.json and layout.json documents."""


def parse_address(text: str) -> tuple[str, int]:
    """'HOST:PORT' (an IP address or localhost; [v6]:PORT) -> (host, port); port 0 = a free one."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"view address {text!r}: must be HOST:PORT with a port 0..65535 (e.g. {DEFAULT_ADDRESS})")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ValueError(
                f"view address {text!r}: the host must be an IP address or localhost (the view binds exactly where it is told)"
            ) from None
    return host, int(port)


def view_layout(scenario) -> dict:
    """What the page draws once: the area, the LBDs, the charging radius, sizes and the clock."""
    return {
        "version": VERSION,
        "scenario": scenario.name,
        "area": {"center_m": list(scenario.area.center_m), "radius_m": scenario.area.radius_m},
        "lbds_m": [list(p) for p in scenario.laser.lbd_positions_m()],
        "charging_radius_m": scenario.laser.charging_radius_m,
        "altitude_m": scenario.uav.altitude_m,
        "n_uav": scenario.uav.count,
        "n_sensor": scenario.sensors.count,
        "slot_s": scenario.time.slot_s,
        "episode_slots": scenario.time.episode_slots,
    }


def view_frame(doc: dict) -> dict:
    """The part of one metrics document the page shows; the document is decoded as
    `wire.metrics_message.SlotMetrics` first (a `MessageError`, a ValueError, names what is wrong:
    a view never draws what it did not understand). A document without a version is read as
    version 1: a recording of a world older than the version field."""
    m = SlotMetrics.decode(doc, allow_unversioned=True)
    ep = m.episode
    return {
        "slot": m.slot,
        "sim_time_s": m.sim_time_s,
        "peak_aoi_s": ep.peak_aoi_s,
        "mean_aoi_s": ep.mean_aoi_s,
        "max_age_s": m.max_age_s,
        "mean_age_s": m.mean_age_s,
        "dead_uavs": ep.dead_uavs,
        "collisions": ep.collisions,
        "uavs": [
            {
                "sysid": u.sysid,
                "mode": u.mode,
                "pos_m": list(u.pos_m),
                "battery_fraction": u.battery_fraction,
                "alive": u.alive,
                "charging": u.charging,
                "armed": u.armed,
                "alt_m": u.alt_m,
                "target_m": None if u.target_m is None else list(u.target_m),
            }
            for u in m.uavs
        ],
        "sensors": m.sensors.encode(),
    }


class ViewState:
    """What the page is shown: the layout, the latest frame and a light per-slot history (AoI figures
    and every UAV's position: the plot and the tracks). Thread-safe: the session or the replay
    pushes, the server's threads read."""

    def __init__(self, layout: dict, max_history: int = MAX_HISTORY):
        self.layout = layout
        self.max_history = max_history
        self._lock = threading.Lock()
        self._history: list[dict] = []
        self._first = 0  # index of _history[0] since the start (older slots were let go)
        self._latest: dict | None = None
        self.done = False
        self.frames = 0
        self.rejected = 0
        """Metrics documents refused by `view_frame` (counted, never fatal)."""
        self.last_refusal = ""
        """Why the last of them was refused (e.g. a recording of another version)."""

    def push(self, metrics: dict) -> bool:
        try:
            frame = view_frame(metrics)
        except ValueError as exc:
            self.rejected += 1
            self.last_refusal = str(exc)
            return False
        light = {k: frame[k] for k in ("slot", "sim_time_s", "peak_aoi_s", "mean_aoi_s", "max_age_s", "mean_age_s")}
        light["uav_xy"] = [u["pos_m"] for u in frame["uavs"]]
        with self._lock:
            if self._latest is not None and self._history and self._history[-1]["slot"] == frame["slot"]:
                self._history[-1] = light  # the same slot again (a world that waits): replaced
            else:
                self._history.append(light)
                if len(self._history) > self.max_history:
                    drop = len(self._history) - self.max_history
                    del self._history[:drop]
                    self._first += drop
            self._latest = frame
            self.frames += 1
        return True

    def finish(self) -> None:
        self.done = True

    def snapshot(self, since: int) -> dict:
        """The latest frame and the history from index `since` on (at most MAX_BATCH of it)."""
        with self._lock:
            start = max(since, self._first)
            part = self._history[start - self._first : start - self._first + MAX_BATCH]
            return {
                "version": VERSION,
                "latest": self._latest,
                "history": part,
                "from": start,
                "next": start + len(part),
                "done": self.done,
                "frames": self.frames,
                "rejected": self.rejected,
            }


def _page() -> bytes:
    return resources.files("sil").joinpath("view_page.html").read_bytes()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = MAX_CLIENTS

    def __init__(self, address: tuple[str, int], state: ViewState):
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        super().__init__(address, _Handler)
        self.state = state
        self.page = _page()
        self.slots = threading.BoundedSemaphore(MAX_CLIENTS)
        self.counters = {"requests": 0, "served": 0, "client_errors": 0, "busy": 0}
        host = address[0]
        self.loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            self.counters["busy"] += 1
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


def _host_is_loopback(host_header: str) -> bool:
    host = host_header.strip()
    host = host[1 : host.index("]")] if host.startswith("[") and "]" in host else host.rsplit(":", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "lbdsil-view"
    sys_version = ""
    protocol_version = "HTTP/1.0"
    default_request_version = "HTTP/1.0"  # no bare HTTP/0.9 answers: every error has its status line
    timeout = 10.0

    def do_GET(self) -> None:
        srv = self.server
        srv.counters["requests"] += 1
        if srv.loopback and not _host_is_loopback(self.headers.get("Host", "")):
            self.send_error(HTTPStatus.FORBIDDEN, "a loopback view answers loopback host names only")
            return
        url = urlsplit(self.path)
        try:
            query = parse_qs(url.query, strict_parsing=bool(url.query), max_num_fields=4)
        except ValueError:
            self.send_error(HTTPStatus.BAD_REQUEST, "malformed query")
            return
        if url.path in ("/", "/layout.json") and url.query:
            self.send_error(HTTPStatus.BAD_REQUEST, f"{url.path} takes no query")
        elif url.path == "/":
            self._send(srv.page, "text/html; charset=utf-8")
        elif url.path == "/layout.json":
            self._json(srv.state.layout)
        elif url.path == "/state.json":
            since = query.pop("since", ["0"])
            if query or len(since) != 1 or not since[0].isdigit() or len(since[0]) > 12:
                self.send_error(HTTPStatus.BAD_REQUEST, "state.json takes one parameter: since=<slot index>")
                return
            self._json(srv.state.snapshot(int(since[0])))
        else:
            self.send_error(HTTPStatus.NOT_FOUND)

    def _json(self, doc: dict) -> None:
        self._send(json.dumps(finite(doc), separators=(",", ":"), allow_nan=False).encode(), "application/json")

    def _send(self, body: bytes, content_type: str) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header(
            "Content-Security-Policy",
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'; img-src 'self' data:",
        )
        self.end_headers()
        self.wfile.write(body)
        self.server.counters["served"] += 1

    def send_error(self, code, message=None, explain=None) -> None:
        # the standard handler answers an unknown method 501 and a bad version 505: the client's fault, 4xx
        code = HTTPStatus.METHOD_NOT_ALLOWED if code == HTTPStatus.NOT_IMPLEMENTED else code
        code = HTTPStatus.BAD_REQUEST if code >= 500 else code
        self.server.counters["client_errors"] += 1
        super().send_error(code, message, explain)

    def send_response(self, code, message=None) -> None:
        super().send_response(code, message)
        if code == HTTPStatus.METHOD_NOT_ALLOWED:
            self.send_header("Allow", "GET")

    def log_message(self, format, *args) -> None:  # counted in `counters`, not printed per request
        pass


class ViewServer:
    """`with ViewServer(state, "127.0.0.1:8765") as view:` serves the page until the block ends."""

    def __init__(self, state: ViewState, address: str = DEFAULT_ADDRESS):
        host, port = parse_address(address)
        self.state = state
        try:
            self.httpd = _Server((host, port), state)
        except OSError as exc:
            raise OSError(exc.errno, f"view: cannot listen on {address}: {exc.strerror}") from None
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.1}, name="view", daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"

    @property
    def counters(self) -> dict:
        return dict(self.httpd.counters)

    def __enter__(self) -> ViewServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._thread.is_alive():
            self.httpd.shutdown()
            self._thread.join(5.0)
        self.httpd.server_close()


class RecordingTail:
    """A metrics recording read as the world writes it: whole lines only (a line still being
    written waits for the next read), from where the last read stopped. The first line is the
    layout header; a line that is not a JSON object is skipped and counted. Reads at most
    `max_read_bytes` per call (a long session catches up over a few calls)."""

    def __init__(self, path: str | Path, max_read_bytes: int = 8 << 20):
        self.path = Path(path)
        self.max_read_bytes = max_read_bytes
        self.offset = 0
        self.partial = b""
        self.layout: dict | None = None
        self.lines = 0
        self.skipped = 0

    def read(self) -> list[dict]:
        """The documents completed since the last call ([] while the file does not exist)."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read(self.max_read_bytes)
        except FileNotFoundError:
            return []
        self.offset += len(data)
        *lines, self.partial = (self.partial + data).split(b"\n")
        docs = []
        for line in lines:
            self.lines += 1
            try:
                doc = json.loads(line)
            except ValueError:
                doc = None
            if self.lines == 1:  # the header, or nothing of use
                self.layout = doc.get("layout") if isinstance(doc, dict) and isinstance(doc.get("layout"), dict) else None
                self.skipped += self.layout is None
            elif isinstance(doc, dict):
                docs.append(doc)
            else:
                self.skipped += 1
        return docs


def read_recording(session_dir: str | Path) -> tuple[dict, list[dict], int]:
    """(layout, metrics documents, lines skipped) of a finished session's metrics recording; a last
    line without its end (a session cut off mid-write) counts as skipped."""
    path = Path(session_dir) / RECORDING
    if not path.is_file():
        raise ValueError(f"{session_dir}: no {RECORDING} (a session of lbdsil launch writes one)")
    tail, size = RecordingTail(path), path.stat().st_size
    docs: list[dict] = []
    while tail.offset < size:
        before = tail.offset
        docs += tail.read()
        if tail.offset == before:  # the file shrank under us: what was read is what there is
            break
    if tail.layout is None:
        raise ValueError(f"{path}: the first line is not the layout header")
    return tail.layout, docs, tail.skipped + (1 if tail.partial.strip() else 0)


@dataclass(frozen=True)
class ViewConfig:
    """`lbdsil view SESSION_DIR`: replay a finished session in the view."""

    session_dir: str = field(default="", metadata={"positional": True, "metavar": "SESSION_DIR"})
    """A session directory of `lbdsil launch` (its metrics.jsonl)."""
    address: str = DEFAULT_ADDRESS
    """HOST:PORT the page is served on (an IP address or localhost; port 0 = a free one)."""
    rate_hz: float = 10.0
    """Slots replayed per wall second (0 = the whole session at once)."""
    serve_s: float = 0.0
    """Stop this many wall seconds after the replay ended (0 = serve until interrupted)."""

    def validate(self) -> ViewConfig:
        if not self.session_dir:
            raise ValueError("session_dir = '': a session directory is needed (lbdsil view SESSION_DIR)")
        parse_address(self.address)
        if not (math.isfinite(self.rate_hz) and self.rate_hz >= 0):
            raise ValueError(f"rate_hz = {self.rate_hz!r}: must be >= 0")
        if not (math.isfinite(self.serve_s) and self.serve_s >= 0):
            raise ValueError(f"serve_s = {self.serve_s!r}: must be >= 0")
        return self


def replay(cfg: ViewConfig, stop: threading.Event | None = None, on_serving=None) -> dict:
    """Serve the page and feed it the session's slots at `rate_hz`; returns the counts."""
    cfg = cfg.validate()
    stop = stop or threading.Event()
    layout, docs, skipped = read_recording(cfg.session_dir)
    state = ViewState(layout)
    with ViewServer(state, cfg.address) as view:
        if on_serving:
            on_serving(view.url)
        t0 = time.monotonic()
        for k, doc in enumerate(docs):
            if cfg.rate_hz > 0:
                stop.wait(max(0.0, t0 + k / cfg.rate_hz - time.monotonic()))
            if stop.is_set():
                break
            state.push(doc)
        state.finish()
        stop.wait(cfg.serve_s if cfg.serve_s > 0 else None)
        return {
            "url": view.url,
            "slots": len(docs),
            "shown": state.frames,
            "rejected": state.rejected,
            "last_refusal": state.last_refusal or None,
            "skipped_lines": skipped,
            "requests": view.counters,
        }
