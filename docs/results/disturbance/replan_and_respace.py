"""After a loss, the teacher re-plans and then also re-spaces on the new tour
(`targets.respace_after_replan`, off by default), in 1000-slot episodes: the peak over slots
600-1000 per layout (docs/results.md, "Disturbances"). Prints JSON rows at the end
(`loss-long-replan-respace.json`: layout -> [peak over 600-1000 s, whole-episode peak s, dead UAVs,
lowest battery fraction]).

    python docs/results/disturbance/replan_and_respace.py 0 2 & python docs/results/disturbance/replan_and_respace.py 1 2
"""

from __future__ import annotations

import dataclasses
import json
import sys

from evaluation.evaluate import evaluate
from evaluation.fleet_policy import FleetPolicy
from fleet_brain.teacher import TEACHER_TARGETS, TourTeacher
from world_model.scenario import load_scenario

LAYOUTS = [0, 101, 102, 103, *range(200, 220)]


def fly(layout: int) -> list:
    over = [f"sensors.layout_seed={layout}", "events.uav_lost=[[3,200]]", "time.episode_slots=1000"]
    sc = load_scenario("scenarios/paper.toml", over)
    policy = FleetPolicy(TourTeacher(), name="teacher", cfg=dataclasses.replace(TEACHER_TARGETS, respace_after_replan=True))
    r = evaluate(policy, sc, episodes=1, seeds=(1,), bound=False, peak_from_slot=600)
    return [r["peak_aoi_window_s"]["mean"], r["peak_aoi_s"]["mean"], r["dead_uavs"], r["min_battery_fraction"]]


if __name__ == "__main__":
    part, parts = (int(a) for a in sys.argv[1:3]) if len(sys.argv) > 2 else (0, 1)
    rows = {}
    for layout in LAYOUTS[part::parts]:
        rows[layout] = fly(layout)
        print(layout, rows[layout], flush=True)
    print(json.dumps(rows))
