"""Signed .lbdpolicy artifacts: export --sign, loading with a trusted key, every way of being refused."""

import base64
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile

import pytest

from policy_runtime.artifact import load_artifact, verify_members
from policy_runtime.artifact_signing import (
    SIGNATURE,
    fingerprint,
    load_private_key,
    load_public_key,
    public_key_path,
    write_key_pair,
)
from policy_runtime.fleet_artifact import load_fleet_artifact
from tests.conftest import ROOT
from tests.policy_runtime.test_artifact import KEPT, SHIPPED
from training.export import export_fleet, export_policy, sign_artifact

FLEET_KEPT = ROOT / "checkpoints" / "fleet_mappo_tm.pt"
FLEET_SHIPPED = ROOT / "policies" / "fleet_mappo_tm.lbdpolicy"


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """Two key pairs: {"a": (private, public), "b": (private, public)}."""
    d = tmp_path_factory.mktemp("keys")
    return {name: write_key_pair(d / f"{name}.pem")[:2] for name in ("a", "b")}


@pytest.fixture(scope="module")
def signed(tmp_path_factory, keys):
    """A paper and a fleet artifact exported with --sign (key a)."""
    d = tmp_path_factory.mktemp("signed")
    export_policy(str(KEPT), d / "paper.lbdpolicy", sign=keys["a"][0])
    export_fleet(FLEET_KEPT, d / "fleet.lbdpolicy", onnx=False, sign=keys["a"][0])
    return {"paper": d / "paper.lbdpolicy", "fleet": d / "fleet.lbdpolicy"}


def _load(kind, path, key=None):
    return (load_artifact if kind == "paper" else load_fleet_artifact)(path, trusted_key=key)


