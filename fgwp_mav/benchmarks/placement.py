"""`fgwp-mav bench`: the paper's computational evaluation, every method side by side in one run.

Venue 15 x 15 x 20 m, N FAPs uniformly at random in it, required SNR uniform in [11, 40] dB, ten
networks per N, a fixed seed. Per method and N: the median execution time with a 95 % interval,
the peak memory increment of one solve (tracemalloc), the power difference to exact, and the
ratios to exact. Every method is timed at the same layer: its solver function on the same
``PlacementProblem`` (numpy arrays in, result out).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..placement import METHODS, PlacementProblem
from ..placement.problem import MethodResult
from ..scenario import Scenario
from .timing import median_ci, peak_memory_bytes, time_call

PAPER_SIZES = (2, 4, 6, 8, 10, 15, 20)
SCALE_SIZES = (100, 1000, 10000)
VENUE_MIN = (-7.5, -7.5, 0.0)
VENUE_MAX = (7.5, 7.5, 20.0)


def random_scenario(n: int, rng: np.random.Generator, min_separation_m: float = 1.0) -> Scenario:
    """One network of the paper's evaluation: N FAPs in the venue, SNR uniform in [11, 40] dB."""
    pos = rng.uniform(VENUE_MIN, VENUE_MAX, (n, 3))
    snr = rng.uniform(11.0, 40.0, n)
    return Scenario.model_validate(
        {
            "venue": {"min": VENUE_MIN, "max": VENUE_MAX},
            "radio": {"p_min_dbm": 0.0, "p_max_dbm": 30.0},
            "min_separation_m": min_separation_m,
            "faps": [
                {"id": f"fap{i + 1}", "position": pos[i].tolist(), "snr_db": float(snr[i])}
                for i in range(n)
            ],
        }
    )


@dataclass
class Row:
    method: str
    n: int
    networks: int = 0
    median_ms: float = math.nan
    ci_low_ms: float = math.nan
    ci_high_ms: float = math.nan
    peak_mem_kib: float = math.nan
    dp_median_db: float = math.nan
    dp_max_db: float = math.nan
    dp_min_db: float = math.nan
    time_ratio: float = math.nan  # median time / exact's
    mem_ratio: float = math.nan
    optimal: int = 0
    separation_binding: int = 0
    note: str = ""


CSV_FIELDS = [
    "method",
    "n",
    "networks",
    "median_ms",
    "ci_low_ms",
    "ci_high_ms",
    "peak_mem_kib",
    "time_ratio",
    "mem_ratio",
    "dp_median_db",
    "dp_min_db",
    "dp_max_db",
    "optimal",
    "separation_binding",
    "note",
]


def _measure(
    solver: Callable[[PlacementProblem], MethodResult],
    prob: PlacementProblem,
    exact: bool,
    min_time_s: float,
    with_memory: bool,
) -> tuple[MethodResult, list[float], float | None]:
    """One network, one method: its result, per-run seconds and (optionally) peak KiB."""
    t0 = time.perf_counter()
    result = solver(prob)
    first = time.perf_counter() - t0
    if exact:
        times = time_call(lambda: solver(prob), min_time_s, 200)
    else:  # slow baselines: up to 3 runs, fewer when one run takes over a second
        times = [first] + (time_call(lambda: solver(prob), 0.0, 2) if first < 1.0 else [])
    mem = peak_memory_bytes(lambda: solver(prob)) / 1024.0 if with_memory or first < 0.5 else None
    return result, times, mem


