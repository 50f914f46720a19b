"""Scenario: every number the system model needs, as frozen dataclasses loaded from TOML.

Values the paper gives (Table III) are in `scenarios/paper.toml`; values it leaves open are
marked there and explained in `docs/assumptions.md`. Unknown keys and invalid values raise
`ValueError` naming the field (``section.field``) and the value.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .checks import fail, non_negative, positive, unit_interval
from .disturbance import EventsConfig, WindConfig
from .motion import MotionConfig


@dataclass(frozen=True)
class TimeConfig:
    slot_s: float = 1.0
    """Slot length t_d in seconds (Table III: 1 s)."""
    episode_slots: int = 600
    """Episode length T in slots (assumption: the paper gives none)."""

    def validate(self, p: str = "time") -> None:
        positive(f"{p}.slot_s", self.slot_s)
        if self.episode_slots < 1:
            fail(f"{p}.episode_slots", self.episode_slots, "must be >= 1")


@dataclass(frozen=True)
class AreaConfig:
    center_m: tuple[float, float] = (0.0, 0.0)
    """Centre of the circular flight area (x east, y north), metres."""
    radius_m: float = 500.0
    """Flight-area radius; constraint (f) makes it 2 R_c around the LBD site."""

    def validate(self, p: str = "area") -> None:
        if len(self.center_m) != 2:
            fail(f"{p}.center_m", self.center_m, "must be [x, y]")
        positive(f"{p}.radius_m", self.radius_m)


@dataclass(frozen=True)
class UavConfig:
    count: int = 4
    """Number of UAVs N_U."""
    altitude_m: float = 80.0
    """Fixed flight altitude H."""
    speed_mps: float = 5.0
    """Cruise speed v; one move covers speed_mps * slot_s metres."""
    capacity_j: float = 30000.0
    """Battery capacity E_u (Table III) in joules."""
    initial_energy_fraction: float = 0.6
    """Energy at episode start as a fraction of capacity (paper: 60 %)."""
    start_positions_m: tuple[tuple[float, float], ...] = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    """Horizontal start position of each UAV, metres (paper: (±1,0), (0,±1))."""
    min_separation_m: float = 1.0
    """Separation d of constraint (e); must be below the start spacing (√2 m in the paper)."""
    rx_energy_per_update_j: float = 0.5
    """UAV energy spent receiving one status update (communication part of the ledger)."""
    takeoff_slots: int = 0
    """Batched env only: slots each UAV spends on the ground, arming and climbing to H, before it flies
    (no moves, no collection, no beam, no propulsion power, as the SIL world counts a climb); 0 = the
    paper's start at altitude at t = 0. A SIL launch from the ground takes off for real and sets this
    to the slot its runtimes begin (36 at H = 80 m on the emulated autopilot: the climb at 2.5 m/s plus
    the GUIDED / arm / takeoff handshake; `sil.arducopter.ArduCopterConfig.takeoff_slots`): the plan
    is made for it and a UAV at H sooner hovers until then, so `lbdsil evaluate --set
    uav.takeoff_slots=36` is what a lockstep launch from the ground flies."""
    max_airspeed_mps: float = 12.0
    """Highest airspeed the airframe flies (its lean-angle limit); only wind makes it bind: a move
    that would need more flies a lower ground speed (`world_model.disturbance`). Assumption."""

    def validate(self, p: str = "uav") -> None:
        if self.count < 1:
            fail(f"{p}.count", self.count, "must be >= 1")
        positive(f"{p}.altitude_m", self.altitude_m)
        positive(f"{p}.speed_mps", self.speed_mps)
        positive(f"{p}.capacity_j", self.capacity_j)
        unit_interval(f"{p}.initial_energy_fraction", self.initial_energy_fraction)
        if len(self.start_positions_m) != self.count:
            fail(f"{p}.start_positions_m", self.start_positions_m, f"needs one [x, y] per UAV ({self.count})")
        for i, xy in enumerate(self.start_positions_m):
            if len(xy) != 2 or not all(math.isfinite(c) for c in xy):
                fail(f"{p}.start_positions_m[{i}]", xy, "must be a finite [x, y]")
        non_negative(f"{p}.min_separation_m", self.min_separation_m)
        non_negative(f"{p}.rx_energy_per_update_j", self.rx_energy_per_update_j)
        if isinstance(self.takeoff_slots, bool) or not isinstance(self.takeoff_slots, int) or self.takeoff_slots < 0:
            fail(f"{p}.takeoff_slots", self.takeoff_slots, "must be an integer >= 0")
        positive(f"{p}.max_airspeed_mps", self.max_airspeed_mps)
        if self.max_airspeed_mps < self.speed_mps:
            fail(f"{p}.max_airspeed_mps", self.max_airspeed_mps, f"must be >= uav.speed_mps ({self.speed_mps})")


@dataclass(frozen=True)
class RotorConfig:
    """Rotary-wing propulsion model, eq. (4) (Zeng et al. 2019); Table III constants."""

    blade_profile_power_w: float = 14.7517
    """P_alpha: blade profile power in hover."""
    induced_power_w: float = 41.5409
    """P_beta: induced power in hover."""
    tip_speed_mps: float = 80.0
    """v_tip: rotor blade tip speed."""
    mean_induced_velocity_mps: float = 5.0463
    """v_0: mean rotor induced velocity in hover."""
    fuselage_drag_ratio: float = 0.5009
    """d_0."""
    air_density_kgpm3: float = 1.225
    """rho."""
    rotor_solidity: float = 0.1248
    """omega (s in Zeng et al.)."""
    rotor_disc_area_m2: float = 0.1256
    """A."""

    def validate(self, p: str = "rotor") -> None:
        for f in dataclasses.fields(self):
            positive(f"{p}.{f.name}", getattr(self, f.name))


@dataclass(frozen=True)
class LaserConfig:
    count: int = 10
    """Number of LBDs N_D."""
    positions_m: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    """LBD positions [x, y, z]; one entry is shared by all LBDs (co-located, as in the paper)."""
    beams_per_lbd: int = 1
    """UAVs one LBD can charge at once; each UAV takes at most one beam."""
    power_w: float = 1000.0
    """Laser power P_L."""
    efficiency: float = 0.15
    """Laser-to-electricity conversion efficiency eta_le."""
    attenuation_per_m: float = 1e-6
    """Attenuation coefficient delta of eq. (2), 1/m."""
    charging_radius_m: float = 250.0
    """Horizontal radius R_c of the charging area around each LBD."""

    def validate(self, p: str = "laser") -> None:
        if self.count < 1:
            fail(f"{p}.count", self.count, "must be >= 1")
        if len(self.positions_m) not in (1, self.count):
            fail(f"{p}.positions_m", self.positions_m, f"needs 1 shared or {self.count} [x, y, z] entries")
        for i, xyz in enumerate(self.positions_m):
            if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
                fail(f"{p}.positions_m[{i}]", xyz, "must be a finite [x, y, z]")
        if self.beams_per_lbd < 1:
            fail(f"{p}.beams_per_lbd", self.beams_per_lbd, "must be >= 1")
        positive(f"{p}.power_w", self.power_w)
        unit_interval(f"{p}.efficiency", self.efficiency)
        non_negative(f"{p}.attenuation_per_m", self.attenuation_per_m)
        positive(f"{p}.charging_radius_m", self.charging_radius_m)

    def lbd_positions_m(self) -> tuple[tuple[float, float, float], ...]:
        """One position per LBD (a single entry is broadcast)."""
        if len(self.positions_m) == 1:
            return self.positions_m * self.count
        return self.positions_m


@dataclass(frozen=True)
class ChannelConfig:
    """Eq. (1) air-to-ground channel; only beta0/sigma^2 is in Table III."""

    bandwidth_hz: float = 1e6
    """W."""
    snr_ref_db: float = 80.0
    """beta_0 / sigma^2 at 1 m (Table III: 80 dB)."""
    path_loss_exponent: float = 2.0
    """alpha of eq. (1)."""
    los_b1: float = 9.61
    """Al-Hourani LoS constant b1 (urban), elevation in degrees."""
    los_b2: float = 0.16
    """Al-Hourani LoS constant b2 (urban)."""
    excess_loss_los_db: float = 1.0
    """eta_LoS; mu_LoS = 10^(-eta_LoS/10)."""
    excess_loss_nlos_db: float = 20.0
    """eta_NLoS; mu_NLoS = 10^(-eta_NLoS/10)."""

    def validate(self, p: str = "channel") -> None:
        positive(f"{p}.bandwidth_hz", self.bandwidth_hz)
        if not math.isfinite(self.snr_ref_db):
            fail(f"{p}.snr_ref_db", self.snr_ref_db, "must be finite")
        positive(f"{p}.path_loss_exponent", self.path_loss_exponent)
        positive(f"{p}.los_b1", self.los_b1)
        positive(f"{p}.los_b2", self.los_b2)
        non_negative(f"{p}.excess_loss_los_db", self.excess_loss_los_db)
        non_negative(f"{p}.excess_loss_nlos_db", self.excess_loss_nlos_db)


@dataclass(frozen=True)
class SensorConfig:
    count: int = 50
    """Number of IoT sensors N_S."""
    layout: str = "fixed"
    """'fixed': one layout from layout_seed (or positions_m); 'per_episode': a new layout every reset."""
    layout_seed: int = 0
    """Seed of the uniform-in-area sensor layout."""
    positions_m: tuple[tuple[float, float], ...] = ()
    """Explicit sensor positions [x, y]; empty means drawn from layout_seed."""
    update_bits: float = 9.6e6
    """V_i: size of one status update; collected in a slot when rate * slot_s >= update_bits."""
    tx_power_w: float = 0.1
    """P_i: sensor transmit power."""
    initial_energy_j: float = 100.0
    """E_i: sensor battery at episode start."""
    energy_threshold_j: float = 1.0
    """E_theta of constraint (c): a sensor never transmits below this reserve."""
    faulty_ids: tuple[int, ...] = ()
    """Sensors that fail during the episode (send nothing from faulty_from_slot on)."""
    faulty_from_slot: tuple[int, ...] = ()
    """Slot from which each sensor of faulty_ids is faulty (0 = from the start)."""

    def validate(self, p: str = "sensors", area: AreaConfig | None = None) -> None:
        if self.count < 1:
            fail(f"{p}.count", self.count, "must be >= 1")
        if self.layout not in ("fixed", "per_episode"):
            fail(f"{p}.layout", self.layout, "must be 'fixed' or 'per_episode'")
        if self.positions_m:
            if len(self.positions_m) != self.count:
                fail(f"{p}.positions_m", f"{len(self.positions_m)} entries", f"needs {self.count} (sensors.count)")
            if self.layout != "fixed":
                fail(f"{p}.layout", self.layout, "explicit positions_m require layout = 'fixed'")
            for i, xy in enumerate(self.positions_m):
                if len(xy) != 2 or not all(math.isfinite(c) for c in xy):
                    fail(f"{p}.positions_m[{i}]", xy, "must be a finite [x, y]")
                if area is not None and math.dist(xy, area.center_m) > area.radius_m:
                    fail(f"{p}.positions_m[{i}]", xy, f"lies outside the flight area (radius {area.radius_m} m)")
        positive(f"{p}.update_bits", self.update_bits)
        positive(f"{p}.tx_power_w", self.tx_power_w)
        positive(f"{p}.initial_energy_j", self.initial_energy_j)
        non_negative(f"{p}.energy_threshold_j", self.energy_threshold_j)
        if len(self.faulty_ids) != len(self.faulty_from_slot):
            fail(f"{p}.faulty_from_slot", self.faulty_from_slot, "needs one slot per entry of faulty_ids")
        for i, sid in enumerate(self.faulty_ids):
            if not 0 <= sid < self.count:
                fail(f"{p}.faulty_ids[{i}]", sid, f"must be a sensor index in [0, {self.count})")
        for i, s in enumerate(self.faulty_from_slot):
            if s < 0:
                fail(f"{p}.faulty_from_slot[{i}]", s, "must be >= 0")


@dataclass(frozen=True)
class ObservationConfig:
    radius_m: float = 200.0
    """A UAV observes the sensors within this horizontal radio range."""
    max_sensors: int = 10
    """K: the K nearest sensors in range fill a fixed, masked block of the observation."""
    stale_sensors: int = 5
    """M: the M stalest operational sensors of the fleet's shared age table (0 = none)."""
    stale_lead: bool = False
    """Add to each stale sensor how much nearer this UAV is to it than its nearest alive teammate
    (layout v3), so that a shared policy can tell which UAV should go."""
    stale_hint: bool = False
    """Add a unit vector to the stale sensor with the highest age - distance / hint_speed_mps among
    those this UAV is the nearest to: a function of the stale block itself, given pre-computed so
    that an actor need not learn the argmax (layout v4)."""
    hint_speed_mps: float = 5.0
    """Speed that converts distance into seconds in the hint's score."""
    include_teammates: bool = True
    """Add the other UAVs' relative positions, batteries and alive flags (fleet telemetry)."""
    include_agent_id: bool = True
    """Append a one-hot UAV index (for a policy shared across UAVs)."""

    def validate(self, p: str = "observation") -> None:
        positive(f"{p}.radius_m", self.radius_m)
        if self.max_sensors < 1:
            fail(f"{p}.max_sensors", self.max_sensors, "must be >= 1")
        if self.stale_sensors < 0:
            fail(f"{p}.stale_sensors", self.stale_sensors, "must be >= 0")
        positive(f"{p}.hint_speed_mps", self.hint_speed_mps)


