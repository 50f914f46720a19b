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
from dataclasses import dataclass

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


@dataclass(frozen=True)
class EntityInputs:
    """What the tokens of B fleets of U UAVs over S sensors are encoded from (arrays batch-first)."""

    uav_pos_m: np.ndarray
    """(B,U,2) the fleet's positions as this UAV's estimate sees them."""
    uav_energy_j: np.ndarray
    """(B,U) batteries."""
    uav_alive: np.ndarray
    """(B,U) bool."""
    slot: np.ndarray
    """(B,) the current slot."""
    sensor_pos_m: np.ndarray
    """(B,S,2)."""
    sensor_age_s: np.ndarray
    """(B,S) the shared age table."""
    sensor_ok: np.ndarray
    """(B,S) operational and present."""
    tour_pos: np.ndarray
    """(B,S) each sensor's arc fraction along the shared tour, in [0, 1)."""
    tour_len_m: np.ndarray
    """(B,) the tour's length."""
    last_sensor: np.ndarray
    """(B,U) each UAV's last reached sensor (-1: none; then its entry sensor, or the nearest
    sensor, stands in)."""
    target_pos_m: np.ndarray
    """(B,U,2) where each UAV is heading."""
    target_sensor: np.ndarray
    """(B,U) its sensor (-1: none or the charging area)."""
    charging: np.ndarray
    """(B,U) held by the energy guard."""
    spare_j: np.ndarray
    """(B,U) energy beyond the way home and the reserve."""
    allowed: np.ndarray
    """(B,U,S) the sensors the guard allows."""
    entry_sensor: np.ndarray
    """(B,U) the sensor each UAV joins the tour at (-1 once joined)."""
    open_mask: np.ndarray
    """(B,U,S) sensors worth flying to (operational, not yet in reach; energy aside)."""
    center_m: np.ndarray
    """(2,) the area's centre."""
    area_radius_m: float
    """Every length is divided by it."""
    site_xy_m: np.ndarray
    """(L,2) the laser beam directors."""
    home_radius_m: float
    """The charging radius."""
    capacity_j: float
    """Battery capacity (energies are divided by it)."""
    episode_slots: int
    """Slots per episode (the time feature is slot / episode_slots)."""

    def check(self) -> tuple[int, int, int]:
        """(B, U, S), after checking every array's shape (naming the first that is wrong)."""
        B, U = self.uav_energy_j.shape
        S = self.sensor_age_s.shape[1]
        dims = {"B": B, "U": U, "S": S, "2": 2}
        for name, shape in _SHAPES.items():
            check_shape(name, np.asarray(getattr(self, name)), tuple(dims[d] for d in shape))
        return B, U, S


# the shape of each array input, by dimension: fleets B, UAVs U, sensors S, and x, y
_SHAPES = {
    "uav_pos_m": "BU2",
    "uav_alive": "BU",
    "slot": "B",
    "sensor_pos_m": "BS2",
    "sensor_ok": "BS",
    "tour_pos": "BS",
    "tour_len_m": "B",
    "last_sensor": "BU",
    "target_pos_m": "BU2",
    "target_sensor": "BU",
    "charging": "BU",
    "spare_j": "BU",
    "allowed": "BUS",
    "entry_sensor": "BU",
    "open_mask": "BUS",
}


