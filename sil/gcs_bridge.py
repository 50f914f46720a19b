"""The world's bridge to one ground station: MAVLink over UDP, vehicle frames out, GCS datagrams in."""

from __future__ import annotations

import hashlib
import socket
import struct

from wire import dialect
from wire.addresses import parse_udp
from wire.frames import new_parser, parse_sample
from wire.signing import IFLAG_SIGNED, MAVLINK2_MARKER, Signer, Verifier

MAVLINK1_MARKER = 0xFE  # the first byte of a MAVLink1 frame


class GcsBridge:
    """MAVLink over UDP to one ground station: vehicle frames out, GCS datagrams in. Only datagrams
    from the configured peer (HOST:PORT) are handed on unless `accept_any`: the socket listens on
    every interface for a remote GCS, and anyone could otherwise command the vehicles through it.
    With a GCS `key`, only frames signed with it are handed on (`verified`: the vehicles need not
    check them again) and every frame sent to the GCS is signed with it.

    The bridge is a MAVLink link of its own, as an autopilot's telemetry port is: it numbers the frames
    it sends per (system, component) from 0 (a ground station counts loss by the gaps in the sequence),
    leaves the lbdsil messages out unless `beacons` (the sensor beacons are most of the traffic; a
    ground station does not know these ids, and a MAVLink parser that drops a frame it cannot decode
    counts its sequence number as lost: MAVProxy's `link` read 5.5 % loss on loopback with them),
    and answers a ground station that speaks only MAVLink1 in MAVLink1, as ArduPilot does until it hears
    MAVLink2 (unsigned links only; the lbdsil messages, ids above 255, have no MAVLink1 form).
    `relay_key`: the world's signing key, to re-sign its frames after renumbering (without it, frames
    signed by the world keep the world's numbering)."""

    def __init__(
        self,
        target: str,
        accept_any: bool = False,
        key: bytes | None = None,
        beacons: bool = False,
        relay_key: bytes | None = None,
        trusted: bool = False,
    ):
        self.trusted = trusted
        """`WorldProcessConfig.gcs_unsigned`: the (loopback) GCS's frames are handed on as verified,
        unsigned, and counted (`unsigned_trusted`)."""
        self.unsigned_trusted = 0
        self.addr = parse_udp(target, "gcs", "udpout")
        host = self.addr[0]
        try:
            self.peer = (socket.gethostbyname(host), self.addr[1])  # as recvfrom reports the sender
        except OSError:  # not resolvable (yet): compare with the name as given
            self.peer = self.addr
        self.accept_any = accept_any
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = self.received = self.errors = self.rejected_peer = self.bad_frames = 0
        self.beacons, self.relay_key = beacons, relay_key
        self.lbdsil_left_out = self.mavlink1_left_out = 0
        self.m = dialect.load()
        self.parser = new_parser(self.m)
        self._lbdsil_ids = dialect.own_message_ids(self.m)
        self._seq: dict[tuple[int, int], int] = {}
        self._v1_encoders: dict[tuple[int, int], object] = {}
        self.heard_mavlink1 = self.heard_mavlink2 = False
        self.signer: Signer | None = None
        self.verifier: Verifier | None = None
        if key is not None:
            self.signer, self.verifier = Signer(self.m, key), Verifier(key)

    @property
    def verified(self) -> bool:
        return self.verifier is not None or self.trusted

    @property
    def mavlink1(self) -> bool:
        """The ground station has sent only MAVLink1 (and nothing on this link is signed)."""
        return self.heard_mavlink1 and not self.heard_mavlink2 and self.signer is None and self.relay_key is None

    @property
    def port(self) -> int:
        """The bridge's own UDP port (where the GCS's replies must come from its peer address)."""
        return self.sock.getsockname()[1]

    def send(self, frame: bytes) -> None:
        out = self._relay(frame)
        if out is None:
            return
        try:
            self.sock.sendto(out, self.addr)
            self.sent += 1
        except OSError:  # no GCS listening yet: keep running
            self.errors += 1

    def _relay(self, frame: bytes) -> bytes | None:
        """The frame as this link sends it (None: left out): its own sequence number, CRC and signature."""
        if len(frame) < 8 or frame[0] not in (MAVLINK2_MARKER, MAVLINK1_MARKER):
            return frame
        v2 = frame[0] == MAVLINK2_MARKER
        msgid = int.from_bytes(frame[7:10], "little") if v2 else frame[5]
        if msgid in self._lbdsil_ids and not self.beacons:
            self.lbdsil_left_out += 1
            return None
        entry = self.m.mavlink_map.get(msgid)
        signed = v2 and bool(frame[2] & IFLAG_SIGNED)
        if entry is None or (signed and self.signer is None and self.relay_key is None):
            return self.signer.sign(frame) if self.signer is not None else frame  # cannot renumber it
        stream = (frame[5], frame[6]) if v2 else (frame[3], frame[4])
        seq = self._seq.get(stream, 0)
        if self.mavlink1 and v2:
            if msgid > 255:
                self.mavlink1_left_out += 1
                return None
            out = self._as_mavlink1(frame, stream, seq)
            if out is None:
                return frame
        else:
            out = self._renumbered(frame, v2, signed, seq, entry.crc_extra)
        self._seq[stream] = (seq + 1) % 256
        return out

    def _renumbered(self, frame: bytes, v2: bool, signed: bool, seq: int, crc_extra: int) -> bytes:
        end = (10 if v2 else 6) + frame[1]
        body = bytearray(frame[:end])
        body[4 if v2 else 2] = seq
        if v2 and self.signer is not None:
            body[2] &= ~IFLAG_SIGNED & 0xFF  # the signer adds the flag, the CRC and its signature
            return self.signer.sign(bytes(body + self._crc(body, crc_extra)))
        out = body + self._crc(body, crc_extra)
        if signed:  # the world's own signature, same link id and timestamp, over the new header
            out += frame[end + 2 : end + 2 + 7]
            out += hashlib.sha256(bytes(self.relay_key or b"") + bytes(out)).digest()[:6]
        return bytes(out)

    def _crc(self, body: bytearray, crc_extra: int) -> bytes:
        crc = self.m.x25crc(body[1:])
        crc.accumulate(struct.pack("B", crc_extra))
        return struct.pack("<H", crc.crc)

    def _as_mavlink1(self, frame: bytes, stream: tuple[int, int], seq: int) -> bytes | None:
        msgs, _ = parse_sample(self.parser, self.m, frame)
        if len(msgs) != 1:
            return None
        mav = self._v1_encoders.get(stream)
        if mav is None:
            mav = self._v1_encoders[stream] = self.m.MAVLink(None, srcSystem=stream[0], srcComponent=stream[1])
        mav.seq = seq  # type: ignore[attr-defined]
        return msgs[0].pack(mav, force_mavlink1=True)

    def receive(self, max_datagrams: int | None = None) -> list[bytes]:
        """Datagrams waiting on the socket, at most `max_datagrams` (the rest stay for the next call)."""
        out: list[bytes] = []
        while max_datagrams is None or len(out) < max_datagrams:
            try:
                data, sender = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                self.errors += 1
                return out
            if not self.accept_any and sender[:2] != self.peer:
                self.rejected_peer += 1
                continue
            self.received += 1
            if data[:1] == bytes([MAVLINK2_MARKER]):  # what the GCS speaks decides what it is answered in
                self.heard_mavlink2 = True
            elif data[:1] == bytes([MAVLINK1_MARKER]):
                self.heard_mavlink1 = True
            if self.verifier is not None:  # keep only the frames signed with the GCS key
                msgs, bad = parse_sample(self.parser, self.m, data, self.verifier)
                self.bad_frames += bad
                data = b"".join(bytes(msg.get_msgbuf()) for msg in msgs)
                if not data:
                    continue
            elif self.trusted:
                self.unsigned_trusted += 1
            out.append(data)
        return out

    def summary(self) -> dict:
        doc = {
            "sent": self.sent,
            "received": self.received,
            "errors": self.errors,
            "rejected_peer": self.rejected_peer,
            "beacons": self.beacons,
            "lbdsil_left_out": self.lbdsil_left_out,
            "mavlink1": self.mavlink1,
            "mavlink1_left_out": self.mavlink1_left_out,
        }
        if self.trusted:
            doc |= {"unsigned_trusted": self.unsigned_trusted}
        if self.verifier is not None:
            doc |= {"signing": True, "bad_frames": self.bad_frames, **self.verifier.rejected.as_dict()}
        return doc

    def close(self) -> None:
        self.sock.close()