def _members(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def _repack(src, dst, replace=None, drop=()):
    """A copy of `src` with some members' bytes replaced, added or dropped; every other byte as is."""
    members = {n: d for n, d in _members(src).items() if n not in drop} | (replace or {})
    with zipfile.ZipFile(dst, "w") as z:
        for n, data in members.items():
            z.writestr(n, data)
    return dst


@pytest.mark.parametrize("kind", ["paper", "fleet"])
def test_a_signed_artifact_loads_with_its_key_and_the_signature_signs_the_exact_manifest(signed, keys, kind):
    path = signed[kind]
    members = _members(path)
    assert SIGNATURE in members and SIGNATURE not in json.loads(members["manifest.json"])["members"]
    sig = json.loads(members[SIGNATURE])
    pub = load_public_key(keys["a"][1])
    assert sig["format"] == 1 and sig["algorithm"] == "ed25519" and sig["signed_member"] == "manifest.json"
    assert sig["key_fingerprint"] == fingerprint(pub) and fingerprint(pub).startswith("sha256:")
    pub.verify(base64.b64decode(sig["signature"]), members["manifest.json"])  # any Ed25519 tool can check it
    art = _load(kind, path, keys["a"][1])
    assert art.manifest == json.loads(members["manifest.json"])
    _load(kind, path)  # without a trusted key the signature is not looked at


def test_signing_an_exported_artifact_keeps_every_member_byte_for_byte(keys, tmp_path):
    for kind, src in (("paper", SHIPPED), ("fleet", FLEET_SHIPPED)):
        out = tmp_path / f"{kind}.lbdpolicy"
        sign_artifact(src, out, keys["b"][0])
        got = _members(out)
        assert {n: d for n, d in got.items() if n != SIGNATURE} == _members(src)
        _load(kind, out, keys["b"][1])
        # signed again with another key: the signature is replaced, not added to
        sign_artifact(out, out, keys["a"][0])
        assert sorted(_members(out)) == sorted(got)
        _load(kind, out, keys["a"][1])


@pytest.mark.parametrize("kind", ["paper", "fleet"])
def test_another_key_is_refused_naming_both_fingerprints(signed, keys, kind):
    a, b = (fingerprint(load_public_key(keys[k][1])) for k in "ab")
    with pytest.raises(
        ValueError,
        match=rf"{signed[kind].name}: signed by another key \({a}\), not by the trusted "
        rf"key .*b.pub.pem \({b}\)",
    ):
        _load(kind, signed[kind], keys["b"][1])


def test_an_unsigned_artifact_is_refused_when_a_key_is_trusted(keys):
    for kind, path in (("paper", SHIPPED), ("fleet", FLEET_SHIPPED)):
        _load(kind, path)
        with pytest.raises(
            ValueError,
            match=rf"{path.name}: not signed \(no manifest.sig\), but the trusted key "
            r".*a.pub.pem \(sha256:[0-9a-f]{32}\) is required",
        ):
            _load(kind, path, keys["a"][1])


@pytest.mark.parametrize("kind", ["paper", "fleet"])
def test_a_manifest_modified_after_signing_is_refused(signed, keys, kind, tmp_path):
    manifest = _members(signed[kind])["manifest.json"]
    edited = json.loads(manifest)
    edited["algorithm"] = "something-else"
    for name, data in (
        ("edited", json.dumps(edited, indent=2, sort_keys=True).encode()),
        ("reformatted", manifest + b"\n"),
    ):  # the exact bytes are signed
        path = _repack(signed[kind], tmp_path / f"{name}.lbdpolicy", {"manifest.json": data})
        with pytest.raises(
            ValueError,
            match=r"signature in manifest.sig does not verify with the trusted key .*"
            r"manifest.json \(or manifest.sig\) was modified after signing",
        ):
            _load(kind, path, keys["a"][1])
    # a signature made by another key but claiming the trusted key's fingerprint does not verify either
    by_b = tmp_path / "b.lbdpolicy"
    sign_artifact(signed[kind], by_b, keys["b"][0])
    forged = json.loads(_members(by_b)[SIGNATURE])
    forged["key_fingerprint"] = fingerprint(load_public_key(keys["a"][1]))
    path = _repack(by_b, tmp_path / "forged.lbdpolicy", {SIGNATURE: json.dumps(forged).encode()})
    with pytest.raises(ValueError, match="does not verify"):
        _load(kind, path, keys["a"][1])


@pytest.mark.parametrize("kind", ["paper", "fleet"])
def test_a_member_modified_or_added_after_signing_is_refused_by_its_digest(signed, keys, kind, tmp_path):
    actor = _members(signed[kind])["actor.pt"]
    path = _repack(signed[kind], tmp_path / "pt.lbdpolicy", {"actor.pt": actor[:-1] + bytes([actor[-1] ^ 1])})
    with pytest.raises(ValueError, match="member actor.pt does not match its SHA-256 in the manifest"):
        _load(kind, path, keys["a"][1])
    path = _repack(signed[kind], tmp_path / "extra.lbdpolicy", {"manifest.sig.bak": b"{}"})
    with pytest.raises(ValueError, match=r"members not in the manifest: manifest.sig.bak"):
        _load(kind, path, keys["a"][1])


def test_verify_members_accepts_the_signature_and_no_other_unlisted_member(tmp_path):
    listed = {"actor.pt": "6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d"}
    verify_members(tmp_path, listed, {"actor.pt": b"\x00", SIGNATURE: b"anything"})
    for extra in ("manifest.SIG", "x/manifest.sig", "actor.onnx"):
        with pytest.raises(ValueError, match=f"members not in the manifest: {extra}"):
            verify_members(tmp_path, listed, {"actor.pt": b"\x00", extra: b""})


def test_a_malformed_signature_member_is_a_clear_error(signed, keys, tmp_path):
    good = json.loads(_members(signed["paper"])[SIGNATURE])
    cases = {
        b"not json": "manifest.sig is not valid JSON",
        json.dumps({**good, "format": 2}).encode(): "manifest.sig format 2, this version reads 1",
        json.dumps({**good, "algorithm": "rsa"}).encode(): "manifest.sig is a 'rsa' signature",
        json.dumps({**good, "signature": "@@"}).encode(): "holds no 64-byte base64 signature",
        json.dumps({**good, "signature": "AAAA"}).encode(): "holds no 64-byte base64 signature",
    }
    for i, (data, match) in enumerate(cases.items()):
        path = _repack(signed["paper"], tmp_path / f"{i}.lbdpolicy", {SIGNATURE: data})
        with pytest.raises(ValueError, match=match):
            load_artifact(path, trusted_key=keys["a"][1])


def test_bad_key_files_are_clear_errors(keys, tmp_path, signed):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519, rsa

    priv, pub = keys["a"]
    with pytest.raises(ValueError, match=r"trusted key .*missing.pem: cannot read it \(No such file"):
        load_artifact(signed["paper"], trusted_key=tmp_path / "missing.pem")
    (tmp_path / "junk.pem").write_text("hello\n")
    with pytest.raises(ValueError, match=r"trusted key .*junk.pem: not a PEM public key"):
        load_fleet_artifact(signed["fleet"], trusted_key=tmp_path / "junk.pem")
    with pytest.raises(ValueError, match=r"trusted key .*a.pem: is a private key; give its public key instead"):
        load_public_key(priv)
    rsa_pub = rsa.generate_private_key(public_exponent=65537, key_size=1024).public_key()
    (tmp_path / "rsa.pub.pem").write_bytes(
        rsa_pub.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    with pytest.raises(ValueError, match=r"rsa.pub.pem: a RSAPublicKey, expected an Ed25519 public key"):
        load_public_key(tmp_path / "rsa.pub.pem")
    with pytest.raises(ValueError, match=r"signing key .*a.pub.pem: mode 0644 lets group/others read it"):
        load_private_key(pub)
    shutil.copy(pub, tmp_path / "pub-as-private.pem")
    os.chmod(tmp_path / "pub-as-private.pem", 0o600)
    with pytest.raises(ValueError, match=r"signing key .*: is a public key; signing needs the private key"):
        load_private_key(tmp_path / "pub-as-private.pem")
    shutil.copy(priv, tmp_path / "open.pem")
    os.chmod(tmp_path / "open.pem", 0o644)
    with pytest.raises(ValueError, match=r"open.pem: mode 0644 lets group/others read it; run `chmod 600"):
        export_policy(str(KEPT), tmp_path / "x.lbdpolicy", sign=tmp_path / "open.pem")
    assert not (tmp_path / "x.lbdpolicy").exists()
    enc = ed25519.Ed25519PrivateKey.generate().private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.BestAvailableEncryption(b"pw")
    )
    (tmp_path / "enc.pem").write_bytes(enc)
    os.chmod(tmp_path / "enc.pem", 0o600)
    with pytest.raises(ValueError, match=r"enc.pem: is encrypted; give an unencrypted PEM key"):
        load_private_key(tmp_path / "enc.pem")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")
def test_keys_made_by_openssl_sign_and_verify(tmp_path):
    priv, pub = tmp_path / "key.pem", tmp_path / "key.pub.pem"
    subprocess.run(["openssl", "genpkey", "-algorithm", "ed25519", "-out", str(priv)], check=True, capture_output=True)
    subprocess.run(["openssl", "pkey", "-in", str(priv), "-pubout", "-out", str(pub)], check=True, capture_output=True)
    os.chmod(priv, 0o600)
    sign_artifact(FLEET_SHIPPED, tmp_path / "f.lbdpolicy", priv)
    load_fleet_artifact(tmp_path / "f.lbdpolicy", trusted_key=pub)
    assert public_key_path(priv) == pub


def test_keygen_writes_a_private_key_0600_and_its_public_key_and_never_overwrites(tmp_path, capsys):
    from lbdsil.cli import main

    assert main(["keygen", str(tmp_path / "release.pem")]) == 0
    out = capsys.readouterr().out
    priv, pub = tmp_path / "release.pem", tmp_path / "release.pub.pem"
    assert oct(priv.stat().st_mode & 0o777) == "0o600" and pub.read_text().startswith("-----BEGIN PUBLIC KEY-----")
    assert fingerprint(load_private_key(priv).public_key()) == fingerprint(load_public_key(pub)) in out
    before = priv.read_bytes()
    assert main(["keygen", str(priv)]) == 2
    assert "release.pem exists: not overwritten" in capsys.readouterr().err and priv.read_bytes() == before


def test_export_cli_signs_and_refuses_a_signing_key_that_is_not_the_trusted_one(keys, tmp_path, capsys):
    from lbdsil.cli import main

    (a, a_pub), (_, b_pub) = keys["a"], keys["b"]
    out = tmp_path / "p.lbdpolicy"
    assert main(["export", str(FLEET_SHIPPED), "-o", str(out), "--sign", str(a), "--trusted-key", str(a_pub)]) == 0
    text = capsys.readouterr().out
    assert f"signed by {fingerprint(load_public_key(a_pub))} (manifest.sig); verified with {a_pub}" in text
    load_fleet_artifact(out, trusted_key=a_pub)
    assert main(["export", str(KEPT), "-o", str(tmp_path / "q.lbdpolicy"), "--sign", str(a), "--trusted-key", str(b_pub)]) == 2
    assert re.search(
        r"--sign .*a.pem is the key sha256:\w+, not the trusted key .*b.pub.pem \(sha256:\w+\)", capsys.readouterr().err
    )
    assert not (tmp_path / "q.lbdpolicy").exists()
    assert main(["export", str(KEPT), "-o", str(tmp_path / "q.lbdpolicy"), "--trusted-key", str(a_pub)]) == 2
    assert "give --sign KEY.pem too" in capsys.readouterr().err
    assert main(["export", str(SHIPPED), "-o", str(tmp_path / "q.lbdpolicy")]) == 2
    assert "already an artifact: give --sign KEY.pem" in capsys.readouterr().err


def test_evaluate_cli_with_a_trusted_key_refuses_an_unsigned_artifact_and_a_checkpoint(keys, signed, capsys):
    from lbdsil.cli import main

    argv = ["--trusted-key", str(keys["a"][1]), "--episodes", "1", "--no-bound", "--json"]
    for policy, match in ((SHIPPED, "not signed (no manifest.sig)"), (KEPT, "is not a .lbdpolicy artifact")):
        assert main(["evaluate", "--policy", str(policy), *argv]) == 2
        assert match in capsys.readouterr().err
    assert main(["evaluate", "--policy", str(signed["paper"]), *argv]) == 0
    assert json.loads(capsys.readouterr().out)["peak_aoi_s"]["mean"] == 327.0  # what the unsigned one scores


def test_the_runtime_takes_a_trusted_key(keys, signed, capsys):
    from lbdsil.cli import main
    from policy_runtime.pilot import Pilot
    from policy_runtime.process_config import RuntimeProcessConfig

    with pytest.raises(SystemExit):
        main(["runtime", "--help"])
    assert "--trusted-key FILE" in capsys.readouterr().out
    Pilot(
        RuntimeProcessConfig(policy=str(signed["paper"]), sysid=1, trusted_key=str(keys["a"][1])).validate(),
        transport=None,
        clock="world",
    )
    with pytest.raises(ValueError, match="not signed"):
        Pilot(
            RuntimeProcessConfig(policy=str(SHIPPED), sysid=1, trusted_key=str(keys["a"][1])).validate(),
            transport=None,
            clock="world",
        )
    with pytest.raises(ValueError, match="trusted key .*: not a PEM public key"):
        RuntimeProcessConfig(policy=str(SHIPPED), sysid=1, trusted_key=str(SHIPPED)).validate()
    with pytest.raises(ValueError, match="heuristic:cycle is no artifact to verify"):
        RuntimeProcessConfig(policy="heuristic:cycle", sysid=1, trusted_key=str(keys["a"][1])).validate()


def test_the_runtime_does_not_load_cryptography_without_a_trusted_key():
    code = (
        "import sys, policy_runtime.process\nfrom policy_runtime.artifact import load_artifact\n"
        f"load_artifact({str(SHIPPED)!r})\nprint('cryptography' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_an_archive_with_two_members_of_one_name_is_refused(signed, keys, tmp_path):
    # another zip reader may take the other copy than the one whose signature and digest we checked
    path = tmp_path / "dup.lbdpolicy"
    shutil.copy(signed["paper"], path)
    with pytest.warns(UserWarning, match="Duplicate name"), zipfile.ZipFile(path, "a") as z:
        z.writestr("manifest.json", b"{}")
    for key in (keys["a"][1], None):
        with pytest.raises(ValueError, match="duplicate member names: manifest.json"):
            load_artifact(path, trusted_key=key)


def _with_member(src, dst, name: str, data: bytes, compression=zipfile.ZIP_DEFLATED):
    shutil.copy(src, dst)
    with zipfile.ZipFile(dst, "a") as z:
        z.writestr(name, data, compress_type=compression)
    return dst


@pytest.mark.parametrize("kind", ["paper", "fleet"])
def test_a_zip_bomb_member_is_refused_from_the_directory_before_anything_is_decompressed(signed, keys, kind, tmp_path):
    """8 MiB of zeros deflate to 8 KB (1000-fold): refused by its compression ratio, listed or not,
    signed or not, with a few kB allocated; an unlisted member of plausible size is refused before
    it is read. The figures of a 1 GiB member are in docs/security.md (benchmarks/attack.py)."""
    import tracemalloc

    bomb = _with_member(signed[kind], tmp_path / "bomb.lbdpolicy", "zeros.bin", bytes(8 << 20))
    for key in (keys["a"][1], None):
        tracemalloc.start()
        with pytest.raises(ValueError, match=r"member zeros.bin decompresses \d+-fold, at most 100"):
            _load(kind, bomb, key)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < (1 << 20), peak
    unlisted = _with_member(signed[kind], tmp_path / "unlisted.lbdpolicy", "extra.bin", os.urandom(1 << 16))
    with pytest.raises(ValueError, match="members not in the manifest: extra.bin"):
        _load(kind, unlisted, keys["a"][1])
    # the kind probe reads the manifest alone, bounded as well
    from policy_runtime.spec import is_fleet_artifact

    assert is_fleet_artifact(bomb) == (kind == "fleet")


def test_a_manifest_beyond_its_bound_is_refused_unread(signed, tmp_path):
    path = tmp_path / "big-manifest.lbdpolicy"
    members = _members(signed["paper"])
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("manifest.json", b" " * (2 << 20) + members["manifest.json"])
        for n, d in members.items():
            if n != "manifest.json":
                z.writestr(n, d)
    with pytest.raises(ValueError, match=r"member manifest.json is \d+ bytes decompressed, at most 1048576"):
        load_artifact(path)
