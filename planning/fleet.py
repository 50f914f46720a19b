"""The frame of the target-level fleet policy: who decides, what they see, where they fly.

`FleetDriver` turns a chooser (the learned network, or the tour teacher below) into a slot-level
controller of B envs x U UAVs: each slot it updates the targets (`planning.targets`), encodes the
deciding UAVs' entity tokens (`world_model.entities`), asks the chooser for their new targets and
returns the compass moves. The driver is torch-free, so the evaluation, the training rollouts
and the policy runtime (B = 1, one UAV's decisions) use the same code.

`TourTeacher` is the non-learned chooser used to warm-start the network by imitation: all UAVs
share one tour of the sensors, join it at their entries and take the next open sensor on it that
no teammate is heading to; one they cannot afford sends them to charge first.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from world_model.entities import SENSOR_FEATURES, encode_entities, tour_positions

from .targets import TargetConfig, TargetLayer
from .tspn import cycle_length_m, tspn_cycle

_RANK = SENSOR_FEATURES.index("tour_rank")


@dataclass(frozen=True)
class WorldRanges:
    """The worlds one artifact is trained for (and, in its manifest, supports)."""

    uavs: tuple[int, int] = (2, 8)
    """Fleet sizes, inclusive."""
    sensors: tuple[int, int] = (30, 100)
    """Sensor counts, inclusive."""
    area_radius_m: tuple[float, float] = (400.0, 700.0)
    """Flight-area radius (the charging radius keeps the scenario's ratio to it)."""
    eta_le: tuple[float, float] = (0.10, 0.25)
    """Laser efficiency."""
    spread_fraction: float = 0.5
    """Share of episodes whose UAVs start anywhere in the area (the rest near the LBD site)."""
    position_noise_m: tuple[float, float] = (0.0, 3.0)
    """Sigma of the position noise in the observations (the truth flies)."""

    def validate(self) -> "WorldRanges":
        for name in ("uavs", "sensors", "area_radius_m", "eta_le", "position_noise_m"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi):
                raise ValueError(f"ranges.{name} = {(lo, hi)}: need 0 <= low <= high")
        if self.uavs[0] < 1 or self.sensors[0] < 1:
            raise ValueError("ranges: need at least one UAV and one sensor")
        if not 0 <= self.spread_fraction <= 1:
            raise ValueError(f"ranges.spread_fraction = {self.spread_fraction}: must lie in [0, 1]")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldRanges":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ranges: unknown keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}).validate()

    def check(self, scenario, what: str = "policy") -> None:
        """Refuse a scenario outside the ranges, naming the field."""
        for field, value, (lo, hi) in (("uav.count", scenario.uav.count, self.uavs),
                                       ("sensors.count", scenario.sensors.count, self.sensors),
                                       ("area.radius_m", scenario.area.radius_m, self.area_radius_m),
                                       ("laser.efficiency", scenario.laser.efficiency, self.eta_le)):
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise ValueError(f"{field} = {value:g} is outside what the {what} was trained for "
                                 f"({lo:g}..{hi:g})")


class Chooser(Protocol):
    def reset(self, driver: "FleetDriver") -> None:
        """Called at the start of an episode."""

    def choose(self, driver: "FleetDriver", tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        """(B, U) targets in [0, S] for the deciding UAVs (others are ignored)."""


class FleetDriver:
    """Target-level control of B envs x U UAVs of one scenario."""

    def __init__(self, model, num_envs: int, cfg: TargetConfig = TargetConfig()):
        self.model, self.cfg = model, cfg
        self.layer = TargetLayer(model, num_envs, cfg)
        self.B, self.U, self.S = num_envs, model.n_uav, model.n_sensor
        g = self.layer.guard
        self.geometry = dict(center_m=model.center_m, area_radius_m=model.scenario.area.radius_m,
                             site_xy_m=g.site_xy, home_radius_m=g.home_r, capacity_j=model.scenario.uav.capacity_j,
                             episode_slots=model.scenario.time.episode_slots)

    def reset(self, sensor_pos_m: np.ndarray, chooser: Chooser, start_pos_m: np.ndarray) -> None:
        """New episode on these layouts (B, S, 2) from these start positions (B, U, 2): the shared
        tours, each UAV's entry sensor on its tour, fresh targets."""
        sensor_pos_m = np.asarray(sensor_pos_m, dtype=np.float64)
        start_pos_m = np.asarray(start_pos_m, dtype=np.float64)
        if sensor_pos_m.shape != (self.B, self.S, 2):
            raise ValueError(f"sensor_pos_m has shape {sensor_pos_m.shape}, expected ({self.B}, {self.S}, 2)")
        if start_pos_m.shape != (self.B, self.U, 2):
            raise ValueError(f"start_pos_m has shape {start_pos_m.shape}, expected ({self.B}, {self.U}, 2)")
        self.tour_pos = np.empty((self.B, self.S))
        self.tour_len_m = np.empty(self.B)
        goal = np.empty((self.B, self.S, 2))
        self.entry_sensor = np.empty((self.B, self.U), dtype=np.int64)
        cache: dict[bytes, tuple] = {}
        radius = np.full(self.S, max(self.model.comm_range_m - self.cfg.touch_margin_m, 0.5))
        area_r = self.model.scenario.area.radius_m - self.cfg.area_margin_m
        for b in range(self.B):
            key = sensor_pos_m[b].tobytes() + start_pos_m[b].tobytes()
            if key not in cache and self.cfg.tour == "cycle":
                planned = _plan_tour(self.model, sensor_pos_m[b], start_pos_m[b], self.cfg.touch_margin_m)
                if planned is not None:        # None: no feasible plan, the TSPN tour stands in
                    cache[key] = planned
            if key not in cache:
                rel = sensor_pos_m[b] - self.model.center_m
                order, pts = tspn_cycle(rel, radius, area_r, rounds=self.cfg.tour_rounds, runs=self.cfg.tour_runs)
                touch = np.empty((self.S, 2))
                touch[order] = pts + self.model.center_m
                cache[key] = (tour_positions(order, touch), cycle_length_m(pts), touch,
                              self._entries(order, pts + self.model.center_m, sensor_pos_m[b], start_pos_m[b]))
            self.tour_pos[b], self.tour_len_m[b], goal[b], self.entry_sensor[b] = cache[key]
        self.layer.reset(goal)
        self.chooser = chooser
        chooser.reset(self)

    def _entries(self, order: np.ndarray, touch_m: np.ndarray, sensor_pos_m: np.ndarray,
                 start_pos_m: np.ndarray) -> np.ndarray:
        """(U,) the sensor each UAV joins the tour at: the join formula of the cycle planner
        (`planning.cycle.design_entries`) on the tour's touch points, from the start positions."""
        from .cycle import CycleConfig, design_entries
        top, (_, _, seg, _), _ = design_entries(touch_m, start_pos_m, self.model, sensor_pos_m,
                                                CycleConfig(top_formula=8), top=1)
        if not top:     # no finite fixed point (tiny tours): spread the UAVs evenly along the tour
            return order[(np.arange(self.U) * len(order)) // self.U]
        return order[(seg[top[0][2]] + 1) % len(order)]

    def tokens(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, allowed) -> dict:
        """Entity tokens of every UAV (the runtime passes its estimates of the fleet)."""
        L = self.layer
        t = L.target
        tgt_sensor = np.where((t >= 0) & (t < self.S), t, -1)
        tgt_pos = L.goals(pos_m, sensor_pos_m)
        tgt_pos = np.where((t >= 0)[..., None], tgt_pos, pos_m)
        return encode_entities(uav_pos_m=pos_m, uav_energy_j=energy_j, uav_alive=alive, slot=slot,
                               sensor_pos_m=sensor_pos_m, sensor_age_s=sensor_age_s, sensor_ok=sensor_ok,
                               tour_pos=self.tour_pos, tour_len_m=self.tour_len_m, last_sensor=L.last_sensor,
                               target_pos_m=tgt_pos,
                               target_sensor=tgt_sensor, charging=L.charging,
                               spare_j=L.guard.spare_j(pos_m, energy_j), allowed=allowed[..., :self.S],
                               entry_sensor=np.where(L.last_sensor < 0, self.entry_sensor, -1),
                               open_mask=self.open_mask(pos_m, sensor_pos_m, sensor_ok, allowed),
                               **self.geometry)

    def open_mask(self, pos_m, sensor_pos_m, sensor_ok, allowed) -> np.ndarray:
        """(B, U, S) sensors worth flying to, energy aside: operational and not yet in reach; while
        the guard holds a UAV, what it allows."""
        L = self.layer
        dist = np.linalg.norm(sensor_pos_m[:, None, :, :] - pos_m[:, :, None, :], axis=-1)
        free = sensor_ok[:, None, :] & (dist > L.reach_m)
        return np.where(L.charging[..., None], allowed[..., :self.S], free | allowed[..., :self.S])

    def step(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok,
             seen_pos_m=None) -> np.ndarray:
        """(B, U) compass moves for this slot. `seen_pos_m` (B, U, 2): the positions the UAVs'
        observations are encoded from (noisy estimates); the truth flies the moves."""
        L = self.layer
        seen = pos_m if seen_pos_m is None else seen_pos_m
        decide, allowed = L.decide_mask(pos_m, energy_j, alive, sensor_pos_m, sensor_age_s, sensor_ok)
        self.last_decide, self.last_allowed = decide, allowed
        if decide.any():
            tok = self.tokens(seen, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, allowed)
            self.last_tokens = tok
            chosen = self.chooser.choose(self, tok, allowed, decide)
            chosen = np.where(decide, chosen, 0)
            ok = np.take_along_axis(allowed, chosen[..., None], axis=-1)[..., 0]
            chosen = np.where(ok, chosen, L.charge)      # a forbidden choice becomes the charging area
            L.set_targets(decide, chosen)
        return L.moves(pos_m, sensor_pos_m, slot)


_PLAN_CACHE: dict[bytes, tuple] = {}


def _plan_tour(model, sensor_pos_m: np.ndarray, start_pos_m: np.ndarray, touch_margin_m: float) -> tuple | None:
    """The tour of `heuristic:cycle`'s plan: each sensor at the first point of the plan's cycle
    inside its disc (shrunk by the margin), in that order; each UAV's entry is the first sensor
    after its entry point. Cached per (scenario, layout, start), so a runtime's warm-up pays for it."""
    from .cycle import InfeasiblePlan, _arc_table, plan_fleet
    key = (repr(model.scenario.to_dict()).encode() + sensor_pos_m.tobytes() + start_pos_m.tobytes()
           + np.float64(touch_margin_m).tobytes())
    if key in _PLAN_CACHE:
        return _PLAN_CACHE[key]
    try:
        plan = plan_fleet(model.scenario, sensor_pos_m, start_pos_m)
    except InfeasiblePlan:
        _PLAN_CACHE[key] = None
        return None
    arc, pts, _, L = _arc_table(plan.cycle_m, 1.0)
    reach = max(model.comm_range_m - touch_margin_m + 0.5, 0.5)
    inside = np.linalg.norm(pts[:, None, :] - sensor_pos_m[None], axis=-1) <= reach       # (M, S)
    missing = ~inside.any(axis=0)
    first = np.argmax(inside, axis=0)
    # a sensor the plan does not pass (a faulty one): at its nearest point of the cycle
    near = np.argmin(np.linalg.norm(pts[:, None, :] - sensor_pos_m[None], axis=-1), axis=0)
    first = np.where(missing, near, first)
    S = len(sensor_pos_m)
    order = np.lexsort((np.arange(S), arc[first]))
    frac = np.empty(S)
    frac[order] = (arc[first][order] + 0.01 * np.arange(S)) / (L + 0.01 * S)
    goal = np.where(missing[:, None], sensor_pos_m, pts[first])
    entry_arc = np.array([arc[int(np.argmin(np.linalg.norm(pts - e, axis=1)))] for e in plan.entries_m]) / L
    entries = np.array([int(np.argmin((frac - a) % 1.0)) for a in entry_arc], dtype=np.int64)
    out = (frac, float(L), goal, entries)
    _PLAN_CACHE[key] = out
    return out


class TourTeacher:
    """Shared-tour chooser: the next open sensor on the tour that no teammate is heading to."""

    def reset(self, driver: FleetDriver) -> None:
        pass

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        S, U = driver.S, driver.U
        s = tokens["sensors"]
        rank = s[..., _RANK]
        ok = allowed[..., :S]
        # the next open, unclaimed sensor on the tour (rank 0); if the battery cannot afford it, charge
        # first (the UAV keeps its place on the tour instead of skipping ahead of its teammates)
        pick = np.where(rank.min(-1) < 1.0, np.argmin(rank, -1), S)
        for u in range(1, U):               # two UAVs deciding in the same slot take different sensors
            for v in range(u):
                same = decide[:, u] & decide[:, v] & (pick[:, u] == pick[:, v]) & (pick[:, u] < S)
                if same.any():
                    r = rank[:, u].copy()
                    r[np.arange(driver.B), pick[:, v]] = 2.0
                    nxt = np.where(r.min(-1) < 1.0, np.argmin(r, -1), S)
                    pick[:, u] = np.where(same, nxt, pick[:, u])
        chosen_ok = np.take_along_axis(ok, np.minimum(pick, S - 1)[..., None], -1)[..., 0]
        pick = np.where((pick < S) & ~chosen_ok, S, pick)
        return pick

