"""The observation-only teacher and the imitation warm start."""

import pytest

from evaluation.evaluate import evaluate
from evaluation.heuristics import make_heuristic
from tests.conftest import make_scenario
from training.imitation import ImitationConfig, warm_start
from training.registry import make_learner
from world_model.scenario import ScenarioRef

LEAD = ("observation.stale_lead=true", "observation.stale_sensors=8")


def test_lead_greedy_uses_only_the_observation_and_keeps_every_uav_alive():
    sc = make_scenario(*LEAD)
    report = evaluate(make_heuristic("heuristic:lead"), sc, episodes=1, layout_seeds=(0, 101))
    assert report["dead_uavs"] == 0
    assert max(report["peak_aoi_s"]["per_episode"]) < 450  # it visits every sensor (600 = never)
    with pytest.raises(ValueError, match="needs observation.stale_lead"):
        evaluate(make_heuristic("heuristic:lead"), make_scenario("observation.stale_lead=false"), episodes=1)


def test_warm_start_teaches_the_actor_the_teacher():
    sc = make_scenario(*LEAD, "time.episode_slots=50")
    learner, _ = make_learner("mappo-tm", sc, {"num_envs": 4, "chunk_len": 25}, seed=0)
    info = warm_start(learner, ImitationConfig(rounds=2, epochs=60), log=lambda _: None)
    assert info["agreement"] > 0.5  # chance is 1/8
    with pytest.raises(ValueError, match="cannot be imitated exactly"):
        warm_start(learner, ImitationConfig(teacher="heuristic:greedy"))


def test_train_with_a_warm_start_records_it_and_keeps_it_as_the_first_best(tmp_path):
    import json

    from tests.conftest import PAPER_TOML
    from training.train import TrainConfig, run

    out = tmp_path / "run"
    run(
        TrainConfig(
            algo="mappo-tm",
            scenario=ScenarioRef(str(PAPER_TOML), (*LEAD, "time.episode_slots=30")),
            algo_overrides=("num_envs=2", "chunk_len=10"),
            env_steps=60,
            out=str(out),
            eval_every=0,
            progress=False,
            warm_start="heuristic:lead",
            warm_start_rounds=1,
        )
    )
    info = json.loads((out / "warm_start.json").read_text())
    assert info["teacher"] == "heuristic:lead" and info["rounds"] == 1 and info["wall_s"] > 0
    assert {"peak", "deaths", "mean"} <= set(info["eval_after"])
    assert (out / "best.pt").exists() and (out / "checkpoint.pt").exists()
    with pytest.raises(ValueError, match="PPO learners"):
        run(
            TrainConfig(
                algo="matd3",
                scenario=ScenarioRef(str(PAPER_TOML), LEAD),
                env_steps=60,
                out=str(tmp_path / "off"),
                progress=False,
                warm_start="heuristic:lead",
            )
        )
