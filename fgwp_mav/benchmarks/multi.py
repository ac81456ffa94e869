"""`fgwp-mav bench --gateways 2,3 --end-to-end`: several FGWs, and the public ``solve()`` end to
end.

Multi-gateway figures: the paper's venue and SNR draw (see :mod:`fgwp_mav.benchmarks.placement`),
ten networks per N; per K and N the median time of the K-center core (``solve_multi`` on the
``PlacementProblem``) and of ``solve()`` end to end, the largest certificate gap, how many
searches ended (exact) and the power saved against one FGW on the same networks.

End to end: ``solve(scenario)`` (arrays, solver, the Placement) against the solver core alone
and the paper's SLSQP on the same networks, the three interleaved round by round in one process
so that load on the shared machine hits them alike; and N = 10 000 FAPs both in a venue scaled
to the paper's density and in the paper's own venue (a stress figure).
"""

from __future__ import annotations

import csv
import gc
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from ..placement import PlacementProblem, fast, solve
from ..placement.exact import solve_exact
from ..placement.multi import solve_multi
from ..placement.slsqp import solve_slsqp
from ..scenario import Scenario
from .placement import VENUE_MAX, VENUE_MIN, random_scenario
from .timing import gc_paused, median_ci, time_call

GATEWAY_SIZES = (10, 20, 50, 100)


@dataclass
class MultiRow:
    k: int
    n: int
    networks: int
    core_median_ms: float
    core_ci_low_ms: float
    core_ci_high_ms: float
    solve_median_ms: float
    gap_max_db: float
    exact: int
    saved_median_db: float
    saved_min_db: float
    saved_max_db: float
    relaxation_median: float
    nodes_median: float


def run_multi_bench(
    ks: Sequence[int] = (2, 3),
    sizes: Sequence[int] = GATEWAY_SIZES,
    networks: int = 10,
    seed: int = 2024,
    min_time_s: float = 0.05,
    min_separation_m: float = 1.0,
    time_budget_s: float = 10.0,
    progress: Callable[[str, int], None] | None = None,
) -> list[MultiRow]:
    """K FGWs against one on the same random networks (see the module docstring)."""
    rng = np.random.default_rng(seed)
    rows = []
    for n in sizes:
        scens = [random_scenario(n, rng, min_separation_m) for _ in range(networks)]
        probs = [PlacementProblem.from_scenario(s) for s in scens]
        one = [solve_exact(p).tx_power_dbm for p in probs]
        for k in ks:
            core, full, gaps, saved, rel, nodes = [], [], [], [], [], []
            exact = 0
            for sc, prob, p1 in zip(scens, probs, one, strict=True):
                r = solve_multi(prob, k, time_budget_s)
                cert = r.multi_certificate
                assert cert is not None
                core_call = partial(solve_multi, prob, k, time_budget_s)
                core.append(float(np.median(time_call(core_call, min_time_s, 50))))
                full_call = partial(solve, sc, gateways=k, time_budget_s=time_budget_s)
                full.append(float(np.median(time_call(full_call, min_time_s, 50))))
                gaps.append(cert.gap_db)
                exact += int(cert.complete and cert.gap_db <= 1e-6)
                saved.append(p1 - r.tx_power_dbm)
                rel.append(cert.relaxation_size)
                nodes.append(cert.nodes)
                if progress:
                    progress(f"K={k} N={n}", 1)
            med, lo, hi = (v * 1e3 for v in median_ci(core))
            rows.append(
                MultiRow(
                    k,
                    n,
                    networks,
                    med,
                    lo,
                    hi,
                    float(np.median(full)) * 1e3,
                    float(max(gaps)),
                    exact,
                    float(np.median(saved)),
                    float(min(saved)),
                    float(max(saved)),
                    float(np.median(rel)),
                    float(np.median(nodes)),
                )
            )
    return rows


@dataclass
class EndToEndRow:
    case: str
    n: int
    networks: int
    solve_median_ms: float
    core_median_ms: float
    slsqp_median_ms: float  # nan when not run
    slsqp_over_solve: float
    slsqp_over_core: float
    kernel: str = "numpy"  # "numba": the exact solver's compiled kernel (placement.fast) ran
    kernel_first_call_s: float = 0.0  # its compile or cache load, done before any timing


def scaled_scenario(
    n: int, rng: np.random.Generator, scale: float, min_separation_m: float = 1.0
) -> Scenario:
    """N FAPs in the paper's venue scaled by ``scale`` on each axis, SNR uniform in [11, 40] dB."""
    lo = np.array(VENUE_MIN) * scale
    hi = np.array(VENUE_MAX) * scale
    pos = rng.uniform(lo, hi, (n, 3))
    snr = rng.uniform(11.0, 40.0, n)
    return Scenario.model_validate(
        {
            "venue": {"min": lo.tolist(), "max": hi.tolist()},
            "radio": {"p_min_dbm": 0.0, "p_max_dbm": 30.0},
            "min_separation_m": min_separation_m,
            "faps": [
                {"id": f"fap{i + 1}", "position": pos[i].tolist(), "snr_db": float(snr[i])}
                for i in range(n)
            ],
        }
    )


