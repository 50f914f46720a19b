"""MAVLink over Eclipse Zenoh: session configuration, key expressions, a frame link.

Key expressions (docs/protocol.md):
    <prefix>/<session>/uav/<sysid>/mav/out   raw MAVLink2 frames the vehicle sends
    <prefix>/<session>/uav/<sysid>/mav/in    raw MAVLink2 frames sent to the vehicle
    <prefix>/<session>/clock                 session clock (JSON: slot, sim time, mode)
    <prefix>/<session>/metrics               session metrics (JSON)
One sample carries one or more whole frames; payload encoding "application/x-mavlink2".
Never fork a process after a session is open (spawn instead); callbacks only enqueue.
"""

from __future__ import annotations

import json
import socket
import threading
from collections import deque
from dataclasses import dataclass, field

import zenoh

MAVLINK_ENCODING = "application/x-mavlink2"
JSON_ENCODING = "application/json"


@dataclass(frozen=True)
class LinkConfig:
    mode: str = field(default="peer", metadata={"choices": ("peer", "client", "router")})
    """Zenoh mode: peer (default, loopback), client (through a router) or router."""
    listen: tuple[str, ...] = field(default=(), metadata={"metavar": "ENDPOINT"})
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    connect: tuple[str, ...] = field(default=(), metadata={"metavar": "ENDPOINT"})
    """Endpoints to connect to."""
    multicast_scouting: bool = False
    """Multicast scouting (off: it stalls in containers and leaks beyond loopback)."""
    prefix: str = "lbdsil"
    """First key-expression chunk."""
    session: str = "default"
    """Session name: several SIL sessions can share a Zenoh network."""
    block_when_congested: bool = True
    """Publishers wait for the network instead of dropping samples (a SIL run must not lose
    telemetry just because it runs faster than real time; impairments are applied on purpose)."""

    def validate(self) -> "LinkConfig":
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode = {self.mode!r}: must be peer, client or router")
        for ep in self.listen + self.connect:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r}: expected <proto>/<address>, e.g. tcp/127.0.0.1:7447")
        for name in ("prefix", "session"):
            v = getattr(self, name)
            if not v or any(c in v for c in "/*$#?"):
                raise ValueError(f"{name} = {v!r}: must be one non-empty key chunk without / * $ # ?")
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one connect endpoint")
        return self

    def zenoh_config(self) -> zenoh.Config:
        self.validate()
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return c

    def key(self, *chunks: object) -> str:
        return "/".join([self.prefix, self.session, *map(str, chunks)])

    def vehicle_out(self, sysid: int | str) -> str:
        return self.key("uav", sysid, "mav", "out")

    def vehicle_in(self, sysid: int | str) -> str:
        return self.key("uav", sysid, "mav", "in")


MAX_SAMPLE_BYTES = 256 * 1024
"""Largest transport sample accepted: a sample holds one vehicle's frames of one slot (MAVLink frames are
at most 280 bytes; a slot's telemetry and beacons of 100 sensors stay far below this) or a small JSON."""


def free_tcp_port() -> int:
    """A currently free TCP port on 127.0.0.1 (for tests and local sessions)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Inbox:
    """Thread-safe queue of (key, payload) filled by Zenoh callbacks (which must never block),
    bounded in samples, in bytes and per sample; every drop is counted by cause."""

    maxlen: int = 10_000
    """Samples held at most; when full the oldest goes (counted in `dropped`)."""
    max_bytes: int = 64 * 2**20
    """Payload bytes held at most; when over the oldest go (counted in `dropped`)."""
    max_sample_bytes: int = MAX_SAMPLE_BYTES
    """A larger sample is dropped on arrival (counted in `oversize`)."""
    _items: deque = field(default_factory=deque)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _bytes: int = 0
    dropped: int = 0
    oversize: int = 0

    def push(self, item) -> None:
        size = len(item[1]) if isinstance(item, tuple) and len(item) == 2 else 0
        with self._lock:
            if size > self.max_sample_bytes:
                self.oversize += 1
                return
            while self._items and (len(self._items) >= self.maxlen or self._bytes + size > self.max_bytes):
                old = self._items.popleft()
                self._bytes -= len(old[1]) if isinstance(old, tuple) and len(old) == 2 else 0
                self.dropped += 1
            self._items.append(item)
            self._bytes += size

    def drain(self) -> list:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
        return items

    def counters(self) -> dict[str, int]:
        return {"dropped_full": self.dropped, "dropped_oversize": self.oversize}


class FrameLink:
    """Publish and receive raw MAVLink frames on vehicle keys over one open Zenoh session."""

    def __init__(self, session: zenoh.Session, cfg: LinkConfig):
        self.session, self.cfg = session, cfg
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list = []

    def publish(self, key: str, payload: bytes, encoding: str = MAVLINK_ENCODING) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.BLOCK if self.cfg.block_when_congested else zenoh.CongestionControl.DROP
            pub = self._pubs[key] = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding),
                                                                   congestion_control=cc)
        pub.put(payload)

    def subscribe(self, key: str, inbox: Inbox) -> None:
        """Every sample on `key` (may contain wildcards) lands in `inbox` as (key, bytes)."""
        def on_sample(sample: zenoh.Sample) -> None:
            inbox.push((str(sample.key_expr), sample.payload.to_bytes()))
        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()
        self._subs.clear()
        self._pubs.clear()
