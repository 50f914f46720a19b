"""A policy artifact with a zip-bomb member, loaded as a runtime would: how long until it is refused
and how much memory the refusal costs.

The shipped fleet artifact gets one more member, `zeros.bin`: `size_mb` MiB of zeros deflated (about
1000-fold). Each case loads it in a fresh process (`load_fleet_artifact`, with and without a trusted
key) and reports the wall time to the refusal, its message and the growth of the process's peak RSS
(VmHWM) over the load. Run with `lbdsil bench zipbomb` (1 GiB by default).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARTIFACT = ROOT / "policies" / "fleet_mappo_tm.lbdpolicy"

_CHILD = r"""
import json, sys, time
def hwm_kb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
from policy_runtime.fleet_artifact import load_fleet_artifact
path, key = sys.argv[1], sys.argv[2] or None
before = hwm_kb()
t0 = time.perf_counter()
try:
    load_fleet_artifact(path, trusted_key=key)
    refused = None
except ValueError as exc:
    refused = str(exc)
print(json.dumps({"refused": refused, "seconds": round(time.perf_counter() - t0, 4),
                  "rss_growth_mb": round((hwm_kb() - before) / 1024, 1)}))
"""


def _bomb(dst: Path, size_mb: int) -> int:
    shutil.copy(ARTIFACT, dst)
    chunk = bytes(1 << 20)
    info = zipfile.ZipInfo("zeros.bin")
    info.compress_type = zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(dst, "a") as z, z.open(info, "w", force_zip64=True) as f:
        for _ in range(size_mb):
            f.write(chunk)
    with zipfile.ZipFile(dst) as z:
        return z.getinfo("zeros.bin").compress_size


def bench_zipbomb(size_mb: int = 1024) -> dict:
    from policy_runtime.artifact_signing import write_key_pair
    from training.export import sign_artifact

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        private, public = write_key_pair(d / "key.pem")[:2]
        signed = d / "signed.lbdpolicy"
        sign_artifact(ARTIFACT, signed, private)
        results = []
        for name, _src, key in (("unsigned load", ARTIFACT, ""), ("trusted key", signed, str(public))):
            path = d / f"bomb-{name.replace(' ', '-')}.lbdpolicy"
            compressed = _bomb(path, size_mb)
            out = subprocess.run(
                [sys.executable, "-c", _CHILD, str(path), key], cwd=ROOT, capture_output=True, text=True, timeout=600, check=True
            )
            results.append(
                {
                    "case": name,
                    "member_mb": size_mb,
                    "file_mb": round(path.stat().st_size / 2**20, 2),
                    "compressed_member_kb": round(compressed / 1024, 1),
                    **json.loads(out.stdout),
                }
            )
    return {"benchmark": "zipbomb", "results": results}


if __name__ == "__main__":
    print(json.dumps(bench_zipbomb(int(sys.argv[1]) if len(sys.argv) > 1 else 1024), indent=2))
