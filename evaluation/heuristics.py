"""Non-learned planners: the yardsticks a learned policy has to beat.

Both see the whole world state (every sensor's age and status, every battery), i.e. more than a
UAV's local observation, and both obey the shared energy rule (`fleet_brain.safety.EnergyGuard`):
leave for the charging area while the energy left still covers the way back plus a reserve,
recharge there, then resume. (`heuristic:lead` sees only the observation and keeps its own
observation-level version of the rule.)

- `GreedyPlanner`: each UAV flies to the sensor with the highest age-minus-travel-time among the
  sensors it can reach and still get back from; lower-index UAVs claim their targets first.
- `TourPlanner`: sensors are split into one angular wedge per UAV around the LBD site; each wedge
  is ordered as a closed tour (networkx Christofides + 2-opt) that the UAV flies cyclically.
- `CyclePlanner` (`heuristic:cycle`): the strongest planner, `planning.cycle` in the env.
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from fleet_brain.cycle_flight import CycleConfig, FleetController
from fleet_brain.safety import EnergyGuard, EnergyGuardConfig
from planning.cycle import plan_fleet
from policy_runtime.spec import PolicySpec
from world_model import BatchedEnv, StepResult

from .policy import heading_action

# the greedy and tour planners' setting of the shared energy rule (fleet_brain.safety)
PLANNER_GUARD = EnergyGuardConfig(reserve_fraction=0.06, resume_fraction=0.95, home_margin_m=15.0)


class _Planner:
    """Shared state and energy bookkeeping of the planners."""

    name = "heuristic"

    def __init__(self, rule: EnergyGuardConfig = PLANNER_GUARD):
        self.rule = rule.validate()

    def reset(self, env: BatchedEnv) -> None:
        m = env.model
        self.guard = EnergyGuard(self.rule, m)
        self.charging = np.zeros((env.num_envs, env.n_uav), dtype=bool)
        self.site_xy = self.guard.site_xy
        self.home_r = self.guard.home_r
        self.j_per_m = self.guard.j_per_m  # cruise energy per metre
        self.capacity = self.guard.capacity
        self.reserve_j = self.guard.reserve_j
        self.step_j = self.guard.step_j

    def _site(self, p: np.ndarray) -> np.ndarray:
        return self.site_xy[np.argmin(np.linalg.norm(self.site_xy - p, axis=1))]

    def _cost_home_j(self, pts: np.ndarray) -> np.ndarray:
        """Energy to fly from each point (..., 2) into the charging area."""
        return self.guard.home_cost_j(pts)

    def _update_mode(self, b: int, u: int, p: np.ndarray, energy_j: float) -> bool:
        """Charging/mission switch of the shared rule: go home while the trip back still leaves the reserve."""
        self.charging[b, u] = bool(self.guard.update(np.array(self.charging[b, u]), p, np.float64(energy_j)))
        return bool(self.charging[b, u])


class GreedyPlanner(_Planner):
    name = "heuristic:greedy"

    def __init__(self, rule: EnergyGuardConfig = PLANNER_GUARD, distance_weight: float = 2.0):
        super().__init__(rule)
        self.distance_weight = distance_weight
        # score = age - distance_weight * travel time; 2.0 was best of {0, 0.5, 1, 2, 4} on 4 layouts

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        w = env.world
        v = env.scenario.uav.speed_mps
        ok = env.model.sensor_operational(w)
        actions = np.zeros((env.num_envs, env.n_uav), dtype=np.int64)
        for b in range(env.num_envs):
            sens = w.sensor_pos_m[b]
            home_cost = self._cost_home_j(sens)
            free = ok[b].copy()
            for u in range(env.n_uav):
                if not w.uav_alive[b, u]:
                    continue
                p, e = w.uav_pos_m[b, u], float(w.uav_energy_j[b, u])
                dist = np.linalg.norm(sens - p, axis=1)
                score = w.sensor_age_s[b] - self.distance_weight * dist / v
                if self._update_mode(b, u, p, e):
                    site = self._site(p)
                    if np.linalg.norm(p - site) > self.home_r:
                        actions[b, u] = heading_action(site - p)
                        continue
                    cand = free & (np.linalg.norm(sens - site, axis=1) <= self.home_r)
                else:
                    cand = free & (dist * self.j_per_m + home_cost <= e - self.reserve_j - self.step_j)
                if not cand.any():
                    actions[b, u] = heading_action(self._site(p) - p)
                    continue
                t = int(np.argmax(np.where(cand, score, -np.inf)))
                free[t] = False
                actions[b, u] = heading_action(sens[t] - p)
        return actions


def _tour_length(order: list[int], pts: np.ndarray) -> float:
    return float(sum(np.linalg.norm(pts[a] - pts[b]) for a, b in zip(order, order[1:] + order[:1], strict=True)))


def _two_opt(order: list[int], pts: np.ndarray) -> list[int]:
    """Plain 2-opt on a closed tour (small tours: a dozen sensors)."""
    best = order[:]
    improved = True
    while improved:
        improved = False
        for i in range(1, len(best) - 1):
            for j in range(i + 1, len(best)):
                cand = best[:i] + best[i : j + 1][::-1] + best[j + 1 :]
                if _tour_length(cand, pts) < _tour_length(best, pts) - 1e-9:
                    best, improved = cand, True
    return best


def closed_tour(points_m: np.ndarray) -> list[int]:
    """Short closed tour through `points_m` (index 0 = depot), starting at the depot."""
    n = len(points_m)
    if n <= 3:
        return list(range(n))
    g = nx.complete_graph(n)
    for a, b in g.edges:
        g[a][b]["weight"] = float(np.linalg.norm(points_m[a] - points_m[b]))
    cycle = nx.approximation.traveling_salesman_problem(g, cycle=True, method=nx.approximation.christofides)
    order = list(dict.fromkeys(cycle))
    k = order.index(0)
    return _two_opt(order[k:] + order[:k], points_m)


class TourPlanner(_Planner):
    name = "heuristic:tour"

    def reset(self, env: BatchedEnv) -> None:
        super().reset(env)
        U = env.n_uav
        center = self.site_xy[0]
        self.tours: list[list[np.ndarray]] = []  # [b][u] -> sensor indices in visiting order
        for b in range(env.num_envs):
            sens = env.world.sensor_pos_m[b]
            ang = np.arctan2(sens[:, 1] - center[1], sens[:, 0] - center[0])
            order = np.argsort(ang, kind="stable")
            shares = np.array_split(order, U)
            tours = []
            for share in shares:
                pts = np.vstack([center[None], sens[share]])
                seq = closed_tour(pts)
                tours.append(np.array([share[i - 1] for i in seq if i > 0], dtype=np.int64))
            self.tours.append(tours)
        self.next = np.zeros((env.num_envs, U), dtype=np.int64)

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        w, m = env.world, env.model
        ok = m.sensor_operational(w)
        actions = np.zeros((env.num_envs, env.n_uav), dtype=np.int64)
        for b in range(env.num_envs):
            sens = w.sensor_pos_m[b]
            for u in range(env.n_uav):
                tour = self.tours[b][u]
                if not w.uav_alive[b, u] or len(tour) == 0:
                    continue
                p, e = w.uav_pos_m[b, u], float(w.uav_energy_j[b, u])
                # skip waypoints already collected (in range now) or out of service
                for _ in range(len(tour)):
                    s = tour[self.next[b, u] % len(tour)]
                    if ok[b, s] and np.linalg.norm(sens[s] - p) > m.comm_range_m:
                        break
                    self.next[b, u] += 1
                target = sens[tour[self.next[b, u] % len(tour)]]
                leg_j = np.linalg.norm(target - p) * self.j_per_m + float(self._cost_home_j(target))
                charging = self._update_mode(b, u, p, e)
                if not charging and leg_j > e - self.reserve_j - self.step_j:
                    self.charging[b, u] = charging = True
                if charging:
                    site = self._site(p)
                    inside_target = np.linalg.norm(target - site) <= self.home_r
                    goal = target if inside_target and np.linalg.norm(p - site) <= self.home_r else site
                    actions[b, u] = heading_action(goal - p)
                else:
                    actions[b, u] = heading_action(target - p)
        return actions


class LeadGreedy:
    """Greedy on the local observation only (layout v3 with `observation.stale_lead`): fly to the
    stale-block sensor with the highest age - travel_weight * travel time among those this UAV
    is the nearest to (lead > 0), else the stalest; head home while the energy left only covers
    the way back plus a reserve, charge to `resume_fraction`. Everything it uses is in the
    observation, so an actor can imitate it exactly (the warm start of training/imitation.py)."""

    name = "heuristic:lead"

    def __init__(self, travel_weight: float = 1.0, reserve_fraction: float = 0.08, resume_fraction: float = 0.95):
        self.travel_weight, self.reserve, self.resume = travel_weight, reserve_fraction, resume_fraction

    def reset(self, env: BatchedEnv) -> None:
        lay = env.layout
        if not lay.stale_lead or lay.stale_sensors < 1:
            raise ValueError("heuristic:lead needs observation.stale_lead = true and stale_sensors >= 1")
        names = {n: i for i, n in enumerate(lay.feature_names())}
        self.ix = names
        M = lay.stale_sensors
        self.cols = {
            f: np.array([names[f"stale{j}.{f}"] for j in range(M)]) for f in ("dx", "dy", "age", "dist", "present", "lead")
        }
        sc = env.scenario
        self.R, self.Rc, self.H = lay.area_radius_m, lay.charging_radius_m, lay.episode_slots * lay.slot_s
        self.v = sc.uav.speed_mps
        self.j_per_m = env.model.move_power_w / sc.uav.speed_mps / sc.uav.capacity_j  # capacity fraction per metre
        self.charging = np.zeros((env.num_envs, env.n_uav), dtype=bool)

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        return self.act_on(res.obs)

    def act_on(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, U) from observations (B, U, D) alone."""
        ix, c = self.ix, self.cols
        energy = obs[..., ix["own.energy"]]
        inside = obs[..., ix["charge.inside"]] > 0
        home_m = np.maximum(obs[..., ix["charge.boundary_dist"]], 0.0) * self.Rc
        need = home_m * self.j_per_m + self.reserve
        self.charging = np.where(self.charging, ~(inside & (energy >= self.resume)), energy <= need + 0.02)
        score = obs[..., c["age"]] * self.H - self.travel_weight * obs[..., c["dist"]] * 2 * self.R / self.v
        score = np.where(obs[..., c["lead"]] > 0, score, score - 1e4)  # mine first
        score = np.where(obs[..., c["present"]] > 0, score, -np.inf)
        best = np.argmax(score, axis=-1)
        to_sensor = np.stack([np.take_along_axis(obs[..., c[f]], best[..., None], -1)[..., 0] for f in ("dx", "dy")], -1)
        to_site = np.stack([obs[..., ix["charge.site_dx"]], obs[..., ix["charge.site_dy"]]], -1)
        if "hint.dx" in ix:  # the encoder's hint is this very choice (same score): use it as is
            to_sensor = np.stack([obs[..., ix["hint.dx"]], obs[..., ix["hint.dy"]]], -1)
        target = np.where(self.charging[..., None] | ~np.isfinite(score.max(-1))[..., None], to_site, to_sensor)
        return heading_action(target)


