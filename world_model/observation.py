"""The one observation encoder (paper eq. 7, extended) and the global state for centralised critics.

The batched env and the per-UAV policy runtime both call `encode_observations`; the layout's
`version` is recorded in checkpoints and exported policies and checked when they load. Change
the feature set only together with OBS_LAYOUT_VERSION (and `upgrade_layout_dict`).

Layout version 4 (docs/assumptions.md explains each block): own state, the charging area, the K
nearest sensors in radio range, the M stalest operational sensors of the fleet's shared age table
(every collection is made by a fleet member, so the fleet knows every age exactly), optionally
with each stale sensor's "lead" (how much nearer this UAV is to it than the nearest teammate),
teammates' positions and batteries, optionally the hint (a unit vector to the lead-greedy stale
sensor), and a one-hot UAV index, always last. Older saved layouts read as version 4
(`upgrade_layout_dict`): v3 is v4 as it was before the version was bumped for the hint (a v3
layout saved without the hint fields had the hint off), v2 is v3 without the lead column.

Every column the encoder writes is looked up by its feature name in the layout
(`ObservationLayout.columns`), so reordering or extending a feature tuple below moves the data
with its name, and a name nothing writes is refused.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .checks import check_shape
from .jit import njit
from .scenario import Scenario

OBS_LAYOUT_VERSION = 4
# Feature names per block; `_encode` writes each column found by these names (`_encoder_columns`).
OWN_FEATURES = ("x", "y", "energy", "alive", "time")
CHARGE_FEATURES = ("site_dx", "site_dy", "boundary_dist", "inside")
SENSOR_FEATURES = ("dx", "dy", "age", "ok", "present")
STALE_FEATURES = ("dx", "dy", "age", "dist", "present")
STALE_LEAD_FEATURE = "lead"
TEAMMATE_FEATURES = ("dx", "dy", "energy", "alive")
HINT_FEATURES = ("dx", "dy")
AGENT_ID_BLOCK = "agent_id"


@dataclass(frozen=True)
class FeatureBlock:
    """`count` entries of `features`, named `{name}{k}.{feature}` if `indexed`, else `{name}.{feature}`
    (count 0 or 1: the block is off or on)."""

    name: str
    features: tuple[str, ...]
    count: int = 1
    indexed: bool = False

    def names(self) -> list[str]:
        if self.indexed:
            return [f"{self.name}{k}.{f}" for k in range(self.count) for f in self.features]
        return [f"{self.name}.{f}" for _ in range(self.count) for f in self.features]


@dataclass(frozen=True)
class ObservationLayout:
    """Everything the encoder needs; all of it comes from the scenario.

    The columns are `feature_names()`, block by block (`blocks()`); find them by name with
    `offset(name)`, `slice(block)` and `columns(block)` rather than by number. Rule: with
    `include_agent_id` the one-hot UAV index is the LAST n_uav columns (`agent_id.0` ..
    `agent_id.{n_uav-1}`), whatever other blocks a layout has: per-UAV actors route rows by
    `obs[..., D - n_uav:]` (training.nets.PerAgentActor, training.export._ExportedActor), so a
    block added later goes before it. The constructor checks this.
    """

    version: int
    n_uav: int
    max_sensors: int
    radius_m: float
    stale_sensors: int
    stale_lead: bool
    stale_hint: bool
    hint_speed_mps: float
    include_teammates: bool
    include_agent_id: bool
    area_center_m: tuple[float, float]
    area_radius_m: float
    charging_radius_m: float
    site_pos_m: tuple[tuple[float, float], ...]
    capacity_j: float
    episode_slots: int
    slot_s: float

    def __post_init__(self) -> None:
        if self.include_agent_id:
            ids = [f"{AGENT_ID_BLOCK}.{i}" for i in range(self.n_uav)]
            names = self.feature_names()
            if names[len(names) - self.n_uav :] != ids:
                raise ValueError(
                    f"observation layout: the agent id must be the last {self.n_uav} columns "
                    f"(per-UAV actors route by them), got {names[len(names) - self.n_uav :]}"
                )

    @classmethod
    def from_scenario(cls, sc: Scenario) -> ObservationLayout:
        sites = sorted({(float(p[0]), float(p[1])) for p in sc.laser.lbd_positions_m()})
        o = sc.observation
        return cls(
            version=OBS_LAYOUT_VERSION,
            n_uav=sc.uav.count,
            max_sensors=o.max_sensors,
            radius_m=o.radius_m,
            stale_sensors=o.stale_sensors,
            stale_lead=o.stale_lead,
            stale_hint=o.stale_hint,
            hint_speed_mps=o.hint_speed_mps,
            include_teammates=o.include_teammates,
            include_agent_id=o.include_agent_id,
            area_center_m=tuple(sc.area.center_m),
            area_radius_m=sc.area.radius_m,
            charging_radius_m=sc.laser.charging_radius_m,
            site_pos_m=tuple(sites),
            capacity_j=sc.uav.capacity_j,
            episode_slots=sc.time.episode_slots,
            slot_s=sc.time.slot_s,
        )

    @property
    def n_teammates(self) -> int:
        return self.n_uav - 1 if self.include_teammates else 0

    @functools.cached_property
    def dim(self) -> int:  # cached: the runtime asks on every decision
        return len(self._names)

    def blocks(self) -> tuple[FeatureBlock, ...]:
        """The feature blocks in column order (blocks that are off have count 0)."""
        stale = STALE_FEATURES + ((STALE_LEAD_FEATURE,) if self.stale_lead else ())
        return (
            FeatureBlock("own", OWN_FEATURES),
            FeatureBlock("charge", CHARGE_FEATURES),
            FeatureBlock("sensor", SENSOR_FEATURES, self.max_sensors, indexed=True),
            FeatureBlock("stale", stale, self.stale_sensors, indexed=True),
            FeatureBlock("mate", TEAMMATE_FEATURES, self.n_teammates, indexed=True),
            FeatureBlock("hint", HINT_FEATURES, int(self.stale_hint)),
            # last: see the class docstring
            FeatureBlock(AGENT_ID_BLOCK, tuple(str(i) for i in range(self.n_uav)), int(self.include_agent_id)),
        )

    @functools.cached_property
    def _names(self) -> tuple[str, ...]:
        return tuple(n for b in self.blocks() for n in b.names())

    @functools.cached_property
    def _index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self._names)}

    @functools.cached_property
    def _block_start(self) -> dict[str, int]:
        out, o = {}, 0
        for b in self.blocks():
            out[b.name] = o
            o += b.count * len(b.features)
        return out

    def feature_names(self) -> list[str]:
        return list(self._names)

    def offset(self, name: str) -> int:
        """Column of feature `name` (e.g. "own.energy", "stale2.lead", "agent_id.0")."""
        try:
            return self._index[name]
        except KeyError:
            raise ValueError(f"observation layout has no feature {name!r}") from None

    def block(self, name: str) -> FeatureBlock:
        for b in self.blocks():
            if b.name == name:
                return b
        raise ValueError(f"observation layout has no block {name!r}: choose from " + ", ".join(b.name for b in self.blocks()))

    def slice(self, name: str) -> slice:
        """Columns of block `name`, all entries (empty, at its place, when the block is off)."""
        b = self.block(name)
        start = self._block_start[name]
        return slice(start, start + b.count * len(b.features))

    def columns(self, name: str, features: tuple[str, ...] | None = None) -> np.ndarray:
        """(count, F) int64 columns of `features` (default: all of the block's) in each entry of
        block `name`, looked up by feature name."""
        b = self.block(name)
        feats = b.features if features is None else tuple(features)
        cols = np.empty((b.count, len(feats)), dtype=np.int64)
        for k in range(b.count):
            for j, f in enumerate(feats):
                cols[k, j] = self.offset(f"{name}{k}.{f}" if b.indexed else f"{name}.{f}")
        return cols

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Stable hash of the layout (for artifact manifests)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    @functools.cached_property
    def _write_columns(self) -> _WriteColumns:  # cached: looked up once per layout, not per call
        return _encoder_columns(self)

    @functools.cached_property
    def _geometry(self) -> _EncoderGeometry:
        f64 = np.float64
        return _EncoderGeometry(
            center_m=np.asarray(self.area_center_m, dtype=f64),
            area_radius_m=float(self.area_radius_m),
            site_xy_m=np.asarray(self.site_pos_m, dtype=f64).reshape(-1, 2),
            charging_radius_m=float(self.charging_radius_m),
            capacity_j=float(self.capacity_j),
            episode_slots=int(self.episode_slots),
            slot_s=float(self.slot_s),
            radius_m=float(self.radius_m),
            stale_lead=bool(self.stale_lead),
            stale_hint=bool(self.stale_hint),
            hint_speed_mps=float(self.hint_speed_mps),
            include_teammates=bool(self.include_teammates),
            include_agent_id=bool(self.include_agent_id),
        )


# Fields each older version lacks, with the value under which that version's columns are
# exactly v4's: v3 gained the hint fields before the version was bumped for them (a v3 layout
# saved without them had no hint), v2 also lacked the lead column.
_ADDED_SINCE = {
    2: {"stale_lead": False, "stale_hint": False, "hint_speed_mps": 5.0},
    3: {"stale_hint": False, "hint_speed_mps": 5.0},
}


def upgrade_layout_dict(saved: dict) -> dict:
    """A saved layout (checkpoint or artifact) in the current version's terms.

    A v2 or v3 layout becomes v4 with the fields it lacked filled in as "off"; the fields it
    has are kept, so comparing the result with a scenario's layout names each field that really
    differs (`interface.check_interface`, `policy_runtime.artifact.check_manifest`). Anything
    else (the current version, a newer one, not a dict) is returned as it is, and that comparison
    names the version.
    """
    if not isinstance(saved, dict) or saved.get("version") not in _ADDED_SINCE:
        return saved
    return {**_ADDED_SINCE[saved["version"]], **saved, "version": OBS_LAYOUT_VERSION}


# The quantities `_encode` computes, in the order it writes them, by the feature name of their
# column: the layout decides where each one goes.
_OWN_WRITES = ("x", "y", "energy", "alive", "time")
_CHARGE_WRITES = ("site_dx", "site_dy", "boundary_dist", "inside")
_SENSOR_WRITES = ("dx", "dy", "age", "ok", "present")
_STALE_WRITES = ("dx", "dy", "age", "dist", "present")
_MATE_WRITES = ("dx", "dy", "energy", "alive")
_HINT_WRITES = ("dx", "dy")


class _WriteColumns(NamedTuple):
    """Where `_encode` writes each quantity (a named tuple: the compiled kernel takes it whole)."""

    own: np.ndarray  # (5,)
    charge: np.ndarray  # (4,)
    sensor: np.ndarray  # (K, 5)
    stale: np.ndarray  # (M, 5)
    lead: np.ndarray  # (M,), -1 without the lead column
    mate: np.ndarray  # (U - 1 or 0, 4)
    hint: np.ndarray  # (2,) or (0,)
    agent_id: np.ndarray  # (U,) or (0,): column of UAV u's one


class _EncoderGeometry(NamedTuple):
    """The layout's scalars and sites as `_encode` reads them."""

    center_m: np.ndarray  # (2,)
    area_radius_m: float
    site_xy_m: np.ndarray  # (L, 2)
    charging_radius_m: float
    capacity_j: float
    episode_slots: int
    slot_s: float
    radius_m: float
    stale_lead: bool
    stale_hint: bool
    hint_speed_mps: float
    include_teammates: bool
    include_agent_id: bool


def _encoder_columns(lay: ObservationLayout) -> _WriteColumns:
    """Where `_encode` writes each quantity; refuses a layout with a column nothing writes."""
    m = lay.stale_sensors
    cols = _WriteColumns(
        own=lay.columns("own", _OWN_WRITES)[0],
        charge=lay.columns("charge", _CHARGE_WRITES)[0],
        sensor=lay.columns("sensor", _SENSOR_WRITES),
        stale=lay.columns("stale", _STALE_WRITES),
        lead=(lay.columns("stale", (STALE_LEAD_FEATURE,))[:, 0] if lay.stale_lead else np.full(m, -1, np.int64)),
        mate=lay.columns("mate", _MATE_WRITES),
        hint=lay.columns("hint", _HINT_WRITES).reshape(-1),
        agent_id=lay.columns(AGENT_ID_BLOCK).reshape(-1),
    )
    written = np.concatenate([a.reshape(-1) for a in cols])
    written = written[written >= 0]
    if len(written) != lay.dim or set(written.tolist()) != set(range(lay.dim)):
        unwritten = [n for i, n in enumerate(lay.feature_names()) if i not in set(written.tolist())]
        raise ValueError(f"observation layout: the encoder writes no value for {unwritten}")
    return cols


def encode_observations(
    layout: ObservationLayout,
    uav_pos_m: np.ndarray,
    uav_energy_j: np.ndarray,
    uav_alive: np.ndarray,
    slot: np.ndarray,
    sensor_pos_m: np.ndarray,
    sensor_age_s: np.ndarray,
    sensor_ok: np.ndarray,
    *,
    agent_index: np.ndarray | None = None,
    sensor_known: np.ndarray | None = None,
) -> np.ndarray:
    """Local observations (B, R, layout.dim) float32 for R observing UAVs of a fleet of U.

    Fleet state: uav_pos_m (B,U,2), uav_energy_j (B,U), uav_alive (B,U), slot (B,) completed
    slots. Sensors: sensor_pos_m (B,S,2), sensor_age_s (B,S) the fleet's age table, sensor_ok
    (B,S) status (operational). agent_index (B,R): the UAVs to encode (default all, R = U; the
    runtime passes its own index). sensor_known (B,R,S): sensors this UAV hears (default all
    within radio range). The radio block holds the K nearest heard sensors within `radius_m`,
    nearest first; the stale block the M operational sensors of highest age, stalest first;
    ties go to the lower sensor index; missing entries are zero.
    """
    B, U = uav_energy_j.shape
    S = sensor_age_s.shape[1]
    if layout.n_uav != U:
        raise ValueError(f"fleet has {U} UAVs, the layout expects {layout.n_uav}")
    check_shape("uav_pos_m", uav_pos_m, (B, U, 2))
    check_shape("uav_alive", uav_alive, (B, U))
    check_shape("slot", slot, (B,))
    check_shape("sensor_pos_m", sensor_pos_m, (B, S, 2))
    check_shape("sensor_ok", sensor_ok, (B, S))
    if agent_index is None:
        agent_index = np.broadcast_to(np.arange(U), (B, U))
    if agent_index.ndim != 2 or agent_index.shape[0] != B:
        raise ValueError(f"agent_index has shape {agent_index.shape}, expected ({B}, R)")
    R = agent_index.shape[1]
    if R and (agent_index.min() < 0 or agent_index.max() >= U):
        raise ValueError(f"agent_index must lie in [0, {U}), got {agent_index.min()}..{agent_index.max()}")
    use_known = sensor_known is not None
    if use_known:
        check_shape("sensor_known", sensor_known, (B, R, S))
    else:
        sensor_known = np.ones((1, 1, 1), dtype=bool)  # placeholder: every sensor is heard
    out = np.zeros((B, R, layout.dim), dtype=np.float32)
    f64 = np.float64
    _encode(
        np.ascontiguousarray(uav_pos_m, dtype=f64),
        np.ascontiguousarray(uav_energy_j, dtype=f64),
        np.ascontiguousarray(uav_alive, dtype=np.bool_),
        np.ascontiguousarray(slot, dtype=np.int64),
        np.asarray(sensor_pos_m, dtype=f64),
        np.ascontiguousarray(sensor_age_s, dtype=f64),
        np.ascontiguousarray(sensor_ok, dtype=np.bool_),
        np.ascontiguousarray(sensor_known, dtype=np.bool_),
        use_known,
        np.ascontiguousarray(agent_index, dtype=np.int64),
        layout._geometry,
        layout._write_columns,
        out,
    )
    return out


@njit(cache=True, nogil=True, inline="always")
def _keep_smallest(keys, ids, n, key, item):  # pragma: no cover - compiled
    """Insert (key, item) into the ascending list keys[:n] / ids[:n] of capacity len(keys), dropping
    the largest when full. Equal keys keep the earlier item first. Returns the new length."""
    cap = len(keys)
    if n == cap and key >= keys[cap - 1]:
        return n
    j = n if n < cap else cap - 1
    while j > 0 and keys[j - 1] > key:
        keys[j] = keys[j - 1]
        ids[j] = ids[j - 1]
        j -= 1
    keys[j] = key
    ids[j] = item
    return n + 1 if n < cap else n


@njit(cache=True, nogil=True)
def _encode(
    uav_pos_m,
    uav_energy_j,
    uav_alive,
    slot,
    sensor_pos_m,
    sensor_age_s,
    sensor_ok,
    sensor_known,
    use_known,
    agent_index,
    geo,
    cols,
    out,
):  # pragma: no cover - compiled
    """Fill out (B, R, dim); each value goes to the column `_encoder_columns` found for its name
    (c_sensor[j, 2]: the age of the j-th radio entry, ...):
    own      x, y (relative to the area centre, / area radius), energy / capacity, alive, slot / T;
    charge   dx, dy to the nearest LBD site (/ area radius), (distance - R_c) / R_c, inside R_c;
    sensors  k x [dx, dy (/ radio radius), age / (T t_d), ok, present], nearest first among the
             heard sensors within the radio radius (sorted insertion; ties keep the lower index);
    stale    m x [dx, dy (/ area radius), age / (T t_d), distance / (2 area radius), present
             (, lead)], stalest operational sensors first (ties keep the lower index); lead =
             (distance of the nearest other alive UAV - own distance) / (2 area radius), clipped
             to [-1, 1], 1 without an alive teammate;
    mates    (U - 1) x [dx, dy (/ area radius), energy / capacity, alive], in index order;
    hint     unit vector to the stale sensor with the highest age - distance / hint_speed among
             those this UAV leads (lead > 0; any, if it leads none), if enabled; 0 without one;
    agent id one-hot UAV index, if enabled.
    """
    center_m, area_radius_m, site_pos_m = geo.center_m, geo.area_radius_m, geo.site_xy_m
    charging_radius_m, capacity_j, episode_slots, slot_s = geo.charging_radius_m, geo.capacity_j, geo.episode_slots, geo.slot_s
    radius_m, stale_lead, stale_hint, hint_speed_mps = geo.radius_m, geo.stale_lead, geo.stale_hint, geo.hint_speed_mps
    include_teammates, include_agent_id = geo.include_teammates, geo.include_agent_id
    c_own, c_charge, c_sensor, c_stale, c_lead, c_mate, c_hint, c_id = cols
    B, R = agent_index.shape
    U = uav_energy_j.shape[1]
    S = sensor_pos_m.shape[1]
    D = site_pos_m.shape[0]
    k = c_sensor.shape[0]
    m = c_stale.shape[0]
    r2 = radius_m * radius_m
    age_scale_s = episode_slots * slot_s
    dist = np.empty(k)
    idx = np.empty(k, dtype=np.int64)
    all_d2 = np.empty(S)
    stale_key = np.empty(max(m, 1))  # minus the age: the smallest keys are the stalest
    stale_idx = np.empty(max(m, 1), dtype=np.int64)
    for b in range(B):
        # the stale list is the same for every UAV of env b
        ns = 0
        for s in range(S):
            if sensor_ok[b, s] and m > 0:
                ns = _keep_smallest(stale_key, stale_idx, ns, -sensor_age_s[b, s], s)
        for r in range(R):
            u = agent_index[b, r]
            ux = uav_pos_m[b, u, 0]
            uy = uav_pos_m[b, u, 1]
            out[b, r, c_own[0]] = (ux - center_m[0]) / area_radius_m
            out[b, r, c_own[1]] = (uy - center_m[1]) / area_radius_m
            out[b, r, c_own[2]] = uav_energy_j[b, u] / capacity_j
            out[b, r, c_own[3]] = 1.0 if uav_alive[b, u] else 0.0
            out[b, r, c_own[4]] = slot[b] / episode_slots
            best, best_d = 0, np.inf
            for d in range(D):
                dd = np.sqrt((site_pos_m[d, 0] - ux) ** 2 + (site_pos_m[d, 1] - uy) ** 2)
                if dd < best_d:
                    best, best_d = d, dd
            out[b, r, c_charge[0]] = (site_pos_m[best, 0] - ux) / area_radius_m
            out[b, r, c_charge[1]] = (site_pos_m[best, 1] - uy) / area_radius_m
            out[b, r, c_charge[2]] = (best_d - charging_radius_m) / charging_radius_m
            out[b, r, c_charge[3]] = 1.0 if best_d <= charging_radius_m else 0.0

            for s in range(S):  # branch-free pass (vectorises); selection below touches few sensors
                dx = sensor_pos_m[b, s, 0] - ux
                dy = sensor_pos_m[b, s, 1] - uy
                all_d2[s] = dx * dx + dy * dy
            n = 0
            for s in range(S):
                if all_d2[s] <= r2 and not (use_known and not sensor_known[b, r, s]):
                    n = _keep_smallest(dist, idx, n, all_d2[s], s)
            for j in range(n):
                s = idx[j]
                out[b, r, c_sensor[j, 0]] = (sensor_pos_m[b, s, 0] - ux) / radius_m
                out[b, r, c_sensor[j, 1]] = (sensor_pos_m[b, s, 1] - uy) / radius_m
                out[b, r, c_sensor[j, 2]] = sensor_age_s[b, s] / age_scale_s
                out[b, r, c_sensor[j, 3]] = 1.0 if sensor_ok[b, s] else 0.0
                out[b, r, c_sensor[j, 4]] = 1.0
            best_score, best_s, best_d = -np.inf, -1, 0.0
            for j in range(ns):
                s = stale_idx[j]
                own_d = np.sqrt(all_d2[s])
                mate_d = np.inf
                if stale_lead or stale_hint:
                    for v in range(U):
                        if v != u and uav_alive[b, v]:
                            dd = np.sqrt(
                                (sensor_pos_m[b, s, 0] - uav_pos_m[b, v, 0]) ** 2
                                + (sensor_pos_m[b, s, 1] - uav_pos_m[b, v, 1]) ** 2
                            )
                            mate_d = min(mate_d, dd)
                if stale_hint:
                    score = sensor_age_s[b, s] - own_d / hint_speed_mps - (0.0 if mate_d > own_d else 1e4)
                    if score > best_score:
                        best_score, best_s, best_d = score, s, own_d
                out[b, r, c_stale[j, 0]] = (sensor_pos_m[b, s, 0] - ux) / area_radius_m
                out[b, r, c_stale[j, 1]] = (sensor_pos_m[b, s, 1] - uy) / area_radius_m
                out[b, r, c_stale[j, 2]] = sensor_age_s[b, s] / age_scale_s
                out[b, r, c_stale[j, 3]] = own_d / (2.0 * area_radius_m)
                out[b, r, c_stale[j, 4]] = 1.0
                if stale_lead:
                    out[b, r, c_lead[j]] = min(1.0, max(-1.0, (mate_d - own_d) / (2.0 * area_radius_m)))
            if stale_hint and best_s >= 0 and best_d > 0:
                out[b, r, c_hint[0]] = (sensor_pos_m[b, best_s, 0] - ux) / best_d
                out[b, r, c_hint[1]] = (sensor_pos_m[b, best_s, 1] - uy) / best_d
            if include_teammates:
                j = 0
                for v in range(U):
                    if v == u:
                        continue
                    out[b, r, c_mate[j, 0]] = (uav_pos_m[b, v, 0] - ux) / area_radius_m
                    out[b, r, c_mate[j, 1]] = (uav_pos_m[b, v, 1] - uy) / area_radius_m
                    out[b, r, c_mate[j, 2]] = uav_energy_j[b, v] / capacity_j
                    out[b, r, c_mate[j, 3]] = 1.0 if uav_alive[b, v] else 0.0
                    j += 1
            if include_agent_id:
                out[b, r, c_id[u]] = 1.0


def global_state_dim(n_uav: int, n_sensor: int) -> int:
    return 4 * n_uav + 4 * n_sensor + 1


def encode_global_state(
    layout: ObservationLayout,
    uav_pos_m: np.ndarray,
    uav_energy_j: np.ndarray,
    uav_alive: np.ndarray,
    slot: np.ndarray,
    sensor_pos_m: np.ndarray,
    sensor_age_s: np.ndarray,
    sensor_ok: np.ndarray,
    sensor_xy: np.ndarray | None = None,
) -> np.ndarray:
    """Global state S_t (eq. 6) for centralised critics: (B, 4U + 4S + 1) float32, in blocks:
    UAV x, y (U each, interleaved per UAV), UAV energy fraction (U), alive (U); sensor x, y
    (interleaved, 2S), age fraction (S), status (S); time fraction (1). `sensor_xy` may pass the
    sensor block precomputed by `normalised_sensor_xy` (sensors do not move within an episode).
    """
    B, U = uav_energy_j.shape
    S = sensor_age_s.shape[1]
    center = np.asarray(layout.area_center_m)
    out = np.empty((B, global_state_dim(U, S)), dtype=np.float32)
    out[:, 0 : 2 * U] = ((uav_pos_m - center) / layout.area_radius_m).reshape(B, 2 * U)
    out[:, 2 * U : 3 * U] = uav_energy_j / layout.capacity_j
    out[:, 3 * U : 4 * U] = uav_alive
    o = 4 * U
    out[:, o : o + 2 * S] = normalised_sensor_xy(layout, sensor_pos_m) if sensor_xy is None else sensor_xy
    out[:, o + 2 * S : o + 3 * S] = sensor_age_s / (layout.episode_slots * layout.slot_s)
    out[:, o + 3 * S : o + 4 * S] = sensor_ok
    out[:, -1] = slot / layout.episode_slots
    return out


def normalised_sensor_xy(layout: ObservationLayout, sensor_pos_m: np.ndarray) -> np.ndarray:
    """(B, 2S) float32 sensor positions relative to the area centre, / area radius."""
    B = sensor_pos_m.shape[0]
    center = np.asarray(layout.area_center_m)
    return ((sensor_pos_m - center) / layout.area_radius_m).reshape(B, -1).astype(np.float32)
