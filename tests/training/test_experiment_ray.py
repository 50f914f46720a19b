"""The ray backend of `lbdsil experiment`: the same runs and summary as the local backend, on a
local Ray instance (loopback only, no dashboard); resumable; bad settings refused."""

import json
import re
import socket
import sys

import pytest

from tests.conftest import PAPER_TOML
from training.experiment import ExperimentConfig, summarise, train_all
from world_model.scenario import ScenarioRef

ray = pytest.importorskip("ray")

SMALL = ("time.episode_slots=30", "sensors.count=8")
BUDGET_ENV_STEPS = 60
RUNS = {"mappo-tm-s0", "mappo-tm-s1", "mappo-s0", "mappo-s1"}


@pytest.fixture
def local_ray():
    from training.experiment_ray import init_local

    init_local(cpus=2)
    try:
        yield
    finally:
        ray.shutdown()


def _loopback_only() -> bool:
    return ray.get_runtime_context().gcs_address.startswith("127.0.0.1:") and {n["NodeManagerAddress"] for n in ray.nodes()} == {
        "127.0.0.1"
    }


def _cfg(out, **kw) -> ExperimentConfig:
    fields = dict(
        algos=("mappo-tm", "mappo"),
        seeds=(0, 1),
        env_steps=BUDGET_ENV_STEPS,
        parallel=2,
        unseen_layouts=(101,),
        baselines=("heuristic:greedy",),
        out=str(out),
        scenario=ScenarioRef(str(PAPER_TOML), SMALL),
        algo_overrides=("num_envs=2",),
        backend="ray",
    )
    return ExperimentConfig(**(fields | kw)).validate()


def test_ray_backend_trains_every_run_once_then_summarises(local_ray, tmp_path):
    assert _loopback_only()
    cfg = _cfg(tmp_path / "exp")
    run_dirs = train_all(cfg)
    assert {d.name for d in run_dirs} == RUNS
    for d in run_dirs:
        rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        assert rows[-1]["env_steps"] >= BUDGET_ENV_STEPS
        train = json.loads((d / "config.json").read_text())["train"]
        assert train["threads"] == 1 and train["out"] == str(d.absolute())  # absolute: a worker starts anywhere
        assert (tmp_path / "exp" / f"{d.name}.log").read_text().strip()  # the run's `lbdsil train` report
    summary = summarise(cfg, run_dirs)
    assert set(summary["runs"]) == RUNS and set(summary["results"]) == {"mappo-tm", "mappo"}
    assert len(summary["results"]["mappo"]["final"]["peak"]["values"]) == 2
    assert summary["runs"]["mappo-s1"]["env_steps"] >= BUDGET_ENV_STEPS
    assert set(summary) == {
        "env_steps",
        "seeds",
        "overrides",
        "algo_overrides",
        "warm_start",
        "eta_le",
        "lower_bound",
        "baselines",
        "runs",
        "results",
    }
    assert json.loads((tmp_path / "exp" / "summary.json").read_text())["runs"].keys() == RUNS
    metrics_before = {d.name: (d / "metrics.jsonl").read_text() for d in run_dirs}
    assert train_all(cfg) == run_dirs  # complete runs are kept, not retrained
    assert {d.name: (d / "metrics.jsonl").read_text() for d in run_dirs} == metrics_before
    longer = _cfg(tmp_path / "exp", algos=("mappo",), seeds=(0,), env_steps=2 * BUDGET_ENV_STEPS)
    [run_dir] = train_all(longer)  # an unfinished run continues from its checkpoint
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert (run_dir / "metrics.jsonl").read_text().startswith(metrics_before["mappo-s0"])
    assert [r["env_steps"] for r in rows] == [BUDGET_ENV_STEPS, 2 * BUDGET_ENV_STEPS]
    assert json.loads((run_dir / "config.json").read_text())["train"]["resume"] is True


def test_a_failed_run_names_the_run_and_its_log_and_the_backends_own_ray_is_shut_down(tmp_path):
    assert not ray.is_initialized()  # the backend starts a local instance itself (address "")
    cfg = _cfg(tmp_path / "exp", algos=("mappo",), seeds=(0,))
    # a run directory holding a damaged checkpoint: the training process (resuming it) exits with an error
    (tmp_path / "exp" / "mappo-s0").mkdir(parents=True)
    (tmp_path / "exp" / "mappo-s0" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    log = tmp_path / "exp" / "mappo-s0.log"
    expected = f"training run mappo-s0 failed (exit 2) on {socket.gethostname()}; see {log}"
    with pytest.raises(RuntimeError, match=f"^{re.escape(expected)}$"):
        train_all(cfg)
    assert "not a readable checkpoint" in log.read_text()
    assert not ray.is_initialized()


def test_bad_backend_and_address_are_refused_naming_the_field(monkeypatch):
    def config(**kw) -> ExperimentConfig:
        return ExperimentConfig(scenario=ScenarioRef(str(PAPER_TOML)), **kw).validate()

    with pytest.raises(ValueError, match=r"backend = 'dask': use local or ray"):
        config(backend="dask")
    with pytest.raises(ValueError, match=r"address = '127.0.0.1:6380': a Ray cluster address needs backend ray"):
        config(address="127.0.0.1:6380")
    for bad in ("127.0.0.1", "127.0.0.1:port", ":6380", "127.0.0.1:70000"):
        with pytest.raises(ValueError, match=r"address = .*: use auto or HOST:PORT"):
            config(backend="ray", address=bad)
    for good in ("", "auto", "10.0.0.2:6380"):
        assert config(backend="ray", address=good).address == good
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    with pytest.raises(ValueError, match=r"backend = 'ray': ray is not installed \(pip install \"lbdsil\[ray\]\"\)"):
        config(backend="ray")


def test_the_cli_has_the_backend_flags_and_names_the_flag_of_a_bad_value():
    from lbdsil.args import config_from_args
    from lbdsil.cli import build_parser

    parser = build_parser("experiment")
    cfg = config_from_args(
        ExperimentConfig,
        parser.parse_args(["experiment", "--scenario", str(PAPER_TOML), "--backend", "ray", "--address", "auto"]),
    )
    assert (cfg.backend, cfg.address) == ("ray", "auto")
    assert config_from_args(ExperimentConfig, parser.parse_args(["experiment", "--scenario", str(PAPER_TOML)])).backend == "local"
    with pytest.raises(SystemExit):  # argparse: invalid choice
        parser.parse_args(["experiment", "--backend", "dask"])
    with pytest.raises(ValueError, match=r"^--address: address = '6380'"):
        config_from_args(
            ExperimentConfig,
            parser.parse_args(["experiment", "--scenario", str(PAPER_TOML), "--backend", "ray", "--address", "6380"]),
        )
