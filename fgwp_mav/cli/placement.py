"""`fgwp-mav solve` and `fgwp-mav bench`: the placement, one scenario or the paper's computational
evaluation."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from .common import (
    EXIT_INFEASIBLE,
    EXIT_OK,
    EXIT_OVER_CAPACITY,
    EXIT_SOLVER_FAILED,
    _BadInput,
    _int_list,
    _load_scenario,
    _method_list_of,
    _positive_int,
)


def _print_placement(placement, console) -> None:
    from rich.table import Table

    x, y, z = placement.position
    many = len(placement.positions) > 1
    console.print(
        f"[bold]{placement.status}[/bold]  {'FGW 0' if many else 'FGW'} at x={x:.3f} y={y:.3f} "
        f"z={z:.3f} m  P_T={placement.tx_power_dbm:.4f} dBm (dispatch "
        f"{placement.dispatch_tx_power_dbm:g} dBm)"
    )
    if many:
        for k, ((gx, gy, gz), need) in enumerate(
            zip(placement.positions, placement.gateway_tx_power_dbm, strict=True)
        ):
            console.print(
                f"FGW {k} at x={gx:.3f} y={gy:.3f} z={gz:.3f} m, its cell needs {need:.4f} dBm"
            )
    console.print(
        f"method {placement.method}, {placement.diagnostics.solve_time_s * 1e3:.3f} ms, "
        f"{placement.diagnostics.message}"
    )
    t = Table(show_edge=False)
    for col in (
        ("FAP",)
        + (("FGW",) if many else ())
        + ("Mbit/s", "need dB", "dist m", "SNR dB", "margin", "MCS", "served")
    ):
        t.add_column(col, justify="right")
    for f in placement.faps:
        t.add_row(
            f.id,
            *((str(f.gateway),) if many else ()),
            "-" if f.demand_bps is None else f"{f.demand_bps / 1e6:g}",
            f"{f.required_snr_db:.2f}",
            f"{f.distance_m:.3f}",
            f"{f.dispatch_snr_db:.2f}",
            f"{f.dispatch_margin_db:.2f}",
            str(f.mcs),
            "yes" if f.served else "[red]NO[/red]",
        )
    console.print(t)
    for w in placement.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")


def cmd_solve(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ..placement import solve
    from ..scenario import PlacementStatus

    scenario = _load_scenario(args.scenario)
    gateways = scenario.gateways if args.gateways is None else args.gateways
    if gateways > 1 and args.method != "exact":
        where = "--gateways" if args.gateways is not None else f"{args.scenario}: gateways"
        raise _BadInput(f"{where} {gateways}: only --method exact places several FGWs")
    placement = solve(scenario, method=args.method, gateways=args.gateways)
    if args.json:
        sys.stdout.write(placement.model_dump_json(indent=2) + "\n")
    else:
        _print_placement(placement, Console())
    return {
        PlacementStatus.OPTIMAL: EXIT_OK,
        PlacementStatus.INFEASIBLE: EXIT_INFEASIBLE,
        PlacementStatus.DEMAND_EXCEEDS_CAPACITY: EXIT_OVER_CAPACITY,
        PlacementStatus.SOLVER_FAILED: EXIT_SOLVER_FAILED,
    }[placement.status]


def _bench_progress(args: argparse.Namespace, console: Any) -> Any:
    """The benches' progress bars on ``console`` (off with ``--no-progress``)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description:<22}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=args.no_progress,
    )


