"""Figures: each kind of plot writes a PNG from real run directories and evaluation files."""

import json
from pathlib import Path

import pytest

from lbdsil.cli import main
from tests.conftest import PAPER_TOML
from training.train import TrainConfig, run
from world_model.scenario import ScenarioRef

SMALL = ("time.episode_slots=30", "sensors.count=8")


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    dirs = []
    for algo, seed in (("mappo-tm", 0), ("mappo-tm", 1), ("mappo", 0)):
        out = tmp_path_factory.mktemp(f"{algo}-{seed}")
        run(
            TrainConfig(
                algo=algo,
                scenario=ScenarioRef(str(PAPER_TOML), SMALL),
                algo_overrides=("num_envs=2",),
                env_steps=180,
                seed=seed,
                out=str(out / "run"),
                eval_every=0,
                progress=False,
            )
        )
        dirs.append(out / "run")
    return dirs


def is_png(path):
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_training_curves(run_dirs, tmp_path):
    out = tmp_path / "fig3.png"
    assert main(["plot", "curves", *map(str, run_dirs), "-o", str(out)]) == 0
    assert is_png(out)


def test_peak_and_eta_from_evaluation_files(tmp_path, capsys):
    files = []
    for eta in ("0.1", "0.2"):
        assert (
            main(
                [
                    "evaluate",
                    "--policy",
                    "heuristic:greedy",
                    "--scenario",
                    str(PAPER_TOML),
                    "--episodes",
                    "1",
                    "--set",
                    SMALL[0],
                    "--set",
                    SMALL[1],
                    "--set",
                    f"laser.efficiency={eta}",
                    "--json",
                ]
            )
            == 0
        )
        f = tmp_path / f"eval-{eta}.json"
        f.write_text(capsys.readouterr().out)
        files.append(str(f))
    assert json.loads(Path(files[0]).read_text())["eta_le"] == 0.1
    for kind in ("peak", "eta"):
        out = tmp_path / f"{kind}.png"
        assert main(["plot", kind, *files, "-o", str(out)]) == 0
        assert is_png(out)


def test_trajectories_of_a_checkpoint(run_dirs, tmp_path):
    out = tmp_path / "traj.png"
    assert (
        main(
            [
                "plot",
                "trajectories",
                "--policy",
                str(run_dirs[0]),
                "--scenario",
                str(PAPER_TOML),
                "--set",
                SMALL[0],
                "--set",
                SMALL[1],
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert is_png(out)


def test_bad_plot_inputs_are_errors(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    assert main(["plot", "peak", str(bad), "-o", str(tmp_path / "p.png")]) == 2
    assert "not an evaluation or experiment JSON file" in capsys.readouterr().err
    bad.write_text('{"policy_name": "x"}')
    assert main(["plot", "eta", str(bad), "-o", str(tmp_path / "p.png")]) == 2
    assert "neither an evaluation JSON" in capsys.readouterr().err
    assert main(["plot", "curves", str(tmp_path), "-o", str(tmp_path / "c.png")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err


def test_eta_points_from_experiment_summaries(tmp_path):
    from evaluation.plot import peak_points

    docs = []
    for eta, peaks in ((0.1, (400.0, 380.0)), (0.2, (350.0, 330.0))):
        docs.append(
            {
                "eta_le": eta,
                "baselines": {"heuristic:greedy": {"peak": 344.0 + eta}},
                "runs": {f"mappo-tm-s{i}": {"algo": "mappo-tm", "final": {"peak": v}} for i, v in enumerate(peaks)},
            }
        )
    assert peak_points(docs[0]) == [("mappo-tm", 0.1, 400.0), ("mappo-tm", 0.1, 380.0), ("heuristic:greedy", 0.1, 344.1)]
    files = []
    for i, d in enumerate(docs):
        files.append(tmp_path / f"summary{i}.json")
        files[-1].write_text(json.dumps(d))
    out = tmp_path / "eta.png"
    assert main(["plot", "eta", *map(str, files), "-o", str(out)]) == 0
    assert is_png(out)


def test_peak_points_carry_the_lower_bound(tmp_path):
    from evaluation.plot import LOWER_BOUND, peak_points

    summary = {
        "eta_le": 0.15,
        "lower_bound": {"peak": 164.0, "peak_unseen": 165.0},
        "baselines": {"heuristic:cycle": {"peak": 207.0}},
        "runs": {"mappo-tm-s0": {"algo": "mappo-tm", "final": {"peak": 389.0}}},
    }
    assert (LOWER_BOUND, 0.15, 164.0) in peak_points(summary)
    evaluation = {"policy": "heuristic:cycle", "eta_le": 0.15, "peak_aoi_s": {"per_episode": [207.0]}, "lower_bound_s": 164.0}
    assert peak_points(evaluation) == [("heuristic:cycle", 0.15, 207.0), (LOWER_BOUND, 0.15, 164.0)]
    f = tmp_path / "s.json"
    f.write_text(json.dumps(summary))
    out = tmp_path / "peak.png"
    assert main(["plot", "peak", str(f), "-o", str(out)]) == 0
    assert is_png(out)


def test_fleet_curves_plot_a_fleet_training_log_and_refuse_other_files(tmp_path):
    import json as _json

    import pytest as _pytest

    from evaluation.plot import fleet_curves

    log = tmp_path / "log.jsonl"
    rows = [
        {
            "iteration": i,
            "phase": "imitation" if i < 12 else "ppo",
            "accuracy": min(1.0, i / 10),
            "peak_aoi_s": 300.0 - i,
            "wall_s": 10.0 * i,
        }
        for i in range(20)
    ]
    log.write_text("\n".join(_json.dumps(r) for r in rows))
    out = fleet_curves([log], tmp_path / "f.png")
    assert out.stat().st_size > 1000
    bad = tmp_path / "bad.jsonl"
    bad.write_text(_json.dumps({"env_steps": 1}))
    with _pytest.raises(ValueError, match="not a fleet training log"):
        fleet_curves([bad], tmp_path / "g.png")
