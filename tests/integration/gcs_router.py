"""A pymavlink ground station behind MAVProxy's `--out udpout:`, for test_gcs.py's router test."""

from __future__ import annotations

import socket
import time

from wire import dialect


class RouterClient:
    """A pymavlink ground station (system 245) on UDP port `port`, behind MAVProxy's `--out udpout:`.
    Every wait is bounded by its own deadline."""

    def __init__(self, port: int):
        self.m = dialect.load()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a starved reader loses less
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.tx = self.m.MAVLink(None, srcSystem=245, srcComponent=190)
        self.rx = self.m.MAVLink(None)
        self.peer: tuple[str, int] | None = None
        self.vehicle_seqs: list[int] = []
        self.acks: dict[int, int] = {}
        self.sent: dict[int, int] = {}
        self.texts: list[str] = []

    def _receive(self) -> list:
        try:
            data, self.peer = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        msgs = [x for x in (self.rx.parse_buffer(data) or []) if x.get_type() != "BAD_DATA"]
        for x in msgs:
            if (x.get_srcSystem(), x.get_srcComponent()) == (1, 1):
                self.vehicle_seqs.append(x.get_seq())
                if x.get_type() == "COMMAND_ACK" and x.target_system == 245:
                    self.acks[x.command] = self.acks.get(x.command, 0) + 1
                if x.get_type() == "STATUSTEXT":
                    self.texts.append(x.text)
        return msgs

    def wait(self, what: str, pred, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for x in self._receive():
                if x.get_srcSystem() == 1 and pred(x):
                    return x
        raise AssertionError(f"through MAVProxy: no {what} within {timeout_s:g} s")

    def send(self, msg) -> None:
        assert self.peer is not None, "nothing heard from MAVProxy yet"
        self.sock.sendto(msg.pack(self.tx), self.peer)

    def request(self, msg, what: str, pred, attempts: int = 3, timeout_s: float = 4.0):
        """Send `msg` and wait for its answer, resending on silence as ground stations do: UDP through a
        router on a loaded machine can lose a datagram either way."""
        cmd = msg.command if msg.get_type() == "COMMAND_LONG" else msg.get_msgId()
        for attempt in range(attempts):
            self.send(msg)
            self.sent[cmd] = self.sent.get(cmd, 0) + 1
            try:
                return self.wait(what, pred, timeout_s)
            except AssertionError:
                if attempt == attempts - 1:
                    raise

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        return self.request(
            self.m.MAVLink_command_long_message(1, 1, cmd, 0, *p),
            f"COMMAND_ACK {cmd}",
            lambda x: x.get_type() == "COMMAND_ACK" and x.command == cmd and x.target_system == 245,
        )

    def upload_mission(self, items: list, timeout_s: float = 20.0):
        """As ground stations upload: send the count, answer whichever item the vehicle asks for
        (again, if it asks again) until its MISSION_ACK, which is returned; the count is sent again
        only while nothing was asked (a repeated count restarts the upload, as on ArduCopter). Under
        load a copy of an item can arrive late: refused as out of sequence, the upload goes on."""
        m = self.m
        count, asked = m.MAVLink_mission_count_message(1, 1, len(items), 0), False
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not asked:
                self.send(count)
            try:
                x = self.wait(
                    "the vehicle's next mission message",
                    lambda x: x.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK") and x.target_system == 245,
                    4.0,
                )
            except AssertionError:
                continue
            if x.get_type() == "MISSION_ACK":
                if x.type == m.MAV_MISSION_INVALID_SEQUENCE:  # a late copy; the vehicle asks again
                    continue
                return x
            asked = True
            if 0 <= x.seq < len(items):
                self.send(items[x.seq])
        raise AssertionError(f"through MAVProxy: the mission upload did not end within {timeout_s:g} s")

    def close(self) -> None:
        self.sock.close()
