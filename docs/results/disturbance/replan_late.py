"""The survivors' re-plan coming D slots after the loss, flown in the env with the tour teacher
(docs/results.md "Disturbances"): re-spaced at the loss, they take at slot loss + D the tour planned
either from the state at the loss ("loss": a runtime with `runtime.replan_lead_s = 0`) or from the
state the runtime's look-ahead predicts for loss + D ("ahead": the replica of the fleet's driver
flown on in the model, `planning.replan.fly_ahead`, what a free-running runtime asks its re-plan
helper for). UAV 3 of 4 lost at slot 200; the peak over slots 200-600.

    python docs/results/disturbance/replan_late.py D {loss,ahead} LAYOUTS > OUT.json
"""

import json
import sys
from pathlib import Path

import numpy as np

from evaluation.evaluate import evaluate
from evaluation.fleet_policy import FleetPolicy
from fleet_brain.driver import FleetDriver
from fleet_brain.replan_frames import Ahead, Mission, Request
from fleet_brain.teacher import TEACHER_TARGETS, TourTeacher
from planning.replan import TourReplanner
from planning.replan_service import answer
from planning.tours import layout_tours
from world_model.scenario import load_scenario

PAPER = Path(__file__).resolve().parents[3] / "scenarios" / "paper.toml"


class LateReplan(FleetPolicy):
    def __init__(self, delay_slots: int, mode: str):
        super().__init__(TourTeacher(), name=f"late re-plan ({mode}, {delay_slots} slots)", cfg=TEACHER_TARGETS)
        self.delay, self.mode = delay_slots, mode

    def reset(self, env) -> None:
        self.asked: tuple[int, tuple] | None = None
        self.ahead: Ahead | None = None
        self.replanner = TourReplanner(self.cfg)

        def at_loss(model, *state):  # the driver's replanner: no tour yet, the survivors re-space
            self.asked = (int(env.world.slot[0]), state)
            return None

        self.driver = FleetDriver(env.model, env.num_envs, self.cfg, replanner=at_loss)
        w = env.world
        self.driver.reset_tours(layout_tours(env.model, w.sensor_pos_m, w.uav_pos_m, self.cfg), self.chooser)

    def act(self, env, res):
        w, d = env.world, self.driver
        slot = int(w.slot[0])
        if self.mode == "ahead" and d.alive_was is not None and (d.alive_was & ~w.uav_alive).any():
            # as a free-running runtime does before the loss's step
            self.ahead = Ahead(
                d.replica(TourTeacher()), w.uav_pos_m[0].copy(), w.uav_energy_j[0].copy(), w.uav_alive[0].copy(), slot, self.delay
            )
        if self.asked is not None and slot >= self.asked[0] + self.delay:
            ok = env.model.sensor_operational(w)
            req = Request(0, *self.asked[1], ahead=self.ahead if self.mode == "ahead" else None)
            reply = answer(Mission(env.model, self.cfg), self.replanner, req)
            if reply.tour is not None:
                d.adopt_tour(0, reply.tour, w.uav_pos_m[0], w.uav_energy_j[0], w.uav_alive[0], w.sensor_age_s[0], ok[0])
            self.asked = None
        return super().act(env, res)


def main() -> None:
    delay, mode, layouts = int(sys.argv[1]), sys.argv[2], [int(x) for x in sys.argv[3].split(",")]
    if mode not in ("loss", "ahead"):
        raise SystemExit(f"mode {mode!r}: loss or ahead")
    per_layout = {}
    for layout in layouts:
        sc = load_scenario(str(PAPER), [f"sensors.layout_seed={layout}", "events.uav_lost=[[3,200]]"])
        r = evaluate(LateReplan(delay, mode), sc, episodes=1, seeds=(1,), peak_from_slot=200)
        per_layout[str(layout)] = {"peak_200_600_s": r["peak_aoi_window_s"]["mean"], "dead_uavs": r["dead_uavs"]}
        print(layout, per_layout[str(layout)], file=sys.stderr, flush=True)
    peaks = [v["peak_200_600_s"] for v in per_layout.values()]
    out = {"delay_slots": delay, "mode": mode, "mean_peak_200_600_s": float(np.mean(peaks)), "per_layout": per_layout}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
