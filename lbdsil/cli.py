"""`lbdsil` console script: thin subcommands over run functions that tests call directly."""

from __future__ import annotations

import argparse
import os
import sys

from .bench import add_bench_parser
from .cli_evaluation import add_evaluation_parsers
from .cli_training import add_training_parsers


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """`command`: the subcommand about to run (its config flags are built; the other SIL
    subcommands import nothing)."""
    parser = argparse.ArgumentParser(prog="lbdsil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_bench_parser(sub)
    add_training_parsers(sub, command)
    add_evaluation_parsers(sub)
    from lbdsil.cli_sil import add_sil_parsers

    add_sil_parsers(sub, command)
    return parser


def main(argv: list[str] | None = None) -> int:
    from lbdsil.perf import tune_allocator
    from wire.supervision import exit_with_parent

    exit_with_parent()  # a child of `lbdsil launch` ends with it
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(next((a for a in argv if not a.startswith("-")), None))
    args = parser.parse_args(argv)
    from lbdsil.logs import configure_logging

    configure_logging(args.command)
    if not getattr(args, "tunes_allocator", False):  # bench measures either way
        tune_allocator()
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"lbdsil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`| head`): nothing more to say, and no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
