"""World state and the per-slot update: motion, collection/AoI, sensor energy, UAV energy ledger.

`WorldModel` holds what a scenario fixes (constants, action table, LBD sites); `WorldState` holds
batched arrays that change. `advance_slot` is the single update used by the batched env and the
real-time world process; `apply_moves` turns discrete actions into positions for the env (the
world process integrates continuous motion itself and calls `advance_slot` with the result).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from . import disturbance, physics
from .disturbance import Disturbances
from .geometry import nearest_uav_in_range
from .scenario import Scenario

# Compass moves, index order N, NE, E, SE, S, SW, W, NW (x east, y north), then hold.
MOVE_NAMES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
N_MOVES = len(MOVE_NAMES)
"""Number of compass moves: the paper's whole action set (indices 0 .. N_MOVES - 1)."""
HOLD_ACTION = 8
"""Index of "hold" (hover in place), the action after the eight compass moves. Only valid when
the scenario sets `actions.allow_hold` (then n_actions = N_MOVES + 1); without it the policy's
action set is the compass moves alone."""
ACTION_NAMES = MOVE_NAMES + ("HOLD",)
_S = np.sqrt(0.5)
ACTION_DIRECTIONS = np.array(
    [[0, 1], [_S, _S], [1, 0], [_S, -_S], [0, -1], [-_S, -_S], [-1, 0], [-_S, _S], [0, 0]], dtype=np.float64
)


