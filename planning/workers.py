"""Processes that share a plan search with the one that asks for it.

A plan search is a list of independent jobs (`planning.cycle`: build one candidate cycle, rank
the entries on it), each a pure function of its arguments, so the plan is the same whoever runs
which job. `share` sends the job list to every worker once; then the workers take jobs from its
front and the calling process from its back, through two counters in shared memory under one
lock, until they meet; the results come back in job order. No job waits for a dispatcher: the
calling process may hold the GIL for milliseconds at a time (LKH does), which would delay every
hand-out made by a thread of its own.

Processes, not threads: LKH (`elkai`) holds the GIL for the whole of each solve, so threads do not
overlap it. Workers are spawned, never forked: the caller may hold open sockets (a zenoh session)
and numba's thread pool, neither of which survives a fork. Each process runs numba's parallel
kernels on one thread while jobs are shared (two processes on two cores already fill them; the
results of those kernels do not depend on the thread count).
"""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, TypeVar

from world_model import jit

log = logging.getLogger(__name__)

J = TypeVar("J")
R = TypeVar("R")

_counters: tuple[Any, Any, Any] | None = None  # (lock, next front job, next back job), shared by all processes


def _start_worker(mode: str, lock: Any, front: Any, back: Any) -> None:
    global _counters
    _counters = (lock, front, back)
    jit.use(mode)  # the caller's kernels: compiled or plain Python alike
    if mode == "numba":
        import numba

        numba.set_num_threads(1)


def _take(end: str) -> int:
    """The next job index from the front or the back; -1 once the two ends have met."""
    if _counters is None:
        raise RuntimeError("no shared job counters: _take runs in a PlanWorkers worker or in share()")
    lock, front, back = _counters
    with lock:
        if front.value > back.value:
            return -1
        if end == "front":
            front.value += 1
            return front.value - 1
        back.value -= 1
        return back.value + 1


def _attempt(fn: Callable[[Any], Any], job: Any) -> tuple[Any, Exception | None]:
    """(result, None) or (None, the job's own error): raised in the caller, as a serial run would."""
    try:
        return fn(job), None
    except Exception as e:
        return None, e


def _work(fn: Callable[[Any], Any], jobs: Sequence[Any]) -> list[tuple[int, Any, Exception | None]]:
    """A worker's part of `share`: jobs from the front until none is left, (index, result, error)."""
    done = []
    while (i := _take("front")) >= 0:
        done.append((i, *_attempt(fn, jobs[i])))
    return done


def check_processes(processes: Any) -> int:
    """`processes` if it is a whole number >= 1, else a ValueError that names it."""
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ValueError(f"processes = {processes!r}: give a whole number >= 1 (1 = no worker process)")
    return processes


class PlanWorkers:
    """`processes - 1` worker processes beside the calling one, for `share`. Use as a context
    manager (the workers stop at its end); `processes=1` runs everything in the caller. One
    `share` at a time per process (the job counters are the process's)."""

    def __init__(self, processes: int = 2):
        self.processes = check_processes(processes)
        self._pool: ProcessPoolExecutor | None = None
        self._counters: tuple[Any, Any, Any] | None = None
        self.broken = False  # a worker died: the caller runs everything from then on

    def __enter__(self) -> PlanWorkers:
        if self.processes > 1 and self._pool is None:
            ctx = multiprocessing.get_context("spawn")
            self._counters = (ctx.Lock(), ctx.Value("q", 0, lock=False), ctx.Value("q", -1, lock=False))
            self._pool = ProcessPoolExecutor(
                self.processes - 1, mp_context=ctx, initializer=_start_worker, initargs=(jit.current_mode(), *self._counters)
            )
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    @property
    def active(self) -> bool:
        return self._pool is not None and not self.broken

    def everywhere(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run fn(*args) in every process, the caller's included, and wait (to compile or load
        what the jobs will need before a measurement, or to clear a memo)."""
        pending = [self._pool.submit(fn, *args) for _ in range(self.processes - 1)] if self.active else []
        fn(*args)
        for f in pending:
            f.result()

    def _share(self, fn: Callable[[J], R], jobs: Sequence[J]) -> list[R]:
        global _counters
        if self._pool is None or self._counters is None:
            raise RuntimeError("PlanWorkers is not open: use it as a context manager")
        lock, front, back = _counters = self._counters
        with lock:
            front.value, back.value = 0, len(jobs) - 1
        futures = [self._pool.submit(_work, fn, jobs) for _ in range(self.processes - 1)]
        done: dict[int, tuple[Any, Exception | None]] = {}
        with _one_thread():
            while (i := _take("back")) >= 0:
                done[i] = _attempt(fn, jobs[i])
        for f in futures:
            try:
                done.update((i, (r, e)) for i, r, e in f.result())
            except BrokenProcessPool:
                log.warning("a plan worker process died; the calling process runs its jobs")
                self.broken = True
        for i in range(len(jobs)):  # those of a worker that died
            if i not in done:
                done[i] = _attempt(fn, jobs[i])
        errors = [e for i in range(len(jobs)) if (e := done[i][1]) is not None]
        if errors:
            raise errors[0]
        return [done[i][0] for i in range(len(jobs))]


def share(fn: Callable[[J], R], jobs: Sequence[J], workers: PlanWorkers | None = None) -> list[R]:
    """[fn(job) for job in jobs], computed by the caller and `workers` together (see the module
    doc). If jobs fail, the error of the first failing job in job order is raised, as without
    workers."""
    if workers is None or not workers.active or len(jobs) < 2:
        return [fn(j) for j in jobs]
    return workers._share(fn, jobs)


@contextmanager
def _one_thread():
    """numba's parallel kernels on one thread in this process for the duration."""
    if jit.current_mode() != "numba":
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)
