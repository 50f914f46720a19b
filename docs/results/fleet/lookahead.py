"""How much can a decision-level policy gain over its tour rule? A rollout lookahead measures it.

The fleet policy decides one thing: each UAV's next target when it decides again. Here every
such decision is taken by search instead: the tour rule's `--candidates` best sensors (by its
tour rank) are each tried by copying the world and the fleet's state, giving the UAV that
sensor, and flying everyone on with the rule for `--horizon` slots; the candidate with the fewest
deaths, then the lowest peak AoI of the episode so far (the ages still open at the horizon
counted as reached), then the lowest mean AoI, is taken
(a tie keeps the rule's own pick). This is not a policy that flies (it simulates the future with
the world's own model), but it is what one step of policy improvement over the rule can reach:
if it gains little, a network trained on decisions cannot gain more this way.

    python docs/results/fleet/lookahead.py --layout-seeds 0,101,102,103 [--candidates 3 --horizon 600] > out.json

Both the rule and the lookahead are flown through the same loop (`world_model.stepper.SlotStepper`
and `fleet_brain.driver.FleetDriver`, the tour teacher's `best` tour), so the rule's peak here is
`lbdsil evaluate --policy heuristic:tour-targets`'s on the same layout.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time

import numpy as np

from fleet_brain.driver import FleetDriver
from fleet_brain.teacher import TEACHER_TARGETS, TourTeacher
from planning.tours import layout_tours
from world_model import Scenario, WorldModel
from world_model.entities import SENSOR_FEATURES
from world_model.scenario import load_scenario
from world_model.stepper import SlotStepper

RANK = SENSOR_FEATURES.index("tour_rank")  # the token column the tour rule ranks by


class Lookahead:
    """A chooser that takes the tour rule's pick unless a rollout shows a better one."""

    reads = "tokens"

    def __init__(self, candidates: int, horizon: int):
        self.rule = TourTeacher()
        self.candidates, self.horizon = candidates, horizon
        self.stepper: SlotStepper | None = None  # set by `fly` before every slot
        self.tried = self.changed = 0

    def reset(self, driver: FleetDriver) -> None:
        pass

    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        pick = self.rule.choose(driver, tokens, allowed, decide)
        rank = tokens["sensors"][..., RANK]
        for u in np.flatnonzero(decide[0]):
            order = np.argsort(rank[0, u], kind="stable")
            cands = [int(s) for s in order[: self.candidates] if rank[0, u, s] < 1.0 and allowed[0, u, s]]
            if len(cands) < 2 and int(pick[0, u]) in cands:
                continue
            base = int(pick[0, u])
            scored = []
            for c in dict.fromkeys([base, *cands]):  # the rule's pick first: a tie keeps it
                trial = pick.copy()
                trial[0, u] = c
                scored.append((self._rollout(driver, decide, trial), c))
            best = min(scored, key=lambda x: x[0])[1]
            self.tried += 1
            self.changed += best != base
            pick[0, u] = best
        return pick

    def _rollout(self, driver: FleetDriver, decide: np.ndarray, chosen: np.ndarray) -> tuple:
        """Finish this slot with `chosen`, fly on with the rule; (deaths, peak age, mean age at the end)."""
        if self.stepper is None:
            raise RuntimeError("Lookahead.stepper: set it to the episode's stepper before each slot (see fly)")
        memo = {id(driver.model): driver.model, id(self): self}
        d = copy.deepcopy(driver, memo)
        st = copy.deepcopy(self.stepper, {id(self.stepper.model): self.stepper.model})
        d.chooser = self.rule
        w = st.world
        L = d.layer
        ok = np.take_along_axis(d.last_allowed, np.where(decide, chosen, 0)[..., None], axis=-1)[..., 0]
        L.set_targets(decide, np.where(ok, np.where(decide, chosen, 0), L.charge))
        st.step(L.moves(w.uav_pos_m, w.sensor_pos_m, w.slot))
        T = st.scenario.time.episode_slots
        for _ in range(self.horizon - 1):
            if int(w.slot[0]) >= T:
                break
            sens_ok = st.model.sensor_operational(w)
            st.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, sens_ok))
        # the episode's figures so far (a rollout to the end: the episode's own); at a horizon short
        # of the end, ages still open count as peaks already reached
        deaths = int((~w.uav_alive & ~w.uav_lost).sum())
        peak = max(float(w.peak_aoi_s[0]), float(w.sensor_age_s.max()))
        return deaths, peak, float(w.mean_aoi_s()[0])


def fly(scenario: Scenario, chooser, seed: int = 0) -> dict:
    """One episode of the scenario's layout with this chooser on the tour teacher's tour."""
    model = WorldModel.from_scenario(scenario)
    st = SlotStepper(model)
    w = st.reset(st.layouts_for(1, 0), seed=seed)
    driver = FleetDriver(model, 1, TEACHER_TARGETS)
    driver.reset_tours(layout_tours(model, w.sensor_pos_m, w.uav_pos_m, TEACHER_TARGETS), chooser)
    peak_slot = 0
    while not st.done:
        if isinstance(chooser, Lookahead):
            chooser.stepper = st
        ok = model.sensor_operational(w)
        before = float(w.peak_aoi_s[0])
        st.step(driver.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
        peak_slot = int(w.slot[0]) if w.peak_aoi_s[0] > before else peak_slot
    peak = float(w.peak_aoi_s[0])
    return {
        "peak_aoi_s": peak,
        "mean_aoi_s": float(w.mean_aoi_s()[0]),
        "dead_uavs": int((~w.uav_alive & ~w.uav_lost).sum()),
        "peak_slot": peak_slot,
        # a sensor first collected in slot t shows an age of t slots: the peak is a first visit
        "peak_is_first_visit": abs(peak - peak_slot * scenario.time.slot_s) <= scenario.time.slot_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scenario overrides, as evaluate's")
    ap.add_argument("--seed", type=int, default=0, help="the episode's seed (wind direction and gusts)")
    ap.add_argument("--layout-seeds", default="0,101,102,103")
    ap.add_argument("--candidates", type=int, default=3, help="the rule's best sensors tried per decision")
    ap.add_argument("--horizon", type=int, default=600, help="slots flown on with the rule per trial (600: to the end)")
    a = ap.parse_args()
    base = load_scenario(a.scenario, a.set)
    rows = []
    for seed in (int(s) for s in a.layout_seeds.split(",")):
        sc = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, layout_seed=seed)).validate()
        t0 = time.perf_counter()
        rule = fly(sc, TourTeacher(), a.seed)
        look = Lookahead(a.candidates, a.horizon)
        ahead = fly(sc, look, a.seed)
        row = {"layout_seed": seed, "rule": rule, "lookahead": ahead, "decisions_searched": look.tried}
        row |= {"decisions_changed": look.changed, "wall_s": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    mean = {k: float(np.mean([r[k]["peak_aoi_s"] for r in rows])) for k in ("rule", "lookahead")}
    head = {"overrides": a.set, "seed": a.seed, "candidates": a.candidates, "horizon": a.horizon}
    print(json.dumps(head | {"mean_peak_aoi_s": mean, "layouts": rows}, indent=1))


if __name__ == "__main__":
    main()
