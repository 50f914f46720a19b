"""Parsing one transport sample of MAVLink frames, the same way on both ends of the link."""

from __future__ import annotations

from .signing import Verifier


def new_parser(m):
    """A robust pymavlink parser of the dialect module `m` (no I/O attached). It is never given
    the signing key: signatures are checked by `wire.signing.Verifier` (see there why)."""
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    return parser


def parse_sample(parser, m, data: bytes, verifier: Verifier | None = None) -> tuple[list, int]:
    """(messages, bad) for one sample of whole frames. The parser starts clean, so a corrupt or
    truncated sample cannot swallow the frames of the next one; `bad` counts BAD_DATA, a
    truncated tail or a parser exception (pymavlink raises on some input even when robust).
    With a `verifier`, frames that are unsigned, badly signed or replayed are left out and counted
    in `verifier.rejected` by cause (not in `bad`); the replay state lives in the verifier, so it
    spans samples."""
    parser.buf, parser.buf_index = bytearray(), 0
    parser.expected_length = m.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        return [], 1
    bad = 1 if parser.buf_len() > 0 else 0
    good = []
    for msg in msgs:
        if msg.get_type() == "BAD_DATA":
            bad += 1
        elif verifier is None or verifier.check(msg.get_msgbuf(), msg.get_srcSystem(), msg.get_srcComponent()) is None:
            good.append(msg)
    return good, bad
