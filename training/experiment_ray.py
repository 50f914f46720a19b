"""The ray backend of `lbdsil experiment`: every run of the grid is one Ray task holding one CPU,
which starts the same `lbdsil train --config` process as the local backend (training.experiment
`start_run`: the same TrainConfig, spec file and log) and waits for it. A crash of the training is
an exit code, not a dead worker; a worker or node that dies is retried by Ray, and the retry resumes
from the run's checkpoint like a rerun does.

Ray is a well-kept distributed engine: tasks that ask for CPUs, one code path from a laptop
(`address=""`: an instance started here with `parallel` CPUs) to a cluster (`ray start`, then
`address` = HOST:PORT or auto). On a cluster every node needs the same lbdsil install and sees
`out` and the scenario file at the same absolute path (a shared filesystem): the runs write there
and the driver reads them back for the summary. deploy/README.md, "Sweeps on a Ray cluster".
"""

from __future__ import annotations

import os
import socket
import subprocess
from collections.abc import Callable
from typing import IO

import ray
import ray.exceptions

# starts one run's training process; returns it and its open log
Start = Callable[[], tuple[subprocess.Popen, IO[str]]]


@ray.remote(num_cpus=1)
def _train_run(name: str, start: Start) -> None:
    proc, log = start()
    with log:
        try:
            code = proc.wait()
        finally:  # a cancelled task stops its training; the run resumes from its checkpoint next time
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if code != 0:
        raise RuntimeError(f"training run {name} failed (exit {code}) on {socket.gethostname()}; see {log.name}")


def init_local(cpus: int) -> None:
    """Start a Ray instance in this process with `cpus` CPUs, reachable on 127.0.0.1 only, no
    dashboard, no usage statistics (unless the environment asks for them)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # On Linux Ray 2.61 swaps 127.0.0.1 for the host's outward address and listens on every interface
    # unless it runs single-machine (what Windows and macOS get): an instance of our own is one machine.
    constants = ray._private.ray_constants
    multi_node = constants.ENABLE_RAY_CLUSTER
    constants.ENABLE_RAY_CLUSTER = False
    try:  # "local": a new instance even when RAY_ADDRESS or a `ray start` cluster is around
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, _node_ip_address="127.0.0.1")
    finally:
        constants.ENABLE_RAY_CLUSTER = multi_node


def train_on_ray(runs: list[tuple[str, Start]], address: str, parallel: int) -> None:
    """Train `runs` (name, start) as Ray tasks, at most `parallel` at once; returns when all are
    done, raises RuntimeError naming the first run that failed (the others are cancelled: they
    resume from their checkpoints next time). Uses the caller's Ray connection when there is one,
    else connects to `address` ("" = a local instance with `parallel` CPUs) and disconnects at the
    end (which stops an instance started here, not a cluster)."""
    if not runs:
        return
    own = not ray.is_initialized()
    if own and address:
        ray.init(address=address)
    elif own:
        init_local(parallel)
    queue = list(runs)
    pending: dict[ray.ObjectRef, str] = {}
    try:
        while queue or pending:
            while queue and len(pending) < parallel:
                name, start = queue.pop(0)
                pending[_train_run.remote(name, start)] = name
            ready, _ = ray.wait(list(pending), num_returns=1)
            name = pending.pop(ready[0])
            try:
                ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:  # raised in the task: the remote traceback is noise here
                message = str(exc.cause or exc)
                raise RuntimeError(message if name in message else f"training run {name}: {message}") from None
            except ray.exceptions.RayError as exc:  # the worker or its node died, past Ray's retries
                raise RuntimeError(f"training run {name}: {exc}") from None
    finally:
        for ref in pending:
            ray.cancel(ref)
        if own:
            ray.shutdown()
