import tomllib
from pathlib import Path

import pytest

from world_model import scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
PAPER_TOML = ROOT / "scenarios" / "paper.toml"


def paper_dict() -> dict:
    return tomllib.loads(PAPER_TOML.read_text())


def make_scenario(*overrides: str, **tables):
    """Paper scenario with `--set`-style overrides, e.g. make_scenario("uav.count=1", ...)."""
    return scenario_from_dict(paper_dict(), list(overrides))


@pytest.fixture
def paper():
    return make_scenario()

