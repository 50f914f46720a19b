"""MAVLink2 message signing on the SIL links: key files, signing outgoing frames, verifying incoming ones.

A signed MAVLink2 frame carries 13 more bytes after the CRC: link id (1), timestamp (6, 10 µs
units since 2015-01-01 00:00 UTC, little endian) and the signature, the first 6 bytes of
SHA-256(secret_key + header + payload + CRC + link id + timestamp). Signing outgoing frames is
pymavlink's (`MAVLink.signing`); verification is done here, after parsing, and not by pymavlink's
`parse_buffer`, because pymavlink
  - reports an unsigned, a badly signed and a replayed frame alike (BAD_DATA "Invalid signature"),
    so the causes could not be counted apart, and
  - records a stream's timestamp before it checks the signature, so one forged frame with a
    far-future timestamp would make every genuine frame of that stream look replayed.
The replay rule is the MAVLink spec's: per stream (link id, system id, component id) the timestamp
must grow strictly; the first frame of a new stream is accepted unless its timestamp is more than
one minute behind the receiver's (its wall clock, or the newest timestamp it accepted). One
`ReplayWindow` holds that state for every key a process reads, so a frame accepted on one key is a
replay on all others; and each key names the one signing link (and system) that may speak on it
(`Speaker`), so a genuine frame moved to another key is refused as foreign before it can touch the
window. The world's fleet-state copies are re-signed under a link of their own (`FLEET_LINK_ID`).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import ipaddress
import os
import stat
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

KEY_BYTES = 32
SIGNATURE_BLOCK_BYTES = 13  # link id 1 + timestamp 6 + signature 6
IFLAG_SIGNED = 0x01
MAVLINK2_MARKER = 0xFD
EPOCH_2015_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
TIMESTAMP_UNITS_PER_S = 100_000  # 10 µs units
NEW_STREAM_WINDOW_UNITS = 60 * TIMESTAMP_UNITS_PER_S


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret key in `path`: 32 raw bytes or 64 hex digits (whitespace around them
    ignored). Refused if group or others may read the file, or if it holds anything else."""
    p = Path(path)
    try:
        mode = stat.S_IMODE(p.stat().st_mode)
        data = p.read_bytes()
    except OSError as e:
        raise ValueError(f"MAVLink key file {p}: cannot read it ({e.strerror})") from None
    if mode & 0o077:
        raise ValueError(f"MAVLink key file {p}: mode {mode:04o} lets group/others read it; run `chmod 600 {p}`")
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"MAVLink key file {p}: {len(data)} bytes; expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits")


SESSION_NONCE_BYTES = 16


def check_session_nonce(nonce_hex: str) -> None:
    """'' or 32 hex digits, else ValueError naming the field."""
    if nonce_hex and not (len(nonce_hex) == 2 * SESSION_NONCE_BYTES and all(c in "0123456789abcdef" for c in nonce_hex)):
        raise ValueError(f"session_nonce = {nonce_hex!r}: must be {2 * SESSION_NONCE_BYTES} lowercase hex digits or ''")


def session_key(secret: bytes, nonce_hex: str = "") -> bytes:
    """The signing key of one session. Without a nonce, the configured secret itself. With one (the
    launcher draws 16 random bytes per session and gives them to the world and every runtime it
    starts), SHA-256 over a label, the secret and the nonce: frames recorded in another session
    with the same key file never verify in this one, however fresh their timestamps look (the
    MAVLink 2 replay rule alone accepts a new stream up to a minute old)."""
    if not nonce_hex:
        return secret
    check_session_nonce(nonce_hex)
    return hashlib.sha256(b"lbdsil session key v1\0" + secret + bytes.fromhex(nonce_hex)).digest()


def create_key_file(path: str | Path) -> bytes:
    """Write a new random key (32 raw bytes, mode 0600) to `path` atomically; returns the key."""
    p = Path(path)
    key = os.urandom(KEY_BYTES)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name + ".", suffix=".tmp")  # created 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(key)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, p)  # a reader never sees half a key
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return key


