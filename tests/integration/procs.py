"""Processes and waiting for the integration tests: every process a test starts is stopped by it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import ROOT

CLI = [sys.executable, "-m", "lbdsil.cli"]


class Procs:
    """Processes of one test: stopped (SIGTERM, then SIGKILL) whatever happens."""

    def __init__(self, tmp: Path):
        self.tmp, self.procs = tmp, []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        """`lbdsil ARGS`, its output in `<tmp>/<name>.log`."""
        return self.spawn(name, CLI + args, env=os.environ | {"PYTHONUNBUFFERED": "1"})

    def spawn(self, name: str, argv: list[str], cwd: Path = ROOT, env: dict | None = None) -> subprocess.Popen:
        """Any command, in a session of its own, its output in `<tmp>/<name>.log`."""
        out = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (the child writes it while it runs)
        p = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=cwd, start_new_session=True, env=env)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig=signal.SIGTERM, timeout_s: float = 15.0) -> int:
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            self.stop(p, timeout_s=10.0)


def wait_for(cond, timeout_s: float, what: str, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
