"""Every algorithm trains a little on a tiny world; checkpoints, resume and bad input."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from evaluation.evaluate import evaluate
from evaluation.heuristics import make_heuristic
from tests.conftest import PAPER_TOML, make_scenario
from training.learner import load_checkpoint
from training.loading import load_policy
from training.registry import make_learner, names
from training.train import TrainConfig, run
from world_model.scenario import ScenarioRef

SMALL = ("time.episode_slots=30", "sensors.count=8")
SMALL_ALGO = {
    "mappo-tm": {"num_envs": 2, "chunk_len": 10},
    "mappo": {"num_envs": 2},
    "matd3": {"num_envs": 2, "learning_starts": 40, "batch_size": 32, "update_every": 1},
    "maddpg": {"num_envs": 2, "learning_starts": 40, "batch_size": 32, "update_every": 1},
}


@pytest.mark.parametrize("algo", sorted(names(target_level=False)))  # the fleet trainer: test_fleet.py
def test_each_algorithm_updates_with_finite_losses(algo):
    learner, _ = make_learner(algo, make_scenario(*SMALL), SMALL_ALGO[algo], seed=0)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    for _ in range(2):
        result = learner.iterate()
    assert len(result.episodes) == 2 and result.losses
    assert all(np.isfinite(v) for v in result.losses.values())
    assert learner.env_steps == 2 * 30 * 2
    changed = any(not torch.equal(a, b) for a, b in zip(before, learner.actor.parameters(), strict=True))
    assert changed


def test_unknown_algorithm_and_bad_config_are_errors():
    with pytest.raises(ValueError, match="unknown algorithm 'ppo2'"):
        make_learner("ppo2", make_scenario(*SMALL))
    with pytest.raises(ValueError, match=r"mappo-tm\.lr_actr: unknown key"):
        make_learner("mappo-tm", make_scenario(*SMALL), {"lr_actr": 1e-3})
    with pytest.raises(ValueError, match="learning_starts = 10"):
        make_learner("matd3", make_scenario(*SMALL), {"learning_starts": 10, "batch_size": 32})


def _train(tmp_path, algo="mappo-tm", steps=120, **kw):
    cfg = TrainConfig(
        algo=algo,
        scenario=ScenarioRef(str(PAPER_TOML), SMALL),
        algo_overrides=tuple(f"{k}={v}" for k, v in SMALL_ALGO[algo].items()),
        env_steps=steps,
        out=str(tmp_path / "run"),
        eval_every=1,
        progress=False,
        **kw,
    )
    return run(cfg), cfg


def test_train_writes_metrics_checkpoints_and_resumes(tmp_path):
    report, cfg = _train(tmp_path)
    out = tmp_path / "run"
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [60, 120]
    for key in (
        "return",
        "aoi_reward",
        "energy_reward",
        "collection_reward",
        "peak_aoi_s",
        "mean_aoi_s",
        "deaths",
        "eval_peak_aoi_s",
    ):
        assert np.isfinite(rows[-1][key]), key
    assert (out / "metrics.csv").read_text().count("\n") == 3
    assert report["env_steps"] == 120 and (out / "checkpoint.pt").exists() and (out / "best.pt").exists()
    with pytest.raises(ValueError, match="already holds a run"):
        run(cfg)
    resumed = run(TrainConfig(**{**cfg.__dict__, "env_steps": 180, "resume": True}))
    assert resumed["env_steps"] == 180 and resumed["iterations"] == 3
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 3


def test_checkpoint_of_another_layout_is_refused(tmp_path):
    _train(tmp_path)
    path = tmp_path / "run"
    policy = load_policy(str(path), make_scenario(*SMALL, "sensors.layout_seed=7"))  # new layout: fine
    assert evaluate(policy, make_scenario(*SMALL, "sensors.layout_seed=7"), episodes=1)["episodes"] == 1
    with pytest.raises(ValueError, match=r"obs_layout\.radius_m: saved 200\.0, here 150\.0"):
        load_policy(str(path), make_scenario(*SMALL, "observation.radius_m=150"))
    with pytest.raises(ValueError, match="checkpoint not found"):
        load_policy(str(tmp_path / "nope.pt"), make_scenario(*SMALL))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(ValueError, match="unknown heuristic"):
        load_policy("heuristic:zigzag", make_scenario(*SMALL))


def test_heuristics_never_let_a_uav_die_on_the_paper_scenario():
    sc = make_scenario()
    for name in ("heuristic:greedy", "heuristic:tour"):
        report = evaluate(make_heuristic(name), sc, episodes=1, layout_seeds=(0, 101))
        assert report["dead_uavs"] == 0, name
        assert report["peak_aoi_s"]["mean"] < 500, name  # both visit every sensor
        assert report["min_battery_fraction"] > 0.02, name


def test_evaluate_json_shape():
    report = evaluate(make_heuristic("heuristic:greedy"), make_scenario(*SMALL), episodes=2, seeds=(0, 1))
    assert report["episodes"] == 4 and len(report["peak_aoi_s"]["per_episode"]) == 4
    assert set(report) >= {"policy", "episodes", "peak_aoi_s", "mean_aoi_s", "dead_uavs", "collisions"}
    assert set(report["peak_aoi_s"]) == {"mean", "std", "per_episode"}
    assert set(report["mean_aoi_s"]) == {"mean", "std"}


class RandomPolicy:
    name = "random"

    def reset(self, env):
        self.rng = np.random.default_rng(0)

    def act(self, env, res):
        return self.rng.integers(0, env.n_actions, size=(env.num_envs, env.n_uav))


LOOP_WORLD = (
    "uav.count=1",
    "uav.start_positions_m=[[0,0]]",
    "sensors.count=4",
    "sensors.positions_m=[[80,0],[0,80],[-80,0],[0,-80]]",
    "area.radius_m=150",
    "laser.charging_radius_m=50",
    "time.episode_slots=200",
    "sensors.update_bits=9.9e6",
    "observation.radius_m=100",
)


def test_mappo_tm_learns_to_beat_random_on_a_tiny_world():
    # one UAV, four sensors 80 m out (collection range 44 m): a random walk never visits them all
    sc = make_scenario(*LOOP_WORLD)
    random_peak = evaluate(RandomPolicy(), sc, episodes=16)["peak_aoi_s"]["mean"]
    assert random_peak == 200.0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        learner, _ = make_learner("mappo-tm", sc, {"chunk_len": 20}, seed=0)
        for _ in range(35):  # about 35 s on one free core; seeds 0-2 reach 87-122 s by 30
            learner.iterate()
    finally:
        torch.set_num_threads(threads)
    trained = evaluate(learner.policy(deterministic=False), sc, episodes=16)["peak_aoi_s"]["mean"]
    assert trained < 0.75 * random_peak, trained


def test_kept_paper_checkpoint_loads_and_flies_the_paper_scenario():
    from tests.conftest import ROOT

    sc = make_scenario()
    policy = load_policy(str(ROOT / "checkpoints" / "paper_mappo_tm.pt"), sc)
    report = evaluate(policy, sc, episodes=1)
    # measured when it was kept (docs/results.md): deterministic, so exactly reproducible
    assert report["mean_aoi_s"]["mean"] == pytest.approx(100.1536, abs=1e-3)
    assert report["peak_aoi_s"]["mean"] == 327.0 and report["dead_uavs"] == 0


def test_per_agent_actor_checkpoint_round_trip(tmp_path):
    from training.learner import actor_from_checkpoint, save_checkpoint

    sc = make_scenario(*SMALL)
    learner, _ = make_learner("mappo-tm", sc, {"num_envs": 2, "chunk_len": 10, "share_actor": False}, seed=0)
    learner.iterate()
    path = tmp_path / "c.pt"
    save_checkpoint(path, "mappo-tm", learner, sc)
    actor = actor_from_checkpoint(load_checkpoint(path), sc, path)
    obs = torch.randn(3, 8, learner.env.obs_dim)
    obs[..., -4:] = torch.eye(4).repeat(2, 1)  # rows 0..7 are UAVs 0..3, twice
    h, c = actor.initial_state(8)
    torch.testing.assert_close(actor(obs, h, c)[0], learner.actor(obs, h, c)[0])


def test_experiment_runs_every_algorithm_and_seed_then_summarises(tmp_path):
    from training.experiment import ExperimentConfig, yardsticks
    from training.experiment import run as run_experiment

    cfg = ExperimentConfig(
        algos=("mappo-tm", "mappo"),
        seeds=(0, 1),
        env_steps=60,
        parallel=2,
        unseen_layouts=(101,),
        out=str(tmp_path / "exp"),
        scenario=ScenarioRef(str(PAPER_TOML), SMALL),
        algo_overrides=("lr_actor=1e-4",),
    )
    summary = run_experiment(cfg)
    assert set(summary["results"]) == {"mappo-tm", "mappo"}
    assert set(summary["baselines"]) == {"heuristic:cycle", "heuristic:greedy", "heuristic:tour", "heuristic:lead"}
    lb = summary["lower_bound"]  # the proven bound sits below every controller
    assert 0 < lb["peak"] <= min(b["peak"] for b in summary["baselines"].values())
    assert lb["peak_unseen"] <= min(b["peak_unseen"] for b in summary["baselines"].values())
    assert set(summary["runs"]) == {"mappo-tm-s0", "mappo-tm-s1", "mappo-s0", "mappo-s1"}
    assert len(summary["results"]["mappo"]["final"]["peak"]["values"]) == 2
    run = summary["runs"]["mappo-s1"]
    assert run["env_steps"] >= 60 and run["final"]["peak_unseen_per_layout"].keys() == {"101"}
    cfg_json = json.loads((tmp_path / "exp" / "mappo-s1" / "config.json").read_text())
    assert cfg_json["algo_config"]["lr_actor"] == 1e-4  # --algo-set reached every run
    md = (tmp_path / "exp" / "summary.md").read_text()
    assert md.count("| mappo-tm-s") == 2 and "heuristic:lead" in md and "(final)" in md and "lower bound" in md
    kept = json.loads((tmp_path / "exp" / "baselines.json").read_text())
    assert kept["baselines"] == summary["baselines"] and kept["bounds"] == lb["per_layout"]
    again = run_experiment(cfg)  # complete runs are kept, not retrained; baselines not re-evaluated
    assert again["baselines"] == summary["baselines"]
    assert again["results"]["mappo-tm"]["final"]["mean"] == summary["results"]["mappo-tm"]["final"]["mean"]
    assert again["runs"]["mappo-s0"]["wall_s"] == run_experiment(cfg)["runs"]["mappo-s0"]["wall_s"]
    # other layouts or baselines: evaluated afresh
    other = dataclasses.replace(cfg, unseen_layouts=(102,), baselines=("heuristic:greedy",))
    assert set(yardsticks(other, cfg.scenario.load())[0]["heuristic:greedy"]["peak_unseen_per_layout"]) == {"102"}


def test_experiment_config_rejects_bad_settings():
    from training.experiment import ExperimentConfig

    with pytest.raises(ValueError, match="parallel = 0"):
        ExperimentConfig(parallel=0).validate()
    with pytest.raises(ValueError, match="matd3"):
        ExperimentConfig(algos=("mappo-tm", "matd3"), warm_start="heuristic:lead").validate()


def test_run_timing_adds_resumed_segments_and_finds_the_first_beating_evaluation(tmp_path):
    from training.experiment import run_timing

    nan = float("nan")
    rows = [
        (100, 10.0, 600.0, 0.0),
        (200, 20.0, nan, nan),
        (300, 5.0, 340.0, 1.0),  # resumed: wall restarts
        (400, 10.0, 330.0, 0.0),
        (500, 15.0, 300.0, 0.0),
    ]
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "metrics.jsonl").write_text(
        "".join(json.dumps({"env_steps": e, "wall_s": w, "eval_peak_aoi_s": p, "eval_deaths": d}) + "\n" for e, w, p, d in rows)
    )
    t = run_timing(tmp_path, target_peak_s=344.0)
    assert t["wall_s"] == 35.0 and t["warm_start_s"] == 0.0
    assert t["time_to_beat_s"] == 30.0  # 340 s had a death; 330 s at 20 + 10 s
    assert t["env_steps_per_s"] == pytest.approx(500 / 35.0, abs=0.1)
    assert run_timing(tmp_path, target_peak_s=100.0)["time_to_beat_s"] is None
    (tmp_path / "warm_start.json").write_text(json.dumps({"wall_s": 12.5}))
    t = run_timing(tmp_path, target_peak_s=344.0)
    assert t["warm_start_s"] == 12.5 and t["wall_s"] == 47.5 and t["time_to_beat_s"] == 42.5