class CyclePlanner:
    """The shared-cycle planner of `planning.cycle` in the env: one plan per env copy (from the
    layout and the start positions alone), then each UAV's compass move from its own position,
    battery and the slot, exactly as a policy runtime flying `heuristic:cycle` computes it."""

    name = "heuristic:cycle"

    def __init__(self, cfg: CycleConfig = CycleConfig()):
        self.cfg = cfg.validate()
        self.plans: list = []
        self._cache: dict = {}  # (scenario, layout, starts) -> plan: episodes of one layout plan once

    def reset(self, env: BatchedEnv) -> None:
        w = env.world
        self.controllers = []
        self.plans = []
        for b in range(env.num_envs):
            key = (env.scenario, w.sensor_pos_m[b].tobytes(), w.uav_pos_m[b].tobytes())
            if key not in self._cache:
                self._cache[key] = plan_fleet(env.scenario, w.sensor_pos_m[b], w.uav_pos_m[b], self.cfg)
            plan = self._cache[key]
            self.plans.append(plan)
            self.controllers.append(FleetController(plan, env.model, w.uav_pos_m[b].copy(), self.cfg))

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        w = env.world
        actions = np.zeros((env.num_envs, env.n_uav), dtype=np.int64)
        for b, ctl in enumerate(self.controllers):
            for u in range(env.n_uav):
                if w.uav_alive[b, u]:
                    actions[b, u] = ctl.act_one(u, w.uav_pos_m[b, u], float(w.uav_energy_j[b, u]), int(w.slot[b]))
        return actions


def TourTargets():
    """`heuristic:tour-targets`: the fleet policy's imitation teacher (`fleet_brain.teacher.TourTeacher`)
    flown through the same target-level driver as the learned fleet policy, on the tour the
    shipped artifact flies (`targets.tour = best`; it trains on the TSPN tour)."""
    from fleet_brain.teacher import TEACHER_POLICY, TEACHER_TARGETS

    from .fleet_policy import teacher_policy

    p = teacher_policy(TEACHER_TARGETS)
    p.name = TEACHER_POLICY
    return p


HEURISTICS = {
    "greedy": GreedyPlanner,
    "tour": TourPlanner,
    "lead": LeadGreedy,
    "cycle": CyclePlanner,
    "tour-targets": TourTargets,
}


def make_heuristic(name: str):
    key = PolicySpec.parse(name).heuristic or name
    if key not in HEURISTICS:
        raise ValueError(f"unknown heuristic {name!r}: choose one of {', '.join('heuristic:' + k for k in HEURISTICS)}")
    return HEURISTICS[key]()
