"""A fleet runtime flying a plan file (`--plan`) flies what it would have planned itself, and a
runtime that plans nothing runs its loops as plain Python without loading numba."""

import dataclasses
import socket
import subprocess
import sys

import numpy as np
import pytest

from fleet_brain.plan_file import load_plan, write_plan
from planning.mission import SearchPlanner
from planning.tours import mission_tour
from policy_runtime.estimator import EstimatorConfig
from policy_runtime.fleet_artifact import load_fleet_artifact
from policy_runtime.fleet_runtime import fleet_policy_runtime
from policy_runtime.pilot import Pilot
from policy_runtime.process_config import RuntimeProcessConfig
from policy_runtime.runtime import RuntimeConfig
from tests.conftest import PAPER_TOML, ROOT, make_scenario
from training.export import export_fleet
from training.fleet_train import FleetTrainConfig, FleetTrainer
from world_model import WorldModel
from world_model.scenario import ScenarioRef

EXACT = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0))
FLAT = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A small fleet artifact (TSPN tour: milliseconds to plan) and its plan of the paper mission."""
    d = tmp_path_factory.mktemp("plan-rt")
    FleetTrainer(make_scenario(), FleetTrainConfig(embed=16, lstm_hidden=16), seed=3).save(d / "f.pt")
    export_fleet(d / "f.pt", d / "f.lbdpolicy")
    sc = make_scenario()
    art = load_fleet_artifact(d / "f.lbdpolicy", sc)
    write_plan(d / "plan.json", sc, art.targets, mission_tour(WorldModel.from_scenario(sc), art.targets), art.name)
    return d / "f.lbdpolicy", d / "plan.json"


class _NoTransport:
    def send(self, frame: bytes) -> None:
        pass


def test_a_runtime_with_the_plan_decides_as_one_without(fleet):
    path, plan = fleet
    sc = make_scenario()
    art = load_fleet_artifact(path, sc)
    given = fleet_policy_runtime(art, sc, 1, EXACT, tour=load_plan(plan, sc, art.targets))
    own = fleet_policy_runtime(art, sc, 1, EXACT, planner=SearchPlanner())
    for rt in (given, own):
        rt.warm_up()
    pos = own.model.start_pos_m.copy()
    for slot in range(40):
        t = float(slot)
        cmds = []
        for rt in (given, own):
            rt.on_fix(t, pos[1])
            rt.on_battery(t, 20000.0 - 10.0 * slot)
            for s, q in enumerate(rt.model.sensor_layout()):
                rt.on_beacon(t, s, q, 10.0 + t, True, radio=False)
            for v in (0, 2, 3):
                rt.on_teammate(t, v, pos[v], 20000.0, True)
            cmds.append(rt.decide(t, slot))
        a, b = cmds
        assert (a.kind, a.action, a.reason) == (b.kind, b.action, b.reason)
        np.testing.assert_array_equal(a.target_m, b.target_m)
        pos[1] = a.target_m
    np.testing.assert_array_equal(given.brain.driver.layer.target, own.brain.driver.layer.target)
    assert given.status()["fleet_decisions"] == own.status()["fleet_decisions"] > 0
    assert given.status()["tour_from_plan"] and not own.status()["tour_from_plan"]


def test_the_runtime_process_loads_the_plan_and_refuses_another_missions(fleet, tmp_path):
    path, plan = fleet
    cfg = RuntimeProcessConfig(policy=str(path), sysid=2, scenario=ScenarioRef(path=str(PAPER_TOML)), plan=str(plan))
    pilot = Pilot(cfg.validate(), _NoTransport(), clock="world")
    assert pilot.rt.brain.tour is not None and pilot.rt.brain.tour.source.startswith("tspn")
    assert cfg.jit_mode() == "python"
    other = RuntimeProcessConfig(
        policy=str(path),
        sysid=2,
        plan=str(plan),
        scenario=ScenarioRef(path=str(PAPER_TOML), overrides=("sensors.layout_seed=9",)),
    )
    with pytest.raises(ValueError, match=rf"{plan} was planned for another scenario .*sensors.layout_seed"):
        Pilot(other.validate(), _NoTransport(), clock="world")
    with pytest.raises(
        ValueError, match="plan = .*only a fleet policy, heuristic:tour-targets or heuristic:cycle flies a plan file"
    ):
        RuntimeProcessConfig(policy=FLAT, sysid=1, plan=str(plan)).validate()
    with pytest.raises(ValueError, match="plan = .*file not found"):
        RuntimeProcessConfig(policy=str(path), sysid=1, plan=str(tmp_path / "none.json")).validate()


def test_auto_compiles_only_a_runtime_that_plans_at_start(fleet):
    path, plan = fleet
    assert RuntimeProcessConfig(policy=FLAT, sysid=1).jit_mode() == "python"
    assert RuntimeProcessConfig(policy=str(path), sysid=1, plan=str(plan)).jit_mode() == "python"
    assert RuntimeProcessConfig(policy=str(path), sysid=1).jit_mode() == "numba"
    assert RuntimeProcessConfig(policy="heuristic:cycle", sysid=1).jit_mode() == "numba"
    assert RuntimeProcessConfig(policy=FLAT, sysid=1, jit="numba").jit_mode() == "numba"
    with pytest.raises(ValueError, match="jit = 'fast'"):
        RuntimeProcessConfig(policy=FLAT, sysid=1, jit="fast").validate()


def test_a_fleet_runtime_flying_its_plan_loads_no_numba(fleet):
    path, plan = fleet
    with socket.socket() as s:  # a port nobody listens on: the runtime starts, finds no world
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = (
        "import sys\nfrom lbdsil.cli import main\n"
        f"rc = main(['runtime', '--policy', {str(path)!r}, '--scenario', {str(PAPER_TOML)!r}, '--plan', "
        f"{str(plan)!r}, '--sysid', '1', '--connect', 'tcp/127.0.0.1:{port}', '--session', 'plan-test', "
        "'--max-wall', '1'])\n"
        "print(rc, 'numba' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "0 False", out.stdout + out.stderr
    assert '"jit": "python", "numba_loaded": false' in out.stderr


def test_lbdsil_plan_writes_the_tour_teachers_plan_and_names_a_policy_without_a_tour(tmp_path, capsys):
    from fleet_brain.teacher import TEACHER_TARGETS
    from lbdsil.cli import main

    out = tmp_path / "teacher-plan.json"
    small = ["--set", "sensors.count=30", "--set", "time.episode_slots=100"]
    assert main(["plan", "--policy", "heuristic:tour-targets", "--scenario", str(PAPER_TOML), *small, "-o", str(out)]) == 0
    sc = ScenarioRef(str(PAPER_TOML), ("sensors.count=30", "time.episode_slots=100")).load()
    tour = load_plan(str(out), sc, TEACHER_TARGETS)  # what a heuristic:tour-targets runtime flies
    expected = mission_tour(WorldModel.from_scenario(sc), TEACHER_TARGETS)
    np.testing.assert_array_equal(tour.tour_pos, expected.tour_pos)
    assert tour.entries.tolist() == expected.entries.tolist()
    capsys.readouterr()
    assert main(["plan", "--policy", "heuristic:greedy", "--scenario", str(PAPER_TOML), "-o", str(out)]) == 2
    assert "neither a fleet policy, heuristic:tour-targets nor heuristic:cycle" in capsys.readouterr().err


def test_a_cycle_plan_file_is_the_plan_the_runtime_computes_and_other_settings_are_refused(tmp_path):
    """`lbdsil plan --policy heuristic:cycle` writes the fleet plan a cycle runtime would compute, bit
    for bit; a runtime whose planner settings differ (GPS noise shrinks the discs) refuses it, naming
    the field, as it refuses a tour file or a damaged plan."""
    import json

    from lbdsil.cli import main
    from policy_runtime.planner import planner_policy_runtime

    out = tmp_path / "cycle-plan.json"
    overrides = ("sensors.count=30", "time.episode_slots=100")
    ref = ScenarioRef(str(PAPER_TOML), overrides)
    assert (
        main(
            [
                "plan",
                "--policy",
                "heuristic:cycle",
                "--scenario",
                str(PAPER_TOML),
                *[a for o in overrides for a in ("--set", o)],
                "-o",
                str(out),
            ]
        )
        == 0
    )
    cfg = RuntimeProcessConfig(policy="heuristic:cycle", sysid=2, scenario=ref, plan=str(out)).validate()
    assert cfg.jit_mode() == "python"  # nothing to plan at start: no numba
    flown = Pilot(cfg, _NoTransport(), clock="world").rt.brain.plan
    computed = planner_policy_runtime("heuristic:cycle", ref.load(), 1, planner=SearchPlanner()).brain.plan
    for name in ("cycle_m", "entries_m", "entry_next", "virtual_arc_m"):
        np.testing.assert_array_equal(getattr(flown, name), getattr(computed, name))
    for name in ("period_s", "predicted_peak_s", "length_m", "margin_m", "variant", "simulated_peak_s", "simulated_deaths"):
        assert getattr(flown, name) == getattr(computed, name), name
    noisy = dataclasses.replace(cfg, runtime=RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=5.0)))
    with pytest.raises(ValueError, match=r"planned with other planner settings than the runtime's: .*margins_m"):
        Pilot(noisy, _NoTransport(), clock="world")
    doc = json.loads(out.read_text())
    doc["cycle"]["entry_next"][0] = len(doc["cycle"]["cycle_m"])
    out.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"cycle.entry_next must be indices of cycle_m points"):
        Pilot(cfg, _NoTransport(), clock="world")
    doc["kind"] = "fleet_tour"
    out.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"kind 'fleet_tour', expected 'cycle_plan'"):
        Pilot(cfg, _NoTransport(), clock="world")
