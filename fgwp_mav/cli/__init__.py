"""The `fgwp-mav` command: one module per group of sub-commands, each registering its sub-parsers.

placement (solve, bench), benchmarks (bench-fleet, bench-service, bench-sim, bench-soak),
service (daemon, dispatch, demo, replay), fleet (sim), evaluate (evaluate, evaluate-link);
common holds the exit codes, the parser class (usage errors exit 64) and the shared argparse types.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from . import benchmarks, evaluate, fleet, placement, service
from .common import (
    EXIT_BAD_INPUT,
    EXIT_INFEASIBLE,
    EXIT_OK,
    EXIT_OVER_CAPACITY,
    EXIT_REPLAY_DIFFERS,
    EXIT_RUNS_FAILED,
    EXIT_SOLVER_FAILED,
    EXIT_USAGE,
    USAGE_EPILOG,
    Parser,
    _BadInput,
)

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_INFEASIBLE",
    "EXIT_OK",
    "EXIT_OVER_CAPACITY",
    "EXIT_REPLAY_DIFFERS",
    "EXIT_RUNS_FAILED",
    "EXIT_SOLVER_FAILED",
    "EXIT_USAGE",
    "build_parser",
    "main",
]


def build_parser() -> Parser:
    """The whole `fgwp-mav` parser; every sub-command's --help ends with the usage-error exit
    code."""
    from .. import __version__

    p = Parser(
        prog="fgwp-mav",
        description="Flying-gateway placement (F-GWP) for flying networks.",
        epilog=USAGE_EPILOG,
    )
    p.add_argument("--version", action="version", version=f"fgwp-mav {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (
        placement,
        benchmarks,
        service,
        fleet,
        evaluate,
    ):  # the order of `fgwp-mav --help`
        group.register(sub)
    for sp in sub.choices.values():
        sp.epilog = f"{sp.epilog} {USAGE_EPILOG}" if sp.epilog else USAGE_EPILOG
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run `fgwp-mav` with ``argv`` (default: the process's); the exit code (EXIT_USAGE via
    SystemExit)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except _BadInput as e:
        print(f"fgwp-mav {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
