"""prototype"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TAU = math.sqrt(2.0) - 1.0          # tan(pi/8)
_EPS_SLOTS = 1e-9


@njit(cache=True)
def _oct_disc_dist(cx, cy, R):  # pragma: no cover - compiled
    """Lower bound (exact up to rounding) of min ||v||_oct over the Euclidean disc |v - c| <= R.

    Dual: ||v||_oct = max over y in the dual octagon {y : y.e_k <= 1} of y.v, so for every such y
    the minimum is >= y.c - R|y|; the maximum of that concave, 1-homogeneous function is 0 or lies
    on one of the 8 edges y = e_k + s e_k_perp, |s| <= tan(pi/8), where it is found in closed form.
    """
    tau = np.sqrt(2.0) - 1.0
    best = 0.0
    h = np.sqrt(0.5)
    for k in range(8):
        if k % 2 == 0:
            ex, ey = (1.0, 0.0) if k == 0 else ((0.0, 1.0) if k == 2 else ((-1.0, 0.0) if k == 4 else (0.0, -1.0)))
        else:
            ex, ey = (h, h) if k == 1 else ((-h, h) if k == 3 else ((-h, -h) if k == 5 else (h, -h)))
        px, py = -ey, ex
        cpar = cx * ex + cy * ey
        cperp = cx * px + cy * py
        if R <= 0.0 or abs(cperp) >= R:
            s = tau if cperp >= 0 else -tau
        else:
            q = cperp / R
            s = q / np.sqrt(1.0 - q * q)
            if s > tau:
                s = tau
            elif s < -tau:
                s = -tau
        f = cpar + s * cperp - R * np.sqrt(1.0 + s * s)
        if f > best:
            best = f
    return best


@njit(cache=True)
def _held_karp(reach, leg):  # pragma: no cover - compiled
    """f[S] = min over orders of the last first-collection slot of one UAV that first-collects
    exactly the discs S: t_1 >= reach[j1], t_{k+1} >= max(t_k + leg[jk, jk+1], reach[jk+1])."""
    n = reach.shape[0]
    N = 1 << n
    big = 1 << 28
    f = np.full((N, n), big, dtype=np.int32)
    best = np.full(N, big, dtype=np.int32)
    best[0] = 0
    for j in range(n):
        f[1 << j, j] = reach[j]
    for S in range(1, N):
        b = big
        for j in range(n):
            if not (S >> j) & 1:
                continue
            v = f[S, j]
            if v >= big:
                continue
            if v < b:
                b = v
            for k in range(n):
                if (S >> k) & 1:
                    continue
                w = v + leg[j, k]
                if w < reach[k]:
                    w = reach[k]
                T = S | (1 << k)
                if w < f[T, k]:
                    f[T, k] = w
        best[S] = b
    return best


@njit(cache=True)
def _partition(F):  # pragma: no cover - compiled
    """min over ordered partitions of the full set into U parts (part u -> UAV u) of max F[u, part]."""
    U, N = F.shape
    full = N - 1
    g = F[0].copy()
    for u in range(1, U):
        last = u == U - 1
        ng = np.empty_like(g)
        lo_S = full if last else 0
        for S in range(lo_S, N):
            best = g[S]            # UAV u takes nothing
            T = S
            while T > 0:
                a = F[u, T]
                if a < best:
                    b = g[S ^ T]
                    m = a if a > b else b
                    if m < best:
                        best = m
                T = (T - 1) & S
            ng[S] = best
        g = ng
    return g[full]


@njit(cache=True)
def _oct_disc_dist_y(cx, cy, R):  # pragma: no cover - compiled
    """(value, y) of `_oct_disc_dist`: y is the maximising dual vector (a subgradient in c)."""
    tau = np.sqrt(2.0) - 1.0
    h = np.sqrt(0.5)
    best, byx, byy = 0.0, 0.0, 0.0
    for k in range(8):
        ang = k * np.pi / 4.0
        ex, ey = np.cos(ang), np.sin(ang)
        px, py = -ey, ex
        cpar = cx * ex + cy * ey
        cperp = cx * px + cy * py
        if R <= 0.0 or abs(cperp) >= R:
            s = tau if cperp >= 0 else -tau
        else:
            q = cperp / R
            s = q / np.sqrt(1.0 - q * q)
            s = min(tau, max(-tau, s))
        f = cpar + s * cperp - R * np.sqrt(1.0 + s * s)
        if f > best:
            best, byx, byy = f, ex + s * px, ey + s * py
    return best, byx, byy


@njit(cache=True)
def _top2_y(cx, cy, R):  # pragma: no cover - compiled
    """The dual vectors of the two best edges of `_oct_disc_dist` at c (see there)."""
    tau = np.sqrt(2.0) - 1.0
    f1, f2 = -1e300, -1e300
    y1x, y1y, y2x, y2y = 0.0, 0.0, 0.0, 0.0
    for k in range(8):
        ang = k * np.pi / 4.0
        ex, ey = np.cos(ang), np.sin(ang)
        px, py = -ey, ex
        cpar = cx * ex + cy * ey
        cperp = cx * px + cy * py
        if R <= 0.0 or abs(cperp) >= R:
            s = tau if cperp >= 0 else -tau
        else:
            q = cperp / R
            s = q / np.sqrt(1.0 - q * q)
            s = min(tau, max(-tau, s))
        f = cpar + s * cperp - R * np.sqrt(1.0 + s * s)
        yx, yy = ex + s * px, ey + s * py
        if f > f1:
            f2, y2x, y2y = f1, y1x, y1y
            f1, y1x, y1y = f, yx, yy
        elif f > f2:
            f2, y2x, y2y = f, yx, yy
    return y1x, y1y, y2x, y2y


@njit(cache=True)
def _phi(px, py, ax, ay, ra, cx, cy, rc):  # pragma: no cover - compiled
    """d_oct(p, A) + d_oct(p, C) (an upper estimate of the triple's length through p)."""
    return _oct_disc_dist(ax - px, ay - py, ra) + _oct_disc_dist(cx - px, cy - py, rc)


@njit(cache=True)
def _dual_lb(yax, yay, ycx, ycy, ax, ay, ra, bx, by, rb, cx, cy, rc):  # pragma: no cover - compiled
    """Weak duality: for y_a, y_c in the dual octagon, every path A -> B -> C is at least this long."""
    gx, gy = yax + ycx, yay + ycy
    return (yax * (ax - bx) + yay * (ay - by) + ycx * (cx - bx) + ycy * (cy - by)
            - ra * np.sqrt(yax * yax + yay * yay) - rc * np.sqrt(ycx * ycx + ycy * ycy)
            - rb * np.sqrt(gx * gx + gy * gy))


@njit(cache=True)
def _triple_lb(ax, ay, ra, bx, by, rb, cx, cy, rc):  # pragma: no cover - compiled
    """Lower bound on the octagonal length of a path  disc A -> disc B -> disc C.

    The length is min over p in B of d(p, A) + d(p, C), a convex problem. Each term is a maximum
    of affine functions y.(a - p) - r_a |y| over the dual octagon {y : y.e_k <= 1}, so any pair
    (y_a, y_c) of dual vectors gives a lower bound (`_dual_lb`, weak duality). The pairs tried
    are the optimal dual vectors (and blends of the two best edges) at near-minimisers p found
    by boundary sampling and golden section; d(A, C) and d(A, B) + d(B, C) are lower bounds too.
    """
    base1 = _oct_disc_dist(cx - ax, cy - ay, ra + rc)
    base2 = _oct_disc_dist(bx - ax, by - ay, ra + rb) + _oct_disc_dist(cx - bx, cy - by, rb + rc)
    best_lb = max(base1, base2)
    n = 64
    k_best, f_best = 0, 1e300
    for k in range(n):
        th = 2.0 * np.pi * k / n
        f = _phi(bx + rb * np.cos(th), by + rb * np.sin(th), ax, ay, ra, cx, cy, rc)
        if f < f_best:
            f_best, k_best = f, k
    lo = 2.0 * np.pi * (k_best - 1) / n
    hi = 2.0 * np.pi * (k_best + 1) / n
    gr = 0.5 * (np.sqrt(5.0) - 1.0)
    for _ in range(40):
        m1 = hi - gr * (hi - lo)
        m2 = lo + gr * (hi - lo)
        f1 = _phi(bx + rb * np.cos(m1), by + rb * np.sin(m1), ax, ay, ra, cx, cy, rc)
        f2 = _phi(bx + rb * np.cos(m2), by + rb * np.sin(m2), ax, ay, ra, cx, cy, rc)
        if f1 <= f2:
            hi = m2
        else:
            lo = m1
    th = 0.5 * (lo + hi)
    for j in range(2):
        if j == 0:
            qx, qy = bx + rb * np.cos(th), by + rb * np.sin(th)
        else:
            qx, qy = bx, by
        a1x, a1y, a2x, a2y = _top2_y(ax - qx, ay - qy, ra)
        c1x, c1y, c2x, c2y = _top2_y(cx - qx, cy - qy, rc)
        for ia in range(11):
            wa = ia / 10.0
            yax, yay = (1 - wa) * a1x + wa * a2x, (1 - wa) * a1y + wa * a2y
            for ic in range(11):
                wc = ic / 10.0
                ycx, ycy = (1 - wc) * c1x + wc * c2x, (1 - wc) * c1y + wc * c2y
                lb = _dual_lb(yax, yay, ycx, ycy, ax, ay, ra, bx, by, rb, cx, cy, rc)
                if lb > best_lb:
                    best_lb = lb
    return best_lb
