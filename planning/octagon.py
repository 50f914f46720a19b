"""Octagonal distances between collection discs, through the dual norm (docs/bounds.md).

A UAV flies at most one step per slot in the octagonal norm of the eight compass moves. These
kernels give lower bounds on that distance between discs: per leg (`oct_disc_dist`), per three
consecutive discs (`triple_lb`), and the subgradient a dual chain bound is built from
(`oct_subgradient`). The bound of planning/bound.py is assembled from them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from world_model.jit import njit

_TAU = math.sqrt(2.0) - 1.0  # tan(22.5 deg): half-width of an edge of the dual octagon
_H = math.sqrt(0.5)
# Compass unit vectors (the vertices of the octagonal unit ball), counter-clockwise from east.
_EX = np.array([1.0, _H, 0.0, -_H, -1.0, -_H, 0.0, _H])
_EY = np.array([0.0, _H, 1.0, _H, 0.0, -_H, -1.0, -_H])


class Disc(NamedTuple):
    """A Euclidean disc: centre (x_m, y_m) and radius r_m, in metres. A named tuple: the compiled
    kernels take it whole (numba passes it by value, as three floats)."""

    x_m: float
    y_m: float
    r_m: float


@njit(cache=True, nogil=True)
def _edge_dual(cx, cy, R, k):  # pragma: no cover - compiled
    """Best dual vector e_k + s e_k_perp on edge k of the dual octagon for the disc (c, R):
    (its value y.c - R|y|, s)."""
    ex, ey = _EX[k], _EY[k]
    cpar = cx * ex + cy * ey
    cperp = -cx * ey + cy * ex
    if R <= 0.0 or abs(cperp) >= R:
        s = _TAU if cperp >= 0 else -_TAU
    else:
        q = cperp / R
        s = min(_TAU, max(-_TAU, q / np.sqrt(1.0 - q * q)))
    return cpar + s * cperp - R * np.sqrt(1.0 + s * s), s


@njit(cache=True, nogil=True)
def oct_disc_dist(cx, cy, R):  # pragma: no cover - compiled
    """min ||v||_oct over the Euclidean disc |v - c| <= R (0 if the disc holds the origin).

    ||v||_oct = max over y in the dual octagon {y : y.e_k <= 1} of y.v, so the minimum equals
    max_y (y.c - R|y|) (minimax; every y gives a lower bound). That concave, 1-homogeneous
    function peaks at y = 0 or on an edge y = e_k + s e_k_perp, |s| <= tan 22.5 deg, where the
    optimum s is in closed form.
    """
    best = 0.0
    for k in range(8):
        f, _ = _edge_dual(cx, cy, R, k)
        if f > best:
            best = f
    return best


@njit(cache=True, nogil=True)
def _dual_families(cx, cy, R, out):  # pragma: no cover - compiled
    """Candidate dual vectors of `oct_disc_dist` at c, as two segments y(w) = p + w (q - p):
    out[0] blends the optimal vectors of the two best edges, out[1] runs from 0 to the largest
    multiple of c/|c| inside the dual octagon (the subgradients when |c| = R)."""
    f1, f2 = -1e300, -1e300
    y1x, y1y, y2x, y2y = 0.0, 0.0, 0.0, 0.0
    for k in range(8):
        f, s = _edge_dual(cx, cy, R, k)
        ex, ey = _EX[k], _EY[k]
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
        dual = 0.0  # ||u||_* = max_k u.e_k
        for k in range(8):
            dual = max(dual, ux * _EX[k] + uy * _EY[k])
        out[1, 2], out[1, 3] = ux / dual, uy / dual


@njit(cache=True, nogil=True)
def _dual_lb(ya, yc, a, b, c):  # pragma: no cover - compiled
    """Weak duality: for dual vectors y_a, y_c ((x, y) tuples in the dual octagon), every path
    disc A -> disc B -> disc C has octagonal length (m)
    >= y_a.(a - b) + y_c.(c - b) - r_a|y_a| - r_c|y_c| - r_b|y_a + y_c|."""
    yax, yay = ya
    ycx, ycy = yc
    ax, ay, ra = a
    bx, by, rb = b
    cx, cy, rc = c
    gx, gy = yax + ycx, yay + ycy
    return (
        yax * (ax - bx)
        + yay * (ay - by)
        + ycx * (cx - bx)
        + ycy * (cy - by)
        - ra * np.sqrt(yax * yax + yay * yay)
        - rc * np.sqrt(ycx * ycx + ycy * ycy)
        - rb * np.sqrt(gx * gx + gy * gy)
    )


@njit(cache=True, nogil=True)
def _on_segment(families, i, w):  # pragma: no cover - compiled
    """The dual vector (x, y) at parameter w in [0, 1] of segment i of `_dual_families`' output."""
    return (
        families[i, 0] + w * (families[i, 2] - families[i, 0]),
        families[i, 1] + w * (families[i, 3] - families[i, 1]),
    )