@dataclass(frozen=True)
class ActionConfig:
    allow_hold: bool = False
    """Add a ninth action 'hold' (hover in place) to the paper's eight compass moves."""


@dataclass(frozen=True)
class RewardConfig:
    """Eq. (10)-(11): r = alpha r_a + beta r_p + gamma r_s (definitions in docs/assumptions.md)."""

    alpha: float = 100.0
    """Weight of the AoI reward r_a (its peak part sums to -peak AoI / (T t_d) per episode)."""
    beta: float = 0.2
    """Weight of the energy/constraint penalty r_p."""
    gamma: float = 30.0
    """Weight of the collection reward r_s."""
    collection_age_exponent: float = 2.0
    """r_s sums (age / (T t_d)) ** this over the updates a UAV collects; > 1 favours stale sensors."""
    aoi_peak_weight: float = 0.8
    """r_a blends the growth of the peak AoI (this weight) and the mean age (1 - this weight)."""
    aoi_excess_weight: float = 0.0
    """Adds to r_a -this * sum over operational sensors of max(0, age - aoi_excess_threshold_s)
    t_d / (T t_d)^2: a per-sensor surrogate of the peak that does not need every sensor to be
    fresh at once before it gives a signal (0 = off)."""
    aoi_excess_threshold_s: float = 250.0
    """Age above which a sensor adds to the excess term."""
    staleness_shaping: float = 0.0
    """Weight of a potential-based shaping term Phi(s') - Phi(s) added to every live UAV's reward,
    Phi = -sum over operational sensors of (age / (T t_d)) ** collection_age_exponent times the
    distance of the nearest live UAV / area diameter: flying toward stale sensors pays at once,
    while the optimum is unchanged (the shaping telescopes). 0 = off."""
    low_energy_fraction: float = 0.2
    """E_phi as a fraction of capacity: below it r_p = -d_c * pen_low_per_m."""
    pen_low_per_m: float = 0.004
    """r_pen1 of eq. (10), per metre of distance d_c still to fly into the charging area."""
    pen_full_per_m: float = 0.002
    """r_pen2 of eq. (10), per metre a full UAV still has to fly to leave the charging area."""
    r0: float = 0.005
    """r_0 of eq. (10): per-slot reward of a live UAV with energy between E_phi and full."""
    geofence_penalty: float = 0.1
    """Added to r_p (negated) when a move that would leave the flight area is refused."""
    collision_penalty: float = 1.0
    """Added to r_p (negated) for each slot a UAV is closer than min_separation_m to another."""
    death_penalty: float = 50.0
    """Added to r_p (negated) once, in the slot a UAV's energy reaches zero."""

    def validate(self, p: str = "reward") -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "r0":
                if not math.isfinite(v):
                    fail(f"{p}.r0", v, "must be finite")
            elif f.name == "aoi_peak_weight":
                unit_interval(f"{p}.{f.name}", v, open_low=False)
            elif f.name == "low_energy_fraction":
                if not 0 <= v < 1:
                    fail(f"{p}.{f.name}", v, "must lie in [0, 1)")
            else:
                non_negative(f"{p}.{f.name}", v)


