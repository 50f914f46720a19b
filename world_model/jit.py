"""One switch for the compiled loops: numba, or the very same functions as plain Python.

The loops of the world model and the planners (`world_model.geometry`, `.physics`,
`.observation`, `planning.bound`, `.kinematic`, `.tspn`) are written once, in the subset of
Python numba compiles, and decorated with `njit` from here instead of numba's. Each becomes a
`Kernel`, which runs either as numba's compiled function ("numba", the default: the simulator,
the training, the planners) or as the plain Python function ("python"). One implementation,
two ways of running it: the observation a runtime encodes in plain Python is the env's, bit
for bit (tests/world_model/test_jit.py).

The mode is taken at the first kernel call, not at import: importing the world model never
imports numba, so a policy runtime selects plain Python (`use("python")`, its `jit` setting)
after parsing its config and never loads numba and llvmlite's LLVM (about 100 MB of memory);
its per-slot work, one observation, takes about a millisecond in Python. Without numba
installed, plain Python is the only mode. The mode is process-wide.

In numba mode a kernel that calls other kernels is compiled against a copy of its module's
globals in which each of them is its numba dispatcher (numba cannot call a `Kernel` object); in
Python mode the calls go through the `Kernel`s to the Python functions.
"""

from __future__ import annotations

import importlib.util
import sys
import threading
import types
from collections.abc import Callable
from typing import Any

MODES = ("numba", "python")

_mode: str | None = None  # None: not taken yet (the first call takes the default)
_kernels: list[Kernel] = []
_PARALLEL_LOCK = threading.Lock()


def numba_installed() -> bool:
    """Whether numba can be imported (checked without importing it)."""
    return importlib.util.find_spec("numba") is not None


def default_mode() -> str:
    return "numba" if numba_installed() else "python"


def current_mode() -> str:
    """The mode kernels run in (the default until `use` or the first call took one)."""
    return _mode or default_mode()


def use(mode: str) -> str:
    """Run every kernel (already defined or defined later) as `mode` from now on; returns the
    previous mode. "numba" needs numba installed."""
    global _mode
    if mode not in MODES:
        raise ValueError(f"jit mode {mode!r}: choose {' or '.join(MODES)}")
    if mode == "numba" and not numba_installed():
        raise ValueError("jit mode 'numba': numba is not installed (pip install \"lbdsil[jit]\")")
    previous = current_mode()
    _mode = mode
    for k in _kernels:
        k._fn = None  # resolved again at its next call
    return previous


def numba_loaded() -> bool:
    """Whether this process has imported numba (a policy runtime in Python mode never does)."""
    return "numba" in sys.modules


class Kernel:
    """A loop written for numba; calling it runs the compiled or the Python version (see module doc)."""

    def __init__(self, py_func: Callable[..., Any], options: dict[str, Any]):
        self.py_func = py_func
        self.options = options
        self.__name__, self.__qualname__ = py_func.__name__, py_func.__qualname__
        self.__doc__, self.__module__ = py_func.__doc__, py_func.__module__
        self.__wrapped__ = py_func
        self._fn: Callable[..., Any] | None = None
        self._dispatcher: Any = None
        _kernels.append(self)

    def __call__(self, *args: Any) -> Any:
        fn = self._fn
        if fn is None:
            global _mode
            _mode = current_mode()
            fn = self._fn = self.py_func if _mode == "python" else self.dispatcher()
        if self.options.get("parallel"):
            # numba's fallback threading layer (workqueue, where neither TBB nor OpenMP loads)
            # aborts the process when two threads run parallel kernels at once: one at a time
            with _PARALLEL_LOCK:
                return fn(*args)
        return fn(*args)

    def dispatcher(self) -> Any:
        """numba's dispatcher of this kernel (imports numba; compiles at its first call)."""
        if self._dispatcher is None:
            import numba

            f = self.py_func
            glob = dict(f.__globals__)  # a copy, so that the module's own names stay Kernels
            twin = types.FunctionType(f.__code__, glob, f.__name__, f.__defaults__, f.__closure__)
            twin.__qualname__, twin.__module__, twin.__doc__ = f.__qualname__, f.__module__, f.__doc__
            self._dispatcher = numba.njit(**self.options)(twin)
            for name, value in glob.items():  # kernels it calls: as dispatchers (set first: recursion)
                if isinstance(value, Kernel):
                    glob[name] = value.dispatcher()
                elif value is prange:  # numba's, which `parallel=True` splits over threads
                    glob[name] = numba.prange
        return self._dispatcher

    def __repr__(self) -> str:
        return f"<Kernel {self.__module__}.{self.__qualname__} ({current_mode()})>"


def prange(*args: int) -> range:
    """`range` for a loop whose iterations are independent: numba's `prange` in a kernel compiled with
    `parallel=True` (its iterations split over threads), `range` itself in Python mode."""
    return range(*args)


def njit(*args: Any, **options: Any) -> Any:
    """numba's `njit` for the kernels of this project: `@njit` or `@njit(cache=True, ...)`;
    the options are numba's (ignored in Python mode)."""
    if args and callable(args[0]) and not options:
        return Kernel(args[0], {})
    if args:
        raise TypeError("njit takes keyword options only (cache=True, nogil=True, ...)")
    return lambda func: Kernel(func, options)
