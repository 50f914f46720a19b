"""A Zenoh router process for multi-host SIL sessions (zenohd is not on PyPI, so we ship this one).

The ground machine runs `lbdsil router` next to the world; companion computers connect to it in
client mode. The router only forwards: it declares nothing on the lbdsil keys itself. The
configuration is explicit like `wire.link.LinkConfig`'s: mode router, multicast scouting off,
given listen/connect endpoints, optionally on top of a full JSON5 zenoh config file
(`--zenoh-config`: mutual TLS and access control in deploy/zenoh/router-acl.json5).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
_ZENOH_DEFAULT_LISTEN = json.loads(zenoh.Config().get_json("listen/endpoints"))
_POLL_S = 0.2  # how fast a set stop event is noticed


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple[str, ...] = field(default=(DEFAULT_LISTEN,), metadata={"metavar": "ENDPOINT"})
    """Endpoints to listen on, e.g. ("tcp/0.0.0.0:7447",) or ("tls/0.0.0.0:7448",) (repeatable). May be
    empty only with `config_file`, whose listen endpoints are then kept (on the command line: a
    --zenoh-config without --listen)."""
    connect: tuple[str, ...] = field(default=(), metadata={"metavar": "ENDPOINT"})
    """Other routers to connect to (a router mesh across sites; repeatable); empty keeps the file's, if any."""
    # --config: the flag's earlier name, still in installed units
    config_file: str = field(default="", metadata={"flag": "--zenoh-config", "aliases": ("--config",), "metavar": "FILE.json5"})
    """Optional full JSON5 zenoh config file (TLS, access control: deploy/zenoh/router-acl.json5); the
    fields above are applied on top, mode router and multicast scouting off are forced."""
    status_every_s: float = 10.0
    """At most one status line (connected clients, peers, routers) per this many seconds, printed
    when the counts change; 0 turns status lines off."""

    def validate(self) -> RouterConfig:
        if not self.listen and not self.config_file:
            raise ValueError("listen = (): give at least one endpoint, e.g. tcp/0.0.0.0:7447 (or a config_file)")
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                if not isinstance(ep, str) or "/" not in ep or ep.startswith("/") or ep.endswith("/"):
                    raise ValueError(f"{name} endpoint {ep!r}: expected <proto>/<address>, e.g. tcp/0.0.0.0:7447")
        if not self.status_every_s >= 0:  # also refuses NaN
            raise ValueError(f"status_every_s = {self.status_every_s!r}: must be >= 0 (0 = no status lines)")
        if self.config_file and not os.path.isfile(self.config_file):
            raise ValueError(f"config_file = {self.config_file!r}: no such file")
        return self


def zenoh_config(cfg: RouterConfig) -> zenoh.Config:
    """Mode router, multicast scouting off, the endpoints; on top of `cfg.config_file` if given."""
    cfg.validate()
    if cfg.config_file:
        try:
            c = zenoh.Config.from_file(cfg.config_file)
        except Exception as exc:  # zenoh raises its own ZError; report it as a config error
            raise ValueError(f"config_file = {cfg.config_file!r}: zenoh refuses it: {exc}") from None
        if not cfg.listen and json.loads(c.get_json("listen/endpoints")) == _ZENOH_DEFAULT_LISTEN:
            # zenoh's default would be every interface: the file must say where the router listens
            raise ValueError(
                f"config_file = {cfg.config_file!r}: names no listen endpoints; give --listen or listen.endpoints in the file"
            )
    else:
        c = zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    # multicast scouting stalls in containers and announces the router beyond the intended network
    c.insert_json5("scouting/multicast/enabled", "false")
    if cfg.listen:
        c.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.connect or not cfg.config_file:
        c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    return c


def _listen_endpoints(c: zenoh.Config) -> list[str]:
    """The listen endpoints a config ends up with (a list, or per-mode lists in zenoh 1.x)."""
    try:
        eps = json.loads(c.get_json("listen/endpoints"))
    except Exception:
        log.debug("no listen endpoints in the config", exc_info=True)
        return []
    if isinstance(eps, dict):
        eps = eps.get("router", [])
    return [str(e) for e in eps or []]


def connection_counts(session: zenoh.Session) -> dict[str, int]:
    """Connected clients, peers and routers of an open session."""
    info = session.info
    transports = getattr(info, "transports", None)
    if transports is not None:  # lists clients too, which peers_zid()/routers_zid() do not
        counts = {"clients": 0, "peers": 0, "routers": 0}
        for t in transports():
            kind = str(t.whatami).lower()
            if kind in ("client", "peer", "router"):
                counts[kind + "s"] += 1
        return counts
    return {"clients": 0, "peers": len(list(info.peers_zid())), "routers": len(list(info.routers_zid()))}


def run_router(cfg: RouterConfig, stop: threading.Event | None = None, on_ready: Callable[[dict], None] | None = None) -> dict:
    """Route until `stop` is set; returns {"zid", "uptime_s", "listen", "max_clients", "max_peers",
    "max_routers"} (the maxima are sampled every status_every_s, so they stay 0 with status lines off).

    `on_ready` is called once with {"zid", "listen"} when the router listens.
    """
    zcfg = zenoh_config(cfg)
    listen = _listen_endpoints(zcfg)
    stop = stop or threading.Event()
    peak = {"clients": 0, "peers": 0, "routers": 0}
    t0 = time.monotonic()
    with zenoh.open(zcfg) as session:
        zid = str(session.info.zid())
        print(
            f"lbdsil router: listening on {', '.join(listen) or '(config file endpoints)'}"
            + (f", connecting to {', '.join(cfg.connect)}" if cfg.connect else "")
            + f" (zid {zid})",
            file=sys.stderr,
            flush=True,
        )
        if on_ready is not None:
            on_ready({"zid": zid, "listen": listen})
        last_status_s, last_counts = time.monotonic(), None
        while not stop.wait(_POLL_S):
            if cfg.status_every_s and time.monotonic() - last_status_s >= cfg.status_every_s:
                last_status_s = time.monotonic()
                counts = connection_counts(session)
                for k, v in counts.items():
                    peak[k] = max(peak[k], v)
                if counts != last_counts:
                    print(
                        "lbdsil router: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + " connected",
                        file=sys.stderr,
                        flush=True,
                    )
                    last_counts = counts
    return {"zid": zid, "uptime_s": round(time.monotonic() - t0, 3), "listen": listen, **{f"max_{k}": v for k, v in peak.items()}}
