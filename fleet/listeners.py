"""Calling a list of listeners (alarm and event callbacks) so that one that raises never stops the
others nor the caller: it is counted in ``counters["listener_error"]`` and its traceback logged.

    notify(self.alarm_listeners, (kind, text), self.counters, log, "alarm listener failed")
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any

__all__ = ["notify"]


def notify(
    listeners: Iterable[Callable[..., Any]],
    args: tuple[Any, ...],
    counters: Counter[str],
    logger: logging.Logger,
    failed: str,
) -> None:
    """Call every listener with ``args``, in order. A listener that raises adds one to
    ``counters["listener_error"]`` and is logged as ``failed`` with its traceback; the rest are
    still called. Never raises (but for BaseExceptions such as a task's cancellation)."""
    for fn in listeners:
        try:
            fn(*args)
        except Exception:
            counters["listener_error"] += 1
            logger.exception(failed)
