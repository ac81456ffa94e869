"""The configuration's shared types (pure; the sim imports them too): a strict base model, ``Vec3``,
``Origin``, the ``HOST:PORT`` address an HTTP endpoint listens on or a ground station is sent to,
and the one TOML reading and one-line error of every configuration file.

MAVLink link URLs (``udpin://``, ``tcpout://``, ``serial://``) are ``fleet.transport.LinkUrl``: the
fleet must not import this package, so that type stays there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class StrictModel(BaseModel):
    """Unknown keys and non-finite numbers are refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Origin(StrictModel):
    """The venue frame's origin (ENU x east, y north, z up from here). No default: it is
    configuration."""

    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt: float = Field(ge=-1000, le=10000, description="metres AMSL")


# the demo venue's origin (Porto City Park): named, and only the default of the configurations that
# run the demo out of the box (the service's [venue], the sim's [sim]); the libraries take it as
# input
DEMO_ORIGIN = Origin(lat=41.1687, lon=-8.6790, alt=100.0)


def parse_host_port(text: str, *, allow_port_0: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) -> (host, port); ``ValueError`` naming the text.

    Port 0 ("any free port") only with ``allow_port_0`` (a command-line flag for tests, not a
    configured address)."""
    host, sep, port = text.strip().rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or "," in text:
        raise ValueError(f"{text!r}: expected HOST:PORT")
    low = 0 if allow_port_0 else 1
    if not low <= int(port) <= 65535:
        raise ValueError(f"{text!r}: port {port} is not in {low}..65535")
    return host, int(port)


def _host_port(text: str) -> str:
    parse_host_port(text)
    return text.strip()


HostPort = Annotated[str, AfterValidator(_host_port)]
"""A ``HOST:PORT`` string, checked once at the boundary; split it with :func:`parse_host_port`."""


def read_toml_file(path: Path, error: type[Exception]) -> dict[str, Any]:
    """The file's tables through pydantic-settings' TOML source, or ``error("<file>: <reason>")``
    (missing, unreadable, bad TOML): one line, never a traceback."""
    import tomllib

    from pydantic_settings import BaseSettings, TomlConfigSettingsSource

    if not path.is_file():
        raise error(f"{path}: {'is not a file' if path.exists() else 'no such file'}")
    try:
        return dict(TomlConfigSettingsSource(BaseSettings, toml_file=path).toml_data)
    except OSError as e:
        raise error(f"{path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: {e}") from None
    except UnicodeDecodeError as e:  # TOML is UTF-8
        raise error(f"{path}: not UTF-8 (byte {e.start}: {e.object[e.start]:#04x})") from None


def one_line(e: ValidationError, where: str) -> str:
    """``<where>: <dotted.key>: <message>`` for the first error."""
    err = e.errors()[0]
    # the keys and indices, without pydantic's names of union members ("list[constrained-int]")
    keys = [str(x) for x in err["loc"] if isinstance(x, int) or str(x).isidentifier()]
    loc = ".".join(keys) or "(top)"
    return f"{where}: {loc}: {err['msg'].removeprefix('Value error, ')}"
