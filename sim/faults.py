"""Fault injection: per link (loss, delay and jitter, duplication, reordering, bit corruption) and
per vehicle (crash, reboot, GPS glitch, demand spike, a pilot taking over), scriptable in simulated
time.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

FaultKind = Literal[
    "crash", "reboot", "gps_jump", "gps_nan", "demand_spike", "link", "battery", "pilot"
]


@dataclass
class LinkFaults:
    """What happens to each datagram on one vehicle's link (both directions). Probabilities are in
    [0, 1]; delays are simulated seconds."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0

    @property
    def active(self) -> bool:
        return any(
            (self.loss, self.delay_s, self.jitter_s, self.duplicate, self.reorder, self.corrupt)
        )


@dataclass
class FaultEvent:
    """One scripted fault: at ``at_s`` (simulated), on system ``vehicle``, for ``duration_s``
    (0: for good, or instantaneous). ``params``: ``jump_m`` (gps_jump), ``factor`` (demand_spike),
    the :class:`LinkFaults` fields (link), ``down_s`` (reboot: how long it is silent).

    ``pilot``: the pilot takes the vehicle over (as from the RC) and switches it to ``mode`` (the
    flavour's name: POSCTL, AUTO.LAND, AUTO.RTL, OFFBOARD, LOITER, RTL, GUIDED, ...); with params
    ``x``, ``y``, ``z`` (venue ENU metres) the pilot then flies it to that waypoint."""

    at_s: float
    vehicle: int
    kind: FaultKind
    duration_s: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    mode: str = ""  # pilot: the mode the pilot switches to


class FaultyPipe:
    """Applies :class:`LinkFaults` to datagrams on their way to ``deliver``."""

    def __init__(self, faults: LinkFaults, rng: random.Random, speed: Callable[[], float]):
        self.faults = faults
        self.rng = rng
        self.speed = speed
        self._held: tuple[bytes, Callable[[bytes], None]] | None = None
        self.counts = {"dropped": 0, "duplicated": 0, "reordered": 0, "corrupted": 0, "delayed": 0}

    def send(self, data: bytes, deliver: Callable[[bytes], None]) -> None:
        f = self.faults
        if not f.active:
            deliver(data)
            return
        r = self.rng
        if f.loss and r.random() < f.loss:
            self.counts["dropped"] += 1
            return
        if f.corrupt and r.random() < f.corrupt and data:
            b = bytearray(data)
            i = r.randrange(len(b))
            b[i] ^= 1 << r.randrange(8)
            data = bytes(b)
            self.counts["corrupted"] += 1
        copies = 2 if f.duplicate and r.random() < f.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1
        for _ in range(copies):
            if f.reorder and self._held is None and r.random() < f.reorder:
                self._held = (data, deliver)  # goes out after the next one
                self.counts["reordered"] += 1
                continue
            self._later(data, deliver)
            if self._held is not None:
                held, self._held = self._held, None
                self._later(*held)

    def _later(self, data: bytes, deliver: Callable[[bytes], None]) -> None:
        f = self.faults
        delay = f.delay_s + (self.rng.uniform(-f.jitter_s, f.jitter_s) if f.jitter_s else 0.0)
        if delay > 0:
            self.counts["delayed"] += 1
            asyncio.get_running_loop().call_later(delay / self.speed(), deliver, data)
        else:
            deliver(data)
