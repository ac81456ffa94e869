"""Running under systemd (``configs/fgwp-mav.service``, ``Type=notify``): the sd_notify protocol.

* ``READY=1`` once the fleet link is open;
* ``WATCHDOG=1`` every ``WATCHDOG_USEC / 2``, but only while the planner loop and the setpoint
  ticker have both shown a heartbeat within that interval: a wedged planner (or ticker, or event
  loop) stops the pings, and systemd restarts the service after ``WatchdogSec``;
* ``STOPPING=1`` as soon as the shutdown begins (before the FGW is held).

The protocol is a few lines: one datagram per state to the unix socket named by ``$NOTIFY_SOCKET``
(``@name`` is Linux's abstract namespace). Without ``$NOTIFY_SOCKET`` nothing is sent.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .daemon import Daemon

log = logging.getLogger("fgwp_mav.systemd")


class Notifier:
    """Sends sd_notify states to ``$NOTIFY_SOCKET`` (never raises: a lost datagram is logged)."""

    def __init__(self, address: str, watchdog_s: float | None = None):
        self.address = "\0" + address[1:] if address.startswith("@") else address
        self.watchdog_s = watchdog_s
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)
        self.sent: list[str] = []

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier | None:
        """The notifier systemd asked for, or None (not started by systemd with Type=notify)."""
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET")
        if not addr:
            return None
        wd: float | None = None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        if usec and usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            wd = int(usec) / 1e6
        return cls(addr, wd)

    def notify(self, state: str) -> bool:
        try:
            self._sock.sendto(state.encode(), self.address)
        except OSError as e:
            log.warning("sd_notify %s to %s: %s", state.split("\n")[0], self.address, e)
            return False
        self.sent.append(state)
        return True

    def close(self) -> None:
        self._sock.close()


def alive(d: Daemon, within_s: float, now_s: float | None = None) -> str | None:
    """None if the planner loop and the setpoint ticker both beat within ``within_s`` (monotonic
    clock); else which one is silent."""
    now = time.monotonic() if now_s is None else now_s
    beat = d.state.planner_beat_s
    if beat is None or now - beat > within_s:
        return "planner loop"
    tick = getattr(d.fleet.offboard, "ticked_s", None) if d.fleet is not None else None
    if tick is None or now - tick > within_s:
        return "setpoint ticker"
    return None


async def supervise(
    d: Daemon, n: Notifier, ready: asyncio.Event, clock: Callable[[], float] = time.monotonic
) -> None:
    """READY=1 when ``ready`` is set, then WATCHDOG=1 while both loops live, STOPPING=1 when the
    daemon stops; until cancelled."""
    await ready.wait()
    n.notify("READY=1\nSTATUS=fleet link open, planning")
    stopping = asyncio.create_task(d._stop.wait())
    interval = n.watchdog_s / 2 if n.watchdog_s else None
    silent_before: str | None = None
    try:
        while not stopping.done():
            await asyncio.wait([stopping], timeout=interval)
            if stopping.done() or interval is None:
                continue
            silent = alive(d, interval, clock())
            if silent is None:
                n.notify("WATCHDOG=1")
            elif silent != silent_before:
                log.error("watchdog: the %s is silent; no WATCHDOG=1 until it beats again", silent)
            silent_before = silent
        n.notify("STOPPING=1\nSTATUS=stopping: holding the FGW")
    finally:
        stopping.cancel()