def now_timestamp() -> int:
    """The wall clock as a signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return int((time.time() - EPOCH_2015_UNIX_S) * TIMESTAMP_UNITS_PER_S)


def sign_outgoing(mav, key: bytes, link_id: int = 0) -> None:
    """Make the pymavlink `MAVLink` object `mav` sign every frame it packs from now on."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"signing key of {len(key)} bytes: must be {KEY_BYTES}")
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id = {link_id}: must lie in [0, 255]")
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = max(mav.signing.timestamp, now_timestamp())


def keep_time(mav) -> None:
    """Before packing: the timestamp follows the wall clock (pymavlink only adds 1 per frame, so
    after a while a receiver that starts later would take the stream for an old one)."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, now_timestamp())


FLEET_LINK_ID = 255
"""The signing link of the world's fleet-state copies (`mav/fleet` keys). Vehicles sign as link id =
their system id (1..254), so a vehicle's frame and its fleet copy are two streams, and neither
verifies on the other's key."""


@dataclass(frozen=True)
class Speaker:
    """Who may speak on one key: a frame signed under another link id, or from another system, is
    refused as foreign (None: any)."""

    link_id: int | None = None
    sysid: int | None = None


@dataclass
class Rejections:
    """Incoming frames refused by the signature check, by cause."""

    unsigned: int = 0
    bad_signature: int = 0
    replay: int = 0
    foreign: int = 0
    """Signed with the key but on a key its link or system may not speak on (moved from another key)."""

    def as_dict(self) -> dict[str, int]:
        return {
            "rejected_unsigned": self.unsigned,
            "rejected_bad_signature": self.bad_signature,
            "rejected_replay": self.replay,
            "rejected_foreign": self.foreign,
        }

    def total(self) -> int:
        return self.unsigned + self.bad_signature + self.replay + self.foreign

    def add(self, other: Rejections) -> None:
        self.unsigned += other.unsigned
        self.bad_signature += other.bad_signature
        self.replay += other.replay
        self.foreign += other.foreign


@dataclass
class ReplayWindow:
    """The replay state of one process: newest accepted timestamp per stream (link id, system id,
    component id), shared by all its verifiers."""

    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    newest: int = 0


@dataclass
class Verifier:
    """Checks the signature, the speaker and the replay rule of parsed frames; counts what it refuses.
    Verifiers given one `window` share it (the counts stay each verifier's own)."""

    key: bytes
    window: ReplayWindow = field(default_factory=ReplayWindow)
    rejected: Rejections = field(default_factory=Rejections)
    accepted: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"signing key of {len(self.key)} bytes: must be {KEY_BYTES}")

    def check(self, frame: bytes | bytearray, src_system: int, src_component: int, speaker: Speaker | None = None) -> str | None:
        """None if `frame` (one whole frame as parsed) is signed with the key, from the `speaker`
        and new; otherwise the cause, counted: "unsigned", "bad_signature", "foreign" or "replay"."""
        if len(frame) < 10 + 2 + SIGNATURE_BLOCK_BYTES or frame[0] != MAVLINK2_MARKER or not frame[2] & IFLAG_SIGNED:
            self.rejected.unsigned += 1
            return "unsigned"
        expected = hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            self.rejected.bad_signature += 1
            return "bad_signature"
        link_id = frame[-13]
        if speaker is not None and (
            (speaker.link_id is not None and link_id != speaker.link_id)
            or (speaker.sysid is not None and src_system != speaker.sysid)
        ):
            self.rejected.foreign += 1  # before the window: a moved frame cannot spoil the genuine one
            return "foreign"
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, src_system, src_component)
        w = self.window
        last = w.streams.get(stream)
        if last is not None:
            if stamp <= last:
                self.rejected.replay += 1
                return "replay"
        elif stamp + NEW_STREAM_WINDOW_UNITS < max(w.newest, now_timestamp()):
            self.rejected.replay += 1  # a "new" stream from more than a minute ago
            return "replay"
        w.streams[stream] = stamp  # only after the signature held: no poisoning
        w.newest = max(w.newest, stamp)
        self.accepted += 1
        return None


