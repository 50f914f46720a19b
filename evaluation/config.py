"""How a controller is evaluated: the settings of `evaluation.evaluate.evaluate` as a config (the
`lbdsil evaluate` flags come from it). It imports no env, so that the console script builds its
flags without loading the simulator."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class EvaluationConfig:
    """Episodes, seeds, sensor layouts and the lower bound of one evaluation. `evaluate()` checks its
    keyword arguments through this; its own default is no bound (a learner's periodic evaluation),
    the command's is the bound."""

    episodes: int = 4
    """Episodes per seed and sensor layout (run side by side in one batched env)."""
    seeds: tuple[int, ...] = (0,)
    """Episode seeds: `episodes` episodes each."""
    layout_seeds: tuple[int, ...] = ()
    """Evaluate on these sensor layouts (sensors.layout_seed) instead of the scenario's (empty: the
    scenario's)."""
    bound: bool = True
    """Report the proven lower bound on peak AoI too (lower_bound_s, ratio_to_bound; --no-bound skips it)."""
    peak_from_slot: int | None = field(default=None, metadata={"metavar": "SLOT"})
    """Also report the peak AoI over the slots from this slot on (peak_aoi_window_s)."""

    def validate(self) -> EvaluationConfig:
        if self.episodes < 1:
            raise ValueError(f"episodes = {self.episodes}: must be >= 1")
        if not self.seeds:
            raise ValueError("seeds = (): give at least one seed")
        if self.peak_from_slot is not None and self.peak_from_slot < 0:
            raise ValueError(f"peak_from_slot = {self.peak_from_slot}: must be >= 0 (a slot of the episode)")
        return self
