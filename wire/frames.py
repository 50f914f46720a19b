"""Parsing one transport sample of MAVLink frames, the same way on both ends of the link."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from .signing import Speaker, Verifier

log = logging.getLogger(__name__)

FLEET_STATE_MESSAGES = ("HEARTBEAT", "LOCAL_POSITION_NED", "LBDSIL_ENERGY_STATUS", "POSITION_TARGET_LOCAL_NED")
"""What a teammate's runtime reads of a vehicle's telemetry (alive, position, battery and the slot
marker, its guided target): the world also publishes copies of these frames on the vehicle's
`mav/fleet` key, so a runtime parses its own vehicle's stream and a few frames per teammate
instead of every teammate's full stream."""


def fleet_state_ids(m) -> frozenset[int]:
    """The message ids of `FLEET_STATE_MESSAGES` in the dialect module `m`."""
    return frozenset(int(getattr(m, f"MAVLINK_MSG_ID_{name}")) for name in FLEET_STATE_MESSAGES)


def frame_msgid(frame: bytes) -> int:
    """The message id in a whole MAVLink frame's header (-1 if it is neither v2 nor v1)."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return -1


def keep_frames(data: bytes, wanted: frozenset[int]) -> tuple[bytes, int] | None:
    """The sample with only the frames whose message id is in `wanted`, and how many were left out,
    read from the MAVLink2 frame headers alone (a frame nobody reads is not CRC-checked, verified
    or decoded); None if the sample is not a clean run of whole MAVLink2 frames: the caller then
    parses it whole, as always."""
    kept, skipped, pos, n = [], 0, 0, len(data)
    while pos < n:
        if data[pos] != 0xFD or pos + 10 > n:
            return None
        end = pos + 12 + data[pos + 1] + (13 if data[pos + 2] & 0x01 else 0)
        if end > n:
            return None
        if data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16) in wanted:
            kept.append(data[pos:end])
        else:
            skipped += 1
        pos = end
    return b"".join(kept), skipped


def new_parser(m):
    """A robust pymavlink parser of the dialect module `m` (no I/O attached). It is never given
    the signing key: signatures are checked by `wire.signing.Verifier` (see there why)."""
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    return parser


@dataclass
class Intake:
    """What became of one sample: the raw bytes of every frame that parsed (and passed the signature
    check), and every refused piece with its cause (see `bad_data_cause`; "truncated",
    "parser_error", or the verifier's "unsigned", "bad_signature", "replay")."""

    accepted: list[bytes] = field(default_factory=list)
    rejected: list[tuple[str, bytes]] = field(default_factory=list)

    @property
    def cause(self) -> str | None:
        """The first refusal's cause (None if nothing was refused)."""
        return self.rejected[0][0] if self.rejected else None


def bad_data_cause(reason: str) -> str:
    """A pymavlink BAD_DATA reason as a counter name."""
    if reason.startswith("invalid MAVLink CRC"):
        return "bad_crc"
    if reason.startswith("Bad prefix"):
        return "bad_prefix"
    if reason.startswith("unknown MAVLink message ID"):
        return "unknown_message"
    return "bad_data"


def parse_sample(
    parser,
    m,
    data: bytes,
    verifier: Verifier | None = None,
    intake: Intake | None = None,
    known_only: bool = False,
    speaker: Speaker | None = None,
) -> tuple[list, int]:
    """(messages, bad) for one sample of whole frames. The parser starts clean, so a corrupt or
    truncated sample cannot swallow the frames of the next one; `bad` counts BAD_DATA, a
    truncated tail or a parser exception (pymavlink raises on some input even when robust).
    With a `verifier`, frames that are unsigned, badly signed or replayed are left out and counted
    in `verifier.rejected` by cause (not in `bad`); the replay state lives in the verifier, so it
    spans samples; `speaker`: the only link/system whose signed frames the sample's key may carry.
    With an `intake`, the accepted frames' bytes and the refused pieces are added to it.
    `known_only`: a frame of a message id the dialect does not define is refused too (counted in `bad`,
    cause "unknown_message"): pymavlink hands such frames on unchecked, since their CRC cannot be
    verified without the message's CRC extra, so random bytes often "parse" as one."""
    parser.buf, parser.buf_index = bytearray(), 0
    parser.expected_length = m.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        log.debug("pymavlink failed on a sample of %d bytes", len(data), exc_info=True)
        if intake is not None:
            intake.rejected.append(("parser_error", bytes(data)))
        return [], 1
    bad = 1 if parser.buf_len() > 0 else 0
    good = []
    unknown = getattr(m, "MAVLink_unknown", None) if known_only else None
    for msg in msgs:
        if msg.get_type() == "BAD_DATA":
            bad += 1
            if intake is not None:
                intake.rejected.append((bad_data_cause(str(getattr(msg, "reason", ""))), bytes(msg.get_msgbuf())))
            continue
        if unknown is not None and isinstance(msg, unknown):
            bad += 1
            if intake is not None:
                intake.rejected.append(("unknown_message", bytes(msg.get_msgbuf())))
            continue
        cause = (
            None if verifier is None else verifier.check(msg.get_msgbuf(), msg.get_srcSystem(), msg.get_srcComponent(), speaker)
        )
        if cause is None:
            good.append(msg)
            if intake is not None:
                intake.accepted.append(bytes(msg.get_msgbuf()))
        elif intake is not None:
            intake.rejected.append((cause, bytes(msg.get_msgbuf())))
    if parser.buf_len() > 0 and intake is not None:
        intake.rejected.append(("truncated", bytes(parser.buf[parser.buf_index :])))
    return good, bad