def first_frame_signed(key: bytes, data: bytes) -> bool:
    """Whether the first frame of a sample carries a valid signature with `key` (no replay check):
    the cheap intake screen that lets a bounded inbox keep genuine frames when a keyless peer
    floods it (one SHA-256 over at most 280 bytes)."""
    if len(data) < 10 + 2 + SIGNATURE_BLOCK_BYTES or data[0] != MAVLINK2_MARKER or not data[2] & IFLAG_SIGNED:
        return False
    end = 10 + data[1] + 2 + SIGNATURE_BLOCK_BYTES
    if end > len(data):
        return False
    expected = hashlib.sha256(key + bytes(data[: end - 6])).digest()[:6]
    return hmac.compare_digest(expected, bytes(data[end - 6 : end]))


class Signer:
    """Signs whole MAVLink2 frames packed elsewhere (the GCS bridge re-signs the vehicles' frames
    with the GCS's key): an existing signature is replaced; an unsigned frame gets the signed flag
    and, since the CRC covers the header, a new CRC. MAVLink1 frames cannot be signed: sent as they are."""

    def __init__(self, m, key: bytes, link_id: int = 0):
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key of {len(key)} bytes: must be {KEY_BYTES}")
        self.m, self.key, self.link_id = m, key, link_id
        self.timestamp = now_timestamp()

    def sign(self, frame: bytes) -> bytes:
        if len(frame) < 12 or frame[0] != MAVLINK2_MARKER:
            return frame
        if frame[2] & IFLAG_SIGNED:
            body = bytearray(frame[:-SIGNATURE_BLOCK_BYTES])
        else:
            entry = self.m.mavlink_map.get(int.from_bytes(frame[7:10], "little"))
            if entry is None:  # no CRC extra known: cannot recompute the CRC
                return frame
            body = bytearray(frame)
            body[2] |= IFLAG_SIGNED
            crc = self.m.x25crc(body[1:-2])
            crc.accumulate(struct.pack("B", entry.crc_extra))
            body[-2:] = struct.pack("<H", crc.crc)
        self.timestamp = max(self.timestamp + 1, now_timestamp())
        body += bytes([self.link_id]) + self.timestamp.to_bytes(6, "little")
        return bytes(body + hashlib.sha256(self.key + body).digest()[:6])


_LOOPBACK_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost"}


def is_loopback_host(host: str) -> bool:
    host = host.strip("[]")
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint 'tcp/HOST:PORT' (IPv6 as [::1]:PORT), or of 'udpin:HOST:PORT' / 'udpout:...'."""
    rest = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint.split(":", 1)[-1]
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return rest[1 : rest.find("]")]
    return rest.rsplit(":", 1)[0]


def exposed_endpoints(endpoints: tuple[str, ...] | list[str]) -> list[str]:
    """The endpoints that are not on the loopback interface."""
    return [ep for ep in endpoints if not is_loopback_host(endpoint_host(ep))]


def check_exposure(endpoints: tuple[str, ...] | list[str], key_path: str, insecure: bool) -> None:
    """Refuse unsigned MAVLink on a non-loopback endpoint unless `insecure` (ValueError naming the fix)."""
    exposed = exposed_endpoints(endpoints)
    if exposed and not key_path and not insecure:
        raise ValueError(
            f"endpoint(s) {', '.join(exposed)} are not on loopback and no --mavlink-key is given: "
            "anyone who reaches them can command the vehicles. Give --mavlink-key FILE "
            "(a 32-byte key, mode 0600) or accept the risk with --insecure"
        )


def warn_exposure(who: str, endpoints: tuple[str, ...] | list[str], key_path: str) -> None:
    """One line on stderr when unsigned MAVLink travels over a non-loopback endpoint."""
    exposed = exposed_endpoints(endpoints)
    if exposed and not key_path:
        print(
            f"{who}: WARNING: unsigned MAVLink on non-loopback endpoint(s) {', '.join(exposed)} "
            "(--insecure): anyone who reaches them can command the vehicles; use --mavlink-key FILE",
            file=sys.stderr,
        )
