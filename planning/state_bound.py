"""A lower bound on the peak AoI still to come, from a fleet's state mid-episode (docs/bounds.md,
"After a loss: what every controller must fly from the state").

Where `planning.bound` bounds a whole episode from its start (every age 0), this bounds the rest of
one from any state: after a UAV is lost, say, the ages the sensors already have and the places the
survivors stand in. Sensor s with age a_s, the nearest survivor d_oct(p_u, D_s) from its collection
disc: no survivor is in range before k_s = max(1, ceil(d / reach)) more slots (a UAV covers at most
`reach` per slot in the octagonal norm, and collection follows the slot's move), so its age reaches
a_s + k_s t_d first, or a_s + (T - t) t_d at the episode's end. The largest of these over the
sensors that stay operational is the one-sensor bound.

One survivor cannot be at two sensors at once. For a subset Q of the most urgent sensors and a
peak P, sensor j must be first collected within D_j = P - a_j slots (unless it can wait out the
episode); the survivor that collects a set first does so in some order, each at least its reach
and each after the one before by at least the disc-to-disc distance (docs/bounds.md). If no split
of Q among the survivors meets every deadline, the peak exceeds P: an exact check by a Held-Karp
DP per survivor (earliest arrivals under deadlines) and a subset cover. The smallest P that
passes bounds the peak. It is a bound for every controller flying on from this state; another
flight before the state would have left another state.
"""

from __future__ import annotations

import math

import numpy as np

from world_model import WorldModel, WorldState

from .bound import slot_reach_m
from .octagon import oct_disc_dist


def _setting(model: WorldModel, state: WorldState, b: int):
    """(counted sensors, survivors' positions (n, 2), slots left, reach per slot (m), disc radius
    (m)) of env copy b's state: the sensors operational until their first collection (present
    now, never faulty nor failing later; a sensor's energy changes only when it is collected)."""
    sc = model.scenario
    T = sc.time.episode_slots
    slot = int(state.slot[b])
    if not 0 <= slot < T:
        raise ValueError(f"state.slot = {slot}: the episode has no slot left (episode_slots = {T})")
    counted = model.sensor_operational(state)[b] & (model.faulty_from_slot >= T) & (state.disturbances.sensor_until_slot[b] >= T)
    r = model.comm_range_m + 1e-6  # (as planning.bound: never below the model's d^2 <= r^2)
    return np.flatnonzero(counted), state.uav_pos_m[b, state.uav_alive[b]], T - slot, slot_reach_m(sc), r


def state_lower_bound(model: WorldModel, state: WorldState, b: int = 0) -> tuple[float, int]:
    """(seconds, sensor): the one-sensor bound (module doc) on the peak AoI that env copy b reaches
    or exceeds in the slots after `state`, whatever its UAVs do from there, and the sensor that
    sets it (-1: none counted, bound 0)."""
    t_d = model.scenario.time.slot_s
    ids, survivors, left, reach, r = _setting(model, state, b)
    best, who = 0.0, -1
    for s in ids:
        c = state.sensor_pos_m[b, s]
        dist = min((oct_disc_dist(float(c[0] - p[0]), float(c[1] - p[1]), r) for p in survivors), default=math.inf)
        k = left if not math.isfinite(dist) else min(max(1, math.ceil(dist / reach - 1e-9)), left)
        age = float(state.sensor_age_s[b, s])
        for _ in range(k):  # the model's ages grow by repeated addition: the same rounding
            age += t_d
        if age > best:
            best, who = age, int(s)
    return best, who


