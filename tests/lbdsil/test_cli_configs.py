"""The flags of evaluate, plan, bound, plot, scenario, rollout, export, keygen, conformance, view,
closed-loop and every bench come from their config dataclasses, keep the spellings the docs use, and name what is wrong."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import typing

import pytest

from evaluation.config import EvaluationConfig
from lbdsil.args import config_from_args, field_docs, flag_name
from lbdsil.bench import BENCHES
from lbdsil.cli import build_parser, main
from lbdsil.cli_evaluation import (
    BoundCommand,
    EvaluateCommand,
    PlanCommand,
    PlotCommand,
    RolloutCommand,
    ScenarioCommand,
)
from lbdsil.cli_sil import ConformanceCommand
from lbdsil.cli_training import ExportCommand, KeygenCommand
from sil.closed_loop import ClosedLoopStudy
from sil.view import ViewConfig
from tests.conftest import PAPER_TOML
from world_model.scenario import ScenarioRef

PAPER = str(PAPER_TOML)
CONFIGS = {
    "evaluate": EvaluateCommand,
    "plan": PlanCommand,
    "bound": BoundCommand,
    "plot": PlotCommand,
    "scenario": ScenarioCommand,
    "rollout": RolloutCommand,
    "export": ExportCommand,
    "keygen": KeygenCommand,
    "conformance": ConformanceCommand,
    "view": ViewConfig,
    "closed-loop": ClosedLoopStudy,
}


def _subparser(command: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser(command)._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def _leaves(cls: type, prefix: str = "") -> dict[str, tuple[dataclasses.Field, type]]:
    """Dotted path -> (field, owner) of every leaf field of a nested config, found independently of
    lbdsil/args.py."""
    out = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out |= _leaves(hints[f.name], prefix + f.name + ".")
        else:
            out[prefix + f.name] = (f, cls)
    return out


def _parsed(*argv: str):
    args = build_parser(argv[0]).parse_args(list(argv))
    assert args.func.__name__ == "cmd_" + argv[0].replace("-", "_")
    return config_from_args(CONFIGS[argv[0]], args)


def _assert_flags_are_fields(parser: argparse.ArgumentParser, cls: type) -> list[argparse.Action]:
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    by_field = {a.dest.removeprefix("cfg:"): a for a in actions if a.dest != "config"}
    assert all(a.dest.startswith("cfg:") for a in by_field.values()), [a.dest for a in by_field.values()]
    leaves = _leaves(cls)
    assert set(by_field) == set(leaves)  # no flag of its own, no field without a flag
    for dotted, action in by_field.items():
        f, owner = leaves[dotted]
        name = action.option_strings[0] if action.option_strings else action.metavar
        assert name == flag_name(f) or (f.metadata.get("choices") and name.startswith("{")), (dotted, name)
        assert action.help.startswith(field_docs(owner)[f.name]), dotted
    return actions


@pytest.mark.parametrize("command", sorted(CONFIGS))
def test_every_flag_and_positional_is_a_field_of_the_commands_config(command):
    actions = _assert_flags_are_fields(_subparser(command), CONFIGS[command])
    assert ("config" in {a.dest for a in actions}) == (command not in ("scenario", "keygen"))


@pytest.mark.parametrize("what", sorted(BENCHES))
def test_every_flag_of_a_benchmark_is_a_field_of_its_config(what):
    bench = next(a for a in _subparser("bench")._actions if isinstance(a, argparse._SubParsersAction))
    _assert_flags_are_fields(bench.choices[what], BENCHES[what][0])
    args = build_parser("bench").parse_args(["bench", what, "--json", "--default-allocator"])
    cfg = config_from_args(BENCHES[what][0], args)
    assert (cfg.json, cfg.default_allocator) == (True, True)
    assert args.tunes_allocator  # the entry point leaves the allocator to the benchmark's flag
    plain = config_from_args(BENCHES[what][0], build_parser("bench").parse_args(["bench", what]))
    assert (plain.json, plain.default_allocator) == (False, False)


def test_the_old_spellings_parse_to_the_old_values():
    e = _parsed("evaluate", "--policy", "heuristic:tour")
    assert e == EvaluateCommand("heuristic:tour")  # episodes 4, seeds 0, the scenario's layout, the bound
    assert e.evaluation == EvaluationConfig(episodes=4, seeds=(0,), layout_seeds=(), bound=True, peak_from_slot=None)
    assert (e.scenario, e.stochastic, e.trusted_key, e.json) == (ScenarioRef("scenarios/paper.toml"), False, "", False)
    e = _parsed(
        "evaluate", "--policy", "runs/x", "--scenario", PAPER, "--set", "laser.efficiency=0.1", "--episodes", "2",
        "--seeds", "0,1", "--layout-seeds", "0,101", "--stochastic", "--no-bound", "--peak-from-slot", "30",
        "--trusted-key", "k.pub.pem", "--json",
    )  # fmt: skip
    assert e == EvaluateCommand(
        "runs/x",
        ScenarioRef(PAPER, ("laser.efficiency=0.1",)),
        EvaluationConfig(2, (0, 1), (0, 101), False, 30),
        True,
        "k.pub.pem",
        True,
    )
    for out in ("-o", "--output"):
        assert _parsed("plan", "--policy", "p.lbdpolicy", "--scenario", PAPER, out, "plan.json", "--trusted-key", "k") == (
            PlanCommand("p.lbdpolicy", "plan.json", ScenarioRef(PAPER), "k")
        )
    assert _parsed("bound").layout_seeds == (0,)
    assert _parsed("bound", "--layout-seeds", "0,101", "--json") == BoundCommand(layout_seeds=(0, 101), json=True)
    assert _parsed("plot", "curves", "runs/a", "runs/b", "-o", "f.png") == PlotCommand("curves", "f.png", ("runs/a", "runs/b"))
    assert _parsed("plot", "trajectories", "--policy", "runs/n", "-o", "t.png") == PlotCommand(
        "trajectories", "t.png", (), "runs/n"
    )
    assert _parsed("plot", "peak", "e.json", "-o", "p.png").policy == "heuristic:greedy"
    assert _parsed("scenario", "--set", "laser.efficiency=0.1") == ScenarioCommand(
        ScenarioRef(overrides=("laser.efficiency=0.1",))
    )
    assert _parsed("rollout") == RolloutCommand(policy="random", episodes=4, seed=0, json=False)
    assert _parsed("rollout", "--policy", "hold", "--episodes", "2", "--seed", "3", "--json") == RolloutCommand(
        policy="hold", episodes=2, seed=3, json=True
    )


def test_the_old_export_keygen_conformance_and_view_spellings_parse_to_the_old_values():
    assert _parsed(
        "export", "runs/n", "-o", "p.lbdpolicy", "--onnx", "--fleet-tour", "best", "--sign", "k.pem", "--trusted-key", "t.pem"
    ) == ExportCommand("runs/n", "p.lbdpolicy", "", True, "best", "k.pem", "t.pem")
    assert _parsed("export", "mcap", "runs/sil", "-o", "s.mcap") == ExportCommand("mcap", "s.mcap", "runs/sil")
    assert _parsed("export", "x.lbdpolicy", "-o", "y.lbdpolicy", "--sign", "k.pem").sign == "k.pem"
    assert _parsed("keygen", "keys/release.pem") == KeygenCommand("keys/release.pem")
    assert _parsed("conformance") == ConformanceCommand(sitl_binary="", speedup=10.0, cases=(), json=False)
    assert _parsed("conformance", "--cases", "") == ConformanceCommand()
    assert _parsed(
        "conformance", "--sitl-binary", "/x/arducopter", "--speedup", "5", "--cases", "takeoff_in_guided,unknown_mode_number",
        "--json",
    ) == ConformanceCommand("/x/arducopter", 5.0, ("takeoff_in_guided", "unknown_mode_number"), True)  # fmt: skip
    assert _parsed("view", "runs/sil", "--rate", "0", "--serve", "2") == ViewConfig("runs/sil", rate_hz=0.0, serve_s=2.0)


def test_a_config_file_holds_the_nested_fields_and_flags_override_it(tmp_path):
    f = tmp_path / "evaluate.toml"
    f.write_text('policy = "heuristic:cycle"\njson = true\n[evaluation]\nepisodes = 2\nbound = false\n')
    e = _parsed("evaluate", "--config", str(f), "--seeds", "3,4")
    assert e == EvaluateCommand("heuristic:cycle", evaluation=EvaluationConfig(2, (3, 4), bound=False), json=True)
    f.write_text('policy = "heuristic:cycle"\n[evaluation]\nepisodez = 2\n')
    with pytest.raises(ValueError, match=r"evaluation.episodez: unknown key \(known: bound, episodes"):
        _parsed("evaluate", "--config", str(f))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "--policy", "p", "--episodes", "0"], "--episodes: episodes = 0: must be >= 1"),
        (["evaluate", "--policy", "p", "--peak-from-slot", "-1"], "--peak-from-slot: peak_from_slot = -1: must be >= 0"),
        (["evaluate", "--episodes", "1"], "--policy is required"),
        (["plan", "--policy", "p"], "--output is required"),
        (["bound", "--layout-seeds", ""], "--layout-seeds: layout_seeds = (): give at least one sensor layout"),
        (["plot", "curves", "-o", "f.png"], "INPUTS: inputs = (): curves plots files"),
        (["plot", "trajectories", "runs/a", "-o", "f.png"], "INPUTS: inputs = ('runs/a',): trajectories reads no files"),
        (["rollout", "--episodes", "0"], "--episodes: episodes = 0: must be >= 1"),
        (["scenario", "--scenario", "nowhere.toml"], "scenario file not found: nowhere.toml"),
        (["export", "r.pt", "-o", "p", "--trusted-key", "t"], "--trusted-key: trusted_key = 't': the written artifact"),
        (["export", "mcap", "-o", "s.mcap"], "SESSION: session = '': give the session directory"),
        (["export", "mcap", "run", "-o", "s.mcap", "--onnx"], "--onnx: onnx = True: applies to policy exports"),
        (["export", "runs/x", "extra", "-o", "p"], "SESSION: session = 'extra': a second path is only for"),
        (["export", "a.lbdpolicy", "-o", "p", "--fleet-tour", "best", "--sign", "k"], "--fleet-tour: fleet_tour = 'best': "),
        (["conformance", "--speedup", "0"], "--speedup: speedup = 0.0: must lie in (0, 50]"),
        (["conformance", "--cases", "takeoff_in_guided,nope"], "--cases: cases = takeoff_in_guided,nope: unknown case(s) nope"),
        (["view"], "SESSION_DIR: session_dir = '': a session directory is needed"),
    ],
)
def test_bad_values_are_errors_that_name_the_flag(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "--policy", "p", "--episodes", "x"], "argument --episodes: invalid int value: 'x'"),
        (["evaluate", "--policy", "p", "--seeds", "0,x"], "argument --seeds: expected comma-separated integers"),
        (["plot", "nope", "-o", "f.png"], "argument {curves,fleet-curves,peak,eta,trajectories}: invalid choice: 'nope'"),
        (["rollout", "--policy", "fly"], "argument --policy: invalid choice: 'fly'"),
        (["export", "r", "-o", "p", "--fleet-tour", "ring"], "argument --fleet-tour: invalid choice: 'ring'"),
        (["keygen"], "the following arguments are required: PRIVATE.pem"),
        (["conformance", "--speedup", "fast"], "argument --speedup: invalid float value: 'fast'"),
    ],
)
def test_values_of_the_wrong_type_are_argparse_errors_that_name_the_flag(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_the_evaluation_config_defaults_are_evaluates_own_but_the_bound():
    """evaluate() without a bound is a learner's periodic evaluation; the command reports the bound."""
    from evaluation.evaluate import evaluate

    params = inspect.signature(evaluate).parameters
    for f in dataclasses.fields(EvaluationConfig):
        default = params[f.name].default
        if f.name == "layout_seeds":
            default = default or ()  # None there: the scenario's layout, as () here
        if f.name == "bound":
            assert (default, f.default) == (False, True)
        else:
            assert default == f.default, f.name


def test_evaluate_checks_its_arguments_as_the_config_does():
    from evaluation.evaluate import evaluate
    from evaluation.heuristics import GreedyPlanner

    sc = ScenarioRef(PAPER).load()
    with pytest.raises(ValueError, match=r"^episodes = 0: must be >= 1$"):
        evaluate(GreedyPlanner(), sc, episodes=0)
    with pytest.raises(ValueError, match=r"^seeds = \(\): give at least one seed$"):
        evaluate(GreedyPlanner(), sc, seeds=())


def test_a_config_file_for_plot_and_export_positionals(tmp_path, capsys):
    f = tmp_path / "plot.json"
    f.write_text(json.dumps({"kind": "peak", "output": "x.png", "inputs": ["a.json"]}))
    # the kind is a positional argparse requires; the inputs from the file stand when none are given
    assert _parsed("plot", "eta", "--config", str(f)) == PlotCommand("eta", "x.png", ("a.json",))
    assert _parsed("plot", "eta", "b.json", "--config", str(f)).inputs == ("b.json",)
