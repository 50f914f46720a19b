"""MAVLink over Eclipse Zenoh: session configuration, key expressions, a frame link.

Key expressions (docs/protocol.md):
    <prefix>/<session>/uav/<sysid>/mav/out   raw MAVLink2 frames the vehicle sends
    <prefix>/<session>/uav/<sysid>/mav/fleet the vehicle's fleet state: the copies of its frames a
                                             teammate needs (`wire.frames.FLEET_STATE_MESSAGES`)
    <prefix>/<session>/uav/<sysid>/mav/in    raw MAVLink2 frames sent to the vehicle
    <prefix>/<session>/clock                 session clock (JSON: slot, sim time, mode)
    <prefix>/<session>/metrics               session metrics (JSON)
One sample carries one or more whole frames; payload encoding "application/x-mavlink2".
Never fork a process after a session is open (spawn instead); callbacks only enqueue.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from .addresses import check_endpoint_port

log = logging.getLogger(__name__)

MAVLINK_ENCODING = "application/x-mavlink2"
JSON_ENCODING = "application/json"


@dataclass(frozen=True)
class LinkConfig:
    mode: str = field(default="", metadata={"choices": ("peer", "client", "router"), "metavar": "MODE"})
    """Zenoh mode: peer (loopback), client (through a router) or router; '' = the --zenoh-config
    file's mode, else peer."""
    listen: tuple[str, ...] = field(default=(), metadata={"metavar": "ENDPOINT"})
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447; empty = the --zenoh-config file's (if it
    names any), else none."""
    connect: tuple[str, ...] = field(default=(), metadata={"metavar": "ENDPOINT"})
    """Endpoints to connect to, e.g. tls/ground.example:7448; empty = the --zenoh-config file's."""
    zenoh_config_file: str = field(default="", metadata={"flag": "--zenoh-config", "metavar": "FILE.json5"})
    """A full zenoh JSON5 config (TLS certificates, access control, ...: deploy/zenoh/); --mode,
    --listen and --connect apply on top when given, and multicast scouting is --multicast-scouting
    (off) whatever the file says."""
    multicast_scouting: bool = False
    """Multicast scouting (off: it stalls in containers and leaks beyond loopback)."""
    prefix: str = "lbdsil"
    """First key-expression chunk."""
    session: str = "sil"
    """Session name: several SIL sessions can share a Zenoh network."""
    block_when_congested: bool = True
    """Publishers wait for the network instead of dropping samples (a SIL run must not lose
    telemetry just because it runs faster than real time; impairments are applied on purpose)."""

    def validate(self) -> LinkConfig:
        if self.mode not in ("", "peer", "client", "router"):
            raise ValueError(f"mode = {self.mode!r}: must be peer, client or router")
        for ep in self.listen + self.connect:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r}: expected <proto>/<address>, e.g. tcp/127.0.0.1:7447")
            check_endpoint_port(ep)
        for name in ("prefix", "session"):
            v = getattr(self, name)
            if not v or any(c in v for c in "/*$#?"):
                raise ValueError(f"{name} = {v!r}: must be one non-empty key chunk without / * $ # ?")
        if not self.zenoh_config_file:
            if self.mode == "client" and not self.connect:
                raise ValueError("client mode needs at least one connect endpoint")
            return self
        c = self._file_config()
        if self.effective_mode(c) == "client" and not self.connect and not self._endpoints(c, "connect", "client"):
            raise ValueError(
                f"zenoh_config_file = {self.zenoh_config_file!r}: client mode needs at least one "
                "connect endpoint (--connect, or connect.endpoints in the file)"
            )
        return self

    def _file_config(self) -> zenoh.Config:
        """The --zenoh-config file as zenoh reads it (ValueError naming the file if it cannot)."""
        import os.path  # here: only a config file needs it

        path = self.zenoh_config_file
        if not os.path.isfile(path):
            raise ValueError(f"zenoh_config_file = {path!r}: no such file")
        try:
            return zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh raises its own ZError; report it as a config error
            raise ValueError(f"zenoh_config_file = {path!r}: zenoh refuses it: {exc}") from None

    def effective_mode(self, file_config: zenoh.Config | None = None) -> str:
        """`mode`, else the --zenoh-config file's mode, else peer."""
        if self.mode:
            return self.mode
        if self.zenoh_config_file:
            mode = json.loads((file_config or self._file_config()).get_json("mode"))
            if mode:
                return str(mode)
        return "peer"

    def endpoints(self) -> tuple[str, ...]:
        """Every listen and connect endpoint the session will use (the fields, else the file's): what
        an exposure check must look at."""
        c = self.zenoh_config()
        mode = self.effective_mode(c)
        return tuple(self._endpoints(c, "listen", mode) + self._endpoints(c, "connect", mode))

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh config: the --zenoh-config file (if any) with the fields that are set on top."""
        self.validate()
        c = self._file_config() if self.zenoh_config_file else zenoh.Config()
        c.insert_json5("mode", json.dumps(self.effective_mode(c)))
        # multicast stalls in containers and announces the session beyond the intended network
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        # listen nowhere unless told: zenoh's default (a file without listen) is every interface
        if self.listen or not self.zenoh_config_file or self._file_sets_no_listen(c):
            c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect or not self.zenoh_config_file:
            c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return c

    @staticmethod
    def _file_sets_no_listen(c: zenoh.Config) -> bool:
        return json.loads(c.get_json("listen/endpoints")) == json.loads(zenoh.Config().get_json("listen/endpoints"))

    @staticmethod
    def _endpoints(c: zenoh.Config, what: str, mode: str) -> list[str]:
        """The `what` ("listen" or "connect") endpoints of `c` for `mode` (zenoh 1.x also takes one
        list per mode)."""
        eps = json.loads(c.get_json(f"{what}/endpoints"))
        if isinstance(eps, dict):
            eps = eps.get(mode, [])
        return [str(e) for e in eps or []]

    # --- the session's key expressions: built here and parsed here, nowhere else -------------------
    def key(self, *chunks: object) -> str:
        return "/".join([self.prefix, self.session, *map(str, chunks)])

    def vehicle_out(self, sysid: int | str = "*") -> str:
        """What vehicle `sysid` sends (its telemetry): world -> its runtime."""
        return self.key("uav", sysid, "mav", "out")

    def vehicle_in(self, sysid: int | str = "*") -> str:
        """What vehicle `sysid` is sent (commands): runtime -> world."""
        return self.key("uav", sysid, "mav", "in")

    def vehicle_fleet(self, sysid: int | str = "*") -> str:
        """The few frames of vehicle `sysid` its teammates' runtimes read."""
        return self.key("uav", sysid, "mav", "fleet")

    def runtime_status(self, sysid: int | str = "*") -> str:
        return self.key("runtime", sysid, "status")

    def clock_key(self) -> str:
        return self.key("clock")

    def metrics_key(self) -> str:
        return self.key("metrics")

    def parse_key(self, key: str) -> SessionKey | None:
        """What a key of this session names (None: not one of its keys, or a malformed one)."""
        chunks = str(key).split("/")
        if chunks[:2] != [self.prefix, self.session]:
            return None
        rest = chunks[2:]
        if rest in (["clock"], ["metrics"]):
            return SessionKey(rest[0])
        if (
            len(rest) == 4
            and rest[0] == "uav"
            and rest[2] == "mav"
            and rest[3] in ("in", "out", "fleet")
            and rest[1].isdigit()
            and len(rest[1]) <= 6
        ):
            return SessionKey(f"vehicle_{rest[3]}", int(rest[1]))
        if len(rest) == 3 and rest[0] == "runtime" and rest[2] == "status" and rest[1].isdigit() and len(rest[1]) <= 6:
            return SessionKey("runtime_status", int(rest[1]))
        return None


