"""Parsers for what users type: UDP addresses, clock modes, integer lists. One home each."""

from __future__ import annotations

import re

_CLOCK_RE = re.compile(r"x(\d+(?:\.\d+)?)")
CLOCK_NAME_MAX = 16
"""Longest clock name (the clock tick carries it; `wire.messages.ClockTick` refuses longer ones)."""
_UDP_RE = re.compile(r"(udp|udpin|udpout):([^:]+):(\d+)")
_UDP_DOES = {"udpout": "sends to that address", "udpin": "listens there"}


def parse_clock(text: str) -> float:
    """'lockstep' -> 0.0, 'realtime' -> 1.0, 'x20' -> 20.0 (simulated seconds per wall second)."""
    if text == "lockstep":
        return 0.0
    if text == "realtime":
        return 1.0
    m = _CLOCK_RE.fullmatch(str(text))
    if not m or not float(m.group(1)) > 0 or len(text) > CLOCK_NAME_MAX:
        raise ValueError(f"clock {text!r}: use lockstep, realtime or x<factor> (e.g. x20; {CLOCK_NAME_MAX} characters at most)")
    return float(m.group(1))


def parse_udp(text: str, what: str = "address", direction: str = "udpout") -> tuple[str, int]:
    """'udpout:HOST:PORT' (this end sends there) or 'udpin:HOST:PORT' (this end listens there), as
    pymavlink and MAVSDK spell them -> (HOST, PORT). `direction` is the one the option means; the
    other one, and the bare 'udp:' that once meant either, are refused with the spelling to use."""
    if direction not in _UDP_DOES:
        raise ValueError(f"direction {direction!r}: udpin or udpout")
    m = _UDP_RE.fullmatch(str(text))
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"{what} {text!r}: expected {direction}:HOST:PORT, e.g. {direction}:127.0.0.1:14550")
    if m.group(1) != direction:
        raise ValueError(
            f"{what} {text!r}: write {direction}:{m.group(2)}:{m.group(3)} (the {what} end "
            f"{_UDP_DOES[direction]}; pymavlink's and MAVSDK's spelling)"
        )
    return m.group(2), int(m.group(3))


def check_port(port, what: str = "port", zero_ok: bool = True) -> int:
    """A TCP/UDP port number (0 = let the system choose, where `zero_ok`), else ValueError naming it."""
    low = 0 if zero_ok else 1
    if isinstance(port, bool) or not isinstance(port, int) or not low <= port <= 65535:
        raise ValueError(f"{what} = {port!r}: a port is an integer {low}-65535" + (" (0 = a free one)" if zero_ok else ""))
    return port


def check_endpoint_port(endpoint: str) -> None:
    """A Zenoh endpoint `proto/host:port[#...]` whose port is out of range fails here, at once, not
    when the session cannot open (zenoh retries for tens of seconds)."""
    locator = endpoint.split("#", 1)[0]
    proto, _, addr = locator.partition("/")
    if proto in ("tcp", "udp", "tls", "quic", "ws") and ":" in addr:
        text = addr.rsplit(":", 1)[1]
        if not text.isdigit():
            raise ValueError(f"endpoint {endpoint!r}: port {text!r} is not a number")
        check_port(int(text), f"endpoint {endpoint!r}: port")


def parse_int_list(text: str) -> list[int]:
    """'1,2, 3' -> [1, 2, 3]; empty items are skipped."""
    try:
        return [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None
