"""The tour teacher in 6 m/s of wind from a random direction with gusts, its tour chosen with the
candidates flown in one and the same wind (`crn`: common random numbers, every candidate as
episode 0 of the planner's draw) or in still air (`calm`), against the search as it is, where
every candidate copy draws its own wind (docs/results.md, "Disturbances").

    python docs/results/disturbance/tour_choice_in_wind.py crn docs/results/disturbance/wind6-tour-targets-crn.json
    python docs/results/disturbance/tour_choice_in_wind.py calm docs/results/disturbance/wind6-tour-targets-calm.json
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys

import numpy as np

import planning.tours as tours
from lbdsil.cli import main
from world_model import disturbance
from world_model.disturbance import WindConfig

LAYOUTS = "0,101,102,103,200,201,202,203,204,205,206,207,208,209,210,211,212,213,214,215,216,217,218,219"
WIND = ["--set", "wind.speed_mps=6.0", "--set", "wind.random_direction=true", "--set", "wind.gust_std_mps=1.5"]


def _flown_as(variant: str):
    fly = tours._fly_tours

    def crn(job):  # every copy in the wind of episode 0
        draw = disturbance.draw
        disturbance.draw = lambda model, B, seed, first_episode=0: draw(model, 1, seed, 0).take(np.zeros(B, dtype=np.int64))
        try:
            return fly(job)
        finally:
            disturbance.draw = draw

    def calm(job):
        return fly(job._replace(scenario=dataclasses.replace(job.scenario, wind=WindConfig())))

    return {"crn": crn, "calm": calm}[variant]


if __name__ == "__main__":
    variant, out = sys.argv[1], sys.argv[2]
    tours._fly_tours = _flown_as(variant)
    args = ["evaluate", "--scenario", "scenarios/paper.toml", "--layout-seeds", LAYOUTS, "--json"]
    args += ["--policy", "heuristic:tour-targets", "--episodes", "2", "--seeds", "1", *WIND]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(args)
    with open(out, "w") as f:
        f.write(buf.getvalue())
