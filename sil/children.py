"""The processes a session launcher starts: each with its output in the run directory, stopped in order."""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from collections import deque
from pathlib import Path

from wire.supervision import PARENT_PID_ENV


class Proc:
    """A child process with its output in the run directory. Its stderr passes through the launcher,
    which keeps the last lines in memory too: the child's reason survives a run directory that can
    no longer be written (a full disk)."""

    TAIL_LINES = 200

    def __init__(self, name: str, cmd: list[str], out: Path):
        self.name, self.cmd = name, cmd
        self.stdout = open(out / f"{name}.out", "w")  # noqa: SIM115 (the child's life; closed in stop())
        self.stderr = open(out / f"{name}.err", "w")  # noqa: SIM115
        self.err_path = out / f"{name}.err"
        self.stderr_tail: deque[str] = deque(maxlen=self.TAIL_LINES)
        self.stderr_lost = 0  # lines that could not be written to the .err file
        # own process group: a Ctrl-C in the terminal reaches the launcher only, which then stops
        # the children in order
        # the child ends with the launcher, even if the launcher is killed (wire.supervision)
        self.p = subprocess.Popen(
            cmd,
            stdout=self.stdout,
            stderr=subprocess.PIPE,
            start_new_session=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1", PARENT_PID_ENV: str(os.getpid())},
        )
        self._pump = threading.Thread(target=self._pump_stderr, name=f"{name}-stderr", daemon=True)
        self._pump.start()

    def _pump_stderr(self) -> None:
        if self.p.stderr is None:  # started without a pipe: nothing to pump
            return
        for raw in iter(self.p.stderr.readline, b""):
            line = raw.decode(errors="replace")
            self.stderr_tail.append(line.rstrip("\n"))
            try:
                self.stderr.write(line)
                self.stderr.flush()
            except (OSError, ValueError):  # disk full, or the file already closed
                self.stderr_lost += 1

    @property
    def running(self) -> bool:
        return self.p.poll() is None

    def error(self) -> str:
        """The child's own error: its `error:` line, else the last line it wrote to stderr."""
        if not self.running:
            self._pump.join(2.0)  # its last lines may still be in the pipe
        lines = [ln.strip() for ln in list(self.stderr_tail) if ln.strip()]
        return next((ln for ln in reversed(lines) if "error:" in ln), lines[-1] if lines else "")[:500]

    def stop(self, grace_s: float) -> int:
        if self.running:
            self.p.terminate()
            try:
                self.p.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._pump.join(5.0)  # the child is gone: its stderr ends
        for f in (self.stdout, self.stderr):
            with contextlib.suppress(OSError):  # what a full disk did not take stays lost; the tail is in memory
                f.close()
        return self.p.returncode


def stop_children(grace_s: float, world: Proc, procs: dict, ended: bool) -> dict[str, int | None]:
    """Stop the world, then the runtimes (after an episode that `ended`, each gets the grace period
    to leave by itself first); their exit codes."""
    exits: dict[str, int | None] = {"world": world.stop(grace_s)}
    deadline = time.monotonic() + (grace_s if ended and exits["world"] == 0 else 0.0)
    for name, (_, p) in procs.items():
        while p.running and time.monotonic() < deadline:
            time.sleep(0.05)
        exits[name] = p.stop(grace_s)
    return exits
