"""What every sub-command shares: the exit codes, the parser (usage errors exit 64), one-line input
errors, argparse types."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NoReturn

from pydantic import ValidationError

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_INFEASIBLE = 2
EXIT_OVER_CAPACITY = 3
EXIT_SOLVER_FAILED = 4
EXIT_RUNS_FAILED = 5
EXIT_REPLAY_DIFFERS = 6
EXIT_USAGE = (
    64  # sysexits.h EX_USAGE: an unknown option or a value its type= rejects (argparse's own is 2)
)

USAGE_EPILOG = f"A usage error (an unknown option, a value out of its range) exits {EXIT_USAGE}."


class Parser(argparse.ArgumentParser):
    """argparse with usage errors on their own exit code, EXIT_USAGE (64), not 2: `solve` and
    `dispatch` use 2 for "infeasible". Sub-parsers made from it are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _validation_line(err: ValidationError) -> str:
    """One line naming the first offending field (and how many more there are)."""
    errors = err.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
    msg = first["msg"].removeprefix("Value error, ")
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc}: {msg}{more}"


def _load_json_model(path: str, model):
    """Read ``path`` ('-': standard input) as JSON into the pydantic ``model``; one-line errors."""
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as e:
        raise _BadInput(f"{path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:  # JSON is UTF-8
        raise _BadInput(f"{path}: not UTF-8 (byte {e.start}: {e.object[e.start]:#04x})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise _BadInput(
            f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}"
        ) from None
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise _BadInput(f"{path}: {_validation_line(e)}") from None


def _load_scenario(path: str):
    from ..scenario import Scenario

    return _load_json_model(path, Scenario)


class _BadInput(Exception):
    pass


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _int_list(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not vals or any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError("sizes must be positive integers")
    return vals


def _method_list_of(choices, allow_all: bool = False, more=()):
    """An argparse type: comma-separated names from ``choices`` (and ``all`` if allowed: every one
    of ``choices``) or from ``more`` (only by name), deduplicated."""

    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if allow_all and items == ["all"]:
            return list(choices)
        choices_all = [*choices, *more]
        bad = [t for t in items if t not in choices_all]
        if bad or not items:
            or_all = " or all" if allow_all else ""
            raise argparse.ArgumentTypeError(
                f"unknown method {bad[0] if bad else text!r}; choose from "
                f"{', '.join(choices_all)}{or_all}"
            )
        return list(dict.fromkeys(items))

    return parse


def _service_config(path: str | None):
    import logging

    from ..service.config import ConfigError, load_config

    try:
        cfg = load_config(path)
    except ConfigError as e:
        raise _BadInput(str(e)) from None
    except ValueError as e:  # e.g. an endpoint string
        raise _BadInput(str(e).splitlines()[0]) from None
    fmt = (
        '{"t":"%(asctime)s","level":"%(levelname)s","logger":"%(name)s","msg":"%(message)s"}'
        if cfg.log.format == "json"
        else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.basicConfig(level=cfg.log.level.upper(), format=fmt)
    return cfg
