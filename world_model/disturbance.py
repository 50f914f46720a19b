"""Disturbances of the paper's world: wind with gusts, and events (UAVs lost, sensors failing or
appearing, laser beam directors out of service). All off by default, so the paper's figures stay
exact; `WindConfig` and `EventsConfig` are the scenario's `[wind]` and `[events]` tables.

Wind. A multicopter's position controller holds its ground track and ground speed (ArduCopter's
WPNAV_SPEED is a ground speed) by flying the airspeed that wind demands: a move in compass
direction d at ground speed g flies the air velocity g d - w, and eq. (4) is evaluated at that
airspeed; a hover flies |w|. The airspeed is limited (`uav.max_airspeed_mps`, the lean-angle
limit): where g = v would need more, the ground speed falls to the largest g with |g d - w| at
the limit. So the ground speed never exceeds v, which keeps the lower bound of `planning.bound`
sound under any wind. The wind is a steady vector (per episode, optionally from a random
direction) plus a gust: a first-order Gauss-Markov process per horizontal axis (the Dryden
spectrum's first-order form), exact in discrete time, stationary from the first slot.

Events are drawn once per episode (`draw`), from the episode's seed and its index in the batch,
so an episode is the same at every batch size and in every process that flies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .checks import finite, require

NEVER = np.iinfo(np.int64).max // 2
"""A slot no episode reaches (an event that does not happen)."""


@dataclass(frozen=True)
class WindConfig:
    """Steady wind plus gusts (0 m/s: still air, the paper's world)."""

    speed_mps: float = 0.0
    """Steady wind speed (m/s)."""
    from_deg: float = 0.0
    """Direction the wind blows from, degrees clockwise from north (meteorological, as ArduPilot's
    SIM_WIND_DIR)."""
    random_direction: bool = False
    """Draw the direction per episode, uniform over the compass, instead of `from_deg`."""
    gust_std_mps: float = 0.0
    """Standard deviation of the gust per horizontal axis (m/s)."""
    gust_tau_s: float = 10.0
    """Correlation time of the gust (s): a gust lasts about this long."""

    def validate(self, p: str = "wind") -> None:
        for name in ("speed_mps", "gust_std_mps"):
            v = getattr(self, name)
            require(f"{p}.{name}", v, finite(v) and 0 <= v <= 30, "must be a finite number in [0, 30]")
        require(f"{p}.from_deg", self.from_deg, finite(self.from_deg), "must be a finite angle")
        require(f"{p}.gust_tau_s", self.gust_tau_s, finite(self.gust_tau_s) and self.gust_tau_s > 0, "must be a finite time > 0")

    @property
    def enabled(self) -> bool:
        return self.speed_mps > 0 or self.gust_std_mps > 0

    @property
    def budget_mps(self) -> float:
        """The wind an energy rule budgets for: the steady speed plus one gust deviation (a flight
        home of a minute or more averages a gust of a 10 s correlation time down to about half
        its deviation; the reserve covers the rest)."""
        return self.speed_mps + self.gust_std_mps


@dataclass(frozen=True)
class EventsConfig:
    """What changes during an episode. Random events are drawn per episode in `window_slots`."""

    uav_lost: tuple[tuple[int, int], ...] = ()
    """[uav, slot] pairs: that UAV leaves the mission for good at the start of that slot (lost, or
    sent home); counted as lost, not as an energy death."""
    uav_losses: int = 0
    """UAVs (drawn at random) lost per episode, each at a random slot of `window_slots`."""
    sensor_failures: int = 0
    """Sensors (at random) that fail per episode at a random slot (send nothing from then on;
    `sensors.faulty_ids` names fixed ones)."""
    sensor_arrivals: int = 0
    """Sensors (at random) that appear mid-episode: absent (age 0, not operational) before a random
    slot."""
    lbd_outages: tuple[tuple[int, int, int], ...] = ()
    """[lbd, from_slot, until_slot] windows in which that laser beam director sends no beam
    (lbd = -1: every LBD)."""
    site_outages: int = 0
    """Random windows of `outage_slots` per episode in which every LBD of one random site is out."""
    outage_slots: int = 60
    """Length of a random site outage (slots)."""
    window_slots: tuple[int, int] = (100, 500)
    """[first, last) slot of the random events."""

    def validate(self, n_uav: int, n_sensor: int, n_lbd: int, episode_slots: int, p: str = "events") -> None:
        for i, pair in enumerate(self.uav_lost):
            require(
                f"{p}.uav_lost[{i}]",
                pair,
                len(pair) == 2 and 0 <= pair[0] < n_uav and 0 <= pair[1] <= episode_slots,
                f"must be [uav in [0, {n_uav}), slot in [0, {episode_slots}]]",
            )
        lost = [u for u, _ in self.uav_lost]
        require(f"{p}.uav_lost", self.uav_lost, len(set(lost)) == len(lost), "names a UAV twice")
        for name, limit in (("uav_losses", n_uav - len(lost)), ("sensor_failures", n_sensor), ("sensor_arrivals", n_sensor)):
            v = getattr(self, name)
            require(f"{p}.{name}", v, 0 <= v <= limit, f"must lie in [0, {limit}]")
        require(
            f"{p}.sensor_arrivals",
            self.sensor_arrivals,
            self.sensor_failures + self.sensor_arrivals <= n_sensor,
            f"with sensor_failures, at most {n_sensor} sensors",
        )
        for i, w in enumerate(self.lbd_outages):
            require(
                f"{p}.lbd_outages[{i}]",
                w,
                len(w) == 3 and -1 <= w[0] < n_lbd and 0 <= w[1] < w[2],
                f"must be [lbd in [-1, {n_lbd}), from_slot, until_slot > from_slot]",
            )
        require(f"{p}.site_outages", self.site_outages, self.site_outages >= 0, "must be >= 0")
        require(f"{p}.outage_slots", self.outage_slots, self.outage_slots >= 1, "must be >= 1")
        lo, hi = self.window_slots
        if self.uav_losses or self.sensor_failures or self.sensor_arrivals or self.site_outages:
            require(
                f"{p}.window_slots",
                self.window_slots,
                0 <= lo < hi <= episode_slots,
                f"must be [first, last) with 0 <= first < last <= {episode_slots} (time.episode_slots)",
            )

    @property
    def enabled(self) -> bool:
        return bool(
            self.uav_lost
            or self.uav_losses
            or self.sensor_failures
            or self.sensor_arrivals
            or self.lbd_outages
            or self.site_outages
        )


@dataclass(frozen=True)
class Disturbances:
    """One batch of episodes' draws (B first): what `WorldState` flies with."""

    wind_mps: np.ndarray | None  # (B, T, 2) air velocity (east, north) in each slot; None: still air
    wind_mean_mps: np.ndarray | None  # (B, 2) its steady part (the episode's direction drawn)
    uav_lost_slot: np.ndarray  # (B, U) slot at whose start a UAV leaves; NEVER if it does not
    sensor_from_slot: np.ndarray  # (B, S) first slot a sensor exists (0 for most)
    sensor_until_slot: np.ndarray  # (B, S) first slot it is faulty (NEVER if never)
    lbd_down_from: np.ndarray  # (B, N_D, K) outage windows of each LBD (NEVER-padded)
    lbd_down_until: np.ndarray  # (B, N_D, K)
    outages: bool = field(init=False)  # any LBD window at all (what every slot asks, worked out once)
    arrivals: bool = field(init=False)  # any sensor absent at the start
    losses: bool = field(init=False)  # any UAV lost
    _all_up: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "outages", bool((self.lbd_down_from < NEVER).any()))
        object.__setattr__(self, "arrivals", bool((self.sensor_from_slot > 0).any()))
        object.__setattr__(self, "losses", bool((self.uav_lost_slot < NEVER).any()))
        object.__setattr__(self, "_all_up", np.ones(self.lbd_down_from.shape[:2], dtype=bool))

    def take(self, idx: np.ndarray) -> Disturbances:
        """The draws of the episodes `idx` (a state built from rows of another)."""
        return Disturbances(
            None if self.wind_mps is None else self.wind_mps[idx],
            None if self.wind_mean_mps is None else self.wind_mean_mps[idx],
            self.uav_lost_slot[idx],
            self.sensor_from_slot[idx],
            self.sensor_until_slot[idx],
            self.lbd_down_from[idx],
            self.lbd_down_until[idx],
        )

    def lbd_up(self, slot: np.ndarray) -> np.ndarray:
        """(B, N_D) bool: the LBDs in service during slot `slot` (B,)."""
        if not self.outages:
            return self._all_up
        t = slot[:, None, None]
        return ~np.any((self.lbd_down_from <= t) & (t < self.lbd_down_until), axis=-1)

    def wind_at(self, slot: np.ndarray) -> np.ndarray | None:
        """(B, 2) the air's velocity during slot `slot` (B,), or None in still air."""
        if self.wind_mps is None:
            return None
        T = self.wind_mps.shape[1]
        return self.wind_mps[np.arange(len(slot)), np.minimum(slot, T - 1)]


