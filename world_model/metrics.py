"""Episode metrics: one accumulator for every place an episode is flown, one schema for its result.

`EpisodeMetrics` sums what the state does not keep (collisions, geofence refusals, energy used and
received, the lowest battery) slot by slot, batched (B, U) like the state; the batched env
(`world_model.env`) and the SIL world (`sil.world`) both feed it from `advance_slot`'s events.
`EpisodeStats` is one finished episode in the one schema that `lbdsil evaluate` aggregates
(`evaluation.evaluate.summarise`) and that the world process, the launcher and the closed loop
report as they are (`EPISODE_KEYS`). Rewards exist only in the env; a SIL session reports them as
None.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .dynamics import SlotEvents, WorldModel, WorldState, slot_energy_j


@dataclass
class EpisodeStats:
    """Metrics of one episode (the peak AoI is the evaluation metric)."""

    peak_aoi_s: float
    """Largest age any operational sensor reached, s."""
    mean_aoi_s: float
    """Age averaged over sensors and slots, s."""
    dead_uavs: int
    """UAVs whose battery ran out."""

    collisions: int
    """UAV-slots in which a UAV broke the separation distance."""
    geofence_refusals: int
    """Moves (env) or guided targets (SIL) refused for leaving the flight area."""
    min_battery_fraction: float
    """Lowest battery of any UAV over the episode, fraction of capacity."""
    energy_used_j: float
    """Energy all UAVs spent, J."""
    energy_received_j: float
    """Energy the laser beams delivered, J."""
    episode_return: float | None = None
    """Sum over slots and UAVs of the total reward (env only)."""
    aoi_reward: float | None = None
    """Sum of r_a (env only)."""
    energy_reward: float | None = None
    """Sum of r_p (env only)."""
    collection_reward: float | None = None
    """Sum of r_s (env only)."""
    lost_uavs: int = 0
    """UAVs an event took out of the mission (`events.uav_lost`, `events.uav_losses`)."""
    sensors_never_collected: int = 0
    """Sensors operational at some slot whose update no UAV ever collected (a plan or policy that
    does not cover every sensor: the peak is then the horizon)."""
    peak_aoi_window_s: float | None = None
    """The peak AoI over the slots from `EpisodeMetrics.stats`' `from_slot` on (None: not asked)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


EPISODE_KEYS = tuple(f.name for f in dataclasses.fields(EpisodeStats))


class EpisodeMetrics:
    """Per-UAV sums over the slots of B episodes. Arrays are rebound, never updated in place, so a
    dict that handed them out earlier stays valid without copies."""

    def __init__(self, state: WorldState):
        B, U = state.uav_energy_j.shape
        self.collisions = np.zeros((B, U), dtype=np.int64)
        self.geofence_refusals = np.zeros((B, U), dtype=np.int64)
        self.energy_used_j = np.zeros((B, U))
        self.energy_received_j = np.zeros((B, U))
        self.min_energy_j = state.uav_energy_j.copy()
        self.slot_peak_s: list[np.ndarray] = []  # (B,) per slot: the largest operational age in it
        self.ever_operational = np.zeros(state.sensor_age_s.shape, dtype=bool)
        self.ever_collected = np.zeros(state.sensor_age_s.shape, dtype=bool)

    def add_slot(self, model: WorldModel, state: WorldState, ev: SlotEvents, refused: np.ndarray | None = None) -> None:
        """After `advance_slot` (with the moves refused by the geofence, if the caller has them)."""
        used_j, received_j = slot_energy_j(model, ev)
        self.collisions = self.collisions + ev.separation
        if refused is not None:
            self.geofence_refusals = self.geofence_refusals + refused
        self.energy_used_j = self.energy_used_j + used_j
        self.energy_received_j = self.energy_received_j + received_j
        self.min_energy_j = np.minimum(self.min_energy_j, state.uav_energy_j)
        self.slot_peak_s.append(np.max(np.where(ev.operational, ev.ages_before_s, 0.0), axis=1))
        self.ever_operational = self.ever_operational | ev.operational
        self.ever_collected = self.ever_collected | ev.collected

    def stats(
        self,
        state: WorldState,
        capacity_j: float,
        b: int = 0,
        geofence_refusals: int | None = None,
        rewards: dict[str, float] | None = None,
        from_slot: int | None = None,
    ) -> EpisodeStats:
        """Episode `b` so far; `geofence_refusals` replaces the counted ones (the SIL world's autopilots
        count refused targets themselves); `from_slot`: also the peak over the slots from it on."""
        window = None
        if from_slot is not None:
            later = [p[b] for p in self.slot_peak_s[from_slot:]]
            window = float(max(later)) if later else 0.0
        return EpisodeStats(
            peak_aoi_s=float(state.peak_aoi_s[b]),
            mean_aoi_s=float(state.mean_aoi_s()[b]),
            dead_uavs=int((~state.uav_alive[b] & ~state.uav_lost[b]).sum()),
            collisions=int(self.collisions[b].sum()),
            geofence_refusals=int(self.geofence_refusals[b].sum()) if geofence_refusals is None else geofence_refusals,
            min_battery_fraction=float(self.min_energy_j[b].min() / capacity_j),
            energy_used_j=float(self.energy_used_j[b].sum()),
            energy_received_j=float(self.energy_received_j[b].sum()),
            lost_uavs=int(state.uav_lost[b].sum()),
            peak_aoi_window_s=window,
            sensors_never_collected=int((self.ever_operational[b] & ~self.ever_collected[b]).sum()),
            **(rewards or {}),
        )
