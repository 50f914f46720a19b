"""The console script: JSON shapes, exit codes and error messages."""

import json

import pytest

from lbdsil.cli import main
from tests.conftest import PAPER_TOML


def test_bench_env_json_shape(capsys):
    assert main(["bench", "env", "--scenario", str(PAPER_TOML), "--num-envs", "1,8", "--min-time", "0.01", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["num_envs"] for r in report["results"]] == [1, 8]
    for r in report["results"]:
        assert r["agent_steps_per_s"] > 0 and r["kernel_agent_steps_per_s"] > 0
        assert r["env_steps"] >= 5 and r["kernel_steps"] >= 5


def test_rollout_reports_peak_aoi(capsys):
    assert main(["rollout", "--scenario", str(PAPER_TOML), "--episodes", "2", "--json", "--set", "time.episode_slots=40"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 2 and len(report["peak_aoi_s"]["per_episode"]) == 2
    # in 40 slots no UAV gets near every sensor, so the peak is the episode length
    assert report["peak_aoi_s"]["mean"] == 40.0
    assert report["dead_uavs"] == 0


def test_scenario_command_prints_derived_values(capsys):
    assert main(["scenario", "--scenario", str(PAPER_TOML)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["derived"]["hover_power_w"] == pytest.approx(56.2926)
    assert out["derived"]["laser_power_above_lbd_w"] == pytest.approx(149.988, abs=1e-3)
    assert out["scenario"]["uav"]["count"] == 4


@pytest.mark.parametrize(
    "argv, message",
    [
        (["scenario", "--set", "uav.speed_mps=-2"], "uav.speed_mps = -2.0: must be a finite number > 0"),
        (["scenario", "--scenario", "missing.toml"], "scenario file not found: missing.toml"),
        (["rollout", "--policy", "hold"], "needs the hold action"),
        (["rollout", "--episodes", "0"], "--episodes: episodes = 0: must be >= 1"),
        (
            [
                "evaluate",
                "--policy",
                "heuristic:cycle",
                "--no-bound",
                "--set",
                "laser.efficiency=0.001",
                "--set",
                "uav.initial_energy_fraction=0.1",
            ],
            "no plan keeps the fleet alive",
        ),
        (
            ["evaluate", "--policy", "heuristic:cycle", "--no-bound", "--set", "sensors.update_bits=1e12"],
            "the collection range is 0 m",
        ),
        (["evaluate", "--policy", "heuristic:nope", "--no-bound"], "choose one of heuristic:greedy"),
    ],
)
def test_errors_exit_2_with_a_message(argv, message, capsys):
    if "--scenario" not in argv:
        argv = argv + ["--scenario", str(PAPER_TOML)]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "value, message",
    [("0,abc", "expected comma-separated integers, got '0,abc'"), ("0,4", "expected positive integers, got '0,4'")],
)
def test_bad_num_envs_is_an_argparse_error(value, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "env", "--num-envs", value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_world_json_shape(capsys):
    assert main(["bench", "world", "--scenario", str(PAPER_TOML), "--uavs", "2", "--sim-seconds", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    (r,) = report["results"]
    assert r["uavs"] == 2 and r["real_time_factor"] > 1
    assert r["frames_received_by_client"] == r["frames_published"] > 0
    assert r["command_rtt_p50_us"] > 0 and r["command_rtt_p99_us"] >= r["command_rtt_p50_us"]


@pytest.mark.parametrize("policy", ["policies/fleet_mappo_tm.lbdpolicy", "policies/paper_mappo_tm.lbdpolicy"])
def test_closed_loop_of_the_shipped_policies_equals_their_evaluation(capsys, policy):
    # the fleet policy is the default; per-slot waypoints are what the env models
    args = ["--policy", policy] if "paper" in policy else ["--waypoints", "slot"]
    assert main(["closed-loop", "--fix-rate", "1", "--json", *args]) == 0
    report = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "--policy", policy, "--episodes", "1", "--json", "--no-bound"]) == 0
    evaluation = json.loads(capsys.readouterr().out)
    run = report["runs"][0]
    assert run["peak_aoi_s"] == evaluation["peak_aoi_s"]["mean"] and run["dead_uavs"] == evaluation["dead_uavs"]
    assert run["mean_aoi_s"] == pytest.approx(evaluation["mean_aoi_s"]["mean"], abs=1e-9)
    assert run["fix_rmse_m"] == 0.0


def test_closed_loop_rejects_bad_seeds(capsys):
    with pytest.raises(SystemExit):
        main(["closed-loop", "--seeds", "0,x"])
    assert "expected comma-separated integers, got '0,x'" in capsys.readouterr().err


def test_bound_and_evaluate_report_the_lower_bound(capsys):
    assert main(["bound", "--scenario", str(PAPER_TOML), "--layout-seeds", "0,101", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["bounds"]
    assert [r["layout_seed"] for r in rows] == [0, 101]
    assert all(r["lower_bound_s"] > 100 and "first-cover" in r["method"] for r in rows)
    assert main(["evaluate", "--scenario", str(PAPER_TOML), "--policy", "heuristic:tour", "--episodes", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["lower_bound_s"] == rows[0]["lower_bound_s"]
    assert report["ratio_to_bound"] == pytest.approx(report["peak_aoi_s"]["mean"] / rows[0]["lower_bound_s"])
    assert report["ratio_to_bound"] > 1.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["launch", "--port", "70000"], "port = 70000: a port is an integer 0-65535"),
        (["world", "--listen", "tcp/127.0.0.1:70000"], "endpoint 'tcp/127.0.0.1:70000': port = 70000"),
        (
            ["runtime", "--policy", "heuristic:cycle", "--sysid", "1", "--connect", "tcp/127.0.0.1:port"],
            "port 'port' is not a number",
        ),
    ],
)
def test_a_port_out_of_range_is_refused_before_anything_starts(argv, message, capsys, tmp_path):
    """Zenoh retries an endpoint it cannot open for tens of seconds: the number is checked first."""
    assert main(argv + (["--out", str(tmp_path / "run")] if argv[0] == "launch" else [])) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_bench_zipbomb_reports_the_refusal_of_a_bomb_member(capsys):
    assert main(["bench", "zipbomb", "--size-mb", "8", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["case"] for r in report["results"]] == ["unsigned load", "trusted key"]
    for r in report["results"]:
        assert "member zeros.bin decompresses" in r["refused"] and r["file_mb"] < 4.0
        assert r["rss_growth_mb"] < 8.0  # the 8 MiB were never decompressed


def test_a_launch_that_cannot_write_its_files_is_a_clear_error(monkeypatch, capsys, tmp_path):
    """ENOSPC (or any OSError writing the session's files) ends the launcher with exit 1 and a message
    naming the directory and the cause, not a traceback."""
    import errno
    import os

    def full_disk(cfg, stop=None):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "run" / "summary.json"))

    monkeypatch.setattr("sil.launch.run_launch", full_disk)
    assert main(["launch", "--out", str(tmp_path / "run"), "--clock", "x10"]) == 1
    err = capsys.readouterr().err
    assert f"cannot write the session's files in {tmp_path / 'run'}" in err and "No space left on device" in err
    assert "Traceback" not in err


def test_router_flags_build_its_config():
    """`lbdsil router`: flags from RouterConfig; the default listen endpoint unless a --zenoh-config
    (or --config, its earlier name, still in installed units) names its own."""
    from lbdsil.args import config_from_args
    from lbdsil.cli import build_parser
    from wire.router import DEFAULT_LISTEN, RouterConfig

    def parsed(*argv):
        args = build_parser("router").parse_args(["router", *argv])
        assert args.func.__name__ == "cmd_router"
        given = vars(args)
        fixed = {"listen": ()} if "cfg:config_file" in given and "cfg:listen" not in given else {}
        return config_from_args(RouterConfig, args, **fixed)

    assert parsed("--connect", "tcp/10.0.0.2:7447") == RouterConfig(listen=(DEFAULT_LISTEN,), connect=("tcp/10.0.0.2:7447",))
    for flag in ("--zenoh-config", "--config"):
        assert parsed(flag, "deploy/zenoh/router.json5") == RouterConfig(listen=(), config_file="deploy/zenoh/router.json5")
    assert parsed("--listen", "tcp/127.0.0.1:7999", "--status-every", "0").listen == ("tcp/127.0.0.1:7999",)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bench", "session", "--uavs", "0"], "expected positive integers, got '0'"),
        (["bench", "train", "--algo", "nope"], "unknown algorithm(s) ['nope']"),
        (["bench", "zipbomb", "--uavs", "4"], "unrecognized arguments: --uavs 4"),
        (["fleet-train", "--seed", "1"], None),
    ],
)
def test_bench_and_fleet_train_flags_are_checked(argv, message, capsys):
    if message is None:
        assert main(argv) == 2 and "--out is required" in capsys.readouterr().err
        return
    with pytest.raises(SystemExit):
        main(argv)
    assert message in capsys.readouterr().err


def test_every_bench_default_is_its_benchmarks_own():
    """A bench config's field defaults agree with the benchmark function's keyword defaults of the same
    name (the flags restate no default of their own), but where the CLI measures shorter."""
    import dataclasses
    import importlib
    import inspect

    from lbdsil.bench import BENCHES

    shorter = {("attack", "flood_s")}  # the CLI floods 10 s, the function's default 30 s
    for name, (cls, _) in BENCHES.items():
        fn = getattr(importlib.import_module(f"benchmarks.{name}"), f"bench_{name}")
        params = inspect.signature(fn).parameters
        for f in dataclasses.fields(cls):
            p = params.get({"sim_s": "sim_seconds"}.get(f.name, f.name))
            if p is not None and p.default is not inspect.Parameter.empty and (name, f.name) not in shorter:
                assert tuple(p.default) == f.default if isinstance(p.default, list) else p.default == f.default, (name, f.name)


def test_scenario_overrides_without_a_scenario_file_are_refused(capsys):
    """A runtime without --scenario flies its artifact's own scenario: a --set there would be dropped
    unseen, so it is an error naming the overrides."""
    from world_model.scenario import ScenarioRef

    argv = ["runtime", "--policy", "policies/paper_mappo_tm.lbdpolicy", "--sysid", "1", "--set", "laser.efficiency=0.1"]
    assert main(argv) == 2
    assert "overrides ['laser.efficiency=0.1'] without a scenario file: give --scenario" in capsys.readouterr().err
    assert ScenarioRef("", ()).validate() == ScenarioRef("", ())  # no file and nothing to override: the artifact's own
