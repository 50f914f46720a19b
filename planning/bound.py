"""A proven lower bound on the episode's peak AoI that no controller can beat (docs/bounds.md).

First-cover argument: a sensor first collected in slot t has pre-collection age t t_d in that
slot, and one never collected has age T t_d in the last slot, so peak >= min(max_j t_j, T) t_d
over any subset of sensors. The slots a UAV needs are bounded below by octagonal distances (with
eight compass moves of step_m, k moves displace by at most k step_m in the octagonal norm), so
for every subset the min-max over UAVs of exact Held-Karp path bounds is a lower bound. The
subset is picked by a deterministic local search that evaluates the exact DP.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from world_model import Scenario, WorldModel

_TAU = math.sqrt(2.0) - 1.0          # tan(22.5 deg): half-width of a dual octagon edge
_H = math.sqrt(0.5)
# Compass unit vectors (the extreme points of the octagonal unit ball), counter-clockwise from E.
_EX = np.array([1.0, _H, 0.0, -_H, -1.0, -_H, 0.0, _H])
_EY = np.array([0.0, _H, 1.0, _H, 0.0, -_H, -1.0, -_H])
_RANGE_PAD_M = 1e-6                  # collection discs are enlarged by this (rounding)
_SLOT_TOL = 1e-7                     # ceil(x - tol): rounding may only lower a bound
_BIG = 1 << 28
_TRIPLE_MAX = 14                     # the two-leg DP stores 2^n (n+1) n states


# --- geometry: octagonal distances, exact through the dual norm ----------------------------------


@njit(cache=True)
def _oct_disc_dist(cx, cy, R):  # pragma: no cover - compiled
    """min ||v||_oct over the Euclidean disc |v - c| <= R (0 if the disc holds the origin).

    ||v||_oct = max over y in the dual octagon {y : y.e_k <= 1} of y.v, so the minimum equals
    max_y (y.c - R|y|) (minimax; every y gives a lower bound). That concave, 1-homogeneous
    function peaks at y = 0 or on an edge y = e_k + s e_k_perp, |s| <= tan 22.5 deg, where the
    optimum s is in closed form.
    """
    best = 0.0
    for k in range(8):
        ex, ey = _EX[k], _EY[k]
        cpar = cx * ex + cy * ey
        cperp = -cx * ey + cy * ex
        if R <= 0.0 or abs(cperp) >= R:
            s = _TAU if cperp >= 0 else -_TAU
        else:
            q = cperp / R
            s = min(_TAU, max(-_TAU, q / np.sqrt(1.0 - q * q)))
        f = cpar + s * cperp - R * np.sqrt(1.0 + s * s)
        if f > best:
            best = f
    return best


@njit(cache=True)
def _dual_families(cx, cy, R, out):  # pragma: no cover - compiled
    """Candidate dual vectors of `_oct_disc_dist` at c, as two segments y(w) = p + w (q - p):
    out[0] blends the optimal vectors of the two best edges, out[1] runs from 0 to the largest
    multiple of c/|c| inside the dual octagon (the subgradients when |c| = R)."""
    f1, f2 = -1e300, -1e300
    y1x, y1y, y2x, y2y = 0.0, 0.0, 0.0, 0.0
    for k in range(8):
        ex, ey = _EX[k], _EY[k]
        cpar = cx * ex + cy * ey
        cperp = -cx * ey + cy * ex
        if R <= 0.0 or abs(cperp) >= R:
            s = _TAU if cperp >= 0 else -_TAU
        else:
            q = cperp / R
            s = min(_TAU, max(-_TAU, q / np.sqrt(1.0 - q * q)))
        f = cpar + s * cperp - R * np.sqrt(1.0 + s * s)
        yx, yy = ex - s * ey, ey + s * ex
        if f > f1:
            f2, y2x, y2y = f1, y1x, y1y
            f1, y1x, y1y = f, yx, yy
        elif f > f2:
            f2, y2x, y2y = f, yx, yy
    out[0, 0], out[0, 1], out[0, 2], out[0, 3] = y1x, y1y, y2x, y2y
    n = np.sqrt(cx * cx + cy * cy)
    out[1, 0], out[1, 1], out[1, 2], out[1, 3] = 0.0, 0.0, 0.0, 0.0
    if n > 0.0:
        ux, uy = cx / n, cy / n
        dual = 0.0                      # ||u||_* = max_k u.e_k
        for k in range(8):
            dual = max(dual, ux * _EX[k] + uy * _EY[k])
        out[1, 2], out[1, 3] = ux / dual, uy / dual


@njit(cache=True)
def _dual_lb(yax, yay, ycx, ycy, ax, ay, ra, bx, by, rb, cx, cy, rc):  # pragma: no cover - compiled
    """Weak duality: for y_a, y_c in the dual octagon, every path disc A -> disc B -> disc C has
    octagonal length >= y_a.(a - b) + y_c.(c - b) - ra|y_a| - rc|y_c| - rb|y_a + y_c|."""
    gx, gy = yax + ycx, yay + ycy
    return (yax * (ax - bx) + yay * (ay - by) + ycx * (cx - bx) + ycy * (cy - by)
            - ra * np.sqrt(yax * yax + yay * yay) - rc * np.sqrt(ycx * ycx + ycy * ycy)
            - rb * np.sqrt(gx * gx + gy * gy))


@njit(cache=True)
def _segment_lb(fa, fc, ia, ic, wa, wc, ax, ay, ra, bx, by, rb, cx, cy, rc):  # pragma: no cover - compiled
    yax = fa[ia, 0] + wa * (fa[ia, 2] - fa[ia, 0])
    yay = fa[ia, 1] + wa * (fa[ia, 3] - fa[ia, 1])
    ycx = fc[ic, 0] + wc * (fc[ic, 2] - fc[ic, 0])
    ycy = fc[ic, 1] + wc * (fc[ic, 3] - fc[ic, 1])
    return _dual_lb(yax, yay, ycx, ycy, ax, ay, ra, bx, by, rb, cx, cy, rc)


@njit(cache=True)
def _phi(px, py, ax, ay, ra, cx, cy, rc):  # pragma: no cover - compiled
    return _oct_disc_dist(ax - px, ay - py, ra) + _oct_disc_dist(cx - px, cy - py, rc)


@njit(cache=True)
def _triple_lb(ax, ay, ra, bx, by, rb, cx, cy, rc):  # pragma: no cover - compiled
    """Lower bound on the octagonal length of any path that meets disc A, then B, then C.

    The shortest one is min over p in B of d(p, A) + d(p, C) (convex). d(A, C) and
    d(A, B) + d(B, C) bound it below; so does `_dual_lb` for every dual pair, which is searched
    near the subgradients at a near-minimiser p (boundary scan plus golden section). Only the
    dual values are returned, so an inexact p can only make the bound weaker, never unsound.
    """
    best = max(_oct_disc_dist(cx - ax, cy - ay, ra + rc),
               _oct_disc_dist(bx - ax, by - ay, ra + rb) + _oct_disc_dist(cx - bx, cy - by, rb + rc))
    n = 48
    k_best, f_best = 0, 1e300
    for k in range(n):
        th = 2.0 * np.pi * k / n
        f = _phi(bx + rb * np.cos(th), by + rb * np.sin(th), ax, ay, ra, cx, cy, rc)
        if f < f_best:
            f_best, k_best = f, k
    lo = 2.0 * np.pi * (k_best - 1) / n
    hi = 2.0 * np.pi * (k_best + 1) / n
    gr = 0.5 * (np.sqrt(5.0) - 1.0)
    for _ in range(30):
        m1 = hi - gr * (hi - lo)
        m2 = lo + gr * (hi - lo)
        if _phi(bx + rb * np.cos(m1), by + rb * np.sin(m1), ax, ay, ra, cx, cy, rc) <= \
                _phi(bx + rb * np.cos(m2), by + rb * np.sin(m2), ax, ay, ra, cx, cy, rc):
            hi = m2
        else:
            lo = m1
    th = 0.5 * (lo + hi)
    qx, qy = bx + rb * np.cos(th), by + rb * np.sin(th)
    fa = np.empty((2, 4))
    fc = np.empty((2, 4))
    _dual_families(ax - qx, ay - qy, ra, fa)
    _dual_families(cx - qx, cy - qy, rc, fc)
    m = 8
    for ia in range(2):
        for ic in range(2):
            # coarse grid over both segment parameters, then coordinate golden sections
            bwa, bwc, bv = 0.0, 0.0, -1e300
            for i in range(m + 1):
                wa = i / m
                yax = fa[ia, 0] + wa * (fa[ia, 2] - fa[ia, 0])
                yay = fa[ia, 1] + wa * (fa[ia, 3] - fa[ia, 1])
                for j in range(m + 1):
                    wc = j / m
                    ycx = fc[ic, 0] + wc * (fc[ic, 2] - fc[ic, 0])
                    ycy = fc[ic, 1] + wc * (fc[ic, 3] - fc[ic, 1])
                    v = _dual_lb(yax, yay, ycx, ycy, ax, ay, ra, bx, by, rb, cx, cy, rc)
                    if v > bv:
                        bv, bwa, bwc = v, wa, wc
            for _r in range(2):
                for coord in range(2):
                    w0 = bwa if coord == 0 else bwc
                    lo_w = max(0.0, w0 - 1.0 / m)
                    hi_w = min(1.0, w0 + 1.0 / m)
                    for _ in range(16):
                        w1 = hi_w - gr * (hi_w - lo_w)
                        w2 = lo_w + gr * (hi_w - lo_w)
                        v1 = _segment_lb(fa, fc, ia, ic, w1 if coord == 0 else bwa, bwc if coord == 0 else w1,
                                         ax, ay, ra, bx, by, rb, cx, cy, rc)
                        v2 = _segment_lb(fa, fc, ia, ic, w2 if coord == 0 else bwa, bwc if coord == 0 else w2,
                                         ax, ay, ra, bx, by, rb, cx, cy, rc)
                        if v1 >= v2:
                            hi_w = w2
                        else:
                            lo_w = w1
                        vb, wb = (v1, w1) if v1 >= v2 else (v2, w2)
                        if vb > bv:
                            bv = vb
                            if coord == 0:
                                bwa = wb
                            else:
                                bwc = wb
            if bv > best:
                best = bv
    return best


# --- slot matrices ------------------------------------------------------------------------------


@njit(cache=True)
def _slots(length_m, step_m):  # pragma: no cover - compiled
    return max(0, int(np.ceil(length_m / step_m - 1e-7)))


@njit(cache=True)
def _leg_reach(sensors, starts, r, step_m):  # pragma: no cover - compiled
    """leg[i, j]: slots between first-collecting i and then j (>= 0); reach[u, j]: first slot in
    which UAV u can collect j (>= 1, collection follows the slot's move)."""
    n = sensors.shape[0]
    U = starts.shape[0]
    leg = np.zeros((n, n), dtype=np.int32)
    for i in range(n):
        for j in range(n):
            if i != j:
                leg[i, j] = _slots(_oct_disc_dist(sensors[j, 0] - sensors[i, 0], sensors[j, 1] - sensors[i, 1],
                                                  2.0 * r), step_m)
    reach = np.zeros((U, n), dtype=np.int32)
    for u in range(U):
        for j in range(n):
            reach[u, j] = max(1, _slots(_oct_disc_dist(sensors[j, 0] - starts[u, 0], sensors[j, 1] - starts[u, 1],
                                                       r), step_m))
    return leg, reach


@njit(cache=True)
def _triples(sensors, starts, r, step_m):  # pragma: no cover - compiled
    """tri[i, j, k]: slots between first-collecting i and k when j is collected in between;
    tri0[u, j, k]: slots from the start of UAV u to k when j is collected first."""
    n = sensors.shape[0]
    U = starts.shape[0]
    tri = np.zeros((n, n, n), dtype=np.int32)
    for i in range(n):
        for k in range(i + 1, n):
            for j in range(n):
                if j == i or j == k:
                    continue
                v = _slots(_triple_lb(sensors[i, 0], sensors[i, 1], r, sensors[j, 0], sensors[j, 1], r,
                                      sensors[k, 0], sensors[k, 1], r), step_m)
                tri[i, j, k] = v      # the path reversed is as long
                tri[k, j, i] = v
    tri0 = np.zeros((U, n, n), dtype=np.int32)
    for u in range(U):
        for j in range(n):
            for k in range(n):
                if j != k:
                    tri0[u, j, k] = _slots(_triple_lb(starts[u, 0], starts[u, 1], 0.0, sensors[j, 0], sensors[j, 1],
                                                      r, sensors[k, 0], sensors[k, 1], r), step_m)
    return tri, tri0


# --- exact DPs ------------------------------------------------------------------------------------


@njit(cache=True)
def _held_karp(reach, leg, cap):  # pragma: no cover - compiled
    """min(cap, f[S]) for every set S, with f[S] the min over orders of the slot by which one UAV
    has first-collected exactly the discs S: t_1 >= reach[j_1] and
    t_{k+1} >= max(t_k + leg[j_k, j_{k+1}], reach[j_{k+1}]); f[empty] = 0. Bounds only grow along
    an order, so states at or above `cap` are not expanded. Returns (table, work)."""
    n = reach.shape[0]
    N = 1 << n
    f = np.full((N, n), cap, dtype=np.int32)
    best = np.full(N, cap, dtype=np.int32)
    best[0] = 0
    work = 0
    for j in range(n):
        f[1 << j, j] = min(cap, reach[j])
    for S in range(1, N):
        b = cap
        for j in range(n):
            if not (S >> j) & 1:
                continue
            v = f[S, j]
            if v >= cap:
                continue
            if v < b:
                b = v
            work += n
            for k in range(n):
                if (S >> k) & 1:
                    continue
                w = max(v + leg[j, k], reach[k])
                T = S | (1 << k)
                if w < f[T, k]:
                    f[T, k] = w
        best[S] = b
    return best, work + N


@njit(cache=True)
def _held_karp3(reach, leg, tri, tri0u, cap):  # pragma: no cover - compiled
    """As `_held_karp`, also with t_{k+2} >= t_k + tri[j_k, j_{k+1}, j_{k+2}] (t_0 = 0 at the start,
    using tri0u). B[S, i, j] is a lower bound on t_j over the orders of S ending (i, j) and
    last[S, j] = min_i B[S, i, j]; as lower bound on t_i such an order uses last[S - j, i]. Both
    are minima over sets of orders and the update is monotone, so each value stays below the
    recursion's value for every order it stands for. i = n stands for the start (t_0 = 0)."""
    n = reach.shape[0]
    N = 1 << n
    B = np.full((N, n + 1, n), cap, dtype=np.int32)
    last = np.full((N, n), cap, dtype=np.int32)
    best = np.full(N, cap, dtype=np.int32)
    best[0] = 0
    work = 0
    for j in range(n):
        B[1 << j, n, j] = min(cap, reach[j])
    for S in range(1, N):
        b = cap
        for j in range(n):
            if not (S >> j) & 1:
                continue
            R = S ^ (1 << j)
            lj = cap
            for i in range(n + 1):
                v = B[S, i, j]
                if v >= cap:
                    continue
                if v < lj:
                    lj = v
                a = 0 if i == n else last[R, i]
                work += n
                for k in range(n):
                    if (S >> k) & 1:
                        continue
                    w = max(v + leg[j, k], reach[k])
                    g = a + (tri0u[j, k] if i == n else tri[i, j, k])
                    if g > w:
                        w = g
                    T = S | (1 << k)
                    if w < B[T, j, k]:
                        B[T, j, k] = w
            last[S, j] = lj
            if lj < b:
                b = lj
        best[S] = b
    return best, work + N * n


@njit(cache=True)
def _minmax_conv(a, b, same, only_full):  # pragma: no cover - compiled
    """c[S] = min over T subset of S of max(a[T], b[S - T]) (two fleets share S). With `same`
    (a is b) T may be taken to hold the lowest element of S. `only_full`: c[full] only."""
    N = a.shape[0]
    full = N - 1
    c = np.empty_like(a)
    work = 0
    for S in range(full if only_full else 0, N):
        best = max(a[0], b[S])      # T empty; the loop covers T = S
        low = S & (-S)
        T = S
        while T > 0:
            if not same or (T & low):
                x = a[T]
                if x < best:
                    y = b[S ^ T]
                    m = x if x > y else y
                    if m < best:
                        best = m
            work += 1
            T = (T - 1) & S
        c[S] = best
    return c, work


def _assign_distinct(F: np.ndarray) -> tuple[int, int, int]:
    """Exact min-max over assignments of the full set to U UAVs with tables F (U, 2^n)."""
    U, N = F.shape
    g, work = F[0], 0
    second = 0
    for u in range(1, U):
        if u == U - 1:
            second = int(g[N - 1])
        g, w = _minmax_conv(g, F[u], False, u == U - 1)
        work += w
    return int(g[N - 1]), second, work


def _assign_identical(F: np.ndarray, U: int) -> tuple[int, int, int]:
    """Exact min-max over assignments of the full set to U UAVs that share one table F (2^n):
    tables for 2, 4, ... UAVs by squaring, then combined along the bits of U."""
    N = F.shape[0]
    powers, work = [F], 0
    while 2 ** len(powers) <= U:
        last = 2 ** len(powers) == U
        g, w = _minmax_conv(powers[-1], powers[-1], True, last)
        powers.append(g)
        work += w
    second = int(powers[-2][N - 1]) if len(powers) > 1 else 0
    bits = [i for i in range(len(powers)) if (U >> i) & 1]
    acc = powers[bits[-1]]
    for k, i in enumerate(reversed(bits[:-1])):
        acc, w = _minmax_conv(acc, powers[i], False, k == len(bits) - 2)
        work += w
    return int(acc[N - 1]), second, work


@njit(cache=True)
def _fill_triples(sensors, starts, r, step_m, sub, tri, tri0):  # pragma: no cover - compiled
    """Compute the entries of the pool-wide caches tri (n, n, n) / tri0 (U, n, n) that the subset
    `sub` needs and that are still -1."""
    m = sub.shape[0]
    U = starts.shape[0]
    for x in range(m):
        i = sub[x]
        for z in range(m):
            k = sub[z]
            if k == i:
                continue
            for y in range(m):
                j = sub[y]
                if j == i or j == k or tri[i, j, k] >= 0:
                    continue
                v = _slots(_triple_lb(sensors[i, 0], sensors[i, 1], r, sensors[j, 0], sensors[j, 1], r,
                                      sensors[k, 0], sensors[k, 1], r), step_m)
                tri[i, j, k] = v
                tri[k, j, i] = v
    for u in range(U):
        for y in range(m):
            j = sub[y]
            for z in range(m):
                k = sub[z]
                if j == k or tri0[u, j, k] >= 0:
                    continue
                tri0[u, j, k] = _slots(_triple_lb(starts[u, 0], starts[u, 1], 0.0, sensors[j, 0], sensors[j, 1], r,
                                                  sensors[k, 0], sensors[k, 1], r), step_m)


# --- evaluation of one subset ----------------------------------------------------------------------


class _Evaluator:
    """Exact bound (in slots) of sensor subsets of a pool, with caches of the slot matrices."""

    def __init__(self, sensors_m: np.ndarray, starts_m: np.ndarray, r_m: float, step_m: float, cap: int):
        self.sensors = np.ascontiguousarray(sensors_m, dtype=np.float64)
        self.starts = np.ascontiguousarray(starts_m, dtype=np.float64)
        self.r, self.step, self.cap = float(r_m), float(step_m), int(cap)
        self.leg, self.reach = _leg_reach(self.sensors, self.starts, self.r, self.step)
        n, U = len(self.sensors), len(self.starts)
        self.U = U
        self.tri = np.full((n, n, n), -1, dtype=np.int32)
        self.tri0 = np.full((U, n, n), -1, dtype=np.int32)
        self.cache: dict = {}
        self.work = 0

    def value(self, sub, triple: bool, merged: bool, cap: int | None = None) -> tuple[int, int]:
        """(bound, secondary) of the subset `sub` (pool indices); `merged` relaxes every UAV's
        start-dependent costs to their minimum over the fleet (sound, and U times cheaper)."""
        cap = self.cap if cap is None else min(int(cap), self.cap)
        key = (tuple(sorted(int(x) for x in sub)), triple, merged, cap)
        hit = self.cache.get(key)
        self.work += 1000               # a repeated query still counts, so searches always end
        if hit is not None:
            return hit
        a = np.array(key[0], dtype=np.int64)
        leg = np.ascontiguousarray(self.leg[np.ix_(a, a)])
        reach = self.reach[:, a]
        if triple:
            _fill_triples(self.sensors, self.starts, self.r, self.step, a, self.tri, self.tri0)
            self.work += len(a) ** 3 * 40
            tri = np.ascontiguousarray(self.tri[np.ix_(a, a, a)])
            tri0 = self.tri0[:, a][:, :, a]
        rows = [reach.min(axis=0)] if merged else list(reach)
        t0s = ([tri0.min(axis=0)] if merged else list(tri0)) if triple else None
        F = []
        for u, rch in enumerate(rows):
            rch = np.ascontiguousarray(rch, dtype=np.int32)
            if triple:
                f, w = _held_karp3(rch, leg, tri, np.ascontiguousarray(t0s[u]), np.int32(cap))
            else:
                f, w = _held_karp(rch, leg, np.int32(cap))
            F.append(f)
            self.work += int(w)
        if merged or self.U == 1:
            v, second, w = _assign_identical(F[0], self.U)
        else:
            v, second, w = _assign_distinct(np.stack(F))
        self.work += int(w)
        out = (min(v, cap), min(second, cap))
        self.cache[key] = out
        return out
