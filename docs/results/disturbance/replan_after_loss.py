"""After a loss: the fleet flies `heuristic:tour-targets` until UAV 3 of 4 is lost at slot 200, then
the survivors switch to the cycle planner's 3-UAV plan from where they stand, the sensors' ages
ignored (docs/results.md, "Disturbances"). Prints the peak over slots 200-600 per layout, as JSON
rows at the end (`loss-replan-cycle.json`).

    python docs/results/disturbance/replan_after_loss.py 0 2 & python docs/results/disturbance/replan_after_loss.py 1 2
"""

from __future__ import annotations

import json
import sys

import numpy as np

from evaluation.heuristics import make_heuristic
from fleet_brain.cycle_flight import CycleConfig, FleetController
from planning.cycle import plan_fleet
from world_model import BatchedEnv, WorldModel
from world_model.scenario import load_scenario

LAYOUTS = [0, 101, 102, 103, *range(200, 220)]
LOST_UAV, LOST_SLOT = 3, 200


def fly(layout: int) -> dict:
    sc = load_scenario("scenarios/paper.toml", [f"sensors.layout_seed={layout}", f"events.uav_lost=[[{LOST_UAV},{LOST_SLOT}]]"])
    env = BatchedEnv(sc, 1)
    policy = make_heuristic("heuristic:tour-targets")
    res = env.reset(1)
    policy.reset(env)
    ctl, plan, survivors, switched_at, window = None, None, np.zeros(0, dtype=np.int64), 0, 0.0
    while not res.done.all():
        w = env.world
        if ctl is None and w.uav_lost[0, LOST_UAV]:  # the first state without it: re-plan for 3
            survivors, switched_at = np.flatnonzero(w.uav_alive[0]), int(w.slot[0])
            sc3 = load_scenario("scenarios/paper.toml", [f"sensors.layout_seed={layout}", "uav.count=3"])
            start = w.uav_pos_m[0, survivors].copy()
            plan = plan_fleet(sc3, w.sensor_pos_m[0], start)
            ctl = FleetController(plan, WorldModel.from_scenario(sc3), start, CycleConfig())
        if ctl is None:
            actions = policy.act(env, res)
        else:
            actions = np.zeros((1, env.n_uav), dtype=np.int64)
            for k, u in enumerate(survivors):
                if w.uav_alive[0, u]:
                    pos, energy = w.uav_pos_m[0, u], float(w.uav_energy_j[0, u])
                    actions[0, u] = ctl.act_one(k, pos, energy, int(w.slot[0]) - switched_at)
        before, slot = w.sensor_age_s[0].copy(), int(w.slot[0])
        operational = env.model.sensor_operational(w)[0]
        res = env.step(actions)
        if slot >= LOST_SLOT:  # the ages this slot shows before its collections
            window = max(window, float(np.where(operational, before + sc.time.slot_s, 0.0).max()))
    dead = int((~env.world.uav_alive[0] & ~env.world.uav_lost[0]).sum())
    return {"layout_seed": layout, "peak_aoi_window_s": window, "dead_uavs": dead, "variant": plan.variant if plan else ""}


if __name__ == "__main__":
    part, parts = (int(a) for a in sys.argv[1:3]) if len(sys.argv) > 2 else (0, 1)
    rows = []
    for layout in LAYOUTS[part::parts]:
        rows.append(fly(layout))
        print(rows[-1], flush=True)
    print(json.dumps(rows))
