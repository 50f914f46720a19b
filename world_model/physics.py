"""The paper's equations as pure, batched numpy functions (one home for the physics).

Conventions: batch first; horizontal positions are ``(..., 2)`` arrays of (x east, y north) in
metres; powers in watts, energies in joules, times in seconds. Nothing here keeps state. The two
per-UAV assignment loops (beams, separation) are compiled with numba (or run as plain Python,
`world_model.jit`); loops run in a fixed order so results do not depend on the batch size.
"""

from __future__ import annotations

import math

import numpy as np

from .disturbance import wind_moves
from .jit import njit
from .scenario import ChannelConfig, LaserConfig, RotorConfig


def propulsion_power_w(speed_mps: np.ndarray | float, rotor: RotorConfig) -> np.ndarray:
    """Eq. (4): rotary-wing propulsion power at horizontal speed v (Zeng et al. 2019).

    The induced term is P_beta * (sqrt(1 + v^4/(4 v0^4)) - v^2/(2 v0^2))^(1/2); the paper's
    typesetting nests the roots differently, see docs/assumptions.md.
    """
    v = np.asarray(speed_mps, dtype=np.float64)
    v0 = rotor.mean_induced_velocity_mps
    profile = rotor.blade_profile_power_w * (1.0 + 3.0 * v**2 / rotor.tip_speed_mps**2)
    induced = rotor.induced_power_w * np.sqrt(np.sqrt(1.0 + v**4 / (4.0 * v0**4)) - v**2 / (2.0 * v0**2))
    parasite = 0.5 * rotor.fuselage_drag_ratio * rotor.air_density_kgpm3 * rotor.rotor_solidity * rotor.rotor_disc_area_m2 * v**3
    return profile + induced + parasite


def min_power_speed_mps(rotor: RotorConfig, max_speed_mps: float = 60.0) -> tuple[float, float]:
    """v_e = argmin_v P(v) and P(v_e); eq. (4) is convex for v > 0 (Wu et al. 2020, Prop. 1)."""
    from scipy.optimize import minimize_scalar  # only `lbdsil scenario` needs it: a runtime never loads it

    res = minimize_scalar(
        lambda v: float(propulsion_power_w(v, rotor)), bounds=(0.0, max_speed_mps), method="bounded", options={"xatol": 1e-9}
    )
    return float(res.x), float(res.fun)


def worst_wind_power_w(ground_speed_mps: float, wind_mps: float, rotor: RotorConfig) -> float:
    """The highest eq. (4) power of a flight at ground speed v in a steady wind of speed w from any
    direction: the airspeed ranges over [|v - w|, v + w], and P falls up to v_e and rises after it
    (one minimum), so the highest lies at an end of that range. w = 0 gives P(v)."""
    v, w = float(ground_speed_mps), float(wind_mps)
    if w == 0.0:
        return float(propulsion_power_w(v, rotor))
    return float(max(propulsion_power_w(abs(v - w), rotor), propulsion_power_w(v + w, rotor)))


def worst_wind_j_per_m(ground_speed_mps: float, wind_mps: float, rotor: RotorConfig, max_airspeed_mps: float = math.inf) -> float:
    """The highest energy per metre of ground track (J/m) of a flight at ground speed v in a steady
    wind w from any direction, with the airspeed limited to `max_airspeed_mps` (where v would need
    more, the ground speed falls: `disturbance.wind_moves`): max over the track's direction of
    P(airspeed) / ground speed. With the limit out of reach, `worst_wind_power_w` / v."""
    v, w = float(ground_speed_mps), float(wind_mps)
    if w == 0.0 or v + w <= max_airspeed_mps:
        return worst_wind_power_w(v, w, rotor) / v
    angle = np.linspace(0.0, 2.0 * np.pi, 721)
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=-1)[None]
    ground, air = wind_moves(direction, np.ones((1, len(angle)), dtype=bool), np.array([[w, 0.0]]), v, max_airspeed_mps)
    if (ground <= 0).any():
        return math.inf
    return float(np.max(propulsion_power_w(air, rotor) / ground))


def los_probability(elevation_deg: np.ndarray, b1: float, b2: float) -> np.ndarray:
    """Al-Hourani LoS probability 1 / (1 + b1 exp(-b2 (theta - b1))), theta in degrees."""
    return 1.0 / (1.0 + b1 * np.exp(-b2 * (elevation_deg - b1)))