@dataclass(frozen=True)
class Scenario:
    name: str = "paper"
    """Label used in logs and artifacts."""
    time: TimeConfig = field(default_factory=TimeConfig)
    area: AreaConfig = field(default_factory=AreaConfig)
    uav: UavConfig = field(default_factory=UavConfig)
    rotor: RotorConfig = field(default_factory=RotorConfig)
    laser: LaserConfig = field(default_factory=LaserConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    events: EventsConfig = field(default_factory=EventsConfig)
    dynamics: MotionConfig = field(default_factory=MotionConfig)

    def validate(self) -> Scenario:
        self.time.validate()
        self.area.validate()
        self.uav.validate()
        self.rotor.validate()
        self.laser.validate()
        self.channel.validate()
        self.sensors.validate(area=self.area)
        self.observation.validate()
        self.reward.validate()
        self.wind.validate()
        self.dynamics.validate()
        if self.wind.budget_mps >= self.uav.max_airspeed_mps:
            fail(
                "wind.speed_mps",
                self.wind.speed_mps,
                f"plus wind.gust_std_mps ({self.wind.gust_std_mps}) must stay below uav.max_airspeed_mps "
                f"({self.uav.max_airspeed_mps}): no UAV could make way home into it",
            )
        self.events.validate(self.uav.count, self.sensors.count, self.laser.count, self.time.episode_slots)
        for i, xy in enumerate(self.uav.start_positions_m):
            if math.dist(xy, self.area.center_m) > self.area.radius_m:
                fail(f"uav.start_positions_m[{i}]", xy, "lies outside the flight area")
        pos = self.uav.start_positions_m
        for i in range(len(pos)):
            for j in range(i + 1, len(pos)):
                if math.dist(pos[i], pos[j]) <= self.uav.min_separation_m:
                    fail(
                        "uav.min_separation_m",
                        self.uav.min_separation_m,
                        f"UAVs {i} and {j} start only {math.dist(pos[i], pos[j]):.3f} m apart",
                    )
        for i, sl in enumerate(self.sensors.faulty_from_slot):
            if sl > self.time.episode_slots:
                fail(f"sensors.faulty_from_slot[{i}]", sl, "lies after the episode end")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --- loading -------------------------------------------------------------------------------------


def _convert(name: str, value: Any, tp: Any) -> Any:
    """Convert a TOML value to the annotated field type, or raise naming the field."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):  # X | None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        if len(args) == 1:
            return _convert(name, value, args[0])
    if tp is bool:
        if not isinstance(value, bool):
            fail(name, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail(name, value, "must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail(name, value, "must be a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            fail(name, value, "must be a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            fail(name, value, "must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{name}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            fail(name, value, f"must have {len(args)} entries")
        return tuple(_convert(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    raise TypeError(f"unsupported field type {tp!r} for {name}")


def build_dataclass(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    """Instantiate (nested) dataclass `cls` from a dict, converting and checking every field."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            where = f"{prefix}.{key}" if prefix else key
            raise ValueError(f"{where}: unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for key, value in data.items():
        tp = hints[key]
        where = f"{prefix}.{key}" if prefix else key
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                fail(where, value, "must be a table")
            kwargs[key] = build_dataclass(tp, value, where)
        else:
            kwargs[key] = _convert(where, value, tp)
    return cls(**kwargs)


def to_plain_dict(cfg: Any) -> dict[str, Any]:
    """A (nested) dataclass as plain JSON data, tuples as lists: what `build_dataclass` reads back."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ValueError(f"--set {item!r}: expected key=value, e.g. laser.efficiency=0.1")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ValueError(f"--set {item!r}: bad key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # bare words are strings: --set sensors.layout=per_episode
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Apply `key.sub=value` strings (TOML literals) to a raw scenario dict."""
    out = dict(data)
    for item in overrides:
        path, value = parse_override(item)
        node = out
        for part in path[:-1]:
            child = node.get(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"--set {item!r}: {part!r} is not a table")
            node[part] = dict(child)
            node = node[part]
        node[path[-1]] = value
    return out


def ring_start_positions(count: int, min_separation_m: float, center_m=(0.0, 0.0)) -> list[list[float]]:
    """`count` start positions on a ring round `center_m` (the area centre, the paper's LBD site),
    2 m in radius or wider so that neighbours sit 1.5 minimum separations apart: the starts the
    fleet policy is trained on."""
    if count < 1:
        raise ValueError(f"uav.count = {count}: must be >= 1")
    ring_m = max(2.0, 1.5 * min_separation_m / (2.0 * math.sin(math.pi / count))) if count > 1 else 2.0
    cx, cy = float(center_m[0]), float(center_m[1])
    return [
        [cx + ring_m * math.cos(2 * math.pi * k / count), cy + ring_m * math.sin(2 * math.pi * k / count)] for k in range(count)
    ]


def scenario_from_dict(data: dict[str, Any], overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """The scenario of `data` with `overrides`. An override of `uav.count` without one of
    `uav.start_positions_m` that leaves the file's start positions for another fleet size puts the
    fleet on `ring_start_positions` (so `--set uav.count=16` is a whole scenario)."""
    merged = apply_overrides(data, overrides)
    keys = {tuple(parse_override(o)[0]) for o in overrides}
    uav = merged.get("uav")
    if ("uav", "count") in keys and ("uav", "start_positions_m") not in keys and isinstance(uav, dict):
        count, starts = uav.get("count"), uav.get("start_positions_m", UavConfig.start_positions_m)
        if type(count) is int and count >= 1 and isinstance(starts, (list, tuple)) and len(starts) != count:
            # the separation and centre as typed fields (a malformed one is named here)
            typed = build_dataclass(Scenario, dict(merged, uav=dict(uav, start_positions_m=[[0.0, 0.0]] * count)))
            sep = typed.uav.min_separation_m if math.isfinite(typed.uav.min_separation_m) else UavConfig.min_separation_m
            merged["uav"] = dict(uav, start_positions_m=ring_start_positions(count, sep, typed.area.center_m))
    return build_dataclass(Scenario, merged).validate()


def load_scenario(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Load, override and validate a scenario TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"scenario file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    try:
        return scenario_from_dict(data, overrides)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


DEFAULT_SCENARIO = "scenarios/paper.toml"


def as_scenario(scenario: Scenario | str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """A Scenario as it is, or a TOML file loaded with `--set`-style overrides (the env wrappers'
    argument; overrides on a Scenario object are refused: apply them before)."""
    if isinstance(scenario, Scenario):
        if overrides:
            raise ValueError("overrides apply to a scenario file; pass the Scenario already overridden")
        return scenario
    return load_scenario(scenario, list(overrides))


@dataclass(frozen=True)
class ScenarioRef:
    """A scenario as a config names it: a TOML file plus overrides. Every config that carries a
    scenario (world, runtime, launch, train, experiment) holds one of these."""

    path: str = field(default=DEFAULT_SCENARIO, metadata={"flag": "--scenario", "metavar": "TOML"})
    """Scenario TOML file."""
    overrides: tuple[str, ...] = field(default=(), metadata={"flag": "--set", "metavar": "KEY=VALUE"})
    """Scenario field overrides as TOML literals, e.g. laser.efficiency=0.1 (repeatable)."""

    @property
    def given(self) -> bool:
        """False for an empty path (a runtime then flies its artifact's own scenario)."""
        return bool(self.path)

    def validate(self) -> ScenarioRef:
        if self.path and not Path(self.path).is_file():
            raise ValueError(f"scenario file not found: {self.path}")
        if self.overrides and not self.path:  # (a runtime without --scenario flies its artifact's own)
            raise ValueError(f"scenario overrides {list(self.overrides)} without a scenario file: give --scenario")
        for item in self.overrides:
            parse_override(item)
        return self

    def load(self) -> Scenario:
        if not self.path:
            raise ValueError("no scenario given (--scenario)")
        return load_scenario(self.path, self.overrides)
