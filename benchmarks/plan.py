"""Planning time of the shared-cycle planner (`heuristic:cycle`) and the lower bound, per layout.

Run with `lbdsil bench plan --layout-seeds 0,101,102,103`. Each layout is planned from scratch
(numba functions are compiled once before timing starts).
"""

from __future__ import annotations

import dataclasses
import time

from planning.bound import peak_aoi_lower_bound
from planning.cycle import plan_fleet
from world_model import Scenario, WorldModel


def bench_plan(scenario: Scenario, layout_seeds: list[int]) -> dict:
    model = WorldModel.from_scenario(scenario)
    # compile on a layout that is not measured (the planner memoises LKH tours per distance matrix)
    plan_fleet(scenario, model.sensor_layout(max(layout_seeds) + 1))
    results = []
    for seed in layout_seeds:
        sc = dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, layout_seed=seed)).validate()
        sensors = model.sensor_layout(seed)
        t0 = time.perf_counter()
        plan = plan_fleet(sc, sensors)
        t1 = time.perf_counter()
        bound = peak_aoi_lower_bound(sc, sensors)
        t2 = time.perf_counter()
        results.append(
            {
                "layout_seed": seed,
                "plan_s": round(t1 - t0, 2),
                "bound_s": round(t2 - t1, 2),
                "peak_aoi_s": plan.simulated_peak_s,
                "lower_bound_s": bound.lower_bound_s,
                "variant": plan.variant,
            }
        )
    return {"benchmark": "plan", "scenario": scenario.name, "results": results}
