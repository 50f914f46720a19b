"""The fleet policy's observation: entities (sensors, teammates) with masks, for any fleet and field size.

One function, `encode_entities`, used by the target-level wrapper of the batched env and by the
policy runtime. Unlike the paper's flat vector (`observation.py`) nothing here depends on the
number of UAVs or sensors: a policy reads sets of tokens and pools over them, so one artifact
serves fleets of 2-16 UAVs and fields of 30-100 sensors (the shipped one's ranges). Every length
is divided by the area radius and every age by `AGE_SCALE_S`, so the features of a 700 m area
look like those of a 400 m one.

Tokens (ENTITY_LAYOUT_VERSION 2; feature names below, in column order):
- own: position in the area, battery, time, guard state, the way home, spare energy;
- sensors (S): offset and distance, age, status, lead (how much nearer this UAV is than the
  nearest teammate), position along the fleet's shared tour counted forward from this UAV's last
  sensor, inside the charging area, teammates already heading there, allowed by the energy guard,
  this UAV's entry onto the tour (until it has joined), and its rank among the open sensors ahead
  on the tour (0 for the next one; v1 left out the claimed ones, which made UAVs that close up on
  a teammate leapfrog it instead of keeping their place on the tour);
- teammates (U - 1): offset and distance, battery, the offset of their target, their place on
  the tour ahead of this UAV.

The shared tour (a closed TSP-with-neighbourhoods order of the sensors, `planning.tspn`) and each
UAV's entry sensor on it (the cycle planner's join formula) are inputs: `tour_pos` (B, S) in
[0, 1) is each sensor's arc fraction along the tour. Like the age table, they are fleet-wide
knowledge every UAV computes from the layout and the start positions.
"""

from __future__ import annotations

import functools

import numpy as np

from .checks import check_shape

ENTITY_LAYOUT_VERSION = 2
AGE_SCALE_S = 300.0
OWN_FEATURES = ("x", "y", "energy", "time", "charging", "home_dist", "spare", "inside_home", "fleet")
SENSOR_FEATURES = (
    "dx",
    "dy",
    "dist",
    "age",
    "ok",
    "lead",
    "tour_ahead",
    "tour_ahead_r",
    "inside_home",
    "claimed",
    "allowed",
    "entry",
    "tour_rank",
)
RANK_SCALE = 10.0  # tour_rank: k-th open sensor ahead, k / RANK_SCALE, capped at 1
MATE_FEATURES = ("dx", "dy", "dist", "energy", "target_dx", "target_dy", "tour_ahead", "tour_ahead_r")
MAX_FLEET = 8.0  # scale of the fleet-size feature only; larger fleets still encode


@functools.lru_cache(maxsize=64)
def _others(U: int) -> np.ndarray:
    """(U, U-1): row i lists every UAV but i, in index order."""
    idx = np.array([[j for j in range(U) if j != i] for i in range(U)], dtype=np.int64).reshape(U, max(U - 1, 0))
    idx.flags.writeable = False
    return idx


