"""Reward of eq. (10)-(11): r = alpha r_a + beta r_p + gamma r_s, components kept apart.

r_a (AoI, shared by the fleet): -(w * growth of the episode's peak AoI in the slot
    + (1 - w) * mean age * t_d / (T t_d) [+ w_e * sum of ages above tau * t_d / (T t_d)]) / (T t_d).
    The peak part telescopes: over an episode it sums to -peak AoI / (T t_d),
    so the return measures the evaluation metric itself; the mean
    part sums to -(time-averaged mean age) / (T t_d) and gives a dense signal. Each in [-1, 0].
r_s (collection, per UAV): sum over the updates this UAV collected in the slot of
    (age / (T t_d)) ** p, p = collection_age_exponent; p > 1 makes stale sensors worth more.
r_p (energy and constraints, per UAV), eq. (10) with d_c the distance still to fly:
    E <= E_phi: -d_c * pen_low_per_m, d_c = distance to the charging-area boundary from outside;
    E == E   : -d_c * pen_full_per_m, d_c = distance to the boundary from inside (leave when full);
    otherwise r_0; plus -geofence_penalty per refused move, -collision_penalty per slot in
    violation of the separation d, -death_penalty in the slot the UAV runs dry.
UAVs dead at the start of the slot get 0. The evaluation metric is peak AoI, never this reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import SlotEvents, WorldModel, WorldState


@dataclass
class RewardParts:
    aoi: np.ndarray  # r_a (B, U)
    penalty: np.ndarray  # r_p (B, U)
    collection: np.ndarray  # r_s (B, U)
    total: np.ndarray  # alpha r_a + beta r_p + gamma r_s (+ shaping) (B, U)


def staleness_potential(model: WorldModel, state: WorldState) -> np.ndarray:
    """(B,) Phi of reward.staleness_shaping: -sum_s (age_s / (T t_d))^p d_min(s) / (2 R)."""
    sc = model.scenario
    ok = model.sensor_operational(state)
    w = np.where(ok, (state.sensor_age_s / (sc.time.episode_slots * sc.time.slot_s)) ** sc.reward.collection_age_exponent, 0.0)
    d = np.hypot(*(state.sensor_pos_m[:, :, None, :] - state.uav_pos_m[:, None, :, :]).transpose(3, 0, 1, 2))
    d = np.where(state.uav_alive[:, None, :], d, np.inf).min(axis=2)  # (B, S) nearest live UAV
    d = np.where(np.isfinite(d), d, 2 * sc.area.radius_m)
    return -(w * d).sum(axis=1) / (2 * sc.area.radius_m)


def nearest_site_distance_m(model: WorldModel, pos_m: np.ndarray) -> np.ndarray:
    """(B, U) horizontal distance to the nearest LBD site."""
    d = pos_m[:, :, None, :] - model.site_pos_m[None, None, :, :2]
    return np.sqrt(np.min(d[..., 0] ** 2 + d[..., 1] ** 2, axis=2))


def compute_rewards(
    model: WorldModel,
    state: WorldState,
    ev: SlotEvents,
    refused: np.ndarray,
    alive_before: np.ndarray,
    shaping: np.ndarray | None = None,
) -> RewardParts:
    """`shaping` (B,): Phi(s') - Phi(s) of this slot, added (weighted) for every live UAV."""
    sc = model.scenario
    rc = sc.reward
    horizon_s = sc.time.episode_slots * sc.time.slot_s
    t_d = sc.time.slot_s
    fleet = rc.aoi_peak_weight * ev.peak_increase_s + (1.0 - rc.aoi_peak_weight) * ev.age_mean_s * t_d / horizon_s
    if rc.aoi_excess_weight > 0:
        ok = model.sensor_operational(state)
        excess = np.where(ok, np.maximum(state.sensor_age_s - rc.aoi_excess_threshold_s, 0.0), 0.0).sum(axis=1)
        fleet = fleet + rc.aoi_excess_weight * excess * t_d / horizon_s
    r_a = np.where(alive_before, -(fleet / horizon_s)[:, None], 0.0)
    r_s = np.where(alive_before, ev.collected_score, 0.0)

    rcharge = sc.laser.charging_radius_m
    dist = nearest_site_distance_m(model, state.uav_pos_m)
    energy = state.uav_energy_j
    low = energy <= rc.low_energy_fraction * sc.uav.capacity_j
    full = energy >= sc.uav.capacity_j
    r_p = np.where(
        low,
        -np.maximum(dist - rcharge, 0.0) * rc.pen_low_per_m,
        np.where(full, -np.maximum(rcharge - dist, 0.0) * rc.pen_full_per_m, rc.r0),
    )
    r_p = r_p - rc.geofence_penalty * refused - rc.collision_penalty * ev.separation
    r_p = np.where(alive_before, r_p - rc.death_penalty * ev.died, 0.0)
    total = rc.alpha * r_a + rc.beta * r_p + rc.gamma * r_s
    if shaping is not None and rc.staleness_shaping > 0:
        total = total + np.where(alive_before, rc.staleness_shaping * shaping[:, None], 0.0)
    return RewardParts(aoi=r_a, penalty=r_p, collection=r_s, total=total)
