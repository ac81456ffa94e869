"""The daemon against a simulated fleet in one process, over real UDP on loopback: what
``fgwp-mav demo`` runs and what the service's tests run (one way to start and stop the pair).

The fleet is made by the caller once the daemon's link is up (it needs the daemon's address), so
this module needs no import of ``sim``: anything with ``start``/``run``/``close`` will do.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Protocol, TypeVar

from .config import ServiceConfig
from .daemon import Daemon


class SimulatedFleet(Protocol):
    """What the harness uses of a simulated fleet (sim.fleet.SimFleet)."""

    async def start(self) -> object: ...

    async def run(self) -> object: ...

    def close(self) -> None: ...


S = TypeVar("S", bound=SimulatedFleet)

MAX_SETPOINT_RATE_HZ = 100.0  # the config's own limit


def scaled_for_speed(cfg: ServiceConfig, speed: float) -> ServiceConfig:
    """``cfg`` (a copy) streaming setpoints at its rate times ``speed`` (a sim faster than real
    time), at most :data:`MAX_SETPOINT_RATE_HZ`; ``cfg`` itself when ``speed`` is 1 or less."""
    if speed <= 1.0:
        return cfg
    out = cfg.model_copy(deep=True)
    out.fleet.setpoint_rate_hz = min(cfg.fleet.setpoint_rate_hz * speed, MAX_SETPOINT_RATE_HZ)
    return out


@contextlib.asynccontextmanager
async def daemon_against_sim(
    cfg: ServiceConfig,
    make_sim: Callable[[tuple[str, int]], S],
    *,
    speed: float = 1.0,
    ready_timeout_s: float = 5.0,
    stop_timeout_s: float = 20.0,
) -> AsyncIterator[tuple[Daemon, S, asyncio.Task[None]]]:
    """Start a :class:`Daemon` for ``cfg``; when its fleet link is up, ``make_sim(its address)``
    makes the simulated fleet, which is started and run. Yields ``(daemon, sim, daemon_task)``.

    If the daemon ends before its link is up, its error is raised (or a RuntimeError when it ended
    without one); if the link is not up within ``ready_timeout_s``, TimeoutError. On exit the
    daemon is stopped first and given ``stop_timeout_s`` to end (its shutdown holds the FGW,
    confirmed from the sim's fresh heartbeat), then the sim is cancelled and closed.

    ``speed``: the sim's time runs that many times faster than the daemon's. The daemon streams
    setpoints in real time, so the sim would see ``setpoint_rate_hz / speed`` in its own time (at
    4x the default 10 Hz is 2.5 Hz, and the sim's PX4, which wants more than 2 Hz over its last
    second, refused OFFBOARD about half the time); the daemon here streams at the configured rate
    times ``speed`` (at most 100 Hz), so the sim sees the configured rate."""
    cfg = scaled_for_speed(cfg, speed)
    daemon = Daemon(cfg)
    box: dict[str, S] = {}
    started = asyncio.Event()

    def ready(d: Daemon) -> None:
        assert d.fleet is not None
        box["sim"] = make_sim(d.fleet.link.local_address)
        started.set()

    task = asyncio.create_task(daemon.run(ready=ready))
    waiting = asyncio.create_task(started.wait())
    await asyncio.wait(
        (task, waiting), timeout=ready_timeout_s, return_when=asyncio.FIRST_COMPLETED
    )
    if not started.is_set():
        waiting.cancel()
        if task.done():  # the daemon ended before its fleet link was up: its error, not a hang
            task.result()
            raise RuntimeError("the daemon stopped before its fleet link was up")
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        raise TimeoutError(f"the daemon's fleet link was not up within {ready_timeout_s:g} s")
    sim = box["sim"]
    await sim.start()
    sim_task = asyncio.create_task(sim.run())
    try:
        yield daemon, sim, task
    finally:
        daemon.stop()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(stop_timeout_s):
                await task
        sim_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sim_task
        sim.close()
