"""Stopping processes: on a signal, within a deadline, and with the launcher, even when it is SIGKILLed.

`stop_on_signals` gives the event that SIGINT/SIGTERM set (the processes' loops watch it).

The launcher puts its pid in the child's environment (`PARENT_PID_ENV`); the child's entry point
calls `exit_with_parent()`, which asks the kernel for SIGTERM when the parent dies (Linux
PR_SET_PDEATHSIG; the child's SIGTERM handler then closes its Zenoh session and recordings) and
falls back to a watcher thread where prctl is missing. Done in the child, not in a `preexec_fn`,
which is unsafe in a parent that runs threads.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PARENT_PID_ENV = "LBDSIL_PARENT_PID"
STOP_DEADLINE_S = 15.0
"""A world or runtime told to stop ends within this many seconds even if closing hangs (a Zenoh
session whose peer vanished, say): after the launcher's death nobody is left to SIGKILL it."""
_PR_SET_PDEATHSIG = 1
_WATCH_S = 0.5


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        threading.Event().wait(_WATCH_S)
    os.kill(os.getpid(), signal.SIGTERM)


def exit_with_parent(environ: dict[str, str] | None = None) -> bool:
    """Arrange SIGTERM for this process when the parent named in the environment dies; returns
    whether a parent was named. Exits at once if that parent is already gone."""
    value = (os.environ if environ is None else environ).get(PARENT_PID_ENV, "")
    if not value.isdigit():
        return False
    parent = int(value)
    armed = False
    if sys.platform.startswith("linux"):
        try:
            armed = ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM)) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:  # it died before the request took effect
        print(f"parent process {parent} is gone: exiting", file=sys.stderr)
        sys.exit(1)
    if not armed:
        threading.Thread(target=_watch, args=(parent,), daemon=True, name="parent-watch").start()
    return True


def stop_on_signals(deadline_s: float | None = STOP_DEADLINE_S) -> threading.Event:
    """An event set by SIGINT or SIGTERM, so that a process closes its Zenoh session and recordings
    cleanly; with `deadline_s`, the process exits (128 + the signal) that long after the first signal
    whatever it is doing. Only the first signal sets the event: a second one arriving while the first
    handler holds the event's lock would otherwise wait for that lock forever (seen: PR_SET_PDEATHSIG
    and a terminate in quick succession). The deadline thread is started here, not in the handler,
    which must not create threads."""
    stop = threading.Event()
    first: list[int] = []

    def on_signal(signum: int, _frame) -> None:
        if first:
            return
        first.append(signum)
        stop.set()

    def deadline() -> None:
        stop.wait()
        time.sleep(deadline_s or 0.0)
        os._exit(128 + (first[0] if first else int(signal.SIGTERM)))

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    if deadline_s:
        threading.Thread(target=deadline, daemon=True, name="stop-deadline").start()
    return stop