@dataclass(frozen=True)
class SessionKey:
    """A parsed key: `kind` is clock, metrics, vehicle_in, vehicle_out, vehicle_fleet or
    runtime_status; `sysid` the vehicle's (0 for clock and metrics)."""

    kind: str
    sysid: int = 0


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
    bounded in samples, in bytes and per sample; every drop is counted by cause.

    With a `screen` (e.g. "its first frame is signed with the session key"), samples that pass it
    are never dropped to make room for samples that do not: a flood of junk displaces only junk
    (`dropped_unscreened`), and a screened sample is dropped only when screened samples alone fill
    the inbox. Samples come out in arrival order either way."""

    maxlen: int = 10_000
    """Samples held at most; when full the oldest goes (counted in `dropped`)."""
    max_bytes: int = 64 * 2**20
    """Payload bytes held at most; when over the oldest go (counted in `dropped`)."""
    max_sample_bytes: int = MAX_SAMPLE_BYTES
    """A larger sample is dropped on arrival (counted in `oversize`)."""
    screen: Callable[[tuple], bool] | None = None
    """Called on each sample before it is queued (in the callback's thread, so it must be cheap)."""
    _items: deque = field(default_factory=deque)
    _junk: deque = field(default_factory=deque)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _bytes: int = 0
    _seq: int = 0
    dropped: int = 0
    dropped_unscreened: int = 0
    """Of `dropped`: samples that did not pass the screen."""
    oversize: int = 0
    received: int = 0
    """Every push, kept or not: received = taken + dropped + oversize + len(inbox)."""
    taken: int = 0
    """Samples handed out by `drain`."""
    max_queued: int = 0
    """Most samples held at once (how far a reader fell behind)."""

    @staticmethod
    def _size(item) -> int:
        return len(item[1]) if isinstance(item, tuple) and len(item) == 2 else 0

    def push(self, item) -> None:
        size = self._size(item)
        if size > self.max_sample_bytes:
            with self._lock:
                self.received += 1
                self.oversize += 1
            return
        passed = True
        if self.screen is not None:
            try:
                passed = bool(self.screen(item))
            except Exception:  # a screen that chokes on a sample does not pass it
                passed = False
                log.debug("the inbox's screen failed on a sample", exc_info=True)
        with self._lock:
            self.received += 1
            while (self._items or self._junk) and (
                len(self._items) + len(self._junk) >= self.maxlen or self._bytes + size > self.max_bytes
            ):
                victims = self._junk if self._junk else (self._items if passed else None)
                if victims is None:  # only screened samples queued: the junk one goes
                    self.dropped += 1
                    self.dropped_unscreened += 1
                    return
                _, old = victims.popleft()
                self._bytes -= self._size(old)
                self.dropped += 1
                self.dropped_unscreened += victims is self._junk
            self._seq += 1
            (self._items if passed else self._junk).append((self._seq, item))
            self._bytes += size
            self.max_queued = max(self.max_queued, len(self._items) + len(self._junk))

    def reject_oversize(self, size: int) -> bool:
        """True, and the sample counted as received and oversize, if a sample of `size` bytes would be
        dropped on arrival: a callback can skip copying it out of the transport."""
        if size <= self.max_sample_bytes:
            return False
        with self._lock:
            self.received += 1
            self.oversize += 1
        return True

    def drain(self, max_items: int | None = None) -> list:
        """The oldest `max_items` samples (all if None); the rest stay queued for the next call, so a
        reader can bound the work it takes on per pass."""
        with self._lock:
            n = len(self._items) + len(self._junk)
            n = n if max_items is None else min(max(max_items, 0), n)
            items = []
            a, b = self._items, self._junk
            for _ in range(n):  # merge the two queues by arrival
                src = a if (a and (not b or a[0][0] < b[0][0])) else b
                items.append(src.popleft()[1])
            self._bytes -= sum(self._size(it) for it in items)
            self.taken += len(items)
        return items

    def queued(self) -> int:
        with self._lock:
            return len(self._items) + len(self._junk)

    def counters(self) -> dict[str, int]:
        return {
            "dropped_full": self.dropped,
            "dropped_oversize": self.oversize,
            **({"dropped_unscreened": self.dropped_unscreened} if self.screen is not None else {}),
        }

    def accounting(self) -> dict[str, int]:
        """`counters` plus where the rest went: received = taken + dropped_full + dropped_oversize + queued."""
        with self._lock:
            return {
                "received": self.received,
                "taken": self.taken,
                "queued": len(self._items) + len(self._junk),
                "max_queued": self.max_queued,
                **self.counters(),
            }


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
            pub = self._pubs[key] = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding), congestion_control=cc)
        pub.put(payload)

    def subscribe(self, key: str, inbox: Inbox) -> None:
        """Every sample on `key` (may contain wildcards) lands in `inbox` as (key, bytes), pushed from
        zenoh's own receiving thread. A plain Python callable would be run by zenoh-python in a thread
        of its own behind an unbounded queue: a flood then piles up there (30 MB in the flood benchmark),
        out of the inbox's bounds and counters. Pushed directly, a receiver that falls behind slows the
        link instead (TCP back-pressure), and whatever arrives is counted; an oversize sample is never
        copied."""

        def on_sample(sample: zenoh.Sample) -> None:
            if not inbox.reject_oversize(len(sample.payload)):
                inbox.push((str(sample.key_expr), sample.payload.to_bytes()))

        self._subs.append(self.session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()
        self._subs.clear()
        self._pubs.clear()
