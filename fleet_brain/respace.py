"""Re-spacing a shared-tour fleet when it changes mid-mission (a UAV lost, or back).

A fleet spaced for U UAVs that loses one keeps a gap twice the others wherever the lost UAV was,
for the rest of the mission, if the survivors keep their places. Flying a survivor across to the
hole does not help: the sensors it skips are the oldest ones, just ahead of it, and the next
survivor comes a whole gap later (docs/bounds.md "After a loss"; tried: it saved up to 47 s on
some layouts and lost 77 s on others). What does help is waiting: a
survivor that hovers w seconds widens the gap ahead of it and narrows the one behind it by w,
for every sensor it passes after the wait. `respace` gives each survivor a wait that evens the
gaps out (all T/n, T the tour time, n the survivors), or a fraction of it, scored on ideal
kinematics from what the fleet knows now (positions, sensor ages):

- the first round: survivor u passes sensor s first at (its wait) + (time to its place) + (tour
  time from there to s); the sensor's age then is its age now plus the soonest of those times
  (a survivor that waits w lets the gap ahead of it reach its old value + w);
- the steady state: once all fly on, every sensor is passed at the same circular gaps, those of
  the survivors' phases (their times to their places less the places' tour times).

The score is the larger of the two peaks; among choices within `TIE_FRACTION` of the best the
lowest steady-state peak wins (the first round's peak is set by the gap the loss left, and
waiting can leave it as it is while the steady state drops to T/n). Waiting costs battery (a
2-minute hover is a quarter of it): the driver spends a wait the battery cannot spare inside the
charging area instead, where it costs nothing, which delays it (`fleet_brain.driver.
WAIT_ANYWHERE_FRACTION`). Numpy only: the evaluation and every fleet runtime compute the same waits.
"""

from __future__ import annotations

import numpy as np

from world_model.geometry import octagonal_length

TIE_FRACTION = 0.01
"""Choices whose score lies within this fraction of the best one tie; the steady state decides."""
FRACTIONS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
"""The waits tried, as fractions of the waits that even the gaps out (0: keep the places)."""


def _scores(
    arc_m: np.ndarray, age_s: np.ndarray, tour_m: float, speed_mps: float, entry: np.ndarray, to_entry_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(C,) first-round and steady-state peaks of C choices of n entries (C, n) sensor indices,
    reached after (C, n) s; arc_m (S,) each sensor's place on the tour, age_s (S,) its age now
    (-inf: not to be counted). Survivor u passes sensor s at t_u(s) + k T, t_u(s) its time to the
    entry plus the tour time from the entry to s, T the tour time."""
    T = tour_m / speed_mps
    e_arc = arc_m[entry]  # (C, n)
    tour_s = ((arc_m[None, None, :] - e_arc[..., None]) % tour_m) / speed_mps  # (C, n, S)
    first_peak = np.max(age_s[None, :] + np.min(to_entry_s[..., None] + tour_s, axis=1), axis=1)
    # t_u(s) - arc_s / v is the same at every sensor: the survivors' phases on the tour, whose
    # largest circular gap is the time between passes everywhere, once all are on the tour
    phase = np.sort((to_entry_s - e_arc / speed_mps) % T, axis=1)
    gaps = np.concatenate([np.diff(phase, axis=1), (phase[:, :1] + T) - phase[:, -1:]], axis=1)
    return first_peak, np.max(gaps, axis=1)


def respace(
    tour_pos: np.ndarray,
    tour_len_m: float,
    goal_m: np.ndarray,
    pos_m: np.ndarray,
    place: np.ndarray,
    age_s: np.ndarray,
    sensor_ok: np.ndarray,
    speed_mps: float,
) -> np.ndarray:
    """Waits (n,) in seconds for n survivors at `pos_m` (n, 2) whose places on the tour are the
    sensors `place` (n,) they head for now: each waits where it is, then flies on. All zero when
    keeping the places scores best.

    tour_pos (S,) each sensor's arc fraction along the tour, goal_m (S, 2) the points flown at,
    age_s (S,) the ages now, sensor_ok (S,) the sensors that count."""
    tour_pos = np.asarray(tour_pos, dtype=np.float64)
    place = np.asarray(place, dtype=np.int64)
    goal_m, pos_m = np.asarray(goal_m, dtype=np.float64), np.asarray(pos_m, dtype=np.float64)
    n = len(place)
    if pos_m.shape != (n, 2):
        raise ValueError(f"respace: pos_m has shape {pos_m.shape}, expected ({n}, 2)")
    if n < 2:
        return np.zeros(n)
    if not (speed_mps > 0 and tour_len_m > 0):
        raise ValueError(f"respace: speed {speed_mps} m/s and tour length {tour_len_m} m must be > 0")
    arc = tour_pos * tour_len_m
    age = np.where(np.asarray(sensor_ok, dtype=bool), np.asarray(age_s, dtype=np.float64), -np.inf)
    d = octagonal_length(goal_m[place] - pos_m) / speed_mps
    # the gap behind each survivor's successor on the tour, and the waits that make them all T / n
    # (a survivor u waiting w_u: gap' = gap + w_behind - w_ahead)
    order = np.argsort(arc[place], kind="stable")
    ahead = np.roll(order, -1)
    span = (arc[place][ahead] - arc[place][order]) % tour_len_m
    gap = d[order] - d[ahead] + span / speed_mps
    even = np.concatenate([[0.0], np.cumsum(gap - tour_len_m / speed_mps / n)[:-1]])
    full = np.empty(n)
    full[order] = even - even.min()
    wait = FRACTIONS[:, None] * full[None, :]  # (choices, n)
    first, steady = _scores(arc, age, float(tour_len_m), float(speed_mps), np.broadcast_to(place, wait.shape), d[None, :] + wait)
    score = np.maximum(first, steady)
    near = score <= score.min() * (1.0 + TIE_FRACTION)
    return wait[int(np.argmin(np.where(near, steady, np.inf)))]