@njit(cache=True, nogil=True)
def _on_circle(d, angle_rad):  # pragma: no cover - compiled
    """The point (x_m, y_m) of the boundary of disc d at `angle_rad` from east."""
    return d.x_m + d.r_m * math.cos(angle_rad), d.y_m + d.r_m * math.sin(angle_rad)


@njit(cache=True, nogil=True)
def _phi(p, a, c):  # pragma: no cover - compiled
    """d(p, A) + d(p, C) (m): the shortest path from disc A through the point p (x_m, y_m) to disc C."""
    px, py = p
    return oct_disc_dist(a.x_m - px, a.y_m - py, a.r_m) + oct_disc_dist(c.x_m - px, c.y_m - py, c.r_m)


@njit(cache=True, nogil=True)
def triple_lb(a, b, c):  # pragma: no cover - compiled
    """Lower bound (m) on the octagonal length of any path that meets disc A, then B, then C
    (`Disc`s).

    The shortest one is min over p in B of d(p, A) + d(p, C) (convex). d(A, C) and
    d(A, B) + d(B, C) bound it below; so does `_dual_lb` for every dual pair, which is searched
    near the subgradients at a near-minimiser p (boundary scan plus golden section). Only the
    dual values are returned, so an inexact p can only make the bound weaker, never unsound.
    """
    ax, ay, ra = a
    bx, by, rb = b
    cx, cy, rc = c
    best = max(
        oct_disc_dist(cx - ax, cy - ay, ra + rc),
        oct_disc_dist(bx - ax, by - ay, ra + rb) + oct_disc_dist(cx - bx, cy - by, rb + rc),
    )
    n = 48
    k_best, f_best = 0, 1e300
    for k in range(n):
        f = _phi(_on_circle(b, 2.0 * np.pi * k / n), a, c)
        if f < f_best:
            f_best, k_best = f, k
    lo = 2.0 * np.pi * (k_best - 1) / n
    hi = 2.0 * np.pi * (k_best + 1) / n
    gr = 0.5 * (np.sqrt(5.0) - 1.0)
    for _ in range(30):
        m1 = hi - gr * (hi - lo)
        m2 = lo + gr * (hi - lo)
        if _phi(_on_circle(b, m1), a, c) <= _phi(_on_circle(b, m2), a, c):
            hi = m2
        else:
            lo = m1
    qx, qy = _on_circle(b, 0.5 * (lo + hi))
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
                ya = _on_segment(fa, ia, wa)
                for j in range(m + 1):
                    wc = j / m
                    v = _dual_lb(ya, _on_segment(fc, ic, wc), a, b, c)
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
                        wa1, wc1 = (w1, bwc) if coord == 0 else (bwa, w1)  # one of w_a, w_c moves
                        wa2, wc2 = (w2, bwc) if coord == 0 else (bwa, w2)
                        v1 = _dual_lb(_on_segment(fa, ia, wa1), _on_segment(fc, ic, wc1), a, b, c)
                        v2 = _dual_lb(_on_segment(fa, ia, wa2), _on_segment(fc, ic, wc2), a, b, c)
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


@njit(cache=True, nogil=True)
def oct_subgradient(dx, dy):  # pragma: no cover - compiled
    """A vector y of the dual octagon with y.d = ||d||_oct (the least-norm one on ties; 0 for d = 0)."""
    best, bx, by = 0.0, 0.0, 0.0
    for k in range(8):
        ex, ey = _EX[k], _EY[k]
        for sgn in (-1.0, 1.0):  # the dual vertices between compass directions
            yx = ex - sgn * _TAU * ey
            yy = ey + sgn * _TAU * ex
            v = yx * dx + yy * dy
            if v > best + 1e-12:
                best, bx, by = v, yx, yy
    # on a compass direction both neighbouring vertices tie: their midpoint e_k has the least norm
    for k in range(8):
        if abs((_EX[k] * dx + _EY[k] * dy) - best) <= 1e-12 * max(1.0, best):
            return _EX[k], _EY[k]
    return bx, by
