"""The brain that flies the learned fleet policy (a `.lbdpolicy` of kind "fleet") or its tour teacher.

The fleet policy decides at the level of targets (`fleet_brain.targets`): a UAV picks a sensor or
the charging area and flies there over several slots. Its tokens hold the teammates' targets and
places on the shared tour, so a runtime keeps a replica of the whole fleet's target state:
`fleet_brain.driver.FleetDriver` over its picture of the fleet (its own filtered state, the
teammates' reports, the fleet's age table), with every UAV's decisions taken by the same actor on
the same picture. In a lockstep session that picture equals the env's state, so the replica is the
env's driver and the runtime's own moves are the evaluation's, bit for bit. The shared tour and
the entries are computed from the scenario's layout and start positions, as in the evaluation:
by the runtime at its start with the planner its caller hands it (`fleet_brain.mission`; seconds,
with numba), or once off the vehicle (`lbdsil plan`, a `fleet_brain.plan_file`) and given to every
runtime (`tour`, `lbdsil runtime --plan`), which then plans nothing and needs no numba.

Commands are the move rule's per-slot compass waypoints, as for the other runtimes (lockstep
parity needs them), or with `RuntimeConfig.waypoints = "target"` the target itself as one guided
waypoint, which the autopilot flies straight.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from fleet_brain.driver import FleetDriver, FleetTour, entry_progress
from fleet_brain.mission import MissionPlanner, no_plan_error
from fleet_brain.targets import DECIDE_CAUSES
from fleet_brain.teacher import TEACHER_POLICY, TEACHER_TARGETS, TourTeacher
from world_model import Scenario, jit
from world_model.physics import inside_area

from .fleet_artifact import ArtifactChooser, FleetArtifact
from .fleet_replan import LossReplan, _PendingReplan
from .replan_helper import ReplanHelper
from .runtime import Command, PolicyRuntime, RuntimeConfig
from .tour_memory import ReplannedTour

log = logging.getLogger(__name__)

RESYNC_SLOTS = 3
YIELD_HORIZON_SLOTS = 2.0
"""With target waypoints, a UAV gives way to a teammate of lower index whose closest approach within
this many slots would be nearer than `FleetBrain.protect_m` (`FleetBrain._give_way`)."""
GIVE_WAY_SLOTS = 3
"""A UAV gives way for at most this many slots in a row, then flies on (a teammate hovering on its
line may be one that has not begun yet: it is not waited for)."""
ENTRY_TOLERANCE_STEPS = 4.0
"""At a runtime's first decision, a UAV within this many moves (v t_d) of its way onto the tour
(start, entry route, entry sensor) is still joining it (`FleetBrain._take_up_tour`); the compass
path and the position noise stay well inside it."""


def led_point(goal_m: np.ndarray, unit: np.ndarray, lead_m: float, center_m: np.ndarray, radius_m: float) -> np.ndarray:
    """`goal_m` carried `lead_m` further along `unit` (`RuntimeConfig.target_lead_m`), the lead
    halved (twice at most) until the point lies within `radius_m` of the area's centre; the goal
    itself when even a quarter of the lead leaves it."""
    for k in (1.0, 0.5, 0.25):
        p = goal_m + k * lead_m * unit
        if inside_area(p, center_m, radius_m):
            return p
    return np.array(goal_m, dtype=np.float64)


class FleetBrain(LossReplan):
    """The fleet policy's move for this UAV from a replica of the fleet's target state: its
    artifact's actor choosing the targets, or with `artifact=None` the tour teacher
    (`heuristic:tour-targets`)."""

    def __init__(
        self,
        artifact: FleetArtifact | None,
        scenario: Scenario,
        tour: FleetTour | None = None,
        planner: MissionPlanner | None = None,
        state_file: str = "",
    ):
        """`tour`: the mission's tour planned off the vehicle (`fleet_brain.plan_file.load_plan` checks
        that it is this mission's); None: planned at `warm_up` by `planner` (an error without one).
        `state_file`: where the tour re-planned after a loss is kept for a restarted process
        (`policy_runtime.tour_memory`; '' = in memory only)."""
        if artifact is not None:
            artifact.check(scenario)
        self.policy = TEACHER_POLICY if artifact is None else artifact.name
        if tour is None and planner is None:
            raise no_plan_error(self.policy)
        self.artifact, self.scenario = artifact, scenario
        self.tour, self.planner = tour, planner
        self.tour_from_plan = tour is not None  # (status: a plan file, or planned here)
        if state_file and not Path(state_file).parent.is_dir():  # (a launcher makes its session directory first)
            raise ValueError(f"state file {state_file!r}: its directory does not exist")
        self.state_file = state_file
        self._state_read = False  # the state file is read once, at this process's first decision
        self.resumed = False  # this process took up a re-planned tour from the state file (and flew it)
        self._resume_loss: np.ndarray | None = None  # (U,) UAVs whose loss a former process was re-planning
        self.state_file_error = ""  # why the state file could not be read or written ("" = it could)

    def bind(self, rt: PolicyRuntime) -> None:
        cfg = rt.cfg
        self.rt, self.model, self.cfg, self.uav = rt, rt.model, cfg, rt.uav
        rt.counters.update(teammate_targets_adopted=0, teammate_resyncs=0, give_way=0, teammates_lost=0, state_file_errors=0)
        self.chooser: ArtifactChooser | TourTeacher
        if self.artifact is None:
            self.targets, self.chooser, self.backend = TEACHER_TARGETS, TourTeacher(), "tour-teacher"
        else:
            self.targets = self.artifact.targets
            self.chooser = ArtifactChooser(self.artifact, backend=cfg.backend, deterministic=cfg.deterministic, seed=cfg.seed)
            self.backend = self.chooser.actor.name
        self.targets = replace(self.targets, guard=self.targets.guard.in_wind(cfg.guard_wind_mps))
        # after a loss the survivors re-plan from what this runtime knows, in a helper process (the
        # search's compiled kernels and memory stay out of the runtime, whose loop goes on meanwhile);
        # the search needs numba there (a companion installed without the jit extra re-spaces)
        replan = cfg.replan_after_loss and self.targets.replan_after_loss and jit.numba_installed()
        self.helper = ReplanHelper(self.model, self.targets) if replan else None
        self.replan_mode = "replan" if replan else "re-space"
        self.driver = FleetDriver(self.model, 1, self.targets, replanner=self._replanned_tour if replan else None)
        self._keys = itertools.count()
        self._pending: _PendingReplan | None = None
        self._replanned: ReplannedTour | None = None  # the fleet's tour since a loss (all U entries)
        self._ready: FleetTour | None = None  # the tour the driver's next step takes after a loss
        self.replan_holds = 0  # slots held for a re-plan (lockstep)
        self.replan_failed = ""  # why the last re-plan gave no tour ("" = it did, or none yet)
        self._rule = TourTeacher()
        # flying to the target itself on a filtered estimate, a UAV leaves a sensor only once the
        # age table shows it served (per-slot waypoints keep the env's rule: lockstep parity)
        self.driver.confirm_served = cfg.waypoints == "target"
        # sensor positions come from the mission (the scenario's layout), not from beacons: the tour
        # is planned before every beacon has arrived, and a beacon cannot move a sensor
        self.layout_m = self.model.sensor_layout()[None]
        self.reset()

    def reset(self) -> None:
        """A new mission or a reconnect: targets, tour and memories are rebuilt at the next decision;
        the teammates' reported targets are forgotten."""
        self._started = False
        self._last_d = np.full(self.model.n_uav, np.inf)  # replica flight-goal distances, last slot
        self._last_goal = np.full((self.model.n_uav, 2), np.nan)
        self._stuck = np.zeros(self.model.n_uav, dtype=np.int64)
        self.mate_target: dict[int, tuple[float, tuple[float, float]]] = {}  # teammate -> (t_s, reported target xy)
        self._lead: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (goal, unit approach, point sent)
        self._given_way = 0  # slots in a row this UAV gave way
        self._ready = None  # (a pending re-plan and a tour re-planned stay: a reconnect mid-mission)

    def mission_tour(self) -> FleetTour:
        """The fleet's tour: the given one, else planned from the mission (once; seconds)."""
        if self.tour is None:
            if self.planner is None:
                raise no_plan_error(self.policy)
            self.tour = self.planner.tour(self.model, self.targets)
        return self.tour

    def warm_up(self) -> None:
        """Plan the tour (unless given) and run the actor once on the scenario's own layout, then
        forget it."""
        d = FleetDriver(self.model, 1, self.targets)
        S = self.model.n_sensor
        d.reset_tours([self.mission_tour()], self.chooser)
        U = self.model.n_uav
        cap = self.scenario.uav.capacity_j
        d.step(
            self.model.start_pos_m[None],
            np.full((1, U), cap),
            np.ones((1, U), dtype=bool),
            np.array([0]),
            self.model.sensor_layout()[None],
            np.zeros((1, S)),
            np.ones((1, S), dtype=bool),
        )
        self._started = False

    def on_teammate_target(self, t_s: float, index: int, target_m) -> bool:
        try:
            x, y = (float(v) for v in target_m)
        except (TypeError, ValueError):
            x = y = math.nan
        if not (0 <= index < self.model.n_uav and index != self.uav and math.isfinite(x) and math.isfinite(y)):
            self.rt.counters["bad_teammates"] += 1
            return False
        self.mate_target[index] = (float(t_s), (x, y))
        return True

    def _adopt_reported_targets(self, t_s: float) -> None:
        """With guided-target waypoints a teammate's autopilot reports its target, the touch point of
        the sensor it chose (or an LBD site), or first the bend of that sensor's route: take that over
        the replica's guess. (Per-slot waypoints report a 5 m step, which names no target; lockstep
        therefore keeps the replica.) A replica's guess and the teammate's own choice can differ on
        a near tie from slightly different pictures; a replica left on its guess puts the teammate
        elsewhere on the tour than it flies, and every decision reads the teammates' places on it
        (with entity layout v1, whose teacher skipped claimed sensors, a teammate left on a bent
        leg's guess cost +14 % on a lossy launch)."""
        L = self.driver.layer
        if L.goal_m is None:  # no tour yet
            return
        fresh = [(v, xy) for v, (t_rep, xy) in self.mate_target.items() if t_s - t_rep <= 3.0 * self.scenario.time.slot_s]
        if not fresh:
            return
        xy = np.array([p for _, p in fresh])  # (n, 2): every report at once
        goals, sites = L.goal_m[0], L.guard.site_xy
        d = np.hypot(goals[None, :, 0] - xy[:, None, 0], goals[None, :, 1] - xy[:, None, 1])  # (n, S)
        nearest = np.argmin(d, axis=1)
        at_sensor = d[np.arange(len(fresh)), nearest] < 0.5
        at_site = np.min(np.hypot(sites[None, :, 0] - xy[:, None, 0], sites[None, :, 1] - xy[:, None, 1]), axis=1) < 0.5
        # a teammate on a tour leg that bends (a dip into the charging area) reports the bend first:
        # it names the sensor whose route that is, on the leg from that sensor's tour predecessor
        via = L.via_m[0]  # (S, K, 2), NaN-padded
        d_via = np.hypot(via[None, :, :, 0] - xy[:, None, None, 0], via[None, :, :, 1] - xy[:, None, None, 1])
        on_bend = np.nan_to_num(d_via, nan=np.inf) < 0.5  # (n, S, K)
        for i, (v, _) in enumerate(fresh):
            bend = None
            if at_sensor[i]:
                new = int(nearest[i])
            elif at_site[i]:
                new = L.charge
            else:
                routes = np.flatnonzero(on_bend[i].any(axis=1) & (L.via_from[0] == L.last_sensor[0, v]))
                if len(routes) != 1:
                    continue
                new = int(routes[0])
                bend = int(np.flatnonzero(on_bend[i, new])[0])
            if L.target[0, v] != new:
                L.target[0, v], L.since[0, v] = new, 0
                self.rt.counters["teammate_targets_adopted"] += 1
                # the route it flies now: from the reported bend on, or none (it heads straight there)
                L.route[0, v] = np.nan
                if bend is not None:
                    L.route[0, v, : via.shape[1]] = via[new]
                    L.route_k[0, v] = bend

    def _picture(self, t_s: float):
        rt, u = self.rt, self.uav
        rt.own_state(t_s)
        # a teammate silent too long is lost to the fleet (the world's POWEROFF may never come)
        silent = (t_s - rt.mate_heard_s > self.cfg.teammate_lost_s) & np.isfinite(rt.mate_heard_s)
        silent[u] = False
        rt.counters["teammates_lost"] += int((silent & rt.fleet_alive[0]).sum())
        rt.fleet_alive[0, silent] = False
        age = rt.sensor_age + (t_s - rt.sensor_age_t)[None]  # never heard of: the time since t = 0
        # a sensor not heard from yet (its first beacons lost) is on the mission's layout all the
        # same: it counts as operational, or the UAV whose entry it is would skip it for a lap
        ok = np.where(rt.sensor_seen[None], rt.sensor_ok, True)
        return age, ok

    def choose(self, t_s: float, slot: int) -> Command:
        cmd = self._command(t_s, slot)
        L, u = self.driver.layer, self.uav
        rule: int | None = None
        mates: tuple[tuple[int, int], ...] = ()
        if L.cause[0, u]:  # it decided: what the tour rule picks on the same tokens
            d = self.driver
            if isinstance(self.chooser, TourTeacher):  # the teacher flown as the policy is the rule
                rule = int(L.target[0, u])
            else:
                rule = int(self._rule.choose(d, d.last_tokens, d.last_allowed, d.last_decide)[0, u])
            # replica teammates deciding in the same slot: a lower index's pick is not this UAV's to take
            mates = tuple((int(k) + 1, int(L.target[0, k])) for k in np.flatnonzero(d.last_decide[0]) if k != u)
        return replace(
            cmd,
            decided=DECIDE_CAUSES[int(L.cause[0, u])],
            fleet_target=int(L.target[0, u]),
            rule_target=rule,
            mates_deciding=mates,
        )

    def _command(self, t_s: float, slot: int) -> Command:
        age, ok = self._picture(t_s)
        if not self._started:
            # the fleet's tour and entries come from the layout and the mission's start positions,
            # so a runtime restarted mid-mission flies the same tour as its teammates
            # (after a re-plan, a runtime reconnecting mid-mission takes up the re-planned tour its
            # teammates fly; a new mission, from before that slot, the mission's)
            self._read_state(slot)
            if self._replanned is not None and slot < self._replanned.slot:
                self._forget_replan()
            if self._pending is not None and slot < self._pending.slot:
                self._pending = None
            rec = self._replanned
            if rec is None:
                tour = self.mission_tour()
                self.driver.reset_tours([tour], self.chooser)
                self._take_up_tour(t_s, tour, self.model.start_pos_m, t_s)
            else:  # its ways onto the tour begin where the fleet stood when it took it
                self.driver.reset_tours([rec.tour], self.chooser)
                self._take_up_tour(t_s, rec.tour, rec.pos_m, t_s - rec.slot * self.scenario.time.slot_s)
                # a UAV lost before and not heard from yet: heard again, the fleet re-spaces as its teammates did
                self.driver.gone[0] = ~rec.alive & ~self.rt.fleet_alive[0]
            self._started = True
        if self._resume_loss is not None:
            if self.driver.alive_was is None:  # (U,) the fleet before that loss: its first step sees the loss
                self.driver.alive_was = (self.rt.fleet_alive[0] | self._resume_loss)[None]
            self._resume_loss = None
        if self.cfg.waypoints == "target":
            self._adopt_reported_targets(t_s)
        inputs = (self.rt.fleet_pos, self.rt.fleet_energy, self.rt.fleet_alive, np.array([slot]), self.layout_m, age, ok)
        if self.helper is not None and self._await_replan(slot, inputs):
            return Command(slot, "wait", None, self.scenario.uav.altitude_m, None, "re-planning")
        self._take_late_replan(inputs)  # (before the step: the tour is planned for this slot's state)
        moves = self.driver.step(*inputs)
        self._resync_teammates()
        action = int(moves[0, self.uav])
        here = self.rt.fleet_pos[:, self.uav : self.uav + 1]
        L = self.driver.layer
        t = int(L.target[0, self.uav])
        if self.cfg.waypoints == "target" and (t < L.S or not L.guard.inside_home(here[0, 0])):
            # the target itself: its touch point, or the LBD site while outside the charging area
            goal = L.flight_goal[0, self.uav].copy()
            if t < L.S and self.cfg.target_lead_m > 0:
                goal = self._led(here[0, 0], goal)
            goal, reason = self._give_way(t_s, here[0, 0], goal)
            return Command(slot, "move", goal, self.scenario.uav.altitude_m, action, reason)
        return self.rt._move_command(slot, here, action, "policy")

    def close(self) -> None:
        if self.helper is not None:
            self.helper.close()

    def tour_digest(self) -> str:
        """8 hex digits of the tour the replica flies and its entries: runtimes whose replicas agree
        show the same (free-running, each re-plans from its own picture and may not)."""
        d = self.driver
        return hashlib.sha256(d.tour_pos[0].tobytes() + d.entry_sensor[0].tobytes()).hexdigest()[:8]

    @property
    def protect_m(self) -> float:
        """Closest approach to a teammate that counts as a conflict: the separation d plus twice the
        fix noise (at least 2 m), for two estimates."""
        return self.scenario.uav.min_separation_m + max(2.0, 2.0 * self.cfg.estimator.fix_sigma_m)

    def _give_way(self, t_s: float, pos_m: np.ndarray, goal_m: np.ndarray) -> tuple[np.ndarray, str]:
        """The guided waypoint once teammates are taken into account, and the command's reason.

        The fleet's start positions lie a metre or two apart and the UAVs reach H seconds apart, so
        two of them can cross each other's departure line at once (ArduCopter: 0.4 m apart 2 s
        after reaching H; the model, which checks separation at slot ends only, never sees it).
        The teammates of lower index have the right of way: each is taken to fly at v to its
        replica's goal (or the target its autopilot last reported; hovering without either). If
        flying at v to `goal_m` would bring this UAV nearer to one of them than `protect_m` within
        `YIELD_HORIZON_SLOTS`, it hovers, at most `GIVE_WAY_SLOTS` in a row. Only closing motion
        counts: UAVs hovering side by side at their starts are not in conflict. (Stepping out of
        the way of a teammate closing in on the hover point was tried: in the start cluster, with
        three teammates leaving at once, the step led into another's departure.)"""
        sc = self.scenario
        v, slot_s = sc.uav.speed_mps, sc.time.slot_s
        horizon = YIELD_HORIZON_SLOTS * slot_s
        protect = self.protect_m
        L = self.driver.layer
        mates = []
        for k in range(self.uav):
            p = self.rt.fleet_pos[0, k]
            if not self.rt.fleet_alive[0, k] or np.hypot(*(p - pos_m)) > protect + 2.0 * v * horizon:
                continue
            # where it flies: its replica's goal (decided this slot on this picture, as it decides
            # itself: two UAVs that begin in one slot see each other's departure), else the target
            # its autopilot reported, else nowhere
            rep = self.mate_target.get(k)
            goal = (
                L.flight_goal[0, k]
                if L.target[0, k] >= 0
                else np.asarray(rep[1])
                if rep is not None and t_s - rep[0] <= 3.0 * slot_s
                else p
            )
            d = goal - p
            n = float(np.hypot(*d))
            mates.append((p, v * d / n if n > 1.0 else np.zeros(2)))
        if not mates:
            self._given_way = 0
            return goal_m, "policy"

        def clearance(own_vel: np.ndarray) -> float:
            best = math.inf
            for p, vel in mates:
                r, w = p - pos_m, vel - own_vel
                ww = float(w @ w)
                if ww < 1e-9:
                    continue
                t_min = min(-float(r @ w) / ww, horizon)
                if t_min <= 0.0:  # not closing
                    continue
                best = min(best, float(np.hypot(*(r + w * t_min))))
            return best

        d = goal_m - pos_m
        n = float(np.hypot(*d))
        if self._given_way >= GIVE_WAY_SLOTS or clearance(v * d / n if n > 1e-6 else np.zeros(2)) >= protect:
            self._given_way = 0
            return goal_m, "policy"
        self._given_way += 1
        self.rt.counters["give_way"] += 1
        return pos_m.copy(), "give way"

    def _led(self, pos_m: np.ndarray, goal_m: np.ndarray) -> np.ndarray:
        """The guided waypoint for `goal_m` (`RuntimeConfig.target_lead_m`): the goal itself until it
        is within the lead, then a point the lead beyond it on the line of approach, fixed for that
        goal (a direction taken again every slot would swing with the position noise as the UAV
        closes in). A UAV half the lead past the goal with no decision (the age table's confirmation
        is late) is sent back to it. Teammates match reported targets to touch points and bends, so
        a point beyond one matches none and is passed over (`_adopt_reported_targets`): they have
        matched the goal itself on the way there. Near the area's edge the lead shrinks so that the
        point stays inside the flight area."""
        lead = self.cfg.target_lead_m
        if self._lead is not None and np.array_equal(self._lead[0], goal_m):
            _, u, sent = self._lead
            if float(np.dot(pos_m - goal_m, u)) > 0.5 * lead:  # for good: no to and fro
                self._lead = (goal_m.copy(), u, goal_m.copy())
                return goal_m
            return sent
        d = float(np.hypot(*(goal_m - pos_m)))
        if d > lead or d < 1e-6:
            return goal_m
        u = (goal_m - pos_m) / d
        sent = led_point(goal_m, u, lead, self.model.center_m, self.scenario.area.radius_m - self.targets.area_margin_m)
        self._lead = (goal_m.copy(), u, sent)
        return sent

    def _take_up_tour(self, t_s: float, tour: FleetTour, start_pos_m: np.ndarray, since_s: float) -> None:
        """The first decision: where each UAV of the replica is on the mission. The fleet does not
        begin together: from the ground each vehicle begins once it reaches H, and a lost startup
        command delays one by seconds more, so a runtime that begins late finds its teammates on
        their entry routes while its own UAV is still at its start. Every UAV on its way onto the
        tour (`fleet_brain.driver.entry_progress`) keeps its join, from the route point it has reached:
        the entries' timing is what spaces the fleet on the tour. The others (a runtime restarted
        mid-mission) take up the tour at their nearest sensor. (Taking the whole fleet for restarted
        once a teammate had left its start sent a runtime that began 4-8 slots late to the nearest
        sensor instead of its entry: it fell in behind a teammate and the two flew as a pair.)
        The ways onto the tour begin at `start_pos_m`, `since_s` ago: the mission's start, or where
        the fleet stood when it took a re-planned tour."""
        L = self.driver.layer
        pos = self.rt.fleet_pos[0]
        on_way, next_via = entry_progress(
            tour,
            start_pos_m,
            pos,
            ENTRY_TOLERANCE_STEPS * self.model.step_m,
            self.scenario.uav.speed_mps * max(since_s, 0.0),
        )
        on_way |= ~self.rt.fleet_alive[0]  # a teammate not heard from yet: where the mission starts it
        L.route_k[0] = np.where(on_way & L.joining[0], next_via, L.route_k[0])
        off = ~on_way
        if off.any():
            d = np.hypot(*(self.layout_m[0][None, :, :] - pos[:, None, :]).transpose(2, 0, 1))
            L.last_sensor[0, off] = np.argmin(d, axis=1)[off]
            L.end_join(off[None])

    def _resync_teammates(self) -> None:
        """The replica's teammates decide from this runtime's picture; a lost or late report can
        make a replica heading for a sensor the real teammate is not flying to (and claiming it,
        so nobody serves it). A teammate that has not closed in on its replica's flight goal (its
        target, or the bend of the route it flies first) for `RESYNC_SLOTS` slots decides again at
        the next slot. In lockstep every teammate closes in every slot (the move heads within
        22.5 deg of the goal; a goal reached gives way to the next, which counts afresh), so parity
        is untouched."""
        L = self.driver.layer
        goal = L.flight_goal[0]  # the point each flies at now (a route's bend, or the target)
        d = np.hypot(*(goal - self.rt.fleet_pos[0]).T)
        sensor_target = (L.target[0] >= 0) & (L.target[0] < L.S)
        closing = d < self._last_d - 1e-6
        moved_on = ~np.all(goal == self._last_goal, axis=1)  # a new target or the next bend: count afresh
        self._stuck = np.where(sensor_target & ~closing & ~moved_on, self._stuck + 1, 0)
        self._stuck[self.uav] = 0  # our own target is ours, not a replica's
        stuck = self._stuck >= RESYNC_SLOTS
        if stuck.any():
            L.since[0, stuck] = self.targets.max_slots
            self.rt.counters["teammate_resyncs"] += int(stuck.sum())
            self._stuck[stuck] = 0
        self._last_d, self._last_goal = d, goal.copy()

    def status(self) -> dict:
        L = self.driver.layer
        tgt = int(L.target[0, self.uav]) if self._started else -1
        return {
            "backend": self.backend,
            "target": tgt,
            "charging": bool(L.charging[0, self.uav]),
            "fleet_decisions": int(L.decisions),
            "respaced": self.driver.respaced,
            "replanned": self.driver.replanned,
            "after_loss": self.replan_mode,
            "replanning": self.replanning,
            "replan_holds": self.replan_holds,
            "replan_s": [round(x, 2) for x in self.helper.seconds] if self.helper is not None else [],
            "replans_superseded": self.helper.superseded if self.helper is not None else 0,
            "replan_failed": self.replan_failed,
            "tour_digest": self.tour_digest() if self._started else "",
            "tour_from_plan": self.tour_from_plan,
            "resumed_tour": self.resumed,
            "state_file_error": self.state_file_error,
        }


def fleet_policy_runtime(
    artifact: FleetArtifact | None,
    scenario: Scenario,
    uav_index: int,
    cfg: RuntimeConfig = RuntimeConfig(),
    tour: FleetTour | None = None,
    planner: MissionPlanner | None = None,
    state_file: str = "",
) -> PolicyRuntime:
    """The runtime of UAV `uav_index` flying the fleet policy, or its tour teacher with
    `artifact=None` (`FleetBrain`): the tour given, or planned by `planner`."""
    return PolicyRuntime(FleetBrain(artifact, scenario, tour, planner, state_file), uav_index, cfg)
