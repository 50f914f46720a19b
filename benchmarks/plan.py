"""Planning time of the shared-cycle planner (`heuristic:cycle`) and the lower bound, per layout.

Run with `lbdsil bench plan --layout-seeds 0,101,102,103`. Each layout is planned from scratch
(numba functions are compiled, and the worker processes started, once before timing starts), by
`processes` processes sharing the search (`planning.workers`) and, for comparison, by one alone.
"""

from __future__ import annotations

import dataclasses
import time

from fleet_brain.plan_file import cycle_plan_to_dict
from planning.bound import peak_aoi_lower_bound
from planning.cycle import plan_fleet
from planning.tspn import forget_tours
from planning.workers import PlanWorkers
from world_model import Scenario, WorldModel


def bench_plan(scenario: Scenario, layout_seeds: list[int], processes: int = 2) -> dict:
    model = WorldModel.from_scenario(scenario)
    results = []
    with PlanWorkers(processes) as workers:
        # compile on a layout that is not measured, in every process
        workers.everywhere(plan_fleet, scenario, model.sensor_layout(max(layout_seeds) + 1))
        for seed in layout_seeds:
            sc = dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, layout_seed=seed)).validate()
            sensors = model.sensor_layout(seed)
            forget_tours()  # each layout's search starts with an empty memo of LKH tours
            t0 = time.perf_counter()
            alone = plan_fleet(sc, sensors)
            t1 = time.perf_counter()
            workers.everywhere(forget_tours)
            t2 = time.perf_counter()
            plan = plan_fleet(sc, sensors, workers=workers)
            t3 = time.perf_counter()
            bound = peak_aoi_lower_bound(sc, sensors)
            t4 = time.perf_counter()
            if cycle_plan_to_dict(plan) != cycle_plan_to_dict(alone):
                raise RuntimeError(f"layout {seed}: the plan of {processes} processes differs from the plan of one")
            results.append(
                {
                    "layout_seed": seed,
                    "plan_s": round(t3 - t2, 2),
                    "plan_one_process_s": round(t1 - t0, 2),
                    "bound_s": round(t4 - t3, 2),
                    "peak_aoi_s": plan.simulated_peak_s,
                    "lower_bound_s": bound.lower_bound_s,
                    "variant": plan.variant,
                }
            )
    return {"benchmark": "plan", "scenario": scenario.name, "processes": processes, "results": results}