def run_bench(
    sizes: Sequence[int] = PAPER_SIZES + SCALE_SIZES,
    methods: Sequence[str] = ("exact", "slsqp", "gwp"),
    networks: int = 10,
    seed: int = 2024,
    min_time_s: float = 0.2,
    min_separation_m: float = 1.0,
    max_seconds: float = 60.0,
    progress: Callable[[str, int], None] | None = None,
) -> list[Row]:
    """Run the evaluation; ``progress(label, advance)`` is called after each (method, network).

    The methods take turns on each network (exact, then each baseline, on the same arrays), so
    a burst of load on this shared machine hits them alike and the ratios stay fair.
    """
    methods = list(dict.fromkeys(["exact", *methods]))
    rng = np.random.default_rng(seed)
    rows: list[Row] = []
    last: dict[str, tuple[int, float]] = {}  # method -> (n, median seconds) for the skip estimate
    for n in sizes:
        problems = [
            PlacementProblem.from_scenario(random_scenario(n, rng, min_separation_m))
            for _ in range(networks)
        ]
        by_method = {m: Row(method=m, n=n) for m in methods}
        running = []
        for m in methods:
            if m != "exact" and m in last:
                n0, t0 = last[m]
                est = t0 * (n / n0) ** 1.5 * networks
                if est > max_seconds:
                    by_method[m].note = (
                        f"skipped: estimated {est:.0f} s for {networks} networks (> "
                        f"{max_seconds:g} s)"
                    )
                    if progress:
                        progress(f"{m} N={n} skipped", networks)
                    continue
            running.append(m)
        per_network: dict[str, list[float]] = {m: [] for m in running}
        mems: dict[str, list[float]] = {m: [] for m in running}
        dps: dict[str, list[float]] = {m: [] for m in running}
        for k, prob in enumerate(problems):
            exact_power = math.nan
            for m in running:
                row = by_method[m]
                result, times, mem = _measure(
                    METHODS[m], prob, m == "exact", min_time_s, with_memory=k < 3
                )
                per_network[m].append(float(np.median(times)))
                if mem is not None:  # tracemalloc slows a run ~2x: slow ones on 3 networks only
                    mems[m].append(mem)
                power = max(result.tx_power_dbm, prob.p_min_dbm)
                if m == "exact":
                    exact_power = power
                    if result.certificate is not None and result.certificate.separation:
                        row.separation_binding += 1
                else:
                    dps[m].append(power - exact_power)
                row.optimal += int(result.success and not result.infeasible)
                if progress:
                    progress(f"{m} N={n}", 1)
        exact_row = by_method["exact"]
        for m in running:
            row = by_method[m]
            row.networks = len(problems)
            row.median_ms, row.ci_low_ms, row.ci_high_ms = (
                v * 1e3 for v in median_ci(per_network[m])
            )
            row.peak_mem_kib = float(np.median(mems[m]))
            d = dps[m] or [0.0]
            row.dp_median_db, row.dp_min_db, row.dp_max_db = (
                float(np.median(d)),
                float(np.min(d)),
                float(np.max(d)),
            )
            row.time_ratio = row.median_ms / exact_row.median_ms
            row.mem_ratio = row.peak_mem_kib / max(exact_row.peak_mem_kib, 1e-9)
            last[m] = (n, float(np.median(per_network[m])))
        rows.extend(by_method[m] for m in methods)
    return rows


def write_csv(rows: Sequence[Row], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: getattr(r, k) for k in CSV_FIELDS})


def write_markdown(rows: Sequence[Row], path: Path) -> None:
    """The table as Markdown (for a README or a report)."""
    lines = [
        "| method | N | median ms (95 % CI) | × exact | peak KiB | P_T − exact dB (median, range) "
        "| sep. binding |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r.note:
            lines.append(f"| {r.method} | {r.n} | {r.note} | | | | |")
            continue
        dp = (
            "0"
            if r.method == "exact"
            else f"{r.dp_median_db:+.2g} ({r.dp_min_db:+.2g} … {r.dp_max_db:+.2g})"
        )
        sep = f"{r.separation_binding}/{r.networks}" if r.method == "exact" else ""
        lines.append(
            f"| {r.method} | {r.n} | {r.median_ms:.3g} ({r.ci_low_ms:.3g}–{r.ci_high_ms:.3g}) | "
            f"{r.time_ratio:.3g} | {r.peak_mem_kib:.0f} | {dp} | {sep} |"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_plot(rows: Sequence[Row], path: Path) -> None:
    """Time and memory against N, log scales, one line per method (like the paper's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
    for method in dict.fromkeys(r.method for r in rows):
        rs = [r for r in rows if r.method == method and not math.isnan(r.median_ms)]
        if not rs:
            continue
        n = [r.n for r in rs]
        med = np.array([r.median_ms for r in rs])
        lo = med - np.array([r.ci_low_ms for r in rs])
        hi = np.array([r.ci_high_ms for r in rs]) - med
        ax_t.errorbar(n, med, yerr=[lo, hi], marker="o", capsize=3, label=method)
        ax_m.plot(n, [r.peak_mem_kib / 1024.0 for r in rs], marker="o", label=method)
    for ax, label in (
        (ax_t, "execution time (ms), median and 95 % CI"),
        (ax_m, "peak memory increment (MB)"),
    ):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("number of FAPs N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("F-GWP placement: exact vs the paper's SLSQP F-GWP vs GWP")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
