"""Start-up checks of the daemon: every resource it will need, tried before anything flies, each
failure one line naming the configuration key and the resource (the CLI prints it, exit 1).

* ``log.decision_log``: its directory exists and the file can be opened for appending;
* ``mavlink.signing_key_file``: the key reads and parses;
* ``mavlink.listen`` and ``metrics.listen``: the host resolves and the port can be bound (the
  sockets are closed again at once; the daemon opens its own).

:func:`one_line_startup_error` turns what still escapes the daemon's TaskGroup (an
``ExceptionGroup`` around an ``OSError``) into the same kind of line.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from fleet.link import parse_endpoint
from fleet.signing import SigningKey, SigningKeyError

from ..types import parse_host_port
from .config import ServiceConfig

__all__ = ["StartupError", "check_startup", "one_line_startup_error"]


class StartupError(Exception):
    """A resource the daemon cannot have: one line naming the key and the resource."""


def check_decision_log(path_text: str | None) -> None:
    """``log.decision_log``'s directory exists and the file is writable (opened for appending)."""
    if not path_text:
        return
    path = Path(path_text)
    parent = path.parent
    if not parent.is_dir():
        raise StartupError(f"log.decision_log = {path_text!r}: directory {parent} does not exist")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as e:
        raise StartupError(
            f"log.decision_log = {path_text!r}: cannot write {path}: {e.strerror or e}"
        ) from None
    os.close(fd)


def check_signing_key(path_text: str | None) -> None:
    if not path_text:
        return
    try:
        SigningKey.from_file(path_text)
    except SigningKeyError as e:
        raise StartupError(f"mavlink.signing_key_file: {e}") from None


def _try_bind(key: str, text: str, host: str, port: int, kind: socket.SocketKind) -> None:
    try:
        infos = socket.getaddrinfo(host or None, port, type=kind, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise StartupError(
            f"{key} = {text!r}: cannot resolve host {host!r}: {e.strerror or e}"
        ) from None
    except UnicodeError:
        raise StartupError(f"{key} = {text!r}: host {host!r} is not a valid name") from None
    family, stype, proto, _, addr = infos[0]
    s = socket.socket(family, stype, proto)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio.start_server does
        s.bind(addr)
    except OSError as e:
        raise StartupError(
            f"{key} = {text!r}: cannot listen on {host}:{port}: {e.strerror or e}"
        ) from None
    finally:
        s.close()


def check_listen_addresses(cfg: ServiceConfig) -> None:
    if cfg.mavlink.listen:
        ep = parse_endpoint(cfg.mavlink.listen)
        _try_bind("mavlink.listen", cfg.mavlink.listen, ep.host, ep.port, socket.SOCK_DGRAM)
    if cfg.metrics.listen:
        host, port = parse_host_port(cfg.metrics.listen)
        _try_bind("metrics.listen", cfg.metrics.listen, host, port, socket.SOCK_STREAM)


def check_startup(cfg: ServiceConfig) -> None:
    """Every start-up check; raises :class:`StartupError` (blocking: DNS; run it off the loop)."""
    check_decision_log(cfg.log.decision_log)
    check_signing_key(cfg.mavlink.signing_key_file)
    check_listen_addresses(cfg)


def leaves(e: BaseException) -> list[BaseException]:
    """The exceptions inside (possibly nested) exception groups."""
    if isinstance(e, BaseExceptionGroup):
        return [x for sub in e.exceptions for x in leaves(sub)]
    return [e]


def one_line_startup_error(eg: BaseExceptionGroup) -> StartupError | None:
    """A :class:`StartupError` for a group whose only real failure is an ``OSError`` (or a
    StartupError); None for anything else (a bug: let its traceback through)."""
    real = [
        x
        for x in leaves(eg)
        if not isinstance(x, (KeyboardInterrupt, SystemExit))
        and type(x).__name__ != "CancelledError"
    ]
    if len(real) != 1:
        return None
    e = real[0]
    if isinstance(e, StartupError):
        return e
    if isinstance(e, OSError):
        where = f" ({e.filename})" if e.filename else ""
        return StartupError(f"cannot start: {e.strerror or e}{where}")
    return None
