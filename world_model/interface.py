"""What a trained policy depends on: the observation layout and the action table.

Checkpoints (and exported artifacts) store `policy_interface(scenario)`; loading compares it
with the scenario at hand. Sensor layout, laser efficiency, rewards and the like may differ (a
policy is evaluated on layouts it never saw); the observation layout and actions may not.
"""

from __future__ import annotations

import hashlib
import json

from .dynamics import ACTION_DIRECTIONS, ACTION_NAMES, WorldModel
from .observation import ObservationLayout
from .scenario import Scenario


def policy_interface(sc: Scenario) -> dict:
    model = WorldModel.from_scenario(sc)
    n = model.n_actions
    return {
        "obs_layout": ObservationLayout.from_scenario(sc).to_dict(),
        "actions": {"names": list(ACTION_NAMES[:n]), "directions": ACTION_DIRECTIONS[:n].tolist(),
                    "step_m": model.step_m},
        "altitude_m": sc.uav.altitude_m,
    }


def interface_digest(iface: dict) -> str:
    return hashlib.sha256(json.dumps(iface, sort_keys=True).encode()).hexdigest()[:16]


def _diff(a, b, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else k)
        return out
    return [] if a == b else [f"{path}: saved {a!r}, here {b!r}"]


def check_interface(saved: dict, sc: Scenario, what: str = "checkpoint") -> None:
    """Raise ValueError naming every field where `saved` and this scenario's interface differ."""
    diffs = _diff(saved, policy_interface(sc))
    if diffs:
        raise ValueError(f"{what} does not fit this scenario (observation layout or actions differ): "
                         + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else ""))