def _interleaved(fns: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Each function once per round, in turn (the order rotating from round to round); per-call
    seconds. The garbage collector runs between calls, not inside one (as in ``time_call``), so
    that no function pays for the garbage of another."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    names = list(fns)
    with gc_paused():
        for r in range(rounds):
            for j in range(len(names)):
                name = names[(r + j) % len(names)]
                gc.collect(0)
                t0 = time.perf_counter()
                fns[name]()
                out[name].append(time.perf_counter() - t0)
    return out


def run_end_to_end(
    seed: int = 2024,
    networks: int = 10,
    rounds: int = 20,
    big_networks: int = 3,
    big_rounds: int = 10,
    big_n: int = 10000,
    progress: Callable[[str, int], None] | None = None,
) -> list[EndToEndRow]:
    """``solve()`` end to end against the core and SLSQP (see the module docstring).

    The large cases have ``big_n`` FAPs (and N = ``big_n`` / 10) in the paper's venue scaled to
    its density (20 FAPs in 15 x 15 x 20 m), and ``big_n`` in the paper's venue itself.
    """
    first_call_s = fast.warm_up()  # the kernel's compile (or cache load) is in no figure
    kernel = "numba" if fast.kernel() is not None else "numpy"
    rng = np.random.default_rng(seed)
    rows = []
    mid_n = max(big_n // 10, 20)
    scale_mid, scale_big = (mid_n / 20) ** (1 / 3), (big_n / 20) ** (1 / 3)
    cases = [
        ("paper venue, with SLSQP", 20, 1.0, networks, rounds, True),
        (
            f"paper density (venue x {scale_mid:.2g})",
            mid_n,
            scale_mid,
            big_networks,
            big_rounds,
            False,
        ),
        (
            f"paper density (venue x {scale_big:.2g}, {15 * scale_big:.0f} x {15 * scale_big:.0f} "
            f"x {20 * scale_big:.0f} m)",
            big_n,
            scale_big,
            big_networks,
            big_rounds,
            False,
        ),
        ("stress: the paper's 15 x 15 x 20 m venue", big_n, 1.0, big_networks, big_rounds, False),
    ]
    for label, n, scale, nets, rnds, with_slsqp in cases:
        per: dict[str, list[float]] = {"solve": [], "core": [], "slsqp": []}
        for _ in range(nets):
            sc = scaled_scenario(n, rng, scale)
            prob = PlacementProblem.from_scenario(sc)
            fns: dict[str, Callable[[], object]] = {
                "solve": partial(solve, sc),
                "core": partial(solve_exact, prob),
            }
            if with_slsqp:
                fns["slsqp"] = partial(solve_slsqp, prob)
            times = _interleaved(fns, rnds)
            for k, v in times.items():
                per[k].append(float(np.median(v)))
            if progress:
                progress(f"solve() N={n}", 1)
        s = float(np.median(per["solve"])) * 1e3
        c = float(np.median(per["core"])) * 1e3
        q = float(np.median(per["slsqp"])) * 1e3 if per["slsqp"] else math.nan
        rows.append(EndToEndRow(label, n, nets, s, c, q, q / s, q / c, kernel, first_call_s))
    return rows


def _write_csv(path: Path, rows: Sequence[MultiRow] | Sequence[EndToEndRow]) -> Path:
    """``rows`` (dataclasses of one type, at least one) as a CSV file with a header; ``path``."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
    return path


def _markdown_table(
    header: Sequence[str], align: str, rows: Iterable[Sequence[object]]
) -> list[str]:
    """A Markdown table's lines: ``header``, the alignment row (``align``: ``l`` or ``r`` per
    column), one line per row (its cells as ``str`` gives them), and a blank line after it."""
    out = ["| " + " | ".join(header) + " |"]
    out.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return [*out, ""]


def write_multi(rows: Sequence[MultiRow], e2e: Sequence[EndToEndRow], out: Path) -> list[Path]:
    """bench-multi.csv / bench-solve.csv and one Markdown page with both tables."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    lines = []
    if rows:
        written.append(_write_csv(out / "bench-multi.csv", rows))
        lines += _markdown_table(
            (
                "K",
                "N",
                "core median ms (95 % CI)",
                "solve() median ms",
                "exact",
                "max gap dB",
                "saved vs K = 1 dB (median, range)",
                "relaxation FAPs",
                "nodes",
            ),
            "rrrrrrrrr",
            (
                (
                    r.k,
                    r.n,
                    f"{r.core_median_ms:.3g} ({r.core_ci_low_ms:.3g}–{r.core_ci_high_ms:.3g})",
                    f"{r.solve_median_ms:.3g}",
                    f"{r.exact}/{r.networks}",
                    f"{r.gap_max_db:.1e}",
                    f"{r.saved_median_db:.2f} ({r.saved_min_db:.2f} … {r.saved_max_db:.2f})",
                    f"{r.relaxation_median:g}",
                    f"{r.nodes_median:g}",
                )
                for r in rows
            ),
        )
    if e2e:
        written.append(_write_csv(out / "bench-solve.csv", e2e))
        lines += _markdown_table(
            (
                "case",
                "N",
                "networks",
                "solve() median ms",
                "core median ms",
                "SLSQP median ms",
                "SLSQP / solve()",
                "SLSQP / core",
            ),
            "lrrrrrrr",
            (
                (
                    r.case,
                    r.n,
                    r.networks,
                    f"{r.solve_median_ms:.3g}",
                    f"{r.core_median_ms:.3g}",
                    "" if math.isnan(r.slsqp_median_ms) else f"{r.slsqp_median_ms:.3g}",
                    "" if math.isnan(r.slsqp_over_solve) else f"{r.slsqp_over_solve:.0f}×",
                    "" if math.isnan(r.slsqp_over_core) else f"{r.slsqp_over_core:.0f}×",
                )
                for r in e2e
            ),
        )
        if e2e[0].kernel == "numba":
            lines.append(
                "Exact solver: the compiled kernel (numba, `fgwp_mav.placement.fast`); its first "
                f"call (compile or cache load) took {e2e[0].kernel_first_call_s:.2f} s, before "
                "any timing."
            )
        else:
            lines.append("Exact solver: the numpy path (numba not installed or turned off).")
        lines.append("")
    p = out / "bench-multi.md"
    p.write_text("\n".join(lines))
    written.append(p)
    return written
