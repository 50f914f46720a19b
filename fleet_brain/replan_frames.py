"""The frames between a policy runtime and its re-plan helper (`planning.replan_service`,
`policy_runtime.replan_helper`): length-prefixed pickle over the child's stdin and stdout, a private
pipe between a process and the child it started (never a socket). The first frame is the mission
(`Mission`); each later one a `Request`, answered by a `Reply` with the same key."""

from __future__ import annotations

import pickle
import struct
from dataclasses import dataclass
from typing import IO

import numpy as np

from world_model import WorldModel

from .driver import FleetDriver, FleetTour
from .plan_file import tour_from_dict, tour_to_dict
from .targets import TargetConfig

MAX_FRAME_BYTES = 64 << 20
"""A frame longer than this is refused (a request is a few kB, a tour tens of kB)."""
_HEADER = struct.Struct("<Q")


@dataclass(frozen=True)
class Mission:
    """The world the re-plans are for: sent once, first."""

    model: WorldModel
    targets: TargetConfig


@dataclass(frozen=True)
class Request:
    """The state after a loss (`fleet_brain.driver.Replanner`'s arguments, the survivors' rows)."""

    key: int
    sensor_pos_m: np.ndarray
    pos_m: np.ndarray
    energy_j: np.ndarray
    age_s: np.ndarray
    sensor_ok: np.ndarray
    slots_left: int
    ahead: Ahead | None = None
    """None: a tour for this state; else one for the state `ahead.slots` slots later."""


@dataclass(frozen=True)
class Ahead:
    """A re-plan for a later slot: the fleet as the runtime's replica left it after the loss's step
    (every UAV's row), flown on `slots` slots in the model by `driver` (a copy of the replica with
    the tour teacher for its chooser), and planned from where that leaves it. A free-running
    runtime asks for the slot its re-plan is expected to come at (`RuntimeConfig.replan_lead_s`)."""

    driver: FleetDriver
    pos_m: np.ndarray  # (U, 2)
    energy_j: np.ndarray  # (U,)
    alive: np.ndarray  # (U,)
    slot: int  # the slot of the state (the loss's)
    slots: int  # flown ahead


@dataclass(frozen=True)
class Reply:
    key: int
    tour: FleetTour | None
    """None: no tour (the runtime re-spaces on the old one); `error` says why."""
    error: str = ""
    flown_peak_s: float = float("nan")
    """The tour's peak AoI over the rest of the episode, flown in the model from the state."""
    variant: str = ""
    seconds: float = 0.0
    """Wall time of the re-plan."""


def write_frame(out: IO[bytes], obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(_HEADER.pack(len(data)) + data)
    out.flush()


def read_frame(inp: IO[bytes]) -> object | None:
    """The next frame's object; None at the end of the stream. A frame over `MAX_FRAME_BYTES` or cut
    short raises ValueError."""
    head = inp.read(_HEADER.size)
    if not head:
        return None
    if len(head) != _HEADER.size:
        raise ValueError("re-plan frame: header cut short")
    (n,) = _HEADER.unpack(head)
    if n > MAX_FRAME_BYTES:
        raise ValueError(f"re-plan frame of {n} bytes: more than {MAX_FRAME_BYTES}")
    data = inp.read(n)
    if len(data) != n:
        raise ValueError(f"re-plan frame: {len(data)} of {n} bytes")
    return pickle.loads(data)


def tour_problem(tour: object, n_sensor: int, n_uav: int) -> str:
    """What makes a reply's tour unfit for a driver of `n_sensor` sensors and `n_uav` survivors ("" =
    nothing): the plan file's checks (`fleet_brain.plan_file.tour_from_dict`: shapes, finite values,
    sensor indices), so a faulty child cannot hand the runtime a tour that breaks it."""
    if not isinstance(tour, FleetTour):
        return f"a {type(tour).__name__} is no FleetTour"
    try:
        tour_from_dict(tour_to_dict(tour), n_sensor, n_uav, what="re-planned tour")
    except (ValueError, TypeError, OverflowError) as exc:
        return str(exc)
    return ""