def encode_entities(
    *,
    uav_pos_m: np.ndarray,
    uav_energy_j: np.ndarray,
    uav_alive: np.ndarray,
    slot: np.ndarray,
    sensor_pos_m: np.ndarray,
    sensor_age_s: np.ndarray,
    sensor_ok: np.ndarray,
    tour_pos: np.ndarray,
    tour_len_m: np.ndarray,
    last_sensor: np.ndarray,
    target_pos_m: np.ndarray,
    target_sensor: np.ndarray,
    charging: np.ndarray,
    spare_j: np.ndarray,
    allowed: np.ndarray,
    entry_sensor: np.ndarray,
    open_mask: np.ndarray,
    center_m: np.ndarray,
    area_radius_m: float,
    site_xy_m: np.ndarray,
    home_radius_m: float,
    capacity_j: float,
    episode_slots: int,
    rows: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Tokens of every UAV of B fleets of U UAVs over S sensors.

    Fleet: uav_pos_m (B,U,2) as this UAV's estimate sees them, uav_energy_j, uav_alive (B,U),
    slot (B,). Sensors: sensor_pos_m (B,S,2), sensor_age_s (B,S) the shared age table,
    sensor_ok (B,S). Tour: tour_pos (B,S) in [0,1), last_sensor (B,U) index of each UAV's last
    reached sensor (-1: none; then its entry sensor, or the nearest sensor, stands in). Targets: target_pos_m (B,U,2) where
    each UAV is heading, target_sensor (B,U) its sensor (-1: none or the charging area). Guard:
    charging (B,U), spare_j (B,U) energy beyond the way home and reserve, allowed (B,U,S) sensors
    the guard allows. entry_sensor (B,U): the sensor each UAV joins the tour at (-1 once joined).
    open_mask (B,U,S): sensors worth flying to (operational, not yet in reach; energy aside).
    rows: the UAV indices whose tokens are wanted (those deciding); the other UAVs' tokens are
    zeros. A runtime's replica of a large fleet has a few deciders per slot: it pays for theirs,
    not the fleet's (the wanted rows are the very values of the full encoding).

    Returns own (B,U,Fo), sensors (B,U,S,Fs), sensor_mask (B,U,S) (operational and present),
    mates (B,U,U-1,Fm) (the other UAVs in index order), mate_mask (B,U,U-1) (alive), float32/bool.
    """
    B, U = uav_energy_j.shape
    S = sensor_age_s.shape[1]
    for name, arr, shape in (
        ("uav_pos_m", uav_pos_m, (B, U, 2)),
        ("uav_alive", uav_alive, (B, U)),
        ("slot", slot, (B,)),
        ("sensor_pos_m", sensor_pos_m, (B, S, 2)),
        ("sensor_ok", sensor_ok, (B, S)),
        ("tour_pos", tour_pos, (B, S)),
        ("tour_len_m", tour_len_m, (B,)),
        ("last_sensor", last_sensor, (B, U)),
        ("target_pos_m", target_pos_m, (B, U, 2)),
        ("target_sensor", target_sensor, (B, U)),
        ("charging", charging, (B, U)),
        ("spare_j", spare_j, (B, U)),
        ("allowed", allowed, (B, U, S)),
        ("entry_sensor", entry_sensor, (B, U)),
        ("open_mask", open_mask, (B, U, S)),
    ):
        check_shape(name, np.asarray(arr), shape)
    idx_rows = np.arange(U) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    if idx_rows.size and not (idx_rows.min() >= 0 and idx_rows.max() < U):
        raise ValueError(f"rows must index the {U} UAVs, got {idx_rows.tolist()}")
    Iw, n = idx_rows, len(idx_rows)
    R = float(area_radius_m)
    pos_i = uav_pos_m[:, Iw]
    rel = (pos_i - center_m) / R
    d_site = np.min(np.linalg.norm(pos_i[..., None, :] - site_xy_m, axis=-1), axis=-1)
    own = np.stack(
        [
            rel[..., 0],
            rel[..., 1],
            uav_energy_j[:, Iw] / capacity_j,
            np.broadcast_to((slot / episode_slots)[:, None], (B, n)),
            charging[:, Iw].astype(np.float64),
            (d_site - home_radius_m) / R,
            spare_j[:, Iw] / capacity_j,
            (d_site <= home_radius_m).astype(np.float64),
            np.broadcast_to(uav_alive.sum(axis=1, keepdims=True) / MAX_FLEET, (B, n)),
        ],
        axis=-1,
    )

    off_all = sensor_pos_m[:, None, :, :] - uav_pos_m[:, :, None, :]  # (B,U,S,2)
    dist_all = np.linalg.norm(off_all, axis=-1)  # (B,U,S)
    off, dist = off_all[:, Iw], dist_all[:, Iw]
    # lead: nearest other alive UAV's distance minus mine (positive: I am nearer)
    # (the nearest alive UAV but i: the nearest of all, or the second nearest where i is the nearest)
    alive_d = np.where(uav_alive[:, :, None], dist_all, np.inf)  # (B,U,S)
    first = np.argmin(alive_d, axis=1)  # (B,S)
    best = np.take_along_axis(alive_d, first[:, None, :], axis=1)[:, 0]
    without = alive_d.copy()
    np.put_along_axis(without, first[:, None, :], np.inf, axis=1)
    second = without.min(axis=1)
    nearest_other = np.where(first[:, None, :] == Iw[None, :, None], second[:, None, :], best[:, None, :])  # (B,n,S)
    lead = np.clip(np.where(np.isfinite(nearest_other), nearest_other - dist, 2 * R) / R, -2.0, 2.0)
    nearest_sensor = np.argmin(dist_all, axis=-1)
    # tour reference: the last sensor reached; before that the entry sensor (or the nearest one)
    ref = np.where(last_sensor >= 0, last_sensor, np.where(entry_sensor >= 0, entry_sensor, nearest_sensor))
    my_tour = np.take_along_axis(tour_pos, ref, axis=1)[:, Iw]  # (B,n)
    ahead = (tour_pos[:, None, :] - my_tour[..., None]) % 1.0
    d_home = np.min(np.linalg.norm(sensor_pos_m[..., None, :] - site_xy_m, axis=-1), axis=-1)  # (B,S)
    inside = np.broadcast_to((d_home <= home_radius_m)[:, None, :], (B, n, S))
    live_target = np.where(uav_alive, target_sensor, -1)
    claims = np.zeros((B, S + 1))
    np.add.at(claims, (np.repeat(np.arange(B), U), np.where(live_target >= 0, live_target, S).ravel()), 1.0)
    claims = claims[:, :S]
    mine = (live_target[:, Iw, None] == np.arange(S)).astype(np.float64)
    claimed = claims[:, None, :] - mine  # teammates heading there
    # k-th open sensor ahead on the tour (the last one reached counts as a full lap away)
    eff = np.where((ahead == 0) & (last_sensor[:, Iw] >= 0)[..., None], 1.0, ahead)
    cand = open_mask[:, Iw]
    key = np.where(cand, eff, np.inf)
    rank = np.argsort(np.argsort(key, axis=-1, kind="stable"), axis=-1, kind="stable")
    tour_rank = np.where(cand, np.minimum(rank / RANK_SCALE, 1.0), 1.0)
    sensors = np.stack(
        [
            off[..., 0] / R,
            off[..., 1] / R,
            dist / R,
            np.broadcast_to(sensor_age_s[:, None, :] / AGE_SCALE_S, (B, n, S)),
            np.broadcast_to(sensor_ok[:, None, :], (B, n, S)).astype(np.float64),
            lead,
            ahead,
            ahead * tour_len_m[:, None, None] / R,
            inside.astype(np.float64),
            claimed,
            allowed[:, Iw].astype(np.float64),
            (entry_sensor[:, Iw, None] == np.arange(S)).astype(np.float64),
            tour_rank,
        ],
        axis=-1,
    )
    sensor_mask = np.broadcast_to(sensor_ok[:, None, :], (B, n, S)).copy()

    idx = _others(U)[Iw]  # (n,U-1)
    m_off = uav_pos_m[:, idx, :] - pos_i[:, :, None, :]  # (B,n,U-1,2)
    m_tgt = target_pos_m[:, idx, :] - pos_i[:, :, None, :]
    mate_ref = ref[:, idx]
    mate_tour = np.take_along_axis(tour_pos, mate_ref.reshape(B, -1), axis=1).reshape(B, n, max(U - 1, 0))
    m_ahead = (mate_tour - my_tour[..., None]) % 1.0
    mates = np.stack(
        [
            m_off[..., 0] / R,
            m_off[..., 1] / R,
            np.linalg.norm(m_off, axis=-1) / R,
            uav_energy_j[:, idx] / capacity_j,
            m_tgt[..., 0] / R,
            m_tgt[..., 1] / R,
            m_ahead,
            m_ahead * tour_len_m[:, None, None] / R,
        ],
        axis=-1,
    )
    mate_mask = uav_alive[:, idx]
    out = {
        "own": own.astype(np.float32),
        "sensors": sensors.astype(np.float32),
        "sensor_mask": sensor_mask,
        "mates": mates.astype(np.float32),
        "mate_mask": mate_mask.copy(),
    }
    if rows is None:
        return out
    full = {}
    for k, v in out.items():  # the wanted rows in place, zeros elsewhere
        a = np.zeros((B, U) + v.shape[2:], dtype=v.dtype)
        a[:, Iw] = v
        full[k] = a
    return full


def tour_positions(order: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """(S,) arc fraction in [0, 1) of each point along the closed tour visiting `order` (Euclidean legs)."""
    order = np.asarray(order, dtype=np.int64)
    if sorted(order.tolist()) != list(range(len(points_m))):
        raise ValueError(f"tour order must be a permutation of the {len(points_m)} sensors")
    pts = points_m[order]
    legs = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(legs)[:-1]])
    # coincident points (overlapping discs share a touch point) keep their tour order: each step
    # adds 1 cm, so the fractions rise strictly (and stay apart in float32) and stay below 1
    eps_m = 0.01
    frac = (arc + eps_m * np.arange(len(order))) / (legs.sum() + eps_m * len(order))
    pos = np.empty(len(order))
    pos[order] = frac
    return pos
