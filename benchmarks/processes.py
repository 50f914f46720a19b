"""The benchmarks' child processes: `lbdsil` commands started in a session of their own (so a stop
reaches their children) and stopped as the launcher stops its own (SIGTERM, then SIGKILL)."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_cli(args: list[str], log: Path) -> subprocess.Popen:
    """`python -m lbdsil.cli ARGS` from the checkout, stdout and stderr to `log`."""
    with open(log, "w") as out:  # the child holds its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "lbdsil.cli", *args], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )


def stop(p: subprocess.Popen, grace_s: float = 60.0) -> None:
    """SIGTERM (the process writes its summary), SIGKILL after `grace_s`; returns once it is gone."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        p.wait(grace_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
