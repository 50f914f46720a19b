"""The survivors' re-plan after a loss, served to a policy runtime from a process of its own.

A runtime that loses a teammate asks for a new tour (`planning.replan`). The search needs numba's
compiled kernels and takes seconds (10-15 s for the paper scenario) and about 440 MB at its peak:
run inside the runtime it would hold the runtime's loop that long and take the runtime past its
memory budget. So the runtime starts this module as a child process at its first loss
(`policy_runtime.replan_helper`, `python -m planning.replan_service`) and goes on serving its
link meanwhile; the child plans, answers, and waits for the next loss until the runtime closes its
input.

The two speak `fleet_brain.replan_frames` over the child's stdin and stdout. Anything a library
prints goes to stderr, not into the frames. The child runs at a lower priority
(`NICE`) and on one numba thread: on a small companion computer the runtimes and the link keep
their cores while it plans.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import sys
import time
from typing import IO

import numpy as np

from fleet_brain.replan_frames import Mission, Reply, Request, read_frame, write_frame
from world_model import jit

NICE = 5
"""Priority the child lowers itself by (os.nice): the runtimes beside it fly on."""


def serve(inp: IO[bytes], out: IO[bytes]) -> int:
    """Answer requests until the input ends; 0, or 2 if the first frame is no `Mission`."""
    mission = read_frame(inp)
    if not isinstance(mission, Mission):
        print(f"planning.replan_service: the first frame is {type(mission).__name__}, not a Mission", file=sys.stderr)
        return 2
    unavailable = "" if jit.numba_installed() else "numba is not installed (a re-plan in plain Python takes minutes)"
    replanner = None
    while (req := read_frame(inp)) is not None:
        if not isinstance(req, Request):
            write_frame(out, Reply(-1, None, error=f"a {type(req).__name__} is no Request"))
            continue
        if unavailable:
            write_frame(out, Reply(req.key, None, error=unavailable))
            continue
        if replanner is None:
            from .replan import TourReplanner

            replanner = TourReplanner(mission.targets)
        write_frame(out, answer(mission, replanner, req))
    return 0


def answer(mission: Mission, replanner, req: Request) -> Reply:
    """The reply to one request (`replanner`: a `planning.replan.TourReplanner`): the tour for its
    state, or for the state its `ahead` leads to; a bad state is said in the reply."""
    from .replan import fly_ahead, switch_or_stay

    start = time.perf_counter()
    try:
        pos, energy, age, slots_left = req.pos_m, req.energy_j, req.age_s, req.slots_left
        flown = None
        if req.ahead is not None:
            a = req.ahead
            if len(a.pos_m) != mission.model.n_uav:
                raise ValueError(f"ahead: {len(a.pos_m)} UAVs for a fleet of {mission.model.n_uav}")
            if a.slots < 0:
                raise ValueError(f"ahead: {a.slots} slots to fly ahead, must be >= 0")
            flown = pos_u, energy_u, _, alive, _ = fly_ahead(mission.model, a, req.age_s, req.sensor_ok)
            if not np.array_equal(alive, a.alive):
                return Reply(req.key, None, error="a survivor dies in the flight ahead", seconds=time.perf_counter() - start)
            pos, energy, slots_left = pos_u[alive], energy_u[alive], req.slots_left - a.slots
            # the ages as if nobody collected on the way: the prediction of who is where holds
            # better than of which sensor is reached in time (a sensor taken as served that is not
            # would be planned as fresh, and wait a round)
            age = np.asarray(req.age_s, dtype=np.float64) + a.slots * mission.model.scenario.time.slot_s
        tour = replanner(mission.model, req.sensor_pos_m, pos, energy, age, req.sensor_ok, slots_left)
        last = replanner.last
        if tour is None or last is None:
            return Reply(req.key, None, error="no feasible tour for the survivors", seconds=time.perf_counter() - start)
        if req.ahead is not None and flown is not None:  # late: only if it beats the re-spacing it ends
            switch, why = switch_or_stay(mission.model, req.ahead, tour, flown, req.sensor_ok, mission.targets)
            if not switch:
                return Reply(req.key, None, error=f"re-spacing flies better {why}", seconds=time.perf_counter() - start)
    except Exception as exc:  # a bad state: said in the reply, the service goes on
        return Reply(req.key, None, error=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - start)
    return Reply(req.key, tour, flown_peak_s=last.flown_peak_s, variant=last.variant, seconds=time.perf_counter() - start)


def main() -> int:
    # frames go out on a copy of stdout; fd 1 itself becomes stderr, so that whatever a library
    # prints (numba, LKH) never lands in the frame stream
    frames = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    with contextlib.suppress(OSError):  # (not permitted: plan at the runtime's priority)
        os.nice(NICE)
    if jit.numba_installed():
        jit.use("numba")
        import numba

        numba.set_num_threads(1)
    try:
        return serve(sys.stdin.buffer, frames)
    except (ValueError, pickle.UnpicklingError, EOFError) as exc:
        print(f"planning.replan_service: {exc}", file=sys.stderr)
        return 2
    finally:
        frames.close()


if __name__ == "__main__":
    sys.exit(main())
