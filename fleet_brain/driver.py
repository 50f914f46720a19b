"""The frame of the target-level fleet policy: who decides, what they see, where they fly.

`FleetDriver` turns a chooser (the learned network, or the tour teacher of `fleet_brain.teacher`)
into a slot-level controller of B envs x U UAVs: each slot it updates the targets (`fleet_brain.targets`), encodes the
deciding UAVs' entity tokens (`world_model.entities`), asks the chooser for their new targets and
returns the compass moves. The driver is torch-free, so the evaluation, the training rollouts
and the policy runtime (B = 1, one UAV's decisions) use the same code.

`FleetTour` is the fleet's shared tour of a layout; the driver flies the one it is given: planned by
the tour search (`planning.tours`, off the vehicle or at a runtime's start) or read from a plan
file (`fleet_brain.plan_file`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from world_model.entities import EntityInputs, encode_entities, encode_tour_rank

from .respace import respace
from .targets import TargetConfig, TargetLayer

WAIT_ANYWHERE_FRACTION = 0.5
"""A re-spacing wait is spent where the UAV is if this much of its battery is left after it, else
inside the charging area (`FleetDriver.respace`)."""


class Chooser(Protocol):
    """Picks the deciding UAVs' targets from their entity tokens. A chooser that reads nothing but
    the tokens' `tour_rank` column (the tour teacher) says so with a class attribute
    `reads = "tour_rank"`: the driver then hands it {"tour_rank": (B, U, S)} alone, the very column."""

    def reset(self, driver: FleetDriver) -> None:
        """Called at the start of an episode."""

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        """(B, U) targets in [0, S] for the deciding UAVs (others are ignored)."""


class Replanner(Protocol):
    """Plans a new tour for a fleet that lost a UAV, from the state it is in
    (`planning.replan.TourReplanner`; the searches stay out of what flies, which knows only this)."""

    def __call__(
        self,
        model,
        sensor_pos_m: np.ndarray,
        pos_m: np.ndarray,
        energy_j: np.ndarray,
        age_s: np.ndarray,
        sensor_ok: np.ndarray,
        slots_left: int,
    ) -> FleetTour | None:
        """The survivors' tour (entries (n,) in the order of `pos_m` (n, 2)), or None: re-space on the old one."""


