"""The simulated clock: simulated seconds that may run faster than real time.

``now()`` is ``speed`` times the event loop's elapsed time (plus an offset), and ``sleep(dt)``
sleeps ``dt / speed`` real seconds, so a whole fleet and its tests can run ten or a hundred
times faster than real time without changing any code that reads the clock.
"""

from __future__ import annotations

import asyncio
import time


class SimClock:
    def __init__(self, speed: float = 1.0, start_s: float = 0.0):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, not {speed!r}")
        self.speed = float(speed)
        self._t0_real = time.monotonic()
        self._t0_sim = float(start_s)

    def now(self) -> float:
        """Simulated seconds."""
        return self._t0_sim + (time.monotonic() - self._t0_real) * self.speed

    def set_speed(self, speed: float) -> None:
        now = self.now()
        self.speed = float(speed)
        self._t0_real, self._t0_sim = time.monotonic(), now

    def real_s(self, sim_s: float) -> float:
        return sim_s / self.speed

    async def sleep(self, sim_s: float) -> None:
        await asyncio.sleep(max(0.0, sim_s) / self.speed)

    def boot_ms(self, boot_at_s: float) -> int:
        """time_boot_ms of a vehicle booted at ``boot_at_s`` (simulated)."""
        return int((self.now() - boot_at_s) * 1000) & 0xFFFFFFFF
