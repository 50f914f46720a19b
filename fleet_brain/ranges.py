"""The worlds a fleet artifact is trained for: drawn by the training, checked by the runtime."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class WorldRanges:
    """The worlds one artifact is trained for (and, in its manifest, supports)."""

    uavs: tuple[int, int] = (2, 8)
    """Fleet sizes, inclusive."""
    sensors: tuple[int, int] = (30, 100)
    """Sensor counts, inclusive."""
    area_radius_m: tuple[float, float] = (400.0, 700.0)
    """Flight-area radius (the charging radius keeps the scenario's ratio to it)."""
    eta_le: tuple[float, float] = (0.10, 0.25)
    """Laser efficiency."""
    spread_fraction: float = 0.5
    """Share of episodes whose UAVs start anywhere in the area (the rest near the LBD site)."""
    position_noise_m: tuple[float, float] = (0.0, 3.0)
    """Sigma of the position noise in the observations (the truth flies)."""
    log_uavs: bool = False
    """Draw the fleet size log-uniformly (as many worlds of 2-4 UAVs as of 16-32), so that a wide
    range is not all large fleets (whose episodes also cost the most)."""
    beams_per_uav: float = 0.0
    """A drawn fleet gets at least this many laser beams per UAV (the paper's 10 for 4 is 2.5), so
    that the physics can keep a large fleet charged; 0 = the base scenario's beam count."""

    def validate(self) -> WorldRanges:
        for name in ("uavs", "sensors", "area_radius_m", "eta_le", "position_noise_m"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi):
                raise ValueError(f"ranges.{name} = {(lo, hi)}: need 0 <= low <= high")
        if self.uavs[0] < 1 or self.sensors[0] < 1:
            raise ValueError("ranges: need at least one UAV and one sensor")
        if not 0 <= self.spread_fraction <= 1:
            raise ValueError(f"ranges.spread_fraction = {self.spread_fraction}: must lie in [0, 1]")
        if not (math.isfinite(self.beams_per_uav) and self.beams_per_uav >= 0):
            raise ValueError(f"ranges.beams_per_uav = {self.beams_per_uav}: must be a finite number >= 0")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WorldRanges:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ranges: unknown keys {sorted(unknown)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**values).validate()

    def check(self, scenario, what: str = "policy") -> None:
        """Refuse a scenario outside the ranges, naming the field."""
        for field, value, (lo, hi) in (
            ("uav.count", scenario.uav.count, self.uavs),
            ("sensors.count", scenario.sensors.count, self.sensors),
            ("area.radius_m", scenario.area.radius_m, self.area_radius_m),
            ("laser.efficiency", scenario.laser.efficiency, self.eta_le),
        ):
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise ValueError(f"{field} = {value:g} is outside what the {what} was trained for ({lo:g}..{hi:g})")
