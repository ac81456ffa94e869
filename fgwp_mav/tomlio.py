"""Reading a TOML configuration file and turning a pydantic error into one line naming the key;
shared by the service's and the simulated fleet's configurations."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError


def read_toml(path: Path, error: type[Exception]) -> dict[str, Any]:
    """The file's tables, or ``error("<file>: <reason>")`` (missing, unreadable, bad TOML)."""
    try:
        return tomllib.loads(path.read_text())
    except OSError as e:
        raise error(f"{path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: {e}") from None


def one_line(e: ValidationError, where: str) -> str:
    """``<where>: <dotted.key>: <message>`` for the first error."""
    err = e.errors()[0]
    loc = ".".join(str(x) for x in err["loc"]) or "(top)"
    return f"{where}: {loc}: {err['msg'].removeprefix('Value error, ')}"