def encode_entities(x: EntityInputs, rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Tokens of every UAV of B fleets of U UAVs over S sensors.

    rows: the UAV indices whose tokens are wanted (those deciding); the other UAVs' tokens are
    zeros. A runtime's replica of a large fleet has a few deciders per slot: it pays for theirs,
    not the fleet's (the wanted rows are the very values of the full encoding).

    Returns own (B,U,Fo), sensors (B,U,S,Fs), sensor_mask (B,U,S) (operational and present),
    mates (B,U,U-1,Fm) (the other UAVs in index order), mate_mask (B,U,U-1) (alive), float32/bool.
    """
    B, U, S = x.check()
    Iw = np.arange(U) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    if Iw.size and not (Iw.min() >= 0 and Iw.max() < U):
        raise ValueError(f"rows must index the {U} UAVs, got {Iw.tolist()}")
    R = float(x.area_radius_m)
    own = _own_tokens(x, Iw, R)
    dist_all, ref, my_tour, ahead = _tour_place(x.uav_pos_m, x.sensor_pos_m, x.tour_pos, x.last_sensor, x.entry_sensor, Iw)
    dx, dy, dist, lead = _sensor_geometry(x.sensor_pos_m, x.uav_pos_m, x.uav_alive, dist_all, Iw, R)
    sensors = np.stack(
        [
            dx,
            dy,
            dist,
            np.broadcast_to(x.sensor_age_s[:, None, :] / AGE_SCALE_S, (B, len(Iw), S)),
            np.broadcast_to(x.sensor_ok[:, None, :], (B, len(Iw), S)).astype(np.float64),
            lead,
            *_sensor_tour(x.sensor_pos_m, x.site_xy_m, x.home_radius_m, ahead, x.tour_len_m, R),
            _claimed(x.uav_alive, x.target_sensor, Iw, S),
            x.allowed[:, Iw].astype(np.float64),
            (x.entry_sensor[:, Iw, None] == np.arange(S)).astype(np.float64),
            _tour_rank(ahead, x.last_sensor[:, Iw], x.open_mask[:, Iw]),
        ],
        axis=-1,
    )
    sensor_mask = np.broadcast_to(x.sensor_ok[:, None, :], (B, len(Iw), S)).copy()
    idx = _others(U)[Iw]  # (n,U-1)
    mates = _mate_tokens(x, Iw, ref, my_tour, R)
    out = {
        "own": own.astype(np.float32),
        "sensors": sensors.astype(np.float32),
        "sensor_mask": sensor_mask,
        "mates": mates.astype(np.float32),
        "mate_mask": x.uav_alive[:, idx].copy(),
    }
    if rows is None:
        return out
    full = {}
    for k, v in out.items():  # the wanted rows in place, zeros elsewhere
        a = np.zeros((B, U) + v.shape[2:], dtype=v.dtype)
        a[:, Iw] = v
        full[k] = a
    return full


def encode_tour_rank(uav_pos_m, sensor_pos_m, tour_pos, last_sensor, entry_sensor, open_mask, rows=None) -> np.ndarray:
    """(B,U,S) float32: the `tour_rank` column of `encode_entities`' sensor tokens alone, of the UAVs
    in `rows` (zeros for the others), from the same arrays: what the tour teacher reads, without
    the rest of the encoding."""
    B, U, S = open_mask.shape
    Iw = np.arange(U) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    _, _, _, ahead = _tour_place(uav_pos_m, sensor_pos_m, tour_pos, last_sensor, entry_sensor, Iw)
    rank = np.zeros((B, U, S), dtype=np.float32)
    rank[:, Iw] = _tour_rank(ahead, last_sensor[:, Iw], open_mask[:, Iw])
    return rank


def _tour_place(uav_pos_m, sensor_pos_m, tour_pos, last_sensor, entry_sensor, Iw):
    """dist_all (B,U,S), the tour reference ref (B,U) (the last sensor reached; before that the entry
    sensor, or the nearest one), its tour fraction my_tour (B,n) and each sensor's fraction ahead of
    it (B,n,S), for the UAVs Iw."""
    dist_all = np.linalg.norm(sensor_pos_m[:, None, :, :] - uav_pos_m[:, :, None, :], axis=-1)
    nearest_sensor = np.argmin(dist_all, axis=-1)
    ref = np.where(last_sensor >= 0, last_sensor, np.where(entry_sensor >= 0, entry_sensor, nearest_sensor))
    my_tour = np.take_along_axis(tour_pos, ref, axis=1)[:, Iw]
    ahead = (tour_pos[:, None, :] - my_tour[..., None]) % 1.0
    return dist_all, ref, my_tour, ahead


def _own_tokens(x: EntityInputs, Iw: np.ndarray, R: float) -> np.ndarray:
    """(B,n,Fo): the deciding UAVs' own features (OWN_FEATURES)."""
    B, n = x.uav_energy_j.shape[0], len(Iw)
    pos_i = x.uav_pos_m[:, Iw]
    rel = (pos_i - x.center_m) / R
    d_site = np.min(np.linalg.norm(pos_i[..., None, :] - x.site_xy_m, axis=-1), axis=-1)
    home_radius_m, capacity_j = x.home_radius_m, x.capacity_j
    return np.stack(
        [
            rel[..., 0],
            rel[..., 1],
            x.uav_energy_j[:, Iw] / capacity_j,
            np.broadcast_to((x.slot / x.episode_slots)[:, None], (B, n)),
            x.charging[:, Iw].astype(np.float64),
            (d_site - home_radius_m) / R,
            x.spare_j[:, Iw] / capacity_j,
            (d_site <= home_radius_m).astype(np.float64),
            np.broadcast_to(x.uav_alive.sum(axis=1, keepdims=True) / MAX_FLEET, (B, n)),
        ],
        axis=-1,
    )


def _sensor_geometry(sensor_pos_m, uav_pos_m, uav_alive, dist_all, Iw, R):
    """dx, dy, dist and lead (B,n,S): the nearest other alive UAV's distance minus mine, positive
    where this UAV is nearer (the nearest of all, or the second nearest where i is the nearest)."""
    off = (sensor_pos_m[:, None, :, :] - uav_pos_m[:, :, None, :])[:, Iw]
    dist = dist_all[:, Iw]
    alive_d = np.where(uav_alive[:, :, None], dist_all, np.inf)  # (B,U,S)
    first = np.argmin(alive_d, axis=1)  # (B,S)
    best = np.take_along_axis(alive_d, first[:, None, :], axis=1)[:, 0]
    without = alive_d.copy()
    np.put_along_axis(without, first[:, None, :], np.inf, axis=1)
    second = without.min(axis=1)
    nearest_other = np.where(first[:, None, :] == Iw[None, :, None], second[:, None, :], best[:, None, :])  # (B,n,S)
    lead = np.clip(np.where(np.isfinite(nearest_other), nearest_other - dist, 2 * R) / R, -2.0, 2.0)
    return off[..., 0] / R, off[..., 1] / R, dist / R, lead


def _sensor_tour(sensor_pos_m, site_xy_m, home_radius_m, ahead, tour_len_m, R):
    """tour_ahead, tour_ahead_r and inside_home (B,n,S)."""
    d_home = np.min(np.linalg.norm(sensor_pos_m[..., None, :] - site_xy_m, axis=-1), axis=-1)  # (B,S)
    inside = np.broadcast_to((d_home <= home_radius_m)[:, None, :], ahead.shape)
    return ahead, ahead * tour_len_m[:, None, None] / R, inside.astype(np.float64)


def _claimed(uav_alive, target_sensor, Iw, S):
    """(B,n,S): how many teammates are heading to each sensor."""
    B, U = uav_alive.shape
    live_target = np.where(uav_alive, target_sensor, -1)
    claims = np.zeros((B, S + 1))
    np.add.at(claims, (np.repeat(np.arange(B), U), np.where(live_target >= 0, live_target, S).ravel()), 1.0)
    mine = (live_target[:, Iw, None] == np.arange(S)).astype(np.float64)
    return claims[:, None, :S] - mine


def _tour_rank(ahead, last_sensor, open_mask):
    """(B,n,S): k / RANK_SCALE (capped at 1) for the k-th open sensor ahead on the tour, 1 for the
    others (the last one reached counts as a full lap away)."""
    eff = np.where((ahead == 0) & (last_sensor >= 0)[..., None], 1.0, ahead)
    key = np.where(open_mask, eff, np.inf)
    rank = np.argsort(np.argsort(key, axis=-1, kind="stable"), axis=-1, kind="stable")
    return np.where(open_mask, np.minimum(rank / RANK_SCALE, 1.0), 1.0)


def _mate_tokens(x: EntityInputs, Iw: np.ndarray, ref: np.ndarray, my_tour: np.ndarray, R: float) -> np.ndarray:
    """(B,n,U-1,Fm): the teammates of each deciding UAV, in index order (MATE_FEATURES)."""
    B, n = my_tour.shape
    idx = _others(x.uav_alive.shape[1])[Iw]  # (n,U-1)
    pos_i = x.uav_pos_m[:, Iw]
    m_off = x.uav_pos_m[:, idx, :] - pos_i[:, :, None, :]  # (B,n,U-1,2)
    m_tgt = x.target_pos_m[:, idx, :] - pos_i[:, :, None, :]
    mate_tour = np.take_along_axis(x.tour_pos, ref[:, idx].reshape(B, -1), axis=1).reshape(B, n, idx.shape[1])
    m_ahead = (mate_tour - my_tour[..., None]) % 1.0
    return np.stack(
        [
            m_off[..., 0] / R,
            m_off[..., 1] / R,
            np.linalg.norm(m_off, axis=-1) / R,
            x.uav_energy_j[:, idx] / x.capacity_j,
            m_tgt[..., 0] / R,
            m_tgt[..., 1] / R,
            m_ahead,
            m_ahead * x.tour_len_m[:, None, None] / R,
        ],
        axis=-1,
    )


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
