"""Children of `lbdsil launch` end with it, even when the launcher is killed with SIGKILL.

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

PARENT_PID_ENV = "LBDSIL_PARENT_PID"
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
    if os.getppid() != parent:      # it died before the request took effect
        print(f"parent process {parent} is gone: exiting", file=sys.stderr)
        sys.exit(1)
    if not armed:
        threading.Thread(target=_watch, args=(parent,), daemon=True, name="parent-watch").start()
    return True
