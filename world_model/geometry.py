"""Geometry: the nearest live UAV of every sensor, and the octagonal length of compass-move flight
(eight moves of one step each: the metric every tour and plan is measured in).

The nearest-UAV search is a compiled loop: numpy can only express this per-row selection with
(B, U, S) temporaries and strided reductions; compiled it is several times faster. Only distances and selection live here; every
equation of the system model stays in `physics.py`. The loop runs in a fixed order, so results
are bit-identical for any batch size. Compiled with numba (cached on disk after the first call),
or run as plain Python with the same results (`world_model.jit`).
"""

from __future__ import annotations

import numpy as np

from .jit import njit


@njit(cache=True, nogil=True)
def nearest_uav_in_range(uav_pos_m, uav_alive, sensor_pos_m, range_m):  # pragma: no cover - compiled
    """For every sensor, the nearest live UAV within `range_m` (horizontal).

    uav_pos_m (B,U,2), uav_alive (B,U) bool, sensor_pos_m (B,S,2).
    Returns nearest (B,S) int64 (-1 if none; ties go to the lower UAV index) and its squared
    distance (B,S) (inf if none).
    """
    B, U = uav_alive.shape
    S = sensor_pos_m.shape[1]
    range2 = range_m * range_m
    nearest = np.full((B, S), -1, dtype=np.int64)
    best = np.full((B, S), np.inf)
    for b in range(B):
        for s in range(S):
            sx = sensor_pos_m[b, s, 0]
            sy = sensor_pos_m[b, s, 1]
            for u in range(U):
                if not uav_alive[b, u]:
                    continue
                dx = uav_pos_m[b, u, 0] - sx
                dy = uav_pos_m[b, u, 1] - sy
                d2 = dx * dx + dy * dy
                if d2 <= range2 and d2 < best[b, s]:
                    best[b, s] = d2
                    nearest[b, s] = u
    return nearest, best


def octagonal_length(delta_m: np.ndarray) -> np.ndarray:
    """(..., 2) displacements -> (...) metres of compass-move flight (the L_inf/L_1 octagon norm)."""
    a = np.abs(np.asarray(delta_m, dtype=np.float64))
    return np.maximum(a[..., 0], a[..., 1]) + (np.sqrt(2.0) - 1.0) * np.minimum(a[..., 0], a[..., 1])


def cycle_length_m(points_m: np.ndarray) -> float:
    """Octagonal length of the closed polyline through `points_m` (n, 2)."""
    return float(octagonal_length(np.roll(points_m, -1, axis=0) - points_m).sum())
