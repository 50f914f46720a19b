"""Ed25519 signatures of `.lbdpolicy` artifacts (optional): who exported what a vehicle flies.

The manifest already holds the SHA-256 of every other member, so one signature over the exact
bytes of `manifest.json` covers the whole artifact. It is stored in the member `manifest.sig`
(the one member the manifest cannot list), a small JSON object:

    {"format": 1, "algorithm": "ed25519", "signed_member": "manifest.json",
     "key_fingerprint": "sha256:<32 hex digits>", "signature": "<base64 of the 64-byte signature>"}

`key_fingerprint` only names the key for error messages; what is trusted is the public key the
loader is given (`trusted_key`), never anything the artifact says about itself. Without a trusted
key the loaders ignore `manifest.sig`.

Keys are PEM files as OpenSSL writes them (`openssl genpkey -algorithm ed25519 -out key.pem`,
`openssl pkey -in key.pem -pubout -out key.pub.pem`) or `write_key_pair` (`lbdsil keygen`).
`cryptography` is imported only here, inside the functions that sign or verify: a runtime without
a trusted key never loads it.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

SIGNATURE = "manifest.sig"
SIGNATURE_FORMAT = 1
ALGORITHM = "ed25519"
SIGNED_MEMBER = "manifest.json"
_SIGNATURE_BYTES = 64
_INSTALL = "the cryptography package is needed for signed artifacts: pip install cryptography"


def _crypto():
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:
        raise ValueError(_INSTALL) from None
    return serialization, ed25519


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot read it ({exc.strerror})") from None


def fingerprint(public_key: Any) -> str:
    """`sha256:` + the first 32 hex digits of the SHA-256 of the raw 32-byte Ed25519 public key
    (`openssl pkey -pubin -in KEY.pub.pem -outform DER | tail -c 32 | sha256sum` shows it too)."""
    serialization, _ = _crypto()
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return "sha256:" + hashlib.sha256(raw).hexdigest()[:32]


def load_public_key(path: str | Path) -> Any:
    """The Ed25519 public key of a PEM file (`-----BEGIN PUBLIC KEY-----`); a clear ValueError
    for anything else, a private key included (a vehicle should hold only the public one)."""
    path = Path(path)
    what = "trusted key"
    data = _read(path, what)
    serialization, ed25519 = _crypto()
    if b"PRIVATE KEY-----" in data:
        raise ValueError(
            f"{what} {path}: is a private key; give its public key instead (openssl pkey -in {path} -pubout -out KEY.pub.pem)"
        )
    try:
        key = serialization.load_pem_public_key(data)
    except Exception:  # ValueError or UnsupportedAlgorithm, by cryptography version
        raise ValueError(
            f"{what} {path}: not a PEM public key (expected -----BEGIN PUBLIC KEY-----, "
            f"as `openssl pkey -in KEY.pem -pubout` writes)"
        ) from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise ValueError(f"{what} {path}: a {type(key).__name__.lstrip('_')}, expected an Ed25519 public key")
    return key


def load_private_key(path: str | Path) -> Any:
    """The Ed25519 private key of an unencrypted PEM file, refused if group or others may read it."""
    path = Path(path)
    what = "signing key"
    data = _read(path, what)
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ValueError(f"{what} {path}: mode {mode:04o} lets group/others read it; run `chmod 600 {path}`")
    serialization, ed25519 = _crypto()
    if b"PUBLIC KEY-----" in data and b"PRIVATE KEY-----" not in data:
        raise ValueError(f"{what} {path}: is a public key; signing needs the private key")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:  # cryptography's way of saying "encrypted, and no password given"
        raise ValueError(
            f"{what} {path}: is encrypted; give an unencrypted PEM key (openssl genpkey -algorithm ed25519 -out KEY.pem)"
        ) from None
    except Exception:
        raise ValueError(
            f"{what} {path}: not a PEM private key (expected -----BEGIN PRIVATE KEY-----, "
            f"as `openssl genpkey -algorithm ed25519` writes)"
        ) from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ValueError(f"{what} {path}: a {type(key).__name__.lstrip('_')}, expected an Ed25519 private key")
    return key


def public_key_path(private_path: str | Path) -> Path:
    """Where `write_key_pair` puts the public key: KEY.pem -> KEY.pub.pem."""
    p = Path(private_path)
    return p.with_name((p.name[:-4] if p.name.endswith(".pem") else p.name) + ".pub.pem")


def write_key_pair(private_path: str | Path) -> tuple[Path, Path, str]:
    """A new Ed25519 key: the private key (PKCS#8 PEM, mode 0600) at `private_path`, the public key
    next to it (`public_key_path`). Refuses to overwrite either. Returns both paths and the fingerprint."""
    serialization, ed25519 = _crypto()
    priv, pub = Path(private_path), public_key_path(private_path)
    for p in (priv, pub):
        if p.exists():
            raise ValueError(f"{p} exists: not overwritten (remove it first to make a new key)")
    key = ed25519.Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    priv.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=priv.parent, prefix=priv.name + ".", suffix=".tmp")  # created 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        os.chmod(tmp, 0o600)
        os.replace(tmp, priv)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    public = key.public_key()
    pub.write_bytes(public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return priv, pub, fingerprint(public)


def sign_manifest(manifest_bytes: bytes, private_key: Any) -> bytes:
    """The `manifest.sig` member for these exact manifest bytes (a key from `load_private_key`)."""
    doc = {
        "format": SIGNATURE_FORMAT,
        "algorithm": ALGORITHM,
        "signed_member": SIGNED_MEMBER,
        "key_fingerprint": fingerprint(private_key.public_key()),
        "signature": base64.b64encode(private_key.sign(manifest_bytes)).decode("ascii"),
    }
    return (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode()


def _parse_signature(path: Path, data: bytes) -> tuple[str, bytes]:
    """(fingerprint the artifact claims, raw signature) of a `manifest.sig` member."""
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        raise ValueError(f"{path}: {SIGNATURE} is not valid JSON") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: {SIGNATURE} is not a JSON object")
    if doc.get("format") != SIGNATURE_FORMAT:
        raise ValueError(f"{path}: {SIGNATURE} format {doc.get('format')!r}, this version reads {SIGNATURE_FORMAT}")
    if doc.get("algorithm") != ALGORITHM or doc.get("signed_member") != SIGNED_MEMBER:
        raise ValueError(
            f"{path}: {SIGNATURE} is a {doc.get('algorithm')!r} signature of {doc.get('signed_member')!r}; "
            f"this version verifies {ALGORITHM} signatures of {SIGNED_MEMBER}"
        )
    try:
        sig = base64.b64decode(str(doc.get("signature", "")), validate=True)
    except binascii.Error:
        sig = b""
    if len(sig) != _SIGNATURE_BYTES:
        raise ValueError(f"{path}: {SIGNATURE} holds no {_SIGNATURE_BYTES}-byte base64 signature")
    return str(doc.get("key_fingerprint", "?")), sig


def verify_signature(path: Path, manifest_bytes: bytes, signature: bytes | None, trusted_key: str | Path) -> str:
    """Refuse the artifact at `path` unless `signature` (its `manifest.sig` member, None if it has
    none) is a valid signature of `manifest_bytes` by the key in `trusted_key`. Returns the
    fingerprint of that key."""
    key = load_public_key(trusted_key)
    want = fingerprint(key)
    if signature is None:
        raise ValueError(
            f"{path}: not signed (no {SIGNATURE}), but the trusted key {trusted_key} ({want}) is "
            f"required: sign it with `lbdsil export ... --sign KEY.pem`"
        )
    claimed, sig = _parse_signature(path, signature)
    if claimed != want:
        raise ValueError(f"{path}: signed by another key ({claimed}), not by the trusted key {trusted_key} ({want})")
    from cryptography.exceptions import InvalidSignature

    try:
        key.verify(sig, manifest_bytes)
    except InvalidSignature:
        raise ValueError(
            f"{path}: the signature in {SIGNATURE} does not verify with the trusted key {trusted_key} "
            f"({want}): manifest.json (or {SIGNATURE}) was modified after signing"
        ) from None
    return want
