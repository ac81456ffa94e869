"""Shared helpers of the asyncio tests: an overall deadline, polling a condition, a free port."""

from __future__ import annotations

import asyncio
import random
import socket
import time
from collections.abc import Awaitable, Callable
from typing import Any


def run(coro: Awaitable[Any], timeout_s: float = 30.0) -> Any:
    """Run ``coro`` with an overall deadline (every asyncio test has one)."""
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


async def until(pred: Callable[[], bool], timeout_s: float = 3.0, step_s: float = 0.01) -> bool:
    """Poll ``pred`` until it holds or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(step_s)
    return pred()


def free_port(kind: socket.SocketKind = socket.SOCK_DGRAM) -> int:
    """A loopback port (UDP, or TCP with ``socket.SOCK_STREAM``) nothing listens on right now
    (MAVSDK's udpin cannot report an ephemeral port, and the processes under test need one fixed
    in advance)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A free loopback UDP port (:func:`free_port`)."""
    return free_port(socket.SOCK_DGRAM)


def free_udp_port_block(n: int) -> int:
    """A base port B with B + 1 .. B + n all free loopback UDP ports right now, below the
    kernel's ephemeral range (32768 and up), so no socket bound to port 0 meanwhile takes one:
    for a simulated fleet whose vehicles listen on B + system id."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 32000 - n)
        socks: list[socket.socket] = []
        try:
            for k in range(1, n + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports below 32000")


def free_tcp_port() -> int:
    """A free loopback TCP port (:func:`free_port`)."""
    return free_port(socket.SOCK_STREAM)


class LoopStalls:
    """How late the event loop woke a short sleep, while :meth:`run` runs as a task: a loaded
    machine's stall of the whole process (the daemon, the sim and the web server share the loop),
    for a failure message to say whether one happened and when."""

    def __init__(self, step_s: float = 0.05, report_over_s: float = 0.5):
        self.step_s = step_s
        self.report_over_s = report_over_s
        self.longest_s = 0.0
        self.started_s = time.monotonic()
        self.stalls: list[
            tuple[float, float]
        ] = []  # (seconds since the start, stall), the long ones

    async def run(self) -> None:
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(self.step_s)
            late_s = time.monotonic() - t0 - self.step_s
            self.longest_s = max(self.longest_s, late_s)
            if late_s > self.report_over_s:
                self.stalls.append((round(t0 - self.started_s, 2), round(late_s, 2)))

    def summary(self) -> str:
        return (
            f"event loop: longest stall {self.longest_s:.2f} s; over {self.report_over_s:g} s "
            f"(at s since start, stall s): {self.stalls[:10] or 'none'}"
        )