class FleetDriver:
    """Target-level control of B envs x U UAVs of one scenario. With a `replanner`, survivors of a
    loss take the tour it plans from the state (positions, batteries, ages) instead of re-spacing
    on the old one."""

    def __init__(self, model, num_envs: int, cfg: TargetConfig = TargetConfig(), replanner: Replanner | None = None):
        self.model, self.cfg, self.replanner = model, cfg, replanner
        self.layer = TargetLayer(model, num_envs, cfg)
        self.B, self.U, self.S = num_envs, model.n_uav, model.n_sensor
        self.confirm_served = False  # a runtime on estimates waits for the age table (`TargetLayer.decide_mask`)
        self.respaced = 0  # re-spacings in this episode (env copies x changes of the fleet)
        self.replanned = 0  # new tours after a loss in this episode (env copies x losses)
        self.last_tokens: dict = {}  # the tokens the chooser was last given (of the UAVs deciding then)
        g = self.layer.guard
        self.geometry = dict(
            center_m=model.center_m,
            area_radius_m=model.scenario.area.radius_m,
            site_xy_m=g.site_xy,
            home_radius_m=g.home_r,
            capacity_j=model.scenario.uav.capacity_j,
            episode_slots=model.scenario.time.episode_slots,
        )

    def reset_tours(self, tours: list[FleetTour], chooser: Chooser) -> None:
        """New episode with one tour per env copy (`planning.tours.layout_tours` plans them for
        layouts; a runtime has its mission's): each UAV's entry sensor on its tour, fresh targets."""
        if len(tours) != self.B:
            raise ValueError(f"{len(tours)} tours for {self.B} env copies")
        for b, t in enumerate(tours):
            if t.tour_pos.shape != (self.S,) or t.goal_m.shape != (self.S, 2) or t.entries.shape != (self.U,):
                raise ValueError(
                    f"tour {b} is of {len(t.tour_pos)} sensors and {len(t.entries)} UAVs, the driver's scenario has "
                    f"{self.S} and {self.U}"
                )
        self.tour_pos = np.stack([t.tour_pos for t in tours])
        self.tour_len_m = np.array([t.length_m for t in tours])
        self.entry_sensor = np.stack([t.entries for t in tours]).astype(np.int64)
        S = self.S
        self.layer.reset(
            np.stack([t.goal_m for t in tours]),
            _stack_paths([t.via_m for t in tours], S),
            np.stack([np.full(S, -1) if t.via_from is None else t.via_from for t in tours]),
            _stack_paths([t.entry_via_m for t in tours], self.U),
        )
        self.layer.start_join(self.entry_sensor)
        self.alive_was: np.ndarray | None = None  # (B, U) the fleet at the last step
        self.gone = np.zeros((self.B, self.U), dtype=bool)  # left the fleet after the start
        self.respaced = self.replanned = 0
        self.chooser = chooser
        chooser.reset(self)

    def tokens(
        self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, allowed, rows: np.ndarray | None = None
    ) -> dict:
        """Entity tokens of every UAV (the runtime passes its estimates of the fleet); with `rows`,
        of those UAVs only (zeros elsewhere: `encode_entities`)."""
        L = self.layer
        t = L.target
        tgt_sensor = np.where((t >= 0) & (t < self.S), t, -1)
        tgt_pos = L.goals(pos_m, sensor_pos_m)
        tgt_pos = np.where((t >= 0)[..., None], tgt_pos, pos_m)
        inputs = EntityInputs(
            uav_pos_m=pos_m,
            uav_energy_j=energy_j,
            uav_alive=alive,
            slot=slot,
            sensor_pos_m=sensor_pos_m,
            sensor_age_s=sensor_age_s,
            sensor_ok=sensor_ok,
            tour_pos=self.tour_pos,
            tour_len_m=self.tour_len_m,
            last_sensor=L.last_sensor,
            target_pos_m=tgt_pos,
            target_sensor=tgt_sensor,
            charging=L.charging,
            spare_j=L.guard.spare_j(pos_m, energy_j),
            allowed=allowed[..., : self.S],
            entry_sensor=np.where(L.last_sensor < 0, self.entry_sensor, -1),
            open_mask=self.open_mask(pos_m, sensor_pos_m, sensor_ok, allowed),
            **self.geometry,
        )
        return encode_entities(inputs, rows=rows)

    def tour_rank(self, pos_m, sensor_pos_m, sensor_ok, allowed, rows: np.ndarray | None = None) -> np.ndarray:
        """The `tour_rank` column of `tokens` alone (B, U, S), from the same inputs."""
        L = self.layer
        entry = np.where(L.last_sensor < 0, self.entry_sensor, -1)
        mask = self.open_mask(pos_m, sensor_pos_m, sensor_ok, allowed)
        return encode_tour_rank(pos_m, sensor_pos_m, self.tour_pos, L.last_sensor, entry, mask, rows=rows)

    def open_mask(self, pos_m, sensor_pos_m, sensor_ok, allowed) -> np.ndarray:
        """(B, U, S) sensors worth flying to, energy aside: operational and not yet in reach; while
        the guard holds a UAV, what it allows."""
        L = self.layer
        dist = np.linalg.norm(sensor_pos_m[:, None, :, :] - pos_m[:, :, None, :], axis=-1)
        free = sensor_ok[:, None, :] & (dist > L.reach_m)
        return np.where(L.charging[..., None], allowed[..., : self.S], free | allowed[..., : self.S])

    def step(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, seen_pos_m=None) -> np.ndarray:
        """(B, U) compass moves for this slot. `seen_pos_m` (B, U, 2): the positions the UAVs'
        observations are encoded from (noisy estimates); the truth flies the moves."""
        L = self.layer
        seen = pos_m if seen_pos_m is None else seen_pos_m
        self._follow_fleet(seen, energy_j, np.asarray(alive, dtype=bool), slot, sensor_pos_m, sensor_age_s, sensor_ok)
        decide, allowed = L.decide_mask(
            pos_m, energy_j, alive, sensor_pos_m, sensor_age_s, sensor_ok, confirm_served=self.confirm_served
        )
        self.last_decide, self.last_allowed = decide, allowed
        if decide.any():
            # the tokens of the UAVs deciding in some env copy: every chooser reads only theirs
            rows = np.flatnonzero(decide.any(axis=0))
            if getattr(self.chooser, "reads", "tokens") == "tour_rank":
                tok = {"tour_rank": self.tour_rank(seen, sensor_pos_m, sensor_ok, allowed, rows=rows)}
            else:
                tok = self.tokens(seen, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok, allowed, rows=rows)
            self.last_tokens = tok  # (a runtime's decision log compares its chooser with the tour rule)
            chosen = self.chooser.choose(self, tok, allowed, decide)
            chosen = np.where(decide, chosen, 0)
            ok = np.take_along_axis(allowed, chosen[..., None], axis=-1)[..., 0]
            chosen = np.where(ok, chosen, L.charge)  # a forbidden choice becomes the charging area
            L.set_targets(decide, chosen)
        return L.moves(pos_m, sensor_pos_m, slot)

    def replica(self, chooser: Chooser) -> FleetDriver:
        """A copy of this driver's state that chooses with `chooser` and has no replanner: what a
        re-plan helper flies ahead from the state of a loss (`fleet_brain.replan_frames.Ahead`)."""
        keep = self.replanner, self.chooser, self.last_tokens
        self.replanner, self.chooser, self.last_tokens = None, chooser, {}
        try:
            return copy.deepcopy(self)
        finally:
            self.replanner, self.chooser, self.last_tokens = keep

    def replan_requests(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok) -> dict[int, tuple]:
        """What the next `step` with these inputs asks its replanner, by env copy: the copies that
        lost a UAV since the last step, each with the `Replanner`'s arguments after the model (the
        survivors' rows). Empty without a replanner, with the re-plan off, or without a loss. A
        runtime asks its helper process for these ahead of the step (`policy_runtime.fleet_runtime`)."""
        if self.alive_was is None or self.replanner is None or not self.cfg.replan_after_loss:
            return {}
        alive = np.asarray(alive, dtype=bool)
        lost = self.alive_was & ~alive
        slots = np.broadcast_to(np.asarray(slot), (self.B,))
        T = self.model.scenario.time.episode_slots
        out = {}
        for i in np.flatnonzero(lost.any(axis=1)):
            b = int(i)
            surv = np.flatnonzero(alive[b])
            left = T - int(slots[b])
            if len(surv) and left > 0:
                out[b] = (sensor_pos_m[b], pos_m[b, surv], energy_j[b, surv], sensor_age_s[b], sensor_ok[b], left)
        return out

    def _follow_fleet(self, pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok) -> None:
        """In every env copy whose fleet changed since the last step: after a loss, the survivors
        take the replanner's tour if there is one; otherwise (and when a UAV lost before is back)
        they re-space on the tour (`fleet_brain.respace`). (A teammate first heard from is no
        change: the runtime's replica begins with the teammates it has not heard yet.)"""
        if self.alive_was is not None:
            asks = self.replan_requests(pos_m, energy_j, alive, slot, sensor_pos_m, sensor_age_s, sensor_ok)
            lost = self.alive_was & ~alive
            changed = lost | (self.gone & alive)
            self.gone |= lost
            self.gone &= ~alive
            for i in np.flatnonzero(changed.any(axis=1)):
                b = int(i)
                tour = None
                if b in asks and self.replanner is not None:
                    tour = self.replanner(self.model, *asks[b])
                if tour is not None:
                    self.adopt_tour(b, tour, pos_m[b], energy_j[b], alive[b], sensor_age_s[b], sensor_ok[b])
                else:
                    self.respace(b, pos_m[b], energy_j[b], alive[b], sensor_age_s[b], sensor_ok[b])
        self.alive_was = alive.copy()

    def adopt_tour(self, b: int, tour: FleetTour, pos_m, energy_j, alive, sensor_age_s, sensor_ok) -> None:
        """Env copy b's survivors (`alive`) fly a re-plan's `tour` from now on (`retour`), re-spaced
        on it too with `respace_after_replan`."""
        self.retour(b, np.flatnonzero(alive), tour)
        if self.cfg.respace_after_replan:
            self.respace(b, pos_m, energy_j, alive, sensor_age_s, sensor_ok)

    def retour(self, b: int, surv: np.ndarray, tour: FleetTour) -> None:
        """Env copy b's survivors `surv` (n,) fly `tour` from now on, each joining at its entry."""
        if tour.tour_pos.shape != (self.S,) or tour.entries.shape != (len(surv),):
            raise ValueError(
                f"replanned tour of {len(tour.tour_pos)} sensors and {len(tour.entries)} entries for {len(surv)} survivors"
            )
        self.tour_pos[b], self.tour_len_m[b] = tour.tour_pos, tour.length_m
        self.entry_sensor[b, surv] = tour.entries
        self.layer.retour(b, surv, tour.goal_m, tour.via_m, tour.via_from, tour.entry_via_m, tour.entries)
        self.replanned += 1

    def respace(self, b: int, pos_m, energy_j, alive, sensor_age_s, sensor_ok) -> None:
        """Even out the gaps between env copy b's survivors on the tour (`fleet_brain.respace`): each
        waits for its share, then flies on to the sensor it was heading for. It waits where it is
        if its battery stays at `WAIT_ANYWHERE_FRACTION` or more after the wait, else once it is
        inside the charging area. One the guard holds at home does not wait (its place is the
        sensor after its last one)."""
        L, S = self.layer, self.S
        if L.goal_m is None:  # (reset_tours always gives the tour's goals)
            raise RuntimeError("re-spacing needs the tour's goal points: reset_tours first")
        surv = np.flatnonzero(alive)
        by_tour = np.argsort(self.tour_pos[b], kind="stable")
        at = np.empty(S, dtype=np.int64)
        at[by_tour] = np.arange(S)
        t, last = L.target[b, surv], L.last_sensor[b, surv]
        ref = np.where(last >= 0, last, self.entry_sensor[b, surv])
        place = np.where((t >= 0) & (t < S), t, by_tour[(at[ref] + 1) % S])
        wait_s = respace(
            self.tour_pos[b],
            float(self.tour_len_m[b]),
            L.goal_m[b],
            pos_m[surv],
            place,
            sensor_age_s,
            sensor_ok,
            self.model.scenario.uav.speed_mps,
        )
        slots = np.where(L.charging[b, surv], 0, np.rint(wait_s / L.slot_s).astype(np.int64))
        L.hold[b, surv] = slots
        after_j = energy_j[surv] - slots * L.guard.step_j
        L.hold_anywhere[b, surv] = after_j >= WAIT_ANYWHERE_FRACTION * self.model.scenario.uav.capacity_j
        self.respaced += 1