@dataclass(frozen=True)
class WorldModel:
    """Scenario constants compiled to arrays; build with `WorldModel.from_scenario`."""

    scenario: Scenario
    n_uav: int
    n_sensor: int
    n_actions: int
    step_m: float
    move_power_w: float
    hover_power_w: float
    center_m: np.ndarray  # (2,)
    site_pos_m: np.ndarray  # (D, 3) distinct LBD positions
    site_capacity: np.ndarray  # (D,) beams available at each site
    site_lbd_ids: np.ndarray  # (D, max capacity) LBD index serving the k-th UAV at a site, -1 pad
    comm_range_m: float  # horizontal range where eq. (1) gives rate * t_d >= V
    start_pos_m: np.ndarray  # (U, 2)
    faulty_from_slot: np.ndarray  # (S,) int, a large value for sensors that never fail

    @classmethod
    def from_scenario(cls, sc: Scenario) -> WorldModel:
        lbd = np.asarray(sc.laser.lbd_positions_m(), dtype=np.float64)
        sites, inverse = np.unique(lbd, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        cap = np.array([sc.laser.beams_per_lbd * np.sum(inverse == k) for k in range(len(sites))])
        table = np.full((len(sites), int(cap.max())), -1, dtype=np.int64)
        for k in range(len(sites)):
            ids = np.repeat(np.flatnonzero(inverse == k), sc.laser.beams_per_lbd)
            table[k, : len(ids)] = ids
        faulty = np.full(sc.sensors.count, np.iinfo(np.int64).max // 2, dtype=np.int64)
        for sid, slot in zip(sc.sensors.faulty_ids, sc.sensors.faulty_from_slot, strict=True):
            faulty[sid] = min(faulty[sid], slot)
        return cls(
            scenario=sc,
            n_uav=sc.uav.count,
            n_sensor=sc.sensors.count,
            n_actions=N_MOVES + 1 if sc.actions.allow_hold else N_MOVES,
            step_m=sc.uav.speed_mps * sc.time.slot_s,
            move_power_w=float(physics.propulsion_power_w(sc.uav.speed_mps, sc.rotor)),
            hover_power_w=float(physics.propulsion_power_w(0.0, sc.rotor)),
            center_m=np.asarray(sc.area.center_m, dtype=np.float64),
            site_pos_m=sites,
            site_capacity=cap,
            site_lbd_ids=table,
            comm_range_m=physics.communication_range_m(
                sc.uav.altitude_m, sc.sensors.update_bits, sc.time.slot_s, sc.sensors.tx_power_w, sc.channel
            ),
            start_pos_m=np.asarray(sc.uav.start_positions_m, dtype=np.float64),
            faulty_from_slot=faulty,
        )

    def sensor_layout(self, seed: int | None = None) -> np.ndarray:
        """(S, 2) sensor positions: the explicit list, or uniform in the flight area from a seed."""
        sc = self.scenario.sensors
        if sc.positions_m:
            return np.asarray(sc.positions_m, dtype=np.float64)
        rng = np.random.default_rng(sc.layout_seed if seed is None else seed)
        r = self.scenario.area.radius_m * np.sqrt(rng.random(self.n_sensor))
        theta = 2.0 * np.pi * rng.random(self.n_sensor)
        return self.center_m + np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)

    def sensor_depleted(self, energy_j: np.ndarray) -> np.ndarray:
        """Constraint (c): a sensor that could not afford a worst-case (one full slot) transmission."""
        s = self.scenario.sensors
        return energy_j - s.tx_power_w * self.scenario.time.slot_s < s.energy_threshold_j

    def sensor_operational(self, state: WorldState) -> np.ndarray:
        """(B, S) bool: present and not yet faulty in the state's slot, and not depleted."""
        d, t = state.disturbances, state.slot[:, None]
        return (d.sensor_from_slot <= t) & (t < d.sensor_until_slot) & ~self.sensor_depleted(state.sensor_energy_j)


@dataclass
class WorldState:
    """Batched mutable state; every array has the batch dimension first."""

    slot: np.ndarray  # (B,) int, completed slots
    uav_pos_m: np.ndarray  # (B, U, 2)
    uav_energy_j: np.ndarray  # (B, U)
    uav_alive: np.ndarray  # (B, U) bool
    sensor_pos_m: np.ndarray  # (B, S, 2), read-only (may be a broadcast view of one layout)
    sensor_age_s: np.ndarray  # (B, S)
    sensor_energy_j: np.ndarray  # (B, S)
    peak_aoi_s: np.ndarray  # (B,) largest age reached so far by an operational sensor
    aoi_sum_s: np.ndarray  # (B,) sum of end-of-slot ages of operational sensors
    aoi_count: np.ndarray  # (B,) number of terms in aoi_sum_s
    uav_lost: np.ndarray  # (B, U) bool, left the mission by an event (not by its battery)
    disturbances: Disturbances  # the episodes' wind and events (read-only, shared by copies)

    @classmethod
    def initial(
        cls,
        model: WorldModel,
        sensor_pos_m: np.ndarray,
        start_pos_m: np.ndarray | None = None,
        seed: int = 0,
        first_episode: int = 0,
    ) -> WorldState:
        """Episode start: UAVs at their start positions (the scenario's, or `start_pos_m` (B, U, 2))
        with the initial energy, all ages 0; the scenario's wind and events drawn from `seed`
        (`world_model.disturbance.draw`; copy b as episode first_episode + b)."""
        sc = model.scenario
        if sensor_pos_m.ndim != 3 or sensor_pos_m.shape[1:] != (model.n_sensor, 2):
            raise ValueError(f"sensor_pos_m has shape {sensor_pos_m.shape}, expected (B, {model.n_sensor}, 2)")
        B = sensor_pos_m.shape[0]
        if start_pos_m is None:
            start_pos_m = model.start_pos_m
        elif start_pos_m.shape != (B, model.n_uav, 2):
            raise ValueError(f"start_pos_m has shape {start_pos_m.shape}, expected ({B}, {model.n_uav}, 2)")
        return cls(
            slot=np.zeros(B, dtype=np.int64),
            uav_pos_m=np.broadcast_to(start_pos_m, (B, model.n_uav, 2)).astype(np.float64, copy=True),
            uav_energy_j=np.full((B, model.n_uav), sc.uav.capacity_j * sc.uav.initial_energy_fraction),
            uav_alive=np.ones((B, model.n_uav), dtype=bool),
            sensor_pos_m=_read_only(sensor_pos_m),
            sensor_age_s=np.zeros((B, model.n_sensor)),
            sensor_energy_j=np.full((B, model.n_sensor), sc.sensors.initial_energy_j),
            peak_aoi_s=np.zeros(B),
            aoi_sum_s=np.zeros(B),
            aoi_count=np.zeros(B, dtype=np.int64),
            uav_lost=np.zeros((B, model.n_uav), dtype=bool),
            disturbances=disturbance.draw(model, B, seed, first_episode),
        )

    def copy(self) -> WorldState:
        fields = {
            f.name: getattr(self, f.name).copy()
            for f in dataclasses.fields(self)
            if f.name not in ("sensor_pos_m", "disturbances")
        }
        return dataclasses.replace(self, **fields)  # the layout and the draws are read-only and shared

    def mean_aoi_s(self) -> np.ndarray:
        return self.aoi_sum_s / np.maximum(self.aoi_count, 1)


def _read_only(arr: np.ndarray) -> np.ndarray:
    """float64 read-only view; a batch of identical layouts stays a stride-0 broadcast (cache-friendly)."""
    out = np.asarray(arr, dtype=np.float64)
    if out.flags.writeable:
        out = out.copy()
        out.flags.writeable = False
    return out


@dataclass
class SlotEvents:
    """What happened in one slot (for rewards, metrics and telemetry)."""

    operational: np.ndarray  # (B, S) bool, sensors able to send during the slot
    n_operational: np.ndarray  # (B,) number of operational sensors
    age_max_s: np.ndarray  # (B,) largest end-of-slot age among operational sensors
    age_mean_s: np.ndarray  # (B,) mean end-of-slot age among operational sensors
    peak_increase_s: np.ndarray  # (B,) growth of the episode's peak AoI in this slot (>= 0)
    ages_before_s: np.ndarray  # (B, S) ages just before collection
    collected: np.ndarray  # (B, S) bool
    collector: np.ndarray  # (B, S) int UAV index, -1 where not collected
    collected_count: np.ndarray  # (B, U)
    collected_age_s: np.ndarray  # (B, U) sum of the ages this UAV reset
    collected_score: np.ndarray  # (B, U) sum of (age / (T t_d)) ** collection_age_exponent (for r_s)
    charging_site: np.ndarray  # (B, U) int LBD site index, -1 if not charged
    charging_lbd: np.ndarray  # (B, U) int LBD index, -1 if not charged
    received_power_w: np.ndarray  # (B, U) laser power received, eq. (2)
    flight_power_w: np.ndarray  # (B, U) propulsion power, eq. (4)
    separation: np.ndarray  # (B, U) bool, constraint (e) violated
    died: np.ndarray  # (B, U) bool, energy reached zero in this slot


def slot_energy_j(model: WorldModel, ev: SlotEvents) -> tuple[np.ndarray, np.ndarray]:
    """(used, received) energy per UAV in the slot: propulsion plus reception, and laser."""
    t_d = model.scenario.time.slot_s
    used = ev.flight_power_w * t_d + model.scenario.uav.rx_energy_per_update_j * ev.collected_count
    return used, ev.received_power_w * t_d


def apply_moves(model: WorldModel, state: WorldState, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete compass actions -> (new_pos_m (B,U,2), airspeed_mps (B,U), refused (B,U) bool).

    A move that would leave the flight area is refused (the UAV hovers); dead UAVs stay put. In
    wind, a move flies the ground speed `disturbance.wind_moves` allows and the airspeed it needs.
    """
    B, U = state.uav_alive.shape
    if actions.shape != (B, U):
        raise ValueError(f"actions have shape {actions.shape}, expected ({B}, {U})")
    if actions.dtype.kind not in "iu":
        raise ValueError(f"actions must be integer action indices, got dtype {actions.dtype}")
    if actions.size and (actions.min() < 0 or actions.max() >= model.n_actions):
        raise ValueError(f"actions must lie in [0, {model.n_actions}), got [{actions.min()}, {actions.max()}]")
    return compass_moves(model, state.uav_pos_m, state.uav_alive, actions, state.disturbances.wind_at(state.slot))


def compass_moves(
    model: WorldModel, pos_m: np.ndarray, alive: np.ndarray, actions: np.ndarray, wind_mps: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The move rule itself (the env and the policy runtime's waypoints both use it): the target
    is pos + v t_d * direction; a target outside the flight area is refused (hover in place).
    With `wind_mps` (B, 2), the step is g t_d at the ground speed the wind allows, and the speed
    returned is the airspeed (what eq. 4 is evaluated at; a hover flies |w|)."""
    v = model.scenario.uav.speed_mps
    direction = ACTION_DIRECTIONS[actions]
    moving = actions != HOLD_ACTION
    if wind_mps is None:
        target, air = pos_m + model.step_m * direction, None
    else:
        ground, air = disturbance.wind_moves(
            direction, moving, np.asarray(wind_mps, dtype=np.float64), v, model.scenario.uav.max_airspeed_mps
        )
        target = pos_m + (ground * model.scenario.time.slot_s)[..., None] * direction
    ok = physics.inside_area(target, model.center_m, model.scenario.area.radius_m)
    refused = alive & moving & ~ok
    go = alive & moving & ok
    new_pos = np.where(go[..., None], target, pos_m)
    if air is None:
        return new_pos, np.where(go, v, 0.0), refused
    hover_air = np.minimum(np.linalg.norm(wind_mps, axis=-1), model.scenario.uav.max_airspeed_mps)[:, None]
    return new_pos, np.where(go, air, hover_air), refused


def advance_slot(
    model: WorldModel, state: WorldState, new_pos_m: np.ndarray, speed_mps: np.ndarray, flying: np.ndarray | None = None
) -> SlotEvents:
    """Advance every env by one slot of t_d seconds, in place.

    `flying` (B, U) marks UAVs airborne at the mission altitude (default: every live UAV; the
    world process passes False for vehicles on the ground, which then draw no propulsion power,
    collect nothing and take no beam).

    Order within the slot: UAVs move to `new_pos_m` (flying at `speed_mps`); ages grow by t_d;
    each operational sensor in range of a UAV that was alive at the slot start sends its update
    to the nearest such UAV (highest rate, eq. 1) and its age resets; the energy ledger is
    applied (flight eq. 4, reception, laser eq. 2, clamp at capacity); UAVs at zero energy die.
    State arrays are replaced by new ones, never written into, so earlier references stay valid.
    """
    sc = model.scenario
    t_d = sc.time.slot_s
    _apply_losses(state)
    live = state.uav_alive
    alive = live if flying is None else live & flying  # the UAVs that take part in this slot
    pos = np.ascontiguousarray(np.where(live[..., None], new_pos_m, state.uav_pos_m))
    state.uav_pos_m = pos

    operational = model.sensor_operational(state)
    peak_before = state.peak_aoi_s
    collected, collector, ages_before = _collect_and_age(model, state, pos, alive, operational)
    ages_ok = np.where(operational, state.sensor_age_s, 0.0)
    n_operational = operational.sum(axis=1)
    age_sum = ages_ok.sum(axis=1)
    state.aoi_sum_s = state.aoi_sum_s + age_sum
    state.aoi_count = state.aoi_count + n_operational
    collected_count, collected_age, collected_score = _tally_collections(sc, live.shape[1], collected, collector, ages_before)

    # --- laser charging (eq. 2), one beam per UAV, limited beams per LBD ---
    site, lbd, dist_h = physics.assign_beams(
        pos, alive, model.site_pos_m, sc.laser.charging_radius_m, model.site_lbd_ids, state.disturbances.lbd_up(state.slot)
    )
    charged = site >= 0
    dz = sc.uav.altitude_m - model.site_pos_m[np.where(charged, site, 0), 2]
    received = np.where(charged, physics.laser_power_w(np.sqrt(np.where(charged, dist_h, 0.0) ** 2 + dz**2), sc.laser), 0.0)

    # --- energy ledger ---
    flight_w = np.where(alive, physics.propulsion_power_w(speed_mps, sc.rotor), 0.0)
    energy = state.uav_energy_j - flight_w * t_d - sc.uav.rx_energy_per_update_j * collected_count + received * t_d
    energy = np.minimum(energy, sc.uav.capacity_j)
    died = alive & (energy <= 0.0)
    state.uav_energy_j = np.where(alive, np.maximum(energy, 0.0), state.uav_energy_j)
    state.uav_alive = live & ~died

    separation = physics.separation_violations(pos, alive, sc.uav.min_separation_m)
    state.slot = state.slot + 1
    return SlotEvents(
        operational=operational,
        n_operational=n_operational,
        age_max_s=ages_ok.max(axis=1),
        age_mean_s=age_sum / np.maximum(n_operational, 1),
        peak_increase_s=state.peak_aoi_s - peak_before,
        ages_before_s=ages_before,
        collected=collected,
        collector=collector,
        collected_count=collected_count,
        collected_age_s=collected_age,
        collected_score=collected_score,
        charging_site=site,
        charging_lbd=lbd,
        received_power_w=received,
        flight_power_w=flight_w,
        separation=separation,
        died=died,
    )


def _apply_losses(state: WorldState) -> None:
    """UAVs lost or sent home for good at the slot start leave the fleet (disturbance events)."""
    if state.disturbances.losses:
        gone = state.uav_alive & (state.disturbances.uav_lost_slot <= state.slot[:, None])
        state.uav_lost = state.uav_lost | gone
        state.uav_alive = state.uav_alive & ~gone


def _collect_and_age(model: WorldModel, state: WorldState, pos, alive, operational):
    """Collection and AoI (eq. 1, generate-at-will), in place: ages grow by t_d, the peak takes the
    ages before collection, collected sensors reset to 0 and pay their transmit energy.
    Returns (collected (B,S), collector (B,S) or -1, ages before collection (B,S))."""
    sc = model.scenario
    t_d = sc.time.slot_s
    # The rate of eq. (1) falls strictly with horizontal distance at a fixed altitude, so
    # "rate * t_d >= V" is "distance <= comm_range_m" and the best UAV is the nearest one.
    nearest, best_d2 = nearest_uav_in_range(pos, alive, state.sensor_pos_m, model.comm_range_m)
    collected = (nearest >= 0) & operational
    collector = np.where(collected, nearest, -1)

    # a sensor that has not appeared yet has no age
    ages_before = state.sensor_age_s + t_d
    if state.disturbances.arrivals:
        ages_before = np.where(state.disturbances.sensor_from_slot <= state.slot[:, None], ages_before, 0.0)
    peak_now = np.max(np.where(operational, ages_before, 0.0), axis=1)
    state.peak_aoi_s = np.maximum(state.peak_aoi_s, peak_now)
    state.sensor_age_s = np.where(collected, 0.0, ages_before)

    # Sensor transmit energy: P_i for the time on air V_i / R (<= t_d by the collection rule).
    rate = physics.rate_bps(np.sqrt(best_d2[collected]), sc.uav.altitude_m, sc.sensors.tx_power_w, sc.channel)
    energy_s = state.sensor_energy_j.copy()
    energy_s[collected] -= sc.sensors.tx_power_w * sc.sensors.update_bits / rate
    state.sensor_energy_j = energy_s
    return collected, collector, ages_before


def _tally_collections(sc, n_uav: int, collected, collector, ages_before):
    """Per UAV (B,U): updates collected this slot, the sum of their ages and the reward's
    collection score (the sum of (age / horizon)^p)."""
    B, U = collected.shape[0], n_uav
    flat = (np.arange(B)[:, None] * U + collector)[collected]
    count = np.bincount(flat, minlength=B * U).reshape(B, U)
    age = np.bincount(flat, weights=ages_before[collected], minlength=B * U).reshape(B, U)
    p = sc.reward.collection_age_exponent
    horizon_s = sc.time.episode_slots * sc.time.slot_s
    score = np.bincount(flat, weights=(ages_before[collected] / horizon_s) ** p, minlength=B * U).reshape(B, U)
    return count, age, score
