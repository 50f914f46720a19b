"""Fast scoring of candidate fleet plans on ideal kinematics (no tracking error).

A plan flown exactly at v along its polylines (octagonal metric) gives each UAV's position per
slot; from those, the collection times, the peak AoI and the battery ledger follow with the same
rules as `world_model.dynamics.advance_slot` (move, then collect within the range; laser power
inside the charging radius; clamp at capacity). Used to rank thousands of entry choices; the
chosen few are then flown for real in the env with the compass tracker.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from world_model.jit import njit


class ScoringRules(NamedTuple):
    """The slot rules `score_paths` applies (a named tuple of floats: the compiled kernel takes it whole)."""

    range_m: float  # a sensor within this distance of a UAV is collected
    site_x_m: float  # the LBD site (charging centre)
    site_y_m: float
    charging_radius_m: float  # a UAV within this distance of the site is charged
    capacity_j: float  # battery capacity (charging clamps here)
    move_j: float  # energy a flying UAV draws per slot
    gain_j: float  # energy the laser delivers per slot inside the charging radius
    slot_s: float  # slot length


def scoring_rules(model) -> ScoringRules:
    """The slot rules of `model`'s scenario (a `world_model.WorldModel`); collection 1 m inside the
    range, so that a scored flight does not hang on a disc's very edge."""
    sc, dt = model.scenario, model.scenario.time.slot_s
    site = model.site_pos_m[0, :2]
    return ScoringRules(
        model.comm_range_m - 1.0,
        float(site[0]),
        float(site[1]),
        float(sc.laser.charging_radius_m),
        float(sc.uav.capacity_j),
        model.move_power_w * dt,
        float(sc.laser.power_w * sc.laser.efficiency) * dt,
        dt,
    )


@njit(cache=True)
def score_paths(pos_m, sensor_pos_m, rules, age0_s, energy0_j, cap_s=np.inf):  # pragma: no cover - compiled
    """pos_m (U, T, 2) positions after each slot's move, sensors (S, 2), `ScoringRules`, the ages
    (S,) and batteries (U,) when the paths begin -> (peak AoI s, min battery J over the fleet). A NaN
    position is a UAV still on the ground: it collects nothing and draws no power. With `cap_s` it
    stops at the first slot whose peak exceeds it (a search that needs only to know that this
    choice loses): the peak it returns is then above `cap_s` but not the whole one."""
    range_m, site_x_m, site_y_m, charge_r_m, capacity_j, move_j, gain_j, slot_s = rules
    U, T, _ = pos_m.shape
    r2 = range_m * range_m
    c2 = charge_r_m * charge_r_m
    age = age0_s.copy()
    peak = 0.0
    energy = energy0_j.copy()
    e_min = energy0_j.min()  # (as the batteries start)
    for t in range(T):
        for s in range(age.shape[0]):
            a = age[s] + slot_s
            if a > peak:
                peak = a
            hit = False
            for u in range(U):
                dx = pos_m[u, t, 0] - sensor_pos_m[s, 0]
                dy = pos_m[u, t, 1] - sensor_pos_m[s, 1]
                if dx * dx + dy * dy <= r2:
                    hit = True
                    break
            age[s] = 0.0 if hit else a
        if peak > cap_s:
            break
        for u in range(U):
            if np.isnan(pos_m[u, t, 0]):  # not yet flying (a start from the ground): no power drawn
                continue
            dx = pos_m[u, t, 0] - site_x_m
            dy = pos_m[u, t, 1] - site_y_m
            e = energy[u] - move_j
            if dx * dx + dy * dy <= c2:
                e += gain_j
            energy[u] = min(e, capacity_j)
            if energy[u] < e_min:
                e_min = energy[u]
    return peak, e_min


def sample_route(
    start_m: np.ndarray,
    entry_m: np.ndarray,
    arc: np.ndarray,
    pts: np.ndarray,
    length_m: float,
    entry_arc_m: float,
    step_m: float,
    slots: int,
) -> np.ndarray:
    """(slots, 2) ideal positions: straight (octagonal) flight to the entry, then round the cycle."""
    d = entry_m - start_m
    a = np.abs(d)
    approach = max(a[0], a[1]) + (np.sqrt(2.0) - 1.0) * min(a[0], a[1])
    s = step_m * np.arange(1, slots + 1)
    out = np.empty((slots, 2))
    on = s <= approach
    if approach > 0:
        out[on] = start_m + (s[on] / approach)[:, None] * d
    x = (entry_arc_m + s[~on] - approach) % length_m
    i = np.searchsorted(arc, x, side="right") - 1
    j = (i + 1) % len(arc)
    span = np.where(j > i, arc[j] - arc[i], length_m - arc[i])
    f = np.where(span > 0, (x - arc[i]) / np.maximum(span, 1e-12), 0.0)
    out[~on] = pts[i] + f[:, None] * (pts[j] - pts[i])
    return out


@njit(cache=True)
def route_hits(pos_m, sensor_pos_m, range_m):  # pragma: no cover - compiled
    """(S, T) bool: which sensors one UAV's path (T, 2) has within `range_m` after each slot's move
    (a NaN position, on the ground, none). With each UAV's path scored once this way, a fleet's
    choice of paths is scored by `score_hits` without a distance in it."""
    T, S = pos_m.shape[0], sensor_pos_m.shape[0]
    r2 = range_m * range_m
    out = np.zeros((S, T), dtype=np.bool_)
    for t in range(T):
        for s in range(S):
            dx = pos_m[t, 0] - sensor_pos_m[s, 0]
            dy = pos_m[t, 1] - sensor_pos_m[s, 1]
            out[s, t] = dx * dx + dy * dy <= r2  # (False for NaN)
    return out


@njit(cache=True)
def score_hits(hits, choices, age0_s, slot_s, cap_s):  # pragma: no cover - compiled
    """Peak AoI (C,) of C choices (C, n) of n paths each, rows of `hits` (R, S, T) (`route_hits`):
    the peak of `score_paths` with those paths, from the ages `age0_s` (S,). A choice whose peak
    passes `cap_s` stops there (its value is then above `cap_s`, not its whole peak)."""
    C, n = choices.shape
    _, S, T = hits.shape
    out = np.empty(C)
    for c in range(C):
        peak = 0.0
        for s in range(S):
            age = age0_s[s]
            for t in range(T):
                a = age + slot_s
                if a > peak:
                    peak = a
                hit = False
                for k in range(n):
                    if hits[choices[c, k], s, t]:
                        hit = True
                        break
                age = 0.0 if hit else a
            if peak > cap_s:
                break
        out[c] = peak
    return out
