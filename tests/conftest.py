import threading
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


class InThread:
    """A context manager running `self.thread` (which watches `self.stop`): started on entry, stopped
    and joined on exit, also when the test fails."""

    thread: threading.Thread
    stop: threading.Event

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=10)
        assert not self.thread.is_alive()
