"""The fleet policy's runtime: replica driver, commands, refusal of worlds outside the ranges."""

import numpy as np
import pytest

from policy_runtime.estimator import EstimatorConfig
from policy_runtime.fleet import FleetRuntime
from policy_runtime.fleet_artifact import load_fleet_artifact
from policy_runtime.runtime import RuntimeConfig
from sil.closed_loop import ClosedLoopConfig, run_closed_loop
from tests.conftest import make_scenario
from training.evaluate import evaluate
from training.fleet_export import export_fleet
from training.fleet_train import FleetTrainConfig, FleetTrainer
from training.loading import load_policy
from world_model.autopilot import AutopilotConfig


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet-rt")
    FleetTrainer(make_scenario(), FleetTrainConfig(embed=16, lstm_hidden=16), seed=2).save(d / "f.pt")
    export_fleet(d / "f.pt", d / "f.lbdpolicy")
    return d / "f.lbdpolicy"


EXACT = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0))


def test_closed_loop_without_noise_equals_evaluate(artifact):
    sc = make_scenario("sensors.layout_seed=23", "uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]")
    art = load_fleet_artifact(artifact, sc)
    res = run_closed_loop(art, ClosedLoopConfig(runtime=EXACT, autopilot=AutopilotConfig(failsafe_fraction=0.0)),
                          scenario=sc)
    report = evaluate(load_policy(str(artifact), sc), sc, episodes=1)
    assert res.peak_aoi_s == report["peak_aoi_s"]["mean"]
    assert res.mean_aoi_s == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert all(s["fleet_decisions"] > 0 and s["backend"] == "onnxruntime" for s in res.runtime_status)


def test_target_waypoints_send_the_goal_itself(artifact):
    sc = make_scenario()
    cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints="target")
    res = run_closed_loop(load_fleet_artifact(artifact, sc), ClosedLoopConfig(
        runtime=cfg, autopilot=AutopilotConfig(failsafe_fraction=0.0)), scenario=sc)
    # a command is the target's touch point (or the site), so it repeats over many slots
    targets = np.array([[c.target_m for c in row] for row in res.commands[:100]])     # (100, U, 2)
    steps = np.hypot(*np.diff(targets, axis=0).transpose(2, 0, 1))
    assert (steps < 1e-9).mean() > 0.8
    assert np.hypot(*(targets[10, 0] - res.positions_m[10, 0])) > 2 * sc.uav.speed_mps
    assert res.dead_uavs == 0


def test_runtime_refuses_a_world_outside_the_ranges(artifact):
    sc = make_scenario("laser.efficiency=0.4")
    with pytest.raises(ValueError, match="laser.efficiency = 0.4 is outside"):
        FleetRuntime(load_fleet_artifact(artifact), sc, 0)
    with pytest.raises(ValueError, match="runtime.waypoints"):
        RuntimeConfig(waypoints="wherever").validate()
