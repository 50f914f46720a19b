"""The tour teacher: the fleet policy's non-learned chooser and the rule it is warm-started from.

All UAVs share one tour of the sensors (`FleetTour`), join it at their entries and take the next
open sensor on it; one they cannot afford sends them to charge first. Flown as a policy of its own
(`heuristic:tour-targets`), it is the same driver, tour and rules for any fleet size.
"""

from __future__ import annotations

import numpy as np

from world_model.entities import SENSOR_FEATURES

from .driver import FleetDriver
from .targets import TargetConfig

_RANK = SENSOR_FEATURES.index("tour_rank")

TEACHER_POLICY = "heuristic:tour-targets"
"""The tour teacher (`TourTeacher`) as a policy of its own: the fleet policy's non-learned twin,
the same driver, tour and rules for any fleet size (evaluation and runtime)."""
TEACHER_TARGETS = TargetConfig(tour="best")
"""Its target settings: the shipped artifact's kind of tour."""


class TourTeacher:
    """Shared-tour chooser: the next open sensor on the tour, whoever else is heading there.

    Every UAV keeps its place on the tour, as `heuristic:cycle`'s UAVs do. A rule that skips the
    sensor a teammate ahead is heading to lets a UAV that closed up on a teammate overtake it, and
    the two leapfrog on as a pair, the gap behind them growing (docs/results.md, "Design rules,
    measured")."""

    reads = "tour_rank"  # the one token column it decides on (`fleet_brain.driver.Chooser`)

    def reset(self, driver: FleetDriver) -> None:
        pass

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        S = driver.S
        rank = tokens["tour_rank"] if "tour_rank" in tokens else tokens["sensors"][..., _RANK]  # the same column
        # the next open sensor on the tour (rank 0); if the battery cannot afford it, charge first
        # (the UAV keeps its place on the tour instead of skipping ahead of its teammates)
        pick = np.where(rank.min(-1) < 1.0, np.argmin(rank, -1), S)
        # two UAVs deciding in the same slot take different sensors, the later its next open one
        B, U = decide.shape
        rows = np.flatnonzero(decide.reshape(-1))
        scores = np.full((len(rows), S + 1), -np.inf)
        r = rank.reshape(B * U, S)[rows].astype(np.float64)
        scores[:, :S] = np.where(r < 1.0, -r, -np.inf)
        flat = pick.reshape(-1).copy()
        flat[rows] = distinct_picks(flat[rows], scores, rows // U, S)
        pick = flat.reshape(B, U)
        chosen_ok = np.take_along_axis(allowed[..., :S], np.minimum(pick, S - 1)[..., None], -1)[..., 0]
        return np.where((pick < S) & ~chosen_ok, S, pick)


def distinct_picks(act: np.ndarray, scores: np.ndarray, env: np.ndarray, S: int) -> np.ndarray:
    """Two UAVs of one env deciding in the same slot never take the same sensor (they would fly on
    as a pair: at 16 UAVs the same peaks, but 226 separation violations without it, none with): in
    index order, a UAV whose pick a lower index already took takes its best remaining sensor by
    its scores (the charging area if none is left). `act`, `env`: per deciding row, in index
    order; scores (rows, S + 1), higher is better, forbidden targets at -inf: the network's
    logits, or the teacher's ranks negated."""
    act = act.copy()
    taken: dict[int, set[int]] = {}
    for i in range(len(act)):
        mine = taken.setdefault(int(env[i]), set())
        a = int(act[i])
        if a < S and a in mine:
            lg = scores[i].astype(np.float64).copy()
            lg[list(mine)] = -np.inf
            a = int(np.argmax(lg)) if np.isfinite(lg.max()) else S
            act[i] = a
        if a < S:
            mine.add(a)
    return act
