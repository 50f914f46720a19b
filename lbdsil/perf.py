"""Process-level performance settings applied by the `lbdsil` entry point (not on import).

The batched env allocates a few MB of fresh arrays per step. With glibc's defaults, large
blocks are returned to the kernel on free and page-faulted back in on the next step, which in a
VM costs as much as the encoder itself (docs/performance.md has both figures). Keeping freed
memory in the heap removes that cost. Call `tune_allocator()` early in your own scripts to get
the same behaviour; it is a no-op where glibc's mallopt is not available.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_applied: bool | None = None


def tune_allocator() -> bool:
    """Keep freed blocks in the process heap (glibc); returns True if the settings were applied."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, 512 * 1024 * 1024) == 1
    ok &= mallopt(_M_TOP_PAD, 64 * 1024 * 1024) == 1
    _applied = bool(ok)
    return _applied