def wind_vector_mps(speed_mps: float, from_deg: float) -> tuple[float, float]:
    """The air's velocity (east, north) of a wind of `speed_mps` blowing from `from_deg`."""
    rad = math.radians(from_deg)
    return (-speed_mps * math.sin(rad), -speed_mps * math.cos(rad))


def gust_series(rng: np.random.Generator, slots: int, dt_s: float, std_mps: float, tau_s: float) -> np.ndarray:
    """(slots, 2) a stationary first-order Gauss-Markov gust: g' = a g + std sqrt(1 - a^2) n,
    a = exp(-dt / tau), g_0 ~ N(0, std^2)."""
    a = math.exp(-dt_s / tau_s)
    noise = rng.standard_normal((slots, 2))
    out = np.empty((slots, 2))
    g = std_mps * noise[0]
    s = std_mps * math.sqrt(1.0 - a * a)
    for t in range(slots):
        if t:
            g = a * g + s * noise[t]
        out[t] = g
    return out


def draw(model, B: int, seed: int, first_episode: int = 0) -> Disturbances:
    """The disturbances of B episodes started with `seed` (episode b from (seed, first_episode + b):
    episodes k..k+B-1 of a batch are drawn alike whether the batch is drawn whole or in parts)."""
    sc = model.scenario
    wind, ev = sc.wind, sc.events
    T, U, S = sc.time.episode_slots, model.n_uav, model.n_sensor
    n_lbd = sc.laser.count
    lost = np.full((B, U), NEVER, dtype=np.int64)
    s_from = np.zeros((B, S), dtype=np.int64)
    s_until = np.broadcast_to(model.faulty_from_slot, (B, S)).copy()
    windows: list[list[list[tuple[int, int]]]] = [[[] for _ in range(n_lbd)] for _ in range(B)]
    gusts = np.zeros((B, T, 2)) if wind.enabled else None
    mean = np.zeros((B, 2)) if wind.enabled else None
    lbd = np.asarray(sc.laser.lbd_positions_m(), dtype=np.float64)
    _, site_of = np.unique(lbd, axis=0, return_inverse=True)
    site_of = site_of.reshape(-1)
    lo, hi = ev.window_slots
    for b in range(B):
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, first_episode + b, 0x5EED])
        if gusts is not None:
            from_deg = rng.uniform(0.0, 360.0) if wind.random_direction else wind.from_deg
            gusts[b] = mean[b] = wind_vector_mps(wind.speed_mps, from_deg)
            if wind.gust_std_mps > 0:
                gusts[b] += gust_series(rng, T, sc.time.slot_s, wind.gust_std_mps, wind.gust_tau_s)
        for u, slot in ev.uav_lost:
            lost[b, u] = slot
        if ev.uav_losses:
            free = np.setdiff1d(np.arange(U), [u for u, _ in ev.uav_lost])
            for u in rng.choice(free, ev.uav_losses, replace=False):
                lost[b, u] = rng.integers(lo, hi)
        if ev.sensor_failures or ev.sensor_arrivals:
            picked = rng.choice(S, ev.sensor_failures + ev.sensor_arrivals, replace=False)
            for s in picked[: ev.sensor_failures]:
                s_until[b, s] = min(s_until[b, s], rng.integers(lo, hi))
            for s in picked[ev.sensor_failures :]:
                s_from[b, s] = rng.integers(lo, hi)
        for k, start, end in ev.lbd_outages:
            for i in range(n_lbd) if k < 0 else (k,):
                windows[b][i].append((start, end))
        for _ in range(ev.site_outages):
            site = rng.integers(site_of.max() + 1)
            start = int(rng.integers(lo, hi))
            for i in np.flatnonzero(site_of == site):
                windows[b][i].append((start, start + ev.outage_slots))
    K = max([1] + [len(w) for env in windows for w in env])
    down_from = np.full((B, n_lbd, K), NEVER, dtype=np.int64)
    down_until = np.full((B, n_lbd, K), NEVER, dtype=np.int64)
    for b in range(B):
        for i in range(n_lbd):
            for k, (start, end) in enumerate(windows[b][i]):
                down_from[b, i, k], down_until[b, i, k] = start, end
    return Disturbances(gusts, mean, lost, s_from, s_until, down_from, down_until)


def wind_moves(
    direction: np.ndarray, moving: np.ndarray, wind_mps: np.ndarray, speed_mps: float, max_airspeed_mps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ground speed and airspeed (both (B, U)) of UAVs that fly `direction` (B, U, 2, unit) where
    `moving`, hover elsewhere, in the wind `wind_mps` (B, 2): the ground speed is v, or less where
    v would need more than `max_airspeed_mps` (the largest g with |g d - w| <= a_max; 0 if none)."""
    w = np.broadcast_to(wind_mps[:, None, :], direction.shape)
    along = np.einsum("bui,bui->bu", direction, w)
    w2 = np.einsum("bui,bui->bu", w, w)
    disc = max_airspeed_mps**2 - w2 + along**2
    g_max = np.where(disc >= 0, along + np.sqrt(np.maximum(disc, 0.0)), 0.0)
    ground = np.where(moving, np.clip(g_max, 0.0, speed_mps), 0.0)
    air = np.linalg.norm(ground[..., None] * direction - w, axis=-1)
    return ground, np.minimum(air, max_airspeed_mps)
