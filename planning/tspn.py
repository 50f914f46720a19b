"""Travelling salesman with neighbourhoods: one short closed path touching every collection disc.

Costs are measured in the **octagonal norm** of the compass action space: with eight moves of
`step_m` each, covering a displacement at angle beta from the nearest lower compass direction
takes |d| (sin(45 deg - beta) + sin beta) / sin 45 deg metres of flight (up to 8.2 % more than
|d|). Ordering and touch points both minimise that real flight cost.

- The visiting order comes from LKH-3 (`elkai`): a maintained, exact-quality TSP heuristic that
  solves 50-100 cities in milliseconds and is deterministic for a given matrix.
- Touch points then slide inside their discs (Gauss-Seidel sweeps, each one a 1-D golden-section
  search on the disc boundary, or the point of the neighbours' chord nearest the centre when the
  chord already crosses the disc), and LKH re-orders the touch points; the best round is kept.
- Every touch point also stays inside the flight area (minus a margin), a convex set, so every
  chord between touch points is flyable.
"""

from __future__ import annotations

import hashlib
import math

import elkai
import numpy as np

from world_model.geometry import cycle_length_m, octagonal_length
from world_model.jit import njit

# Kernels take scalar cos, sin and atan2 from `math`: numba compiles both `math` and numpy's to the
# C library's, but numpy's own scalar atan2 (and exp) may differ in the last bit, and a kernel run
# as plain Python (`world_model.jit`) must give what the compiled one gives.

_SIN45 = np.sqrt(0.5)


@njit(cache=True)
def _oct(dx, dy):  # pragma: no cover - compiled
    """Octagonal length of (dx, dy): flight metres with compass moves."""
    ax, ay = abs(dx), abs(dy)
    hi, lo = (ax, ay) if ax >= ay else (ay, ax)
    return hi + (np.sqrt(2.0) - 1.0) * lo


@njit(cache=True)
def _best_in_disc(ax, ay, bx, by, cx, cy, r, area_r):  # pragma: no cover - compiled
    """Point x of the disc (c, r) minimising oct(a - x) + oct(x - b), kept within |x| <= area_r."""
    # chord a-b crossing the disc: its point nearest the centre costs nothing extra
    ux, uy = bx - ax, by - ay
    L2 = ux * ux + uy * uy
    t = 0.0 if L2 == 0 else min(1.0, max(0.0, ((cx - ax) * ux + (cy - ay) * uy) / L2))
    px, py = ax + t * ux, ay + t * uy
    if (px - cx) ** 2 + (py - cy) ** 2 <= r * r and px * px + py * py <= area_r * area_r:
        return px, py
    # otherwise on the boundary: golden section over the half circle facing the chord
    phi0 = math.atan2(py - cy, px - cx)
    lo, hi = phi0 - np.pi / 2, phi0 + np.pi / 2
    g = 0.5 * (np.sqrt(5.0) - 1.0)
    best_x, best_y, best_f = cx, cy, 1e300
    for _ in range(2):  # two passes: a coarse scan picks the basin, golden section refines it
        n = 24
        k_best = 0
        f_best = 1e300
        for k in range(n + 1):
            phi = lo + (hi - lo) * k / n
            x, y = cx + r * math.cos(phi), cy + r * math.sin(phi)
            n2 = x * x + y * y
            if n2 > area_r * area_r:
                s = area_r / np.sqrt(n2)
                x, y = x * s, y * s
            f = _oct(ax - x, ay - y) + _oct(x - bx, y - by)
            if f < f_best:
                f_best, k_best = f, k
        step = (hi - lo) / n
        lo, hi = lo + (k_best - 1) * step, lo + (k_best + 1) * step
    a_, b_ = lo, hi
    for _ in range(40):
        m1 = b_ - g * (b_ - a_)
        m2 = a_ + g * (b_ - a_)
        x1, y1 = cx + r * math.cos(m1), cy + r * math.sin(m1)
        x2, y2 = cx + r * math.cos(m2), cy + r * math.sin(m2)
        f1 = _oct(ax - x1, ay - y1) + _oct(x1 - bx, y1 - by)
        f2 = _oct(ax - x2, ay - y2) + _oct(x2 - bx, y2 - by)
        if f1 <= f2:
            b_ = m2
        else:
            a_ = m1
    phi = 0.5 * (a_ + b_)
    x, y = cx + r * math.cos(phi), cy + r * math.sin(phi)
    n2 = x * x + y * y
    if n2 > area_r * area_r:  # pull back inside the area; stays in the disc if the two meet
        s = area_r / np.sqrt(n2)
        x, y = x * s, y * s
    f = _oct(ax - x, ay - y) + _oct(x - bx, y - by)
    if f < best_f:
        best_x, best_y = x, y
    return best_x, best_y


