"""A lower bound on the peak AoI still to come, from a fleet's state mid-episode (docs/bounds.md,
"After a loss: what every controller must fly from the state").

Where `planning.bound` bounds a whole episode from its start (every age 0), this bounds the rest of
one from any state: after a UAV is lost, say, the ages the sensors already have and the places the
survivors stand in. Sensor s with age a_s, the nearest survivor d_oct(p_u, D_s) from its collection
disc: no survivor is in range before k_s = max(1, ceil(d / reach)) more slots (a UAV covers at most
`reach` per slot in the octagonal norm, and collection follows the slot's move), so its age reaches
a_s + k_s t_d first, or a_s + (T - t) t_d at the episode's end. The bound is the largest of these
over the sensors that stay operational. It is a bound for every controller flying on from this
state; another flight before the state would have left another state.
"""

from __future__ import annotations

import math

import numpy as np

from world_model import WorldModel, WorldState

from .bound import slot_reach_m
from .octagon import oct_disc_dist


def state_lower_bound(model: WorldModel, state: WorldState, b: int = 0) -> tuple[float, int]:
    """(seconds, sensor): a peak AoI that env copy b reaches or exceeds in the slots after `state`,
    whatever its UAVs do from there, and the sensor that sets it (-1: none counted, bound 0)."""
    sc = model.scenario
    T, t_d = sc.time.episode_slots, sc.time.slot_s
    slot = int(state.slot[b])
    if not 0 <= slot < T:
        raise ValueError(f"state.slot = {slot}: the episode has no slot left (episode_slots = {T})")
    left = T - slot
    reach = slot_reach_m(sc)
    r = model.comm_range_m + 1e-6  # (as planning.bound: never below the model's d^2 <= r^2)
    d = state.disturbances
    operational = model.sensor_operational(state)[b]
    # operational until their first collection: present now, never faulty nor failing later (a
    # sensor's energy changes only when it is collected)
    counted = operational & (model.faulty_from_slot >= T) & (d.sensor_until_slot[b] >= T)
    survivors = state.uav_pos_m[b, state.uav_alive[b]]
    best, who = 0.0, -1
    for s in np.flatnonzero(counted):
        c = state.sensor_pos_m[b, s]
        dist = min((oct_disc_dist(float(c[0] - p[0]), float(c[1] - p[1]), r) for p in survivors), default=math.inf)
        k = left if not math.isfinite(dist) else min(max(1, math.ceil(dist / reach - 1e-9)), left)
        age = float(state.sensor_age_s[b, s])
        for _ in range(k):  # the model's ages grow by repeated addition: the same rounding
            age += t_d
        if age > best:
            best, who = age, int(s)
    return best, who
