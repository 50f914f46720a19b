"""Following a polyline with compass moves (the learners' action space).

A segment in direction u lies between two adjacent compass directions; alternating between them
(whichever keeps the cross-track error smaller, as Bresenham draws a line) flies the segment in
its octagonal length and never strays more than a few metres from it, so every disc a planned
chord crosses is crossed by the flown path too.
"""

from __future__ import annotations

import numpy as np

from world_model.dynamics import ACTION_DIRECTIONS, N_MOVES

MOVES = ACTION_DIRECTIONS[:N_MOVES]
"""The compass moves N, NE, E, SE, S, SW, W, NW (unit vectors): the env's action table without hold."""


def line_move(
    pos_m: np.ndarray, a_m: np.ndarray, b_m: np.ndarray, step_m: float, center_m: np.ndarray, area_radius_m: float
) -> int:
    """The compass move (0-7) that advances from `pos_m` along the segment a -> b with the smallest
    cross-track error afterwards; moves that would leave the flight area are avoided."""
    d = b_m - a_m
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-9:
        d = b_m - pos_m
        n = float(np.hypot(d[0], d[1]))
        if n < 1e-9:
            return 0
    u = d / n
    dots = MOVES @ u
    cand = np.argsort(-dots, kind="stable")[:2]
    best, best_err = -1, np.inf
    for k in cand:
        q = pos_m + step_m * MOVES[k]
        if np.sum((q - center_m) ** 2) > area_radius_m**2:
            continue
        r = q - a_m
        err = abs(u[0] * r[1] - u[1] * r[0])
        if err < best_err - 1e-12:
            best, best_err = int(k), err
    if best < 0:  # both refused by the geofence: the inside move that goes furthest along u
        inside = [
            k for k in np.argsort(-dots, kind="stable") if np.sum((pos_m + step_m * MOVES[k] - center_m) ** 2) <= area_radius_m**2
        ]
        best = int(inside[0]) if inside else int(cand[0])
    return best


class PolylineFollower:
    """Flies a route (a list of waypoints, optionally repeating a closed cycle) with compass moves.

    `route` is flown from the first point; with `cycle` given, after the route it goes round the
    cycle for ever starting at `cycle_start` (the index of the cycle point after the route's end).
    """

    def __init__(
        self,
        route_m: np.ndarray,
        step_m: float,
        center_m: np.ndarray,
        area_radius_m: float,
        cycle_m: np.ndarray | None = None,
        cycle_start: int = 0,
    ):
        self.route = np.asarray(route_m, dtype=np.float64).reshape(-1, 2)
        self.cycle: np.ndarray | None = None if cycle_m is None else np.asarray(cycle_m, dtype=np.float64)
        self.step, self.center, self.R = float(step_m), np.asarray(center_m, dtype=np.float64), float(area_radius_m)
        self.k = 1  # index of the segment's end in route, then in the cycle
        self.on_cycle = False
        self.cycle_start = cycle_start
        self.a = self.route[0].copy()
        self.b = self.route[1].copy() if len(self.route) > 1 else self.route[0].copy()

    def _advance(self) -> bool:
        self.a = self.b
        if not self.on_cycle:
            self.k += 1
            if self.k < len(self.route):
                self.b = self.route[self.k].copy()
                return True
            if self.cycle is None:
                return False
            self.on_cycle, self.k = True, self.cycle_start
            self.b = self.cycle[self.k].copy()
            return True
        if self.cycle is None:  # (on_cycle is only ever set with a cycle)
            return False
        self.k = (self.k + 1) % len(self.cycle)
        self.b = self.cycle[self.k].copy()
        return True

    def finished(self) -> bool:
        return self.cycle is None and self.k >= len(self.route) - 1 and not self.on_cycle

    def act(self, pos_m: np.ndarray) -> int | None:
        """The move for this slot, or None once a route without cycle is done."""
        pos = np.asarray(pos_m, dtype=np.float64)
        limit = len(self.route) + (0 if self.cycle is None else len(self.cycle)) + 2
        for _ in range(limit):
            d = self.b - self.a
            n = float(np.hypot(d[0], d[1]))
            remaining = float((self.b - pos) @ (d / n)) if n > 1e-9 else 0.0
            if remaining > 0.5 * self.step:
                return line_move(pos, self.a, self.b, self.step, self.center, self.R)
            if not self._advance():
                return None
        return line_move(pos, self.a, self.b, self.step, self.center, self.R)