@njit(cache=True)
def _optimise_touch_points(order, centers, radii, area_r, sweeps):  # pragma: no cover - compiled
    n = order.shape[0]
    pts = np.empty((n, 2))
    for i in range(n):
        pts[i] = centers[order[i]]
        nn = pts[i, 0] ** 2 + pts[i, 1] ** 2
        if nn > area_r * area_r:
            s = area_r / np.sqrt(nn)
            pts[i, 0] *= s
            pts[i, 1] *= s
    for _ in range(sweeps):
        for i in range(n):
            a = pts[(i - 1) % n]
            b = pts[(i + 1) % n]
            c = centers[order[i]]
            x, y = _best_in_disc(a[0], a[1], b[0], b[1], c[0], c[1], radii[order[i]], area_r)
            pts[i, 0], pts[i, 1] = x, y
    return pts


_LKH_CACHE: dict[tuple[bytes, int, int], list[int]] = {}
_LKH_CACHE_SIZE = 1024


def _solve_tsp(d_m: np.ndarray, runs: int) -> list[int]:
    """LKH's closed tour (elkai) over the distance matrix d_m (n, n), in centimetres. Memoised: a plan
    search asks for the same sub-tour many times (each rosette rotation and portal choice rebuilds
    its petals), and LKH is deterministic for one matrix."""
    d_cm = np.rint(d_m * 100.0).astype(np.int64)
    key = (hashlib.blake2b(d_cm.tobytes(), digest_size=32).digest(), len(d_cm), runs)  # 32 bytes, not the matrix
    if key not in _LKH_CACHE:
        if len(_LKH_CACHE) >= _LKH_CACHE_SIZE:
            del _LKH_CACHE[next(iter(_LKH_CACHE))]
        _LKH_CACHE[key] = elkai.DistanceMatrix(d_cm.tolist()).solve_tsp(runs=runs)
    return list(_LKH_CACHE[key])


def forget_tours() -> None:
    """Empty the memo of LKH tours (a measurement of a search from scratch)."""
    _LKH_CACHE.clear()


def _lkh_order(points_m: np.ndarray, runs: int) -> np.ndarray:
    n = len(points_m)
    if n <= 3:
        return np.arange(n)
    d = octagonal_length(points_m[:, None, :] - points_m[None, :, :])
    return np.asarray(_solve_tsp(d, runs)[:-1], dtype=np.int64)


def tspn_cycle(
    centers_m: np.ndarray, radii_m: np.ndarray, area_radius_m: float, rounds: int = 4, sweeps: int = 60, runs: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Closed path touching every disc (centers_m (n, 2), radii_m (n,)) inside |x| <= area_radius_m.

    Returns (order (n,) disc indices in visiting order, touch points (n, 2) in that order).
    Area coordinates are relative to the area centre.
    """
    centers = np.ascontiguousarray(centers_m, dtype=np.float64)
    radii = np.ascontiguousarray(radii_m, dtype=np.float64)
    if centers.ndim != 2 or centers.shape[1] != 2 or radii.shape != (len(centers),):
        raise ValueError(f"centers_m {centers.shape} and radii_m {radii.shape} must be (n, 2) and (n,)")
    n = len(centers)
    if n == 0:
        raise ValueError("tspn_cycle needs at least one disc")
    order = _lkh_order(centers, runs)
    best = None
    for _ in range(rounds):
        pts = _optimise_touch_points(order, centers, radii, float(area_radius_m), sweeps)
        length = cycle_length_m(pts)
        if best is None or length < best[0] - 1e-6:
            best = (length, order.copy(), pts)
        elif length >= best[0] - 1e-6:
            break
        perm = _lkh_order(pts, runs)  # re-order the touch points, keep the disc of each
        order = order[perm]
    _, order, pts = best
    return order, pts


def tspn_path(start_m: np.ndarray, end_m: np.ndarray, centers_m: np.ndarray, runs: int = 10) -> np.ndarray:
    """Visiting order (n,) of the discs on a short open path from start_m to end_m (order only:
    touch points are optimised later on the whole cycle)."""
    n = len(centers_m)
    if n <= 1:
        return np.arange(n)
    pts = np.vstack([start_m[None], end_m[None], centers_m])
    d = octagonal_length(pts[:, None, :] - pts[None, :, :])
    big = 10.0 * (float(d.max()) + 1.0)
    d[:2, 2:] += big  # the tour must use the edge start-end; cut there it is the path
    d[2:, :2] += big
    d[0, 1] = d[1, 0] = 0.0
    tour = _solve_tsp(d, runs)[:-1]
    k = tour.index(0)
    tour = tour[k:] + tour[:k]
    if tour[1] == 1:  # 0 -> 1 -> ... : walk the other way round
        tour = [0] + tour[1:][::-1]
    return np.asarray([i - 2 for i in tour if i >= 2], dtype=np.int64)


def optimise_cycle(
    order: np.ndarray, centers_m: np.ndarray, radii_m: np.ndarray, area_radius_m: float, sweeps: int = 60
) -> np.ndarray:
    """Touch points (n, 2) of a closed path visiting the discs in `order`."""
    return _optimise_touch_points(
        np.ascontiguousarray(order, dtype=np.int64),
        np.ascontiguousarray(centers_m),
        np.ascontiguousarray(radii_m, dtype=np.float64),
        float(area_radius_m),
        sweeps,
    )
