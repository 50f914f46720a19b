"""Authenticated JSON control samples: the clock, the runtimes' status, the metrics.

A signed session's processes share the MAVLink signing key; its JSON samples carry a seal made
with a key derived from it (HMAC-SHA256 with a label, so a JSON seal is never a MAVLink
signature): `"_seal": {"n": COUNTER, "mac": HEX}` inside the object, where the MAC covers the key
expression the sample was put on, the counter and the object without `_seal` in canonical form
(sorted keys, no spaces). A reader without the key still parses the object and may ignore the
seal; a reader with it acts only on samples whose seal verifies:

- the key expression is bound in, so runtime 1's status put on runtime 2's key does not verify;
- the counter (nanoseconds of the sender's wall clock, strictly growing per sender) must grow per
  key expression, and the first sample of a key expression must be within one minute of the
  reader's clock (as MAVLink 2 signing treats a new stream): a sample recorded in an earlier
  session with the same key file, or earlier in this one, is refused as a replay.

Rejections are counted by cause (`unsigned`, `bad_seal`, `replay`), never fatal.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time

SEAL_FIELD = "_seal"
NEW_KEY_WINDOW_NS = 60 * 1_000_000_000
"""The first sample of a key expression may be this much older than the reader's clock."""
_LABEL = b"lbdsil json seal v1"


def canonical(doc: dict) -> bytes:
    """The object in canonical form (sorted keys, no spaces); ValueError for NaN, infinity or
    nesting too deep to encode."""
    try:
        return json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    except RecursionError:
        raise ValueError("nested too deep") from None


def loads(data: bytes | str):
    """JSON from the network: ValueError for anything that is not JSON, nesting too deep to decode
    included (`[` repeated some thousand times makes the decoder raise RecursionError)."""
    try:
        return json.loads(data)
    except RecursionError:
        raise ValueError("nested too deep") from None


class JsonSeal:
    """Seal outgoing JSON objects and open incoming ones with a session key (None: no signing, every
    well-formed object is taken as it is, as before)."""

    def __init__(self, mavlink_key: bytes | None):
        self.key = None if mavlink_key is None else hmac.new(mavlink_key, _LABEL, hashlib.sha256).digest()
        self._sent_ns = 0
        self._last_ns: dict[str, int] = {}
        self.rejected = {"unsigned": 0, "bad_seal": 0, "replay": 0}

    @property
    def signing(self) -> bool:
        return self.key is not None

    def _mac(self, key_expr: str, counter: int, body: bytes) -> str:
        if self.key is None:
            raise RuntimeError("JsonSeal without a key has no MAC to make")
        msg = key_expr.encode() + b"\0" + counter.to_bytes(8, "big") + body
        return hmac.new(self.key, msg, hashlib.sha256).hexdigest()

    def seal(self, key_expr: str, doc: dict) -> bytes:
        """The sample to put on `key_expr` (plain JSON without a key)."""
        if self.key is None:
            return json.dumps(doc).encode()
        self._sent_ns = max(time.time_ns(), self._sent_ns + 1)
        body = canonical(doc)
        sealed = dict(doc)
        sealed[SEAL_FIELD] = {"n": self._sent_ns, "mac": self._mac(key_expr, self._sent_ns, body)}
        return json.dumps(sealed, separators=(",", ":"), allow_nan=False).encode()

    def authentic(self, key_expr: str, data: bytes) -> bool:
        """Whether the sample's seal verifies (no replay check, nothing counted, nothing kept): an
        intake screen, so that a keyless flood cannot displace sealed samples."""
        if self.key is None:
            return True
        try:
            doc = loads(data)
            seal = doc.pop(SEAL_FIELD)
            n, mac = seal["n"], seal["mac"]
            return (
                isinstance(n, int)
                and isinstance(mac, str)
                and 0 < n < 2**63
                and hmac.compare_digest(mac, self._mac(key_expr, n, canonical(doc)))
            )
        except (ValueError, TypeError, KeyError, AttributeError):
            return False

    def open(self, key_expr: str, data: bytes) -> dict | None:
        """The object of a sample, or None if it is not JSON, not an object or (with a key) its seal
        does not verify (counted in `rejected`)."""
        try:
            doc = loads(data)
        except ValueError:
            return None
        if not isinstance(doc, dict):
            return None
        if self.key is None:
            return doc
        seal = doc.pop(SEAL_FIELD, None)
        n = seal.get("n") if isinstance(seal, dict) else None
        mac = seal.get("mac") if isinstance(seal, dict) else None
        if isinstance(n, bool) or not isinstance(n, int) or not isinstance(mac, str) or not 0 < n < 2**63:
            self.rejected["unsigned"] += 1
            return None
        try:
            body = canonical(doc)
        except ValueError:  # NaN or infinity: never what a sealed sample holds
            self.rejected["bad_seal"] += 1
            return None
        if not hmac.compare_digest(mac, self._mac(key_expr, n, body)):
            self.rejected["bad_seal"] += 1
            return None
        last = self._last_ns.get(key_expr)
        if (last is not None and n <= last) or (last is None and n < time.time_ns() - NEW_KEY_WINDOW_NS):
            self.rejected["replay"] += 1
            return None
        self._last_ns[key_expr] = n
        return doc
