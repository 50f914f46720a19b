"""What a trained policy depends on: the observation layout and the action table.

Checkpoints (and exported artifacts) store `policy_interface(scenario)`; loading compares it
with the scenario at hand. Sensor layout, laser efficiency, rewards and the like may differ (a
policy is evaluated on layouts it never saw); the observation layout and actions may not.
"""

from __future__ import annotations

import hashlib
import json

from .dynamics import ACTION_DIRECTIONS, ACTION_NAMES, WorldModel
from .observation import ObservationLayout, upgrade_layout_dict
from .scenario import Scenario


def policy_interface(sc: Scenario) -> dict:
    model = WorldModel.from_scenario(sc)
    n = model.n_actions
    return {
        "obs_layout": ObservationLayout.from_scenario(sc).to_dict(),
        "actions": {"names": list(ACTION_NAMES[:n]), "directions": ACTION_DIRECTIONS[:n].tolist(), "step_m": model.step_m},
        "altitude_m": sc.uav.altitude_m,
    }


def interface_digest(iface: dict) -> str:
    return hashlib.sha256(json.dumps(iface, sort_keys=True).encode()).hexdigest()[:16]


def scenario_digest(sc: Scenario) -> str:
    """Stable hash of every scenario parameter (exported policies record it)."""
    return hashlib.sha256(json.dumps(sc.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def dict_diff(a, b, path: str = "", names: tuple[str, str] = ("saved", "here")) -> list[str]:
    """Human-readable differences between two nested dicts, one line per differing leaf."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += dict_diff(a.get(k), b.get(k), f"{path}.{k}" if path else k, names)
        return out
    return [] if a == b else [f"{path}: {names[0]} {a!r}, {names[1]} {b!r}"]


def check_interface(
    saved: dict, sc: Scenario, what: str = "checkpoint", names: tuple[str, str] = ("saved", "here"), obs_dim: int | None = None
) -> None:
    """Raise ValueError naming every field where `saved` (a checkpoint's or an artifact's
    interface) and this scenario's differ. An older layout version reads as the current one when
    its fields say it has the same columns; `obs_dim`, if given, must then agree with them."""
    here = json.loads(json.dumps(policy_interface(sc)))  # tuples -> lists on both sides
    saved = json.loads(json.dumps(saved))
    if isinstance(saved, dict) and "obs_layout" in saved:
        saved = {**saved, "obs_layout": upgrade_layout_dict(saved["obs_layout"])}
    diffs = dict_diff(saved, here, names=names)
    if not diffs and obs_dim is not None:
        diffs = dict_diff(obs_dim, ObservationLayout.from_scenario(sc).dim, "obs_dim", names)
    if diffs:
        raise ValueError(
            f"{what} does not fit this scenario (observation layout or actions differ): "
            + "; ".join(diffs[:6])
            + (" ..." if len(diffs) > 6 else "")
        )
