"""A runtime's re-plan after a loss, computed in a child process (`planning.replan_service`).

The runtime never imports the search: at its first loss it starts `python -m planning.replan_service`,
hands it the mission once and then each state it wants a tour for, and reads the replies on a
thread of its own, so its loop goes on serving the link (and, in lockstep, telling the world that
it is re-planning) while the child plans. The child is started at the first request, not before: a
mission without a loss never pays for it. It ends when the runtime closes its input (or dies).
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time

import numpy as np

from fleet_brain.driver import FleetTour
from fleet_brain.replan_frames import Mission, Reply, Request, read_frame, tour_problem, write_frame

log = logging.getLogger(__name__)

SERVICE_COMMAND = (sys.executable, "-m", "planning.replan_service")
"""What starts the child (the interpreter this runtime runs on, so the same installation)."""


class ReplanHelper:
    """One re-plan at a time: a request supersedes those before it (their replies are dropped; a
    child still busy with one is stopped and a new one started, so that a second loss does not
    wait for the first's re-plan), and `reply(key)` is None until the child has answered `key`,
    then (tour or None, why not), once. A child that exits, or a reply that does not parse,
    answers the open request with None and the reason; the next request starts a new child."""

    def __init__(self, model, targets, command: tuple[str, ...] = SERVICE_COMMAND):
        self.model, self.targets, self.command = model, targets, command
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._replies: dict[int, tuple[FleetTour | None, str]] = {}
        self._open: dict[int, subprocess.Popen] = {}  # the request not answered yet -> the child asked
        self._survivors: dict[int, int] = {}  # request -> how many UAVs its tour must have entries for
        self.started = 0  # children started
        self.superseded = 0  # children stopped busy with a request a newer one replaced
        self.seconds: list[float] = []  # wall time of each re-plan, as the child measured it
        self.last_peak_s = float("nan")  # what the last tour's re-plan predicted (flown in the model)

    def request(self, key: int, sensor_pos_m, pos_m, energy_j, age_s, sensor_ok, slots_left: int, ahead=None) -> None:
        """Ask for the survivors' tour from this state (`fleet_brain.driver.Replanner`'s arguments),
        or from the state `ahead` leads to (`fleet_brain.replan_frames.Ahead`)."""
        req = Request(
            key,
            np.asarray(sensor_pos_m, dtype=np.float64).copy(),
            np.asarray(pos_m, dtype=np.float64).copy(),
            np.asarray(energy_j, dtype=np.float64).copy(),
            np.asarray(age_s, dtype=np.float64).copy(),
            np.asarray(sensor_ok, dtype=bool).copy(),
            int(slots_left),
            ahead,
        )
        with self._lock:
            busy = bool(self._open)
            self._open.clear()
            self._replies.clear()
            self._survivors = {key: len(req.pos_m)}
        if busy and self._proc is not None:  # planning for a fleet that is no more: start afresh
            self._stop(self._proc, kill=True)
            self._proc = None
            self.superseded += 1
        try:
            self._send(req)
        except (OSError, ValueError) as exc:  # the child is gone: no tour
            with self._lock:
                self._open[key] = self._proc  # type: ignore[assignment]
            self._fail(self._proc, f"re-plan helper unreachable: {exc}")

    def reply(self, key: int) -> tuple[FleetTour | None, str] | None:
        with self._lock:
            return self._replies.pop(key, None)

    def close(self) -> None:
        """Stop the child: at once if it is busy (it reads its input only between requests), else by
        ending its input. The next request starts a new one."""
        proc, self._proc = self._proc, None
        with self._lock:
            busy = bool(self._open)
        if proc is not None:
            self._stop(proc, kill=busy)

    @staticmethod
    def _stop(proc: subprocess.Popen, kill: bool) -> None:
        try:
            if kill:
                proc.kill()
            elif proc.stdin is not None:
                proc.stdin.close()  # the child's input ends: it exits
            proc.wait(timeout=5.0)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait(timeout=5.0)
        try:
            if proc.stdin is not None:
                proc.stdin.close()  # (its output is the reader thread's, which closes it at its end)
        except OSError:
            pass

    def _send(self, req) -> None:
        proc = self._proc
        if proc is None or proc.poll() is not None:
            proc = self._proc = subprocess.Popen(self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            self.started += 1
            threading.Thread(target=self._read, args=(proc,), name="replan-helper", daemon=True).start()
            assert proc.stdin is not None
            write_frame(proc.stdin, Mission(self.model, self.targets))
        with self._lock:
            self._open[req.key] = proc
        assert proc.stdin is not None
        write_frame(proc.stdin, req)

    def _read(self, proc: subprocess.Popen) -> None:
        why = "the re-plan helper exited"
        assert proc.stdout is not None
        try:
            while (rep := read_frame(proc.stdout)) is not None:
                if not isinstance(rep, Reply):
                    raise ValueError(f"a {type(rep).__name__} is no Reply")
                unfit = "" if rep.tour is None else tour_problem(rep.tour, self.model.n_sensor, self._survivors.get(rep.key, -1))
                with self._lock:
                    if self._open.get(rep.key) is proc:
                        del self._open[rep.key]
                        self._replies[rep.key] = (
                            (None, f"the re-plan helper's tour is unusable: {unfit}") if unfit else (rep.tour, rep.error)
                        )
                        self.seconds.append(rep.seconds)
                        if rep.tour is not None and not unfit:
                            self.last_peak_s = rep.flown_peak_s
        except Exception as exc:  # a reply that does not parse: this child is no use any more
            why = f"the re-plan helper's reply did not parse: {exc}"
            log.warning(why)
            proc.kill()
        proc.stdout.close()
        self._fail(proc, f"{why} (code {proc.wait()})")

    def _fail(self, proc: subprocess.Popen | None, why: str) -> None:
        """The requests open with `proc` get no tour, and `why`."""
        with self._lock:
            for key in [k for k, p in self._open.items() if p is proc]:
                self._replies[key] = (None, why)
                del self._open[key]


def wait_for_reply(helper: ReplanHelper, key: int, timeout_s: float) -> tuple[FleetTour | None, str]:
    """`key`'s reply, waited for up to `timeout_s` (tests and tools; a runtime polls instead)."""
    deadline = time.monotonic() + timeout_s
    while (rep := helper.reply(key)) is None:
        if time.monotonic() > deadline:
            return None, f"no reply within {timeout_s:g} s"
        time.sleep(0.01)
    return rep
