"""The fleet policy as a slot-level `Policy`: any target-level chooser (the learned actor of an
artifact, a network in training, the tour teacher) flown through `fleet_brain.driver.FleetDriver`."""

from __future__ import annotations

import numpy as np

from fleet_brain.driver import FleetDriver
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from planning.replan import TourReplanner
from planning.tours import layout_tours
from world_model import BatchedEnv, StepResult


class FleetPolicy:
    """Slot-level policy (the `evaluation.policy.Policy` protocol) around a target-level chooser."""

    def __init__(
        self, chooser, name: str = "fleet", cfg: TargetConfig = TargetConfig(), position_noise_m: float = 0.0, seed: int = 0
    ):
        self.chooser, self.name, self.cfg = chooser, name, cfg
        self.noise_m = float(position_noise_m)
        self.rng = np.random.default_rng(seed)

    def reset(self, env: BatchedEnv) -> None:
        # a loss mid-episode: the survivors fly a tour planned from the state then (planning.replan)
        self.driver = FleetDriver(env.model, env.num_envs, self.cfg, replanner=TourReplanner(self.cfg))
        tours = layout_tours(env.model, env.world.sensor_pos_m, env.world.uav_pos_m, self.cfg)
        self.driver.reset_tours(tours, self.chooser)

    def act(self, env: BatchedEnv, res: StepResult) -> np.ndarray:
        w = env.world
        ok = env.model.sensor_operational(w)
        seen = None
        if self.noise_m > 0:
            seen = w.uav_pos_m + self.rng.normal(0.0, self.noise_m, w.uav_pos_m.shape)
        self.driver.current_slot = int(w.slot[0])
        return self.driver.step(
            w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok, seen_pos_m=seen
        )


def teacher_policy(cfg: TargetConfig = TargetConfig()) -> FleetPolicy:
    return FleetPolicy(TourTeacher(), name="fleet:tour-teacher", cfg=cfg)
