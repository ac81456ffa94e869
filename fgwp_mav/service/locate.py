"""Where the service's configuration is: ``--config``, else ``$FGWP_CONFIG``, else
``/etc/fgwp-mav/config.toml`` when it exists, else None (the built-in demo fleet's defaults)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

SYSTEM_CONFIG = Path("/etc/fgwp-mav/config.toml")


def config_path(
    given: str | None, environ: Mapping[str, str] | None = None, system: Path = SYSTEM_CONFIG
) -> str | None:
    """The configuration file to load (None: the defaults)."""
    if given:
        return given
    env = os.environ if environ is None else environ
    if env.get("FGWP_CONFIG"):
        return env["FGWP_CONFIG"]
    return str(system) if system.is_file() else None