@dataclass(frozen=True)
class FleetTour:
    """The fleet's shared tour of one layout and where each UAV joins it."""

    tour_pos: np.ndarray  # (S,) arc fraction in [0, 1) of each sensor along the tour
    length_m: float  # tour length
    goal_m: np.ndarray  # (S, 2) the point each sensor is flown at (inside its disc)
    entries: np.ndarray  # (U,) the sensor each UAV joins the tour at
    source: str = ""  # which candidate it is
    via_m: np.ndarray | None = None  # (S, K, 2) points flown through to reach a sensor, NaN-padded
    via_from: np.ndarray | None = None  # (S,) the predecessor sensor the via points apply after
    entry_via_m: np.ndarray | None = None  # (U, K, 2) each UAV's way onto the tour, NaN-padded


def entry_progress(
    tour: FleetTour, start_pos_m: np.ndarray, pos_m: np.ndarray, tol_m: float, max_arc_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which UAVs are still on their way onto the tour, and how far along it they are.

    UAV u's way is the polyline from its start position through its entry route (`entry_via_m[u]`,
    if any) to its entry sensor's touch point. A UAV within `tol_m` of that polyline, at most
    `max_arc_m` along it (the distance it can have flown since the mission began), is on its way:
    it has not begun (at its start: a late or ground start) or is flying its join. Returns
    (on_way (U,) bool, next_via (U,) int: the first point of its entry route not yet passed; the
    number of route points once it is on the last leg, to the entry sensor)."""
    start_pos_m, pos_m = np.asarray(start_pos_m, dtype=np.float64), np.asarray(pos_m, dtype=np.float64)
    U = len(start_pos_m)
    on_way = np.zeros(U, dtype=bool)
    next_via = np.zeros(U, dtype=np.int64)
    for u in range(U):
        via = np.empty((0, 2)) if tour.entry_via_m is None else np.asarray(tour.entry_via_m[u], dtype=np.float64)
        via = via[np.isfinite(via).all(axis=1)]
        pts = np.vstack([start_pos_m[u][None], via, tour.goal_m[int(tour.entries[u])][None]])
        a, b = pts[:-1], pts[1:]
        ab = b - a
        seg_len = np.hypot(ab[:, 0], ab[:, 1])
        f = np.clip(np.einsum("ij,ij->i", pos_m[u] - a, ab) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        d = np.hypot(*(a + f[:, None] * ab - pos_m[u]).T)
        i = int(np.argmin(d))  # the first of equally near legs: at the start, the first leg
        arc = float(seg_len[:i].sum() + f[i] * seg_len[i])
        on_way[u] = d[i] <= tol_m and arc <= max_arc_m + tol_m
        next_via[u] = i
    return on_way, next_via


def _stack_paths(paths: list, n: int) -> np.ndarray:
    """Per-tour (n, K_i, 2) paths (or None) as one (B, n, max K, 2) NaN-padded array."""
    paths = [np.full((n, 1, 2), np.nan) if p is None else np.asarray(p, dtype=np.float64).reshape(n, -1, 2) for p in paths]
    K = max(p.shape[1] for p in paths)
    out = np.full((len(paths), n, K, 2), np.nan)
    for b, p in enumerate(paths):
        out[b, :, : p.shape[1]] = p
    return out