def rate_bps(horizontal_m: np.ndarray, altitude_m: float, tx_power_w: float, ch: ChannelConfig) -> np.ndarray:
    """Eq. (1): achievable rate (bit/s) of a sensor at horizontal distance `horizontal_m` from a UAV.

    Uses the 3-D distance sqrt(h^2 + H^2) (the paper's horizontal distance diverges under the UAV).
    """
    d2 = horizontal_m**2 + altitude_m**2
    elevation_deg = np.degrees(np.arctan2(altitude_m, horizontal_m))
    p_los = los_probability(elevation_deg, ch.los_b1, ch.los_b2)
    mu_los = 10.0 ** (-ch.excess_loss_los_db / 10.0)
    mu_nlos = 10.0 ** (-ch.excess_loss_nlos_db / 10.0)
    gain = p_los * mu_los + (1.0 - p_los) * mu_nlos
    snr_ref = 10.0 ** (ch.snr_ref_db / 10.0)
    snr = snr_ref * tx_power_w * gain / d2 ** (ch.path_loss_exponent / 2.0)
    return ch.bandwidth_hz * np.log2(1.0 + snr)


def laser_power_w(distance_3d_m: np.ndarray, laser: LaserConfig) -> np.ndarray:
    """Eq. (2): electrical power a UAV receives from one beam at 3-D distance d."""
    return laser.power_w * laser.efficiency * np.exp(-laser.attenuation_per_m * distance_3d_m)


@njit(cache=True, nogil=True)
def assign_beams(uav_pos_m, active, site_pos_m, charging_radius_m, site_lbd_ids, lbd_up):  # pragma: no cover - compiled
    """Give each active UAV inside a charging area at most one beam (LBD beam limits).

    uav_pos_m (B,U,2), active (B,U) bool, site_pos_m (D,3) distinct LBD positions,
    site_lbd_ids (D, C): the LBD behind each of a site's C beams (-1 pads sites with fewer),
    lbd_up (B, N_D) bool: the LBDs in service (an LBD out of service gives no beam).
    UAVs are served in index order, each by the nearest site (horizontally) with a free beam.
    Returns (site (B,U), lbd (B,U), horizontal distance to that site (B,U)); -1 / inf if uncharged.
    """
    B, U = active.shape
    D, C = site_lbd_ids.shape
    r2 = charging_radius_m * charging_radius_m
    site = np.full((B, U), -1, dtype=np.int64)
    lbd = np.full((B, U), -1, dtype=np.int64)
    dist = np.full((B, U), np.inf)
    used = np.zeros(D, dtype=np.int64)
    for b in range(B):
        used[:] = 0
        for d in range(D):  # the next beam of a site is its next LBD in service
            while used[d] < C and site_lbd_ids[d, used[d]] >= 0 and not lbd_up[b, site_lbd_ids[d, used[d]]]:
                used[d] += 1
        for u in range(U):
            if not active[b, u]:
                continue
            best, best_d2 = -1, np.inf
            for d in range(D):
                if used[d] >= C or site_lbd_ids[d, used[d]] < 0:
                    continue
                dx = uav_pos_m[b, u, 0] - site_pos_m[d, 0]
                dy = uav_pos_m[b, u, 1] - site_pos_m[d, 1]
                d2 = dx * dx + dy * dy
                if d2 <= r2 and d2 < best_d2:
                    best, best_d2 = d, d2
            if best >= 0:
                site[b, u] = best
                lbd[b, u] = site_lbd_ids[best, used[best]]
                dist[b, u] = np.sqrt(best_d2)
                used[best] += 1
                while used[best] < C and site_lbd_ids[best, used[best]] >= 0 and not lbd_up[b, site_lbd_ids[best, used[best]]]:
                    used[best] += 1
    return site, lbd, dist


@njit(cache=True, nogil=True)
def separation_violations(pos_m, alive, min_sep_m):  # pragma: no cover - compiled
    """Constraint (e): (B, U) bool, True where a live UAV is within min_sep_m of another live one."""
    B, U = alive.shape
    out = np.zeros((B, U), dtype=np.bool_)
    lim2 = min_sep_m * min_sep_m
    for b in range(B):
        for i in range(U):
            if not alive[b, i]:
                continue
            for j in range(i + 1, U):
                if not alive[b, j]:
                    continue
                dx = pos_m[b, i, 0] - pos_m[b, j, 0]
                dy = pos_m[b, i, 1] - pos_m[b, j, 1]
                if dx * dx + dy * dy <= lim2:
                    out[b, i] = True
                    out[b, j] = True
    return out


def inside_area(pos_m: np.ndarray, center_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Constraint (f): True where a horizontal position lies within the flight area."""
    d = pos_m - center_m
    return d[..., 0] ** 2 + d[..., 1] ** 2 <= radius_m**2


def communication_range_m(
    altitude_m: float, update_bits: float, slot_s: float, tx_power_w: float, ch: ChannelConfig, max_range_m: float = 1e5
) -> float:
    """Largest horizontal distance at which rate * slot_s >= update_bits (0 if never).

    Informational only (logs, docs, heuristics); collection itself evaluates eq. (1) every slot.
    """

    def ok(h: float) -> bool:
        return float(rate_bps(np.float64(h), altitude_m, tx_power_w, ch)) * slot_s >= update_bits

    if not ok(0.0):
        return 0.0
    lo, hi = 0.0, max_range_m
    if ok(hi):
        return hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo
