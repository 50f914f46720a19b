"""Launched sessions that lose a UAV: the lockstep session re-plans as `evaluate` does, and a
survivor's runtime killed after the re-plan and started again takes the fleet's new tour up.

Every process a test starts is stopped by it (also on failure); all traffic is on 127.0.0.1.
"""

import json
import os
import signal

import pytest

from evaluation.evaluate import evaluate
from tests.conftest import ROOT, make_scenario
from tests.integration.procs import Procs, wait_for
from tests.integration.test_session import SCENARIO, decisions, lockstep_launch
from training.loading import load_policy


def test_a_lockstep_session_that_loses_a_uav_re_plans_as_evaluate_does(tmp_path):
    """A UAV lost mid-mission (a scenario event): the world takes it down, and every runtime's
    replica sees it go. Each survivor's runtime (flying the launcher's plan file, as plain Python)
    re-plans the survivors' tour in a helper process while its slot waits, and the world waits for
    them: the lockstep session of the shipped fleet policy reproduces `lbdsil evaluate` of the
    same policy, whose driver re-plans in the same slot, exactly."""
    art = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    overrides = [
        "uav.count=3",
        "uav.start_positions_m=[[2.0,0.0],[-2.0,0.0],[0.0,2.0]]",
        "sensors.count=30",
        "time.episode_slots=240",
        "events.uav_lost=[[1,90]]",
    ]
    sc = make_scenario(*overrides)
    report = evaluate(load_policy(art, sc), sc, episodes=1)
    sets = [a for o in overrides for a in ("--set", o)]
    summary = lockstep_launch(tmp_path, [*sets, "--policy", art])
    assert report["lost_uavs"] == 1 and report["dead_uavs"] == 0
    assert summary["peak_aoi_s"] == report["peak_aoi_s"]["mean"]
    assert summary["mean_aoi_s"] == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == 240
    # the lost UAV (sysid 2) is commanded until its vehicle goes down at slot 90, the others to the end
    assert [r["slot"] for r in decisions(tmp_path / "run" / "runtime-2.jsonl")] == list(range(91))
    assert len(decisions(tmp_path / "run" / "runtime-3.jsonl")) == 240
    for sysid in ("1", "3"):
        survivor = summary["runtimes"][sysid]["runtime"]
        assert (survivor["replanned"], survivor["respaced"], survivor["after_loss"]) == (1, 0, "replan")
        assert survivor["replan_holds"] == 1 and len(survivor["replan_s"]) == 1 and survivor["replan_failed"] == ""
    # the runtime itself stays plain Python: the search and numba ran in the helper
    assert not summary["runtimes"]["3"]["numba_loaded"]
    # both survivors fly the same new tour (the lost UAV's runtime stopped on the old one)
    digests = {k: summary["runtimes"][k]["runtime"]["tour_digest"] for k in ("1", "2", "3")}
    assert digests["1"] == digests["3"] != digests["2"]


def test_a_runtime_killed_after_a_re_plan_and_started_again_flies_the_fleets_new_tour(tmp_path):
    """After a loss the survivors fly a re-planned tour. One survivor's runtime process is killed
    then and started again from the launcher's config for it: it takes the tour up from its state
    file (the launcher gives each fleet runtime one) and flies the tour its teammate flies, not the
    plan file's, with no re-plan of its own; the episode's end removes the file. Its teammate's
    link stays up while the world holds slots for the dead runtime: the vehicles beat at 1 Hz."""
    from sil.session_dir import final_statuses

    art = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    overrides = [
        "uav.count=3",
        "uav.start_positions_m=[[2.0,0.0],[-2.0,0.0],[0.0,2.0]]",
        "sensors.count=30",
        "time.episode_slots=200",
        "events.uav_lost=[[1,60]]",
    ]
    sets = [a for o in overrides for a in ("--set", o)]
    run, again_log = tmp_path / "run", tmp_path / "runtime-3-again.jsonl"
    state = run / "runtime-3.state.json"
    with Procs(tmp_path) as procs:
        args = ["launch", "--scenario", SCENARIO, *sets, "--policy", art, "--out", str(run), "--status-every", "0"]
        p = procs.start("launch", [*args, "--clock", "lockstep", "--failsafe", "0", "--airborne"])
        pids = wait_for(
            lambda: (run / "pids.json").exists() and json.loads((run / "pids.json").read_text()), 60, "the launcher's pid file"
        )
        wait_for(lambda: state.exists() and len(decisions(run / "runtime-3.jsonl")) > 70, 240, "UAV 3's re-plan")
        os.kill(pids["runtimes"]["3"], signal.SIGKILL)
        killed_at = decisions(run / "runtime-3.jsonl")[-1]["slot"]
        again = procs.start(
            "runtime-3-again", ["runtime", "--config", str(run / "runtime-3.config.json"), "--log", str(again_log)]
        )
        assert p.wait(300) == 0, (tmp_path / "launch.log").read_text()[-2000:]
        assert again.wait(60) == 0, (tmp_path / "runtime-3-again.log").read_text()[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    mate = summary["runtimes"]["1"]["runtime"]
    restarted = final_statuses(tmp_path / "runtime-3-again.log")[3]["runtime"]
    assert len(mate["replan_s"]) == 1 and mate["replan_failed"] == ""
    # the world held slots for the dead runtime (lockstep_timeout_s each) and beat meanwhile: no link lost
    assert summary["lockstep_timeouts"] >= 1 and summary["runtimes"]["1"]["link_losses"] == 0
    assert restarted["resumed_tour"] and restarted["state_file_error"] == "" and restarted["replan_s"] == []
    assert restarted["tour_digest"] == mate["tour_digest"]
    assert decisions(again_log)[0]["slot"] > killed_at and decisions(again_log)[-1]["slot"] == 199
    assert summary["dead_uavs"] == 0 and not state.exists()
