"""Parsers for what users type: UDP addresses, clock modes, integer lists. One home each."""

from __future__ import annotations

import re

_CLOCK_RE = re.compile(r"x(\d+(?:\.\d+)?)")
_UDP_RE = re.compile(r"udp:([^:]+):(\d+)")


def parse_clock(text: str) -> float:
    """'lockstep' -> 0.0, 'realtime' -> 1.0, 'x20' -> 20.0 (simulated seconds per wall second)."""
    if text == "lockstep":
        return 0.0
    if text == "realtime":
        return 1.0
    m = _CLOCK_RE.fullmatch(str(text))
    if not m or not float(m.group(1)) > 0:
        raise ValueError(f"clock {text!r}: use lockstep, realtime or x<factor> (e.g. x20)")
    return float(m.group(1))


def parse_udp(text: str, what: str = "address") -> tuple[str, int]:
    """'udp:HOST:PORT' -> (HOST, PORT)."""
    m = _UDP_RE.fullmatch(str(text))
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(f"{what} {text!r}: expected udp:HOST:PORT, e.g. udp:127.0.0.1:14550")
    return m.group(1), int(m.group(2))


def parse_int_list(text: str) -> list[int]:
    """'1,2, 3' -> [1, 2, 3]; empty items are skipped."""
    try:
        return [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None
