"""Timing helpers every benchmark shares: median and a distribution-free interval, p95, per-call
timing with the garbage collector paused (collected between calls, not inside one), peak memory,
and the CPU share of one core over a stretch of wall-clock time."""

from __future__ import annotations

import gc
import time
import tracemalloc
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import numpy as np


def median_ci(samples: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """Median and a distribution-free confidence interval (binomial order statistics)."""
    x = np.sort(np.asarray(samples, dtype=float))
    n = len(x)
    med = float(np.median(x))
    if n < 6:
        return med, float(x[0]), float(x[-1])
    from scipy.stats import binom

    alpha = 1.0 - confidence
    lo = int(binom.ppf(alpha / 2, n, 0.5))
    hi = int(binom.isf(alpha / 2, n, 0.5))
    return med, float(x[max(lo - 1, 0)]), float(x[min(hi, n - 1)])


def p95(samples: Sequence[float]) -> float:
    """The 95th percentile as the benchmarks report it: the order statistic at 0.95 (n - 1), no
    interpolation (so it is always a measured sample)."""
    if not samples:
        raise ValueError("p95 of no samples")
    return sorted(samples)[int(0.95 * (len(samples) - 1))]


@contextmanager
def gc_paused() -> Iterator[None]:
    """The garbage collector off inside the block (a caller collects between timed calls), and
    back as it was afterwards, even on an exception."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def time_call(fn: Callable[[], object], min_time_s: float, max_repeats: int) -> list[float]:
    """Repeat ``fn`` until ``min_time_s`` has passed (at least once); per-call seconds."""
    out: list[float] = []
    start = time.perf_counter()
    with gc_paused():
        while True:
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
            if len(out) >= max_repeats or time.perf_counter() - start >= min_time_s:
                return out


def peak_memory_bytes(fn: Callable[[], object]) -> int:
    """Peak memory allocated during one call of ``fn`` (tracemalloc), above what it started with."""
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        fn()
        return max(0, tracemalloc.get_traced_memory()[1] - base)
    finally:
        tracemalloc.stop()


class CpuShare:
    """This process's CPU time over wall-clock time since it was made: 1.0 = one core busy."""

    def __init__(self) -> None:
        self.cpu0_s = time.process_time()
        self.wall0_s = time.monotonic()

    def cpu_s(self) -> float:
        """CPU seconds used since the start."""
        return time.process_time() - self.cpu0_s

    def wall_s(self) -> float:
        """Wall-clock seconds since the start."""
        return time.monotonic() - self.wall0_s

    def share(self) -> float:
        """CPU seconds per wall-clock second since the start."""
        return self.cpu_s() / self.wall_s()
