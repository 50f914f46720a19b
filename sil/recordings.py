"""What the world process leaves on disk, written so that a kill or a full disk cannot spoil it.

- `TlogWriter`: the .tlog (8-byte big-endian µs timestamp + one whole MAVLink frame per record, as
  pymavlink writes and mavlogdump.py reads them). Records wait in memory and go out in batches,
  one `os.write` per batch, so a process killed between batches leaves a file that ends on a record
  boundary; a short write (disk full) is cut back to the last whole record.
- `RejectedLog`: the input that did not parse, one text line per sample, bounded in bytes.
- `MetricsLog`: each slot's metrics document as a JSON line (what `lbdsil view` replays).
- `write_json_atomic`: temporary file, fsync, rename: a reader sees the old file, the whole new one
  or none, never a part.
Every failure to write is a `RecordingError` naming the path.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import struct
import tempfile

FLUSH_EVERY_SIM_S = 1.0
"""Records reach the file at least once per simulated second ..."""
FLUSH_EVERY_WALL_S = 1.0
"""... and once per wall second (a lockstep world waiting for its runtimes does not advance)."""
FLUSH_AT_BYTES = 1 << 20
"""... and whenever this much is waiting (memory stays bounded at any clock speed)."""
REJECTED_LOG_MAX_BYTES = 4 << 20
"""rejected.log stops growing here; what did not fit is counted (`not_logged`)."""
HEX_PREFIX_BYTES = 32
"""How much of a refused sample rejected.log shows, in hex."""


class RecordingError(OSError):
    """An output file could not be written; the message names the path. `summary`: what the run
    had to say when it stopped (set by the world process)."""

    summary: dict | None = None

    def __init__(self, path: str, exc: OSError):
        code = errno.errorcode.get(exc.errno or 0, "")
        super().__init__(exc.errno, f"cannot write {path}: {exc.strerror or exc}" + (f" ({code})" if code else ""))
        self.path = path

    def __str__(self) -> str:
        return str(self.strerror)


class RecordFile:
    """An append-only file of whole records (bytes each), written in batches."""

    def __init__(self, path: str, truncate: bool = False):
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if truncate else 0)
        try:
            self.fd: int | None = os.open(path, flags, 0o644)
            self.size_bytes = os.fstat(self.fd).st_size  # the file's length up to the last whole record
        except OSError as exc:
            raise RecordingError(path, exc) from None
        self.batch = bytearray()
        self.ends: list[int] = []  # end offset of each record in the batch
        self.records = 0  # records in the file (this session's)
        self.lost = 0  # records that could not be written
        self.flushes = 0
        self.error: RecordingError | None = None

    def add(self, record: bytes) -> None:
        if self.error is not None or self.fd is None:
            self.lost += 1
            return
        self.batch += record
        self.ends.append(len(self.batch))

    @property
    def pending_bytes(self) -> int:
        return len(self.batch)

    def flush(self) -> None:
        """Write the batch; on a failure cut the file back to its last whole record and raise
        `RecordingError` (later records are counted as lost, not written)."""
        if not self.batch or self.fd is None or self.error is not None:
            return
        view, done = memoryview(self.batch), 0
        try:
            while done < len(view):  # one call, unless the kernel writes short
                n = os.write(self.fd, view[done:])
                if n <= 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += n
        except OSError as exc:
            whole = [end for end in self.ends if end <= done]
            keep = whole[-1] if whole else 0
            if keep < done:
                with contextlib.suppress(OSError):
                    os.ftruncate(self.fd, self.size_bytes + keep)
            self.size_bytes += keep
            self.records += len(whole)
            self.lost += len(self.ends) - len(whole)
            self.error = RecordingError(self.path, exc)
            view.release()
            self.batch, self.ends = bytearray(), []
            raise self.error from None
        view.release()
        self.size_bytes += done
        self.records += len(self.ends)
        self.flushes += 1
        self.batch, self.ends = bytearray(), []

    def close(self) -> None:
        """Flush (may raise `RecordingError`) and close, also after an error."""
        if self.fd is None:
            return
        try:
            self.flush()
            with contextlib.suppress(OSError):  # a pipe or /dev/null: nothing to make durable
                os.fsync(self.fd)
        finally:
            os.close(self.fd)
            self.fd = None

    def stats(self) -> dict:
        return {
            "path": self.path,
            "records": self.records,
            "bytes": self.size_bytes,
            "flushes": self.flushes,
            "lost": self.lost + len(self.ends),
            "error": str(self.error) if self.error else None,
        }


class _OptionalRecordFile:
    """A recording that may have no file (path ''): flushing and closing it are then no-ops."""

    file: RecordFile | None

    def flush(self) -> None:
        if self.file is not None:
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


class TlogWriter(_OptionalRecordFile):
    """The session's .tlog; `path` '' writes nothing. `due` says when the batch should go out."""

    def __init__(self, path: str, start_wall_s: float):
        self.file = RecordFile(path) if path else None
        self.start_us = int(start_wall_s * 1e6)
        self.next_flush_sim_s = FLUSH_EVERY_SIM_S
        self.next_flush_wall_s = 0.0

    @property
    def frames(self) -> int:
        """Frames in the file (written so far)."""
        return self.file.records if self.file else 0

    def write(self, sim_s: float, frame: bytes) -> None:
        if self.file is not None:
            self.file.add(struct.pack(">Q", self.start_us + int(sim_s * 1e6)) + frame)

    def due(self, sim_s: float, wall_s: float) -> bool:
        """True (and the next deadlines set) when the batch should be written now: a simulated or a
        wall second passed since the last time, or `FLUSH_AT_BYTES` are waiting."""
        if not (
            sim_s >= self.next_flush_sim_s
            or wall_s >= self.next_flush_wall_s
            or (self.file is not None and self.file.pending_bytes >= FLUSH_AT_BYTES)
        ):
            return False
        self.next_flush_sim_s = (int(sim_s / FLUSH_EVERY_SIM_S) + 1) * FLUSH_EVERY_SIM_S
        self.next_flush_wall_s = wall_s + FLUSH_EVERY_WALL_S
        return True

    def stats(self) -> dict | None:
        return self.file.stats() if self.file else None


