"""The benchmarks' shared timing helpers (fgwp_mav/benchmarks/timing.py): each figure they
report is a measured sample, the garbage collector comes back, a busy loop is near one core."""

import gc
import time

import pytest

from fgwp_mav.benchmarks.timing import CpuShare, gc_paused, median_ci, p95, time_call


def test_p95_is_the_order_statistic_and_a_sample() -> None:
    xs = [float(v) for v in range(100, 0, -1)]  # 1..100, unsorted
    assert p95(xs) == 95.0 and p95([3.0]) == 3.0
    assert p95([1.0, 2.0]) == 1.0  # int(0.95 * 1) = 0: no interpolation
    with pytest.raises(ValueError):
        p95([])


def test_gc_paused_restores_the_collector_even_on_an_exception() -> None:
    assert gc.isenabled()
    with pytest.raises(RuntimeError):
        with gc_paused():
            assert not gc.isenabled()
            raise RuntimeError
    assert gc.isenabled()
    gc.disable()
    try:
        with gc_paused():
            pass
        assert not gc.isenabled()  # left off as it was
    finally:
        gc.enable()


def test_time_call_runs_with_the_collector_off_and_at_least_once() -> None:
    seen: list[bool] = []
    out = time_call(lambda: seen.append(gc.isenabled()), min_time_s=0.0, max_repeats=5)
    assert len(out) == 1 and seen == [False] and gc.isenabled()
    out = time_call(lambda: None, min_time_s=10.0, max_repeats=7)
    assert len(out) == 7 and all(t >= 0 for t in out)
    med, lo, hi = median_ci([5.0, 1.0, 3.0, 2.0, 4.0, 6.0, 7.0, 8.0, 9.0])
    assert med == 5.0 and lo <= med <= hi


def test_cpu_share_of_a_busy_loop_and_of_a_sleep() -> None:
    busy = CpuShare()
    while busy.wall_s() < 0.2:
        pass
    assert busy.share() > 0.3  # one core busy, less what the loaded machine takes away
    idle = CpuShare()
    time.sleep(0.2)
    assert idle.share() < 0.5 and idle.wall_s() >= 0.2
