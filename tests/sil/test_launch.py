"""The launcher's handling of what it reads from the network and of its command line."""

import json

import pytest

from lbdsil.cli import main
from sil.launch import _metrics_ok, render_status
from sil.world import World
from tests.conftest import make_scenario


def test_the_worlds_own_metrics_pass_and_a_fake_sample_is_refused():
    world = World(make_scenario(), airborne=True)
    for _ in range(world.cfg.substeps):
        world.step()
    doc = json.loads(json.dumps(world.metrics() | {"runtimes": {"1": {"phase": "mission"}}}))
    assert _metrics_ok(doc)
    assert "slot    1" in render_status(doc, {1: {"phase": "mission"}})
    for fake in ({"slot": 1}, [], None, "x", {**doc, "slot": "1"}, {**doc, "uavs": [{"sysid": 1}]},
                 {**doc, "runtimes": {"one": {}}}, {**doc, "peak_aoi_s": True}):
        assert not _metrics_ok(fake), fake


@pytest.mark.parametrize("argv, message", [
    (["launch", "--duration", "-5"], "--duration: duration_s = -5.0: must be a finite number >= 0"),
    (["launch", "--latency", "inf"], "--latency: latency_s = inf: must be a finite number >= 0"),
    (["launch", "--drop-rate", "1"], "--drop-rate: drop_rate = 1"),
    (["world", "--lockstep-timeout", "nan"], "--lockstep-timeout: lockstep_timeout_s = nan: must be a finite number > 0"),
    (["world", "--start-timeout", "0"], "--start-timeout: start_timeout_s = 0.0: must be a finite number > 0"),
])
def test_bad_numbers_on_the_command_line_name_the_flag(argv, message, capsys, tmp_path):
    assert main(argv + (["--out", str(tmp_path / "run")] if argv[0] == "launch" else [])) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