class MetricsLog(_OptionalRecordFile):
    """The session's metrics, one JSON document per line: a header line first (what does not change:
    the view's layout), then each slot's metrics as published. Lines are whole records of the same
    batched file as the .tlog's (a kill leaves whole lines) and go out with its batches; `path` ''
    writes nothing. Non-finite numbers are written as null (the lines are strict JSON)."""

    def __init__(self, path: str, header: dict):
        self.file = RecordFile(path, truncate=True) if path else None
        self.lines = 0
        if self.file is not None:
            self.write(header)

    def write(self, doc: dict) -> None:
        if self.file is not None:
            self.file.add(json.dumps(finite(doc), separators=(",", ":"), allow_nan=False).encode() + b"\n")
            self.lines += 1

    def stats(self) -> dict | None:
        return self.file.stats() if self.file else None


def finite(doc):
    """`doc` with every NaN or infinity replaced by None (strict JSON has neither)."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {k: finite(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [finite(v) for v in doc]
    return doc


class RejectedLog(_OptionalRecordFile):
    """Bad input, one line per sample: `<sim s> <key or source> <cause> len=<bytes> <hex prefix>`.
    Holds at most `max_bytes` (written with the .tlog's batches); further lines are counted in
    `not_logged`. `path` '' counts only."""

    def __init__(self, path: str, max_bytes: int = REJECTED_LOG_MAX_BYTES):
        self.file = RecordFile(path, truncate=True) if path else None
        self.max_bytes = max_bytes
        self.lines = 0
        self.not_logged = 0
        self._bytes = 0

    def add(self, sim_s: float, source: str, cause: str, data: bytes, note: str = "") -> None:
        line = (
            f"{sim_s:.3f} {source[:200]} {cause} len={len(data)}{' ' + note if note else ''} {data[:HEX_PREFIX_BYTES].hex()}\n"
        ).encode("ascii", "replace")
        if self.file is None or self._bytes + len(line) > self.max_bytes:
            self.not_logged += 1
            return
        self._bytes += len(line)
        self.lines += 1
        self.file.add(line)

    def stats(self) -> dict:
        return {
            "path": self.file.path if self.file else None,
            "lines": self.lines,
            "not_logged": self.not_logged,
            "bytes": self._bytes,
            "max_bytes": self.max_bytes,
            "error": str(self.file.error) if self.file and self.file.error else None,
        }


def tlog_records(data: bytes):
    """(offset, µs timestamp, frame bytes) of each whole record of .tlog bytes, in order, without a
    MAVLink parser (only the frame lengths); it stops where the framing breaks or a record is cut."""
    pos = 0
    while pos + 8 + 8 <= len(data):
        stamp_us = struct.unpack_from(">Q", data, pos)[0]
        stx, n = data[pos + 8], data[pos + 9]
        if stx == 0xFD:
            size = 12 + n + (13 if data[pos + 10] & 0x01 else 0)
        elif stx == 0xFE:
            size = 8 + n
        else:
            return
        if pos + 8 + size > len(data):
            return
        yield pos, stamp_us, data[pos + 8 : pos + 8 + size]
        pos += 8 + size


def check_tlog(path: str) -> dict:
    """Walk a .tlog record by record (`tlog_records`): `whole` is True if the file is a sequence of
    whole records up to its last byte; `records`, the first and last timestamps (µs) and, if not
    whole, the offset where the framing broke."""
    with open(path, "rb") as f:
        data = f.read()
    end, records, first_us, last_us = 0, 0, None, None
    for pos, stamp_us, frame in tlog_records(data):
        first_us = stamp_us if first_us is None else first_us
        last_us = stamp_us
        end = pos + 8 + len(frame)
        records += 1
    return {
        "records": records,
        "bytes": len(data),
        "whole": end == len(data),
        "broken_at": None if end == len(data) else end,
        "first_us": first_us,
        "last_us": last_us,
    }


def check_writable(path: str) -> None:
    """Raise `RecordingError` now if a file cannot be created next to `path` (its directory is
    missing, read-only or a regular file), rather than after a whole session."""
    try:
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".probe.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise RecordingError(path, exc) from None


def write_json_atomic(path: str, doc: object, indent: int | None = None) -> None:
    """Write `doc` as JSON to `path`: a temporary file in the same directory, fsync, rename, fsync of
    the directory. A reader (or a kill at any point) sees the old file, the complete new one or
    none. Raises `RecordingError` naming `path`."""
    directory = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=indent)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; a summary is for everyone to read
        os.replace(tmp, path)
        tmp = None
        try:
            dfd = os.open(directory, os.O_RDONLY)
            try:
                os.fsync(dfd)  # the rename itself survives a power cut
            finally:
                os.close(dfd)
        except OSError:
            pass
    except OSError as exc:
        raise RecordingError(path, exc) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
