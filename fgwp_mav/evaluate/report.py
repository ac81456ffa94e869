"""What an evaluation's runs say: CSV tables, a power-versus-throughput summary, and the paper's
plots.

Pure functions of the run records (``runs.jsonl``): nothing here runs ns-3, so a report can be
rebuilt from a finished or half-finished sweep at any time (``fgwp-mav evaluate --report-only``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SERVED_RATIO = 0.95  # a flow is served when at least 95 % of the packets it sent reach the FGW


def _flows(rec: dict) -> list[dict]:
    return rec["result"]["flows"]


def _served_flows(rec: dict) -> int:
    return sum(1 for f in _flows(rec) if f["rx_packets"] >= SERVED_RATIO * max(f["tx_packets"], 1))


def _delivered(rec: dict) -> float:
    """Packets received at the FGW over packets the FAPs sent (the offered Poisson traffic)."""
    sent = sum(f["tx_packets"] for f in _flows(rec))
    return sum(f["rx_packets"] for f in _flows(rec)) / sent if sent else float("nan")


def _ms(x: float | None) -> float:
    return float("nan") if x is None or (isinstance(x, float) and math.isnan(x)) else 1e3 * x


def _order(methods: Iterable[str]) -> list[str]:
    from .sweep import ALL_METHODS

    have = set(methods)
    known = [m for m in ALL_METHODS if m in have]
    return known + sorted(have - set(known))


def write_runs_csv(records: Sequence[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "case",
                "n",
                "method",
                "run",
                "status",
                "tx_power_dbm",
                "fgw_x_m",
                "fgw_y_m",
                "fgw_z_m",
                "served_by_model",
                "offered_mbps",
                "throughput_mbps",
                "delivered_ratio",
                "mean_delay_ms",
                "flows_served",
                "wall_s",
            ]
        )
        for r in sorted(records, key=lambda r: (r["n"], r["case"], r["method"], r["run"])):
            res = r["result"]
            x, y, z = r["fgw_position_m"]
            w.writerow(
                [
                    r["case"],
                    r["n"],
                    r["method"],
                    r["run"],
                    r["status"],
                    f"{r['tx_power_dbm']:g}",
                    f"{x:.4f}",
                    f"{y:.4f}",
                    f"{z:.4f}",
                    r["served_by_model"],
                    f"{res['offered_bps'] / 1e6:.4f}",
                    f"{res['throughput_bps'] / 1e6:.4f}",
                    f"{_delivered(r):.5f}",
                    f"{_ms(res['mean_delay_s']):.4f}",
                    _served_flows(r),
                    f"{res['events_wall_s']:.3f}",
                ]
            )


def write_flows_csv(records: Sequence[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "case",
                "n",
                "method",
                "run",
                "fap",
                "demand_mbps",
                "throughput_mbps",
                "delivered_ratio",
                "mean_delay_ms",
                "tx_packets",
                "rx_packets",
            ]
        )
        for r in sorted(records, key=lambda r: (r["n"], r["case"], r["method"], r["run"])):
            for f in _flows(r):
                w.writerow(
                    [
                        r["case"],
                        r["n"],
                        r["method"],
                        r["run"],
                        f["fap_id"],
                        f"{f['demand_bps'] / 1e6:.4f}",
                        f"{f['throughput_bps'] / 1e6:.4f}",
                        f"{f['rx_packets'] / max(f['tx_packets'], 1):.5f}",
                        f"{_ms(f['mean_delay_s']):.4f}",
                        f["tx_packets"],
                        f["rx_packets"],
                    ]
                )


@dataclass(frozen=True)
class SummaryRow:
    method: str
    n: int | None  # None: every size together
    runs: int
    median_power_dbm: float
    mean_power_mw: float
    offered_mbps: float
    throughput_mbps: float
    delivered_ratio: float  # mean over runs of packets received / packets sent
    runs_all_served: float  # share of runs where every flow delivered >= 95 % of its packets
    median_delay_ms: float  # median over runs of the mean delay at the FGW
    p95_delay_ms: float


def summarize(records: Sequence[dict]) -> list[SummaryRow]:
    """Per method, for every size together and then per N: power used versus throughput
    delivered."""
    rows: list[SummaryRow] = []
    methods = _order({r["method"] for r in records})
    sizes = sorted({r["n"] for r in records})
    for m in methods:
        for n in [None, *sizes] if len(sizes) > 1 else sizes:
            sel = [r for r in records if r["method"] == m and (n is None or r["n"] == n)]
            if not sel:
                continue
            power = np.array([r["tx_power_dbm"] for r in sel], dtype=float)
            offered = np.array([r["result"]["offered_bps"] for r in sel]) / 1e6
            thr = np.array([r["result"]["throughput_bps"] for r in sel]) / 1e6
            delay = np.array([_ms(r["result"]["mean_delay_s"]) for r in sel], dtype=float)
            delay = delay[~np.isnan(delay)]
            all_served = np.mean([_served_flows(r) == len(_flows(r)) for r in sel])
            rows.append(
                SummaryRow(
                    method=m,
                    n=n,
                    runs=len(sel),
                    median_power_dbm=float(np.median(power)),
                    mean_power_mw=float(np.mean(10.0 ** (power / 10.0))),
                    offered_mbps=float(offered.mean()),
                    throughput_mbps=float(thr.mean()),
                    delivered_ratio=float(np.mean([_delivered(r) for r in sel])),
                    runs_all_served=float(all_served),
                    median_delay_ms=float(np.median(delay)) if delay.size else float("nan"),
                    p95_delay_ms=float(np.percentile(delay, 95)) if delay.size else float("nan"),
                )
            )
    return rows


_SUMMARY_COLUMNS = (
    "method",
    "N",
    "runs",
    "median P_T dBm",
    "mean P_T mW",
    "offered Mbit/s",
    "delivered Mbit/s",
    "delivered / sent",
    "runs all served",
    "median delay ms",
    "p95 delay ms",
)


def _summary_cells(r: SummaryRow) -> list[str]:
    return [
        r.method,
        "all" if r.n is None else str(r.n),
        str(r.runs),
        f"{r.median_power_dbm:g}",
        f"{r.mean_power_mw:.1f}",
        f"{r.offered_mbps:.1f}",
        f"{r.throughput_mbps:.1f}",
        f"{r.delivered_ratio:.3f}",
        f"{100 * r.runs_all_served:.0f} %",
        f"{r.median_delay_ms:.3g}",
        f"{r.p95_delay_ms:.3g}",
    ]


def write_summary(rows: Sequence[SummaryRow], csv_path: Path, md_path: Path, title: str) -> None:
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "method",
                "n",
                "runs",
                "median_power_dbm",
                "mean_power_mw",
                "offered_mbps",
                "throughput_mbps",
                "delivered_ratio",
                "runs_all_served",
                "median_delay_ms",
                "p95_delay_ms",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r.method,
                    "" if r.n is None else r.n,
                    r.runs,
                    f"{r.median_power_dbm:g}",
                    f"{r.mean_power_mw:.4f}",
                    f"{r.offered_mbps:.4f}",
                    f"{r.throughput_mbps:.4f}",
                    f"{r.delivered_ratio:.5f}",
                    f"{r.runs_all_served:.4f}",
                    f"{r.median_delay_ms:.5g}",
                    f"{r.p95_delay_ms:.5g}",
                ]
            )
    lines = [
        f"# {title}",
        "",
        "| " + " | ".join(_SUMMARY_COLUMNS) + " |",
        "|" + "---|" * len(_SUMMARY_COLUMNS),
    ]
    lines += ["| " + " | ".join(_summary_cells(r)) + " |" for r in rows]
    lines += [
        "",
        f"delivered / sent: packets received at the FGW over packets the FAPs sent. A run has all "
        f"FAPs served when every flow delivers at least {SERVED_RATIO:.0%} of its packets. Delay: "
        "the mean one-way delay of the packets received at the FGW.",
    ]
    md_path.write_text("\n".join(lines) + "\n")


def summary_table(rows: Sequence[SummaryRow], title: str):
    from rich.table import Table

    t = Table(title=title)
    for c in _SUMMARY_COLUMNS:
        t.add_column(c, justify="right", no_wrap=c == "method")
    for r in rows:
        t.add_row(*_summary_cells(r))
    return t


def _grid(n_panels: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, n_panels)
    rows = math.ceil(n_panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(6.4, 4.2 * cols), 3.6 * rows), squeeze=False)
    for ax in axes.flat[n_panels:]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat[:n_panels])


_STYLE = {
    "exact": ("C0", "-"),
    "slsqp": ("C1", "--"),
    "gwp": ("C2", ":"),
    "centroid_pmax": ("C3", "-."),
    "centroid_exact_power": ("C4", (0, (5, 1, 1, 1))),
}


def _per_n_figure(
    records,
    sizes,
    methods,
    value_of,
    curve,
    xlabel: str,
    ylabel: str,
    title: str,
    path: Path,
    log_x: bool,
) -> Path:
    """One panel per N, one distribution curve per method (the paper's figure layout)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    plt, fig, axes = _grid(len(sizes))
    for ax, n in zip(axes, sizes, strict=True):
        for m in methods:
            x = np.array(
                [value_of(r) for r in records if r["n"] == n and r["method"] == m], dtype=float
            )
            x = np.sort(x[~np.isnan(x)])
            if x.size:
                color, ls = _STYLE.get(m, (None, "-"))
                xs, ys = curve(x)
                ax.step(xs, ys, where="post", label=m, color=color, ls=ls)
        if log_x:
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"N = {n}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(records: Sequence[dict], folder: Path, title: str) -> list[Path]:
    """throughput_ccdf.png, delay_cdf.png (one panel per N) and power_throughput.png."""
    sizes = sorted({r["n"] for r in records})
    methods = _order({r["method"] for r in records})
    written = []

    def throughput_ccdf(x):
        ccdf = 1.0 - np.arange(1, x.size + 1) / x.size  # P(X > x) at each sample
        return np.r_[x[0], x], np.r_[1.0, ccdf]

    def delay_cdf(x):
        return np.r_[x[0], x], np.r_[0.0, np.arange(1, x.size + 1) / x.size]

    written.append(
        _per_n_figure(
            records,
            sizes,
            methods,
            lambda r: r["result"]["throughput_bps"] / 1e6,
            throughput_ccdf,
            "aggregate throughput at the FGW (Mbit/s)",
            "CCDF",
            f"{title}: throughput CCDF",
            folder / "throughput_ccdf.png",
            log_x=False,
        )
    )
    written.append(
        _per_n_figure(
            records,
            sizes,
            methods,
            lambda r: _ms(r["result"]["mean_delay_s"]),
            delay_cdf,
            "mean delay at the FGW (ms)",
            "CDF",
            f"{title}: delay CDF",
            folder / "delay_cdf.png",
            log_x=True,
        )
    )

    rows = [r for r in summarize(records) if r.n is not None]
    plt, fig, (ax_p, ax_t) = _grid(2)
    for m in methods:
        sel = [r for r in rows if r.method == m]
        color, ls = _STYLE.get(m, (None, "-"))
        ax_p.plot(
            [r.n for r in sel],
            [r.median_power_dbm for r in sel],
            marker="o",
            label=m,
            color=color,
            ls=ls,
        )
        ax_t.plot(
            [r.n for r in sel],
            [r.delivered_ratio for r in sel],
            marker="o",
            label=m,
            color=color,
            ls=ls,
        )
    ax_p.set_xlabel("N (FAPs)")
    ax_p.set_ylabel("median TX power (dBm)")
    ax_t.set_xlabel("N (FAPs)")
    ax_t.set_ylabel("packets delivered / sent (mean over runs)")
    for ax in (ax_p, ax_t):
        ax.grid(alpha=0.3)
    ax_p.legend(fontsize=8)
    fig.suptitle(f"{title}: power used versus throughput delivered", fontsize=10)
    fig.tight_layout()
    written.append(folder / "power_throughput.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written