def cmd_bench(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from ..benchmarks.placement import run_bench, write_csv, write_markdown, write_plot

    console = Console(stderr=True)
    if args.gateways or args.end_to_end:
        _bench_gateways_and_end_to_end(args, console)
        if args.no_methods:
            return EXIT_OK
    methods = list(dict.fromkeys(["exact", *args.methods]))
    total = len(args.sizes) * len(methods) * args.networks
    with _bench_progress(args, console) as prog:
        task = prog.add_task("bench", total=total)
        rows = run_bench(
            sizes=args.sizes,
            methods=methods,
            networks=args.networks,
            seed=args.seed,
            min_separation_m=args.min_separation_m,
            max_seconds=args.max_seconds,
            min_time_s=args.min_time_s,
            progress=lambda label, k: prog.update(task, advance=k, description=label),
        )
    out = Path(args.out)
    write_csv(rows, out / "bench.csv")
    write_markdown(rows, out / "bench.md")
    plot_note = ""
    if not args.no_plot:
        try:
            write_plot(rows, out / "bench.png")
        except ImportError:
            plot_note = " (no plot: install the 'bench' extra for matplotlib)"
    t = Table(
        title=f"fgwp-mav bench: {args.networks} networks per N, seed {args.seed}, "
        f"min separation {args.min_separation_m:g} m"
    )
    for col in (
        "method",
        "N",
        "median ms",
        "95% CI ms",
        "x exact",
        "peak KiB",
        "x exact mem",
        "dP median dB",
        "dP range dB",
        "ok",
        "sep.",
        "note",
    ):
        t.add_column(col, justify="right")
    for r in rows:
        if r.note.startswith("skipped"):
            t.add_row(r.method, str(r.n), *["-"] * 9, r.note)
            continue
        t.add_row(
            r.method,
            str(r.n),
            f"{r.median_ms:.4g}",
            f"{r.ci_low_ms:.3g}-{r.ci_high_ms:.3g}",
            f"{r.time_ratio:.3g}",
            f"{r.peak_mem_kib:.4g}",
            f"{r.mem_ratio:.3g}",
            f"{r.dp_median_db:+.2e}",
            f"{r.dp_min_db:+.2g}..{r.dp_max_db:+.2g}",
            f"{r.optimal}/{r.networks}",
            str(r.separation_binding) if r.method == "exact" else "",
            r.note,
        )
    Console(width=max(Console().width, 150)).print(t)
    written = [out / "bench.csv", out / "bench.md"] + (
        [] if args.no_plot or plot_note else [out / "bench.png"]
    )
    console.print("wrote " + ", ".join(str(p) for p in written) + plot_note)
    return EXIT_OK


def _bench_gateways_and_end_to_end(args: argparse.Namespace, console) -> None:
    """The multi-gateway and solve()-end-to-end tables of ``fgwp-mav bench`` (bench_multi)."""
    from ..benchmarks.multi import run_end_to_end, run_multi_bench, write_multi

    gateways = args.gateways or []
    total = len(gateways) * len(args.gateway_sizes) * args.networks + (
        args.networks + 9 if args.end_to_end else 0
    )
    with _bench_progress(args, console) as prog:
        task = prog.add_task("bench", total=total)

        def step(label: str, k: int) -> None:
            prog.update(task, advance=k, description=label)

        multi = (
            run_multi_bench(
                gateways,
                args.gateway_sizes,
                args.networks,
                args.seed,
                min_separation_m=args.min_separation_m,
                progress=step,
            )
            if gateways
            else []
        )
        e2e = (
            run_end_to_end(args.seed, networks=args.networks, progress=step)
            if args.end_to_end
            else []
        )
    written = write_multi(multi, e2e, Path(args.out))
    console.print(Path(written[-1]).read_text())
    console.print("wrote " + ", ".join(str(p) for p in written))


def register(sub: argparse._SubParsersAction) -> None:
    """Add `solve` and `bench`."""
    from ..benchmarks.placement import PAPER_SIZES, SCALE_SIZES
    from ..placement import METHODS

    s = sub.add_parser(
        "solve",
        help="place the FGW for a scenario JSON file",
        description=(
            "Exit codes: 0 optimal, 1 bad input, 2 infeasible (p_max not enough), "
            "3 demand exceeds capacity, 4 a baseline solver failed."
        ),
    )
    s.add_argument("scenario", help="Scenario JSON file ('-' for standard input)")
    s.add_argument("--method", choices=list(METHODS), default="exact")
    s.add_argument("--json", action="store_true", help="print the Placement as JSON")
    s.add_argument(
        "--gateways",
        type=_positive_int,
        default=None,
        help="number of FGWs (overrides the scenario's 'gateways')",
    )
    s.set_defaults(func=cmd_solve)

    b = sub.add_parser(
        "bench", help="the paper's computational evaluation, all methods side by side"
    )
    b.add_argument(
        "--sizes",
        type=_int_list,
        default=list(PAPER_SIZES + SCALE_SIZES),
        help="comma-separated N values (default: 2,4,6,8,10,15,20,100,1000,10000)",
    )
    b.add_argument(
        "--methods",
        type=_method_list_of(list(METHODS)),
        default=list(METHODS),
        help="comma-separated methods (exact is always run: it is the reference)",
    )
    b.add_argument(
        "--networks", type=_positive_int, default=10, help="random networks per N (default 10)"
    )
    b.add_argument("--seed", type=int, default=2024)
    b.add_argument("--min-separation-m", type=float, default=1.0)
    b.add_argument(
        "--max-seconds",
        type=float,
        default=60.0,
        help="skip a baseline at a size whose estimated run exceeds this (default 60)",
    )
    b.add_argument(
        "--min-time-s",
        type=float,
        default=0.2,
        help="time each exact solve by repeating it for at least this long",
    )
    b.add_argument(
        "--out", default="bench-out", help="folder for bench.csv, bench.md and bench.png"
    )
    b.add_argument("--no-plot", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.add_argument(
        "--gateways",
        type=_int_list,
        default=None,
        help="also bench K FGWs, e.g. 2,3 (bench-multi.md): time, gap, power saved vs K = 1",
    )
    b.add_argument(
        "--gateway-sizes",
        type=_int_list,
        default=[10, 20, 50, 100],
        help="N values of the multi-gateway bench (default 10,20,50,100)",
    )
    b.add_argument(
        "--end-to-end",
        action="store_true",
        help="also time solve() end to end against the core and SLSQP, and N = 10 000 "
        "(bench-multi.md)",
    )
    b.add_argument(
        "--no-methods",
        action="store_true",
        help="with --gateways / --end-to-end: skip the per-method table",
    )
    b.set_defaults(func=cmd_bench)
