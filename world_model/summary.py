"""Derived quantities of a scenario, for `lbdsil scenario` and the docs."""

from __future__ import annotations

from . import physics
from .dynamics import WorldModel
from .observation import ObservationLayout
from .scenario import Scenario


def describe_scenario(sc: Scenario) -> dict:
    model = WorldModel.from_scenario(sc)
    v_e, p_min = physics.min_power_speed_mps(sc.rotor)
    laser_above_w = float(physics.laser_power_w(abs(sc.uav.altitude_m - model.site_pos_m[0, 2]), sc.laser))
    return {
        "scenario": sc.to_dict(),
        "derived": {
            "hover_power_w": model.hover_power_w,
            "cruise_power_w": model.move_power_w,
            "min_power_speed_mps": v_e,
            "min_power_w": p_min,
            "laser_power_above_lbd_w": laser_above_w,
            "net_charge_power_hover_w": laser_above_w - model.hover_power_w,
            "collection_range_m": model.comm_range_m,
            "step_m": model.step_m,
            "lbd_sites": model.site_pos_m.tolist(),
            "beams_per_site": model.site_capacity.tolist(),
            "endurance_at_cruise_s": sc.uav.capacity_j / model.move_power_w,
            "obs_dim": ObservationLayout.from_scenario(sc).dim,
            "n_actions": model.n_actions,
        },
    }
