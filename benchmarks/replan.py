"""Time of the re-plan after a loss (`planning.replan.replan_tour`), per layout.

Run with `lbdsil bench replan --layout-seeds 0,101,102,103`. The tour teacher flies each layout
to `lost_slot`; then UAV `lost_uav` is taken out and the survivors' tour is planned from that state
twice: with the cycles of the smaller fleet still to build (as at a runtime's first loss) and with
them built (a second loss on the layout, or an evaluation's next episode). The kernels are
compiled on a layout that is not measured before timing starts.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from evaluation.fleet_policy import teacher_policy
from fleet_brain.teacher import TEACHER_TARGETS
from planning import replan
from world_model import BatchedEnv, Scenario


def _state_at(scenario: Scenario, slot: int, lost_uav: int):
    """(model, sensors, survivors' positions, batteries, ages, operational sensors, slots left)
    of the teacher's flight of `scenario` after `slot` slots, without UAV `lost_uav`."""
    env = BatchedEnv(scenario, 1)
    policy = teacher_policy(TEACHER_TARGETS)
    res = env.reset(1)
    policy.reset(env)
    while int(env.world.slot[0]) < slot and not res.done.all():
        res = env.step(policy.act(env, res))
    w = env.world
    keep = np.flatnonzero(np.arange(env.n_uav) != lost_uav)
    ok = env.model.sensor_operational(w)[0]
    left = scenario.time.episode_slots - int(w.slot[0])
    return env.model, w.sensor_pos_m[0], w.uav_pos_m[0, keep], w.uav_energy_j[0, keep], w.sensor_age_s[0], ok, left


def bench_replan(scenario: Scenario, layout_seeds: list[int], lost_slot: int = 200, lost_uav: int = 0) -> dict:
    def layout(seed: int) -> Scenario:
        return dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, layout_seed=seed)).validate()

    replan.replan_tour(*_state_at(layout(max(layout_seeds) + 1), lost_slot, lost_uav), TEACHER_TARGETS)  # compile
    results = []
    for seed in layout_seeds:
        state = _state_at(layout(seed), lost_slot, lost_uav)
        replan.forget_cycles()
        t0 = time.perf_counter()
        cold = replan.replan_tour(*state, TEACHER_TARGETS)
        t1 = time.perf_counter()
        warm = replan.replan_tour(*state, TEACHER_TARGETS)
        t2 = time.perf_counter()
        if warm.tour.entries.tolist() != cold.tour.entries.tolist() or warm.variant != cold.variant:
            raise RuntimeError(f"layout {seed}: the re-plan with the cycles built differs from the one that built them")
        results.append(
            {
                "layout_seed": seed,
                "replan_s": round(t1 - t0, 2),
                "replan_cycles_built_s": round(t2 - t1, 2),
                "flown_peak_s": cold.flown_peak_s,
                "variant": cold.variant,
            }
        )
    return {"benchmark": "replan", "scenario": scenario.name, "lost_slot": lost_slot, "lost_uav": lost_uav, "results": results}
