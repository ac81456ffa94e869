"""A failure that repeats: logged in full once, then counted, retried later and later.

    log = logging.getLogger("fgwp_mav.daemon")
    guard = RepeatedFailure(log, "planning", base_s=1.0, cap_s=30.0)
    if guard.may_run(now):
        try:
            work()
        except Exception as e:
            guard.failed(e, now)     # traceback on the first (or a different) error, then a count
        else:
            guard.succeeded()        # "planning recovered after 17 failures"

The delay after the n-th failure in a row is ``min(base_s * 2 ** (n - 1), cap_s)``.
"""

from __future__ import annotations

import logging
import math

from fleet.ratelimit import RateLimitedLog

__all__ = ["RepeatedFailure", "backoff_delay_s"]


def backoff_delay_s(failures_in_a_row: int, base_s: float, cap_s: float) -> float:
    """The wait after ``failures_in_a_row`` failures (0: none). Pure."""
    if failures_in_a_row <= 0:
        return 0.0
    return min(base_s * 2.0 ** min(failures_in_a_row - 1, 60), cap_s)


class RepeatedFailure:
    """Exponential, capped back-off and one-line-per-minute logging of a repeating error."""

    def __init__(
        self,
        logger: logging.Logger,
        what: str,
        *,
        base_s: float = 1.0,
        cap_s: float = 30.0,
        repeat_log_period_s: float = 60.0,
    ):
        self.logger = logger
        self.what = what
        self.base_s = base_s
        self.cap_s = cap_s
        self.in_a_row = 0
        self.total = 0
        self.retry_at_s = -math.inf
        self._last_error: str | None = None
        self._repeat = RateLimitedLog(logger, repeat_log_period_s)

    def may_run(self, now_s: float) -> bool:
        return now_s >= self.retry_at_s

    def failed(self, e: BaseException, now_s: float) -> bool:
        """Count ``e``; True when it is new (first in a row, or a different error): the caller
        alarms."""
        self.in_a_row += 1
        self.total += 1
        delay = backoff_delay_s(self.in_a_row, self.base_s, self.cap_s)
        self.retry_at_s = now_s + delay
        text = f"{type(e).__name__}: {e}"
        new = text != self._last_error
        self._last_error = text
        if new:
            self.logger.error(
                "%s failed (%d in a row); next try in %.1f s",
                self.what,
                self.in_a_row,
                delay,
                exc_info=e,
            )
        else:
            self._repeat.error(
                text,
                "%s failed again: %s (%d in a row); next try in %.1f s",
                self.what,
                text,
                self.in_a_row,
                delay,
            )
        return new

    def succeeded(self) -> None:
        if self.in_a_row:
            self.logger.warning(
                "%s recovered after %d failure(s) in a row", self.what, self.in_a_row
            )
        self.in_a_row = 0
        self.retry_at_s = -math.inf
        self._last_error = None
