"""How far beyond a guided target to aim on ArduCopter (`RuntimeConfig.target_lead_m`).

One ArduCopter SITL behind `sil.sitl_world.SitlWorld` flies ten consecutive touch points of the
paper tour (fleet policy's shared tour), deciding once per simulated second as the fleet runtime
does: the next target once the sensor is in reach (collection range - 2 m), and with a lead L the
target is sent L beyond its touch point once it is within L. Prints the time per lead and the ideal
(path length / v). Run from the checkout (needs ../shared/sitl/arducopter, ~3 min):

    .venv/bin/python docs/results/arducopter_lead.py 0,8,12,20 [FIRST_TOUR_INDEX]

Measured 2026-12-23, tour indices 0-9: lead 0: 167 s, 12 m: 148 s, 20 m: 149 s (ideal 151 s);
indices 25-34: lead 0: 162 s, 8 m: 146 s (ideal 143 s).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
from sitl_script import GuidedScript  # this folder

from fleet_brain.teacher import TEACHER_TARGETS
from planning.tours import mission_tour
from sil.arducopter import ArduCopterConfig
from sil.sitl_world import SitlWorld
from sil.world import WorldConfig
from world_model import WorldModel
from world_model.scenario import ScenarioRef

ALT_M = 20.0  # a short climb; the horizontal flight is what is measured


def main() -> None:
    leads = [float(x) for x in sys.argv[1].split(",")] if len(sys.argv) > 1 else [0.0, 10.0]
    first = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    model = WorldModel.from_scenario(ScenarioRef("scenarios/paper.toml").load())
    tour = mission_tour(model, TEACHER_TARGETS)
    sel = np.argsort(tour.tour_pos)[first : first + 10]
    sensors, points = model.sensor_layout()[sel], tour.goal_m[sel]
    reach = model.comm_range_m - 2.0
    sc = ScenarioRef("scenarios/paper.toml", ("uav.count=1", f"uav.altitude_m={ALT_M}")).load()
    with TemporaryDirectory() as scratch:
        world = SitlWorld(sc, WorldConfig(), ArduCopterConfig(autopilot="arducopter"), 10.0, Path(scratch))
        try:
            fly(world, sensors, points, reach, leads)
        finally:
            world.close()


def fly(world: SitlWorld, sensors: np.ndarray, points: np.ndarray, reach: float, leads: list[float]) -> None:
    script = GuidedScript(world, ALT_M)
    script.take_off()
    goto, step, until = script.goto, script.step, script.until
    goto(points[0])
    until(lambda: np.hypot(*(world.pos[0] - points[0])) < 0.5)
    for lead in leads:
        t0, last_decision, i, sent = world.now_s, -1.0, 1, None
        t_start = time.monotonic()
        while i < len(points) and time.monotonic() - t_start < 600:
            step()
            if world.now_s - last_decision < 1.0:  # one decision per simulated second
                continue
            last_decision = world.now_s
            pos = world.pos[0]
            if np.hypot(*(sensors[i] - pos)) <= reach:
                i, sent = i + 1, None
                if i == len(points):
                    break
            goal = points[i]
            d = float(np.hypot(*(goal - pos)))
            if lead > 0 and d <= lead:
                if sent is None:
                    sent = goal + lead * (goal - pos) / max(d, 1e-6)
                goto(sent)
            else:
                goto(goal)
        ideal = float(np.hypot(*np.diff(points, axis=0).T).sum()) / 5.0
        print(f"lead {lead:5.1f} m: {world.now_s - t0:6.1f} s (ideal {ideal:.0f} s)", flush=True)
        points, sensors = points[::-1].copy(), sensors[::-1].copy()  # and back again for the next lead


if __name__ == "__main__":
    main()