def state_lower_bound_subset(model: WorldModel, state: WorldState, b: int = 0, subset: int = 10) -> tuple[float, list[int]]:
    """(seconds, sensors): the subset bound (module doc), the best of three subsets of `subset`
    sensors (the highest one-sensor values; the oldest; the highest values at least a disc
    apart, so that apart clusters of old sensors are in), and never below the one-sensor bound.
    The ages are taken in whole slots."""
    t_d = model.scenario.time.slot_s
    one, who = state_lower_bound(model, state, b)
    ids, survivors, left, reach, r = _setting(model, state, b)
    if len(ids) == 0 or len(survivors) == 0:
        return one, [who] if who >= 0 else []
    pos = state.sensor_pos_m[b, ids]
    age = np.floor(state.sensor_age_s[b, ids] / t_d + 1e-6).astype(np.int64)  # whole slots (rounded down)
    dist = np.array([[oct_disc_dist(float(c[0] - p[0]), float(c[1] - p[1]), r) for c in pos] for p in survivors])
    reach_slots = np.maximum(1, np.ceil(dist / reach - 1e-9)).astype(np.int64)  # (U, n)
    n = len(ids)
    legs = np.array(
        [
            [
                math.ceil(oct_disc_dist(float(pos[j, 0] - pos[i, 0]), float(pos[j, 1] - pos[i, 1]), 2 * r) / reach - 1e-9)
                for j in range(n)
            ]
            for i in range(n)
        ],
        dtype=np.int64,
    )
    single = age + np.minimum(reach_slots.min(axis=0), left)
    by_value = np.argsort(-single, kind="stable")
    apart: list[int] = []
    for j in by_value:  # the highest values, each at least a leg of one slot from those taken
        if all(legs[i, j] >= 1 for i in apart):
            apart.append(int(j))
        if len(apart) == subset:
            break
    best, best_q = one, [who]
    for q in (by_value[:subset], np.argsort(-age, kind="stable")[:subset], np.array(apart, dtype=np.int64)):
        v = _smallest_peak(int(round(one / t_d)), age[q], reach_slots[:, q], legs[np.ix_(q, q)], left) * t_d
        if v > best:
            best, best_q = v, [int(ids[j]) for j in q]
    return best, best_q


def _smallest_peak(lo: int, age: np.ndarray, reach: np.ndarray, legs: np.ndarray, left: int) -> int:
    """The smallest peak (slots, >= lo) whose deadlines some split among the survivors meets:
    looser deadlines only help, so bisect; at the largest age + `left` every sensor can wait out
    the episode."""
    hi = max(lo, int(age.max()) + left)
    while lo < hi:
        mid = (lo + hi) // 2
        if _split_meets_deadlines(mid - age, reach, legs, left):
            hi = mid
        else:
            lo = mid + 1
    return lo


def _split_meets_deadlines(deadline: np.ndarray, reach: np.ndarray, legs: np.ndarray, left: int) -> bool:
    """Can the survivors first-collect every sensor that cannot wait out the episode (deadline <
    left) within its deadline (slots), each survivor in some order, at least `reach` (U, n) slots
    from its start and `legs` (n, n) slots after the one before?"""
    must = [j for j in range(len(deadline)) if deadline[j] < left]
    if any(deadline[j] < 1 for j in must):
        return False
    n = len(must)
    full = (1 << n) - 1
    covered = np.zeros(1 << n, dtype=bool)  # sets some split among the survivors so far meets
    covered[0] = True
    for u in range(reach.shape[0]):
        alone = _one_survivor(deadline[must], reach[u, must], legs[np.ix_(must, must)])
        grown = covered.copy()
        for m in np.flatnonzero(alone):
            grown[np.flatnonzero(covered) | m] = True  # (disjointness is not needed: a superset is fine)
        covered = grown
        if covered[full]:
            return True
    return bool(covered[full])


def _one_survivor(deadline: np.ndarray, reach: np.ndarray, legs: np.ndarray) -> np.ndarray:
    """(2^n,) bool: which sets one survivor can first-collect in some order within their deadlines
    (Held-Karp over (set, last) of the earliest arrival; with deadlines only, earliest is best)."""
    n = len(deadline)
    INF = np.iinfo(np.int64).max // 4
    E = np.full((1 << n, n), INF, dtype=np.int64)
    for j in range(n):
        if reach[j] <= deadline[j]:
            E[1 << j, j] = reach[j]
    for m in range(1, 1 << n):
        for i in range(n):
            t = E[m, i]
            if t >= INF:
                continue
            for j in range(n):
                if m >> j & 1:
                    continue
                a = max(t + legs[i, j], reach[j])
                if a <= deadline[j] and a < E[m | 1 << j, j]:
                    E[m | 1 << j, j] = a
    ok = (E < INF).any(axis=1)
    ok[0] = True
    return ok
