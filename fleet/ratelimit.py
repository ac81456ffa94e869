"""A rate-limited logger: per key (a peer, a system, a kind of message), at most one line every
``period_s``; the next line that gets through says how many were suppressed in between.

    limited = RateLimitedLog(logging.getLogger("fleet.registry"), period_s=10.0)
    limited.warning(("demand", sysid), "system %d: demand dropped: %s", sysid, reason)

Used for every per-peer or per-frame message, so that a flood of frames cannot become a flood of
log lines. Pure bookkeeping, no I/O besides the logger; the clock is injectable for tests.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """At most one record per key and ``period_s``; suppressed records are counted and reported
    by the next record of that key (``"... (12 similar suppressed)"``)."""

    def __init__(
        self,
        logger: logging.Logger,
        period_s: float = 10.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 4096,
    ):
        if period_s < 0:
            raise ValueError("period_s must be >= 0")
        self.logger = logger
        self.period_s = period_s
        self.clock = clock
        self.max_keys = max_keys
        self._last_s: dict[Hashable, float] = {}
        self._suppressed: dict[Hashable, int] = {}
        self.suppressed_total = 0

    def log(self, level: int, key: Hashable, msg: str, *args: Any, **kw: Any) -> bool:
        """Log ``msg % args`` at ``level`` unless ``key`` logged within ``period_s``; True when
        it was logged."""
        now = self.clock()
        last = self._last_s.get(key)
        if last is not None and now - last < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            self.suppressed_total += 1
            return False
        if (
            last is None and len(self._last_s) >= self.max_keys
        ):  # a spoofer inventing keys: forget the oldest
            oldest = next(iter(self._last_s))
            self._last_s.pop(oldest)
            self._suppressed.pop(oldest, None)
        self._last_s.pop(key, None)
        self._last_s[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            msg = (
                f"{msg} ({n} similar suppressed in the last "
                f"{now - (now if last is None else last):.0f} s)"
            )
        self.logger.log(level, msg, *args, **kw)
        return True

    def warning(self, key: Hashable, msg: str, *args: Any, **kw: Any) -> bool:
        return self.log(logging.WARNING, key, msg, *args, **kw)

    def info(self, key: Hashable, msg: str, *args: Any, **kw: Any) -> bool:
        return self.log(logging.INFO, key, msg, *args, **kw)

    def error(self, key: Hashable, msg: str, *args: Any, **kw: Any) -> bool:
        return self.log(logging.ERROR, key, msg, *args, **kw)
