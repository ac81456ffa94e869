"""`fgwp-mav evaluate` and `evaluate-link`: the network evaluation in ns-3."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from .common import (
    EXIT_OK,
    EXIT_RUNS_FAILED,
    _BadInput,
    _int_list,
    _load_json_model,
    _load_scenario,
    _method_list_of,
    _positive_int,
)


def _sigterm_as_interrupt(signum, frame) -> None:
    # SIGTERM ends a sweep like Ctrl-C: the workers are stopped and finished runs stay in the store
    raise KeyboardInterrupt


def _load_given_placement(path: str):
    from ..evaluate.sweep import GivenPlacement

    return _load_json_model(path, GivenPlacement)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from ..evaluate import report
    from ..evaluate.netsim import NetworkSetup
    from ..evaluate.sweep import (
        EvaluationError,
        NetworkCase,
        RunStore,
        Settings,
        bench_cases,
        plan_runs,
        run_evaluation,
    )

    console = Console(stderr=True)
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    try:
        setup = NetworkSetup(
            packet_size_bytes=args.packet_size,
            duration_s=args.duration_s,
            rng_seed=args.rng_seed,
            implementation_loss_db=args.implementation_loss_db,
        )
        settings = Settings(
            seed=args.seed, load=args.load, min_separation_m=args.min_separation_m, setup=setup
        )
    except (ValueError, EvaluationError) as e:
        raise _BadInput(str(e)) from None
    if args.scenario:
        cases = [NetworkCase(Path(f).stem, _load_scenario(f)) for f in args.scenario]
        names = [c.name for c in cases]
        if len(set(names)) != len(names):
            raise _BadInput("two --scenario files share a name; rename one")
    else:
        cases = bench_cases(args.sizes, args.networks, args.seed, args.min_separation_m)
    given = {}
    for item in args.placement or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise _BadInput(f"--placement {item!r}: write NAME=FILE")
        if not args.scenario or len(args.scenario) != 1:
            raise _BadInput("--placement needs exactly one --scenario (the network it places)")
        given[name] = _load_given_placement(path)
    runs = list(range(1, args.runs + 1))
    out = Path(args.out)
    try:
        planned = plan_runs(cases, args.methods, runs, settings, given)
        store = RunStore(out, settings, restart=args.restart, read_only=args.report_only)
    except EvaluationError as e:
        raise _BadInput(str(e)) from None
    if store.unreadable_lines:
        console.print(
            f"[yellow]warning[/yellow]: {store.unreadable_lines} unreadable lines in {store.path} "
            "were skipped (left in the file); their runs are simulated again"
        )
    if args.report_only:
        records = [store.records[p.key] for p in planned if store.done(p)]
        console.print(f"{len(records)} of {len(planned)} runs are in {store.path}")
        outcome = None
    else:
        label = "evaluate" if not args.dask else f"evaluate on {args.dask}"
        with Progress(
            TextColumn("{task.description:<34}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=args.no_progress,
        ) as prog:
            task = prog.add_task(label, total=len(planned))

            def progress(done: int, total: int, what: str) -> None:
                prog.update(task, completed=done, description=what[:34])

            try:
                outcome = run_evaluation(
                    planned, store, workers=args.workers, dask_address=args.dask, progress=progress
                )
            except EvaluationError as e:
                raise _BadInput(str(e)) from None
            finally:
                store.close()
        records = outcome.records
        console.print(
            f"{outcome.ran} runs simulated, {outcome.reused} kept from {store.path}, "
            f"{len(outcome.failed)} failed"
        )
        for key, why in outcome.failed[:10]:
            console.print(f"[red]failed[/red] {key[0]} {key[1]} run {key[2]}: {why}")
    if not records:
        console.print("no finished runs to report")
        return EXIT_RUNS_FAILED if outcome and outcome.failed else EXIT_OK
    title = (
        f"fgwp-mav evaluate: load {settings.load:g}, {setup.duration_s:g} s, "
        f"{len({r['run'] for r in records})} runs"
        + (
            f", implementation loss {setup.implementation_loss_db:g} dB"
            if setup.implementation_loss_db
            else ""
        )
    )
    rows = report.summarize(records)
    report.write_runs_csv(records, out / "runs.csv")
    report.write_flows_csv(records, out / "flows.csv")
    report.write_summary(rows, out / "summary.csv", out / "summary.md", title)
    written = [out / "runs.csv", out / "flows.csv", out / "summary.csv", out / "summary.md"]
    if not args.no_plot:
        try:
            written += report.write_plots(records, out, title)
        except ImportError:
            console.print("no plots: install the 'bench' extra for matplotlib")
    Console(width=max(Console().width, 150)).print(report.summary_table(rows, title))
    console.print("wrote " + ", ".join(str(p) for p in written))
    return EXIT_RUNS_FAILED if outcome and outcome.failed else EXIT_OK


def cmd_evaluate_link(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from ..evaluate.netsim import NetworkSetup, link_curve
    from ..radio import MCS_TABLES

    try:
        setup = NetworkSetup(
            mcs_table=args.mcs_table,
            duration_s=args.duration_s,
            implementation_loss_db=args.implementation_loss_db,
        )
    except ValueError as e:
        raise _BadInput(str(e)) from None
    lo, hi = args.snr_range
    table = MCS_TABLES[args.mcs_table]
    snrs = [lo + i for i in range(int(hi - lo) + 1)]
    curve = link_curve(snrs, setup)
    t = Table(
        title=f"one saturated FAP in ns-3 ({args.mcs_table}, implementation loss "
        f"{args.implementation_loss_db:g} dB) beside the {table.name} MCS table"
    )
    for c in ("SNR dB", "table MCS", "table PHY Mbit/s", "ns-3 UDP Mbit/s"):
        t.add_column(c, justify="right")
    rows = []
    for snr, thr in curve:
        mcs = int(table.mcs_for_snr(snr))
        phy = table.phy_rate_for_snr_bps(snr) / 1e6
        rows.append((snr, mcs, phy, thr / 1e6))
        t.add_row(f"{snr:g}", str(mcs) if mcs >= 0 else "-", f"{phy:g}", f"{thr / 1e6:.1f}")
    Console().print(t)
    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["snr_db", "table_mcs", "table_phy_mbps", "ns3_udp_mbps"])
            w.writerows([(f"{a:g}", b, f"{c:g}", f"{d:.3f}") for a, b, c, d in rows])
    return EXIT_OK


def _snr_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write LOW:HIGH in dB, e.g. 2:42") from None
    if not lo <= hi or hi - lo > 200:
        raise argparse.ArgumentTypeError(
            f"{text!r}: LOW must not exceed HIGH (at most 200 dB apart)"
        )
    return lo, hi


def register(sub: argparse._SubParsersAction) -> None:
    """Add `evaluate` and `evaluate-link`."""
    from ..evaluate.sweep import ALL_METHODS, GATEWAY_METHODS
    from ..radio import MCS_TABLES

    ev = sub.add_parser(
        "evaluate",
        help="the paper's network evaluation in ns-3: throughput and delay per method",
        description=(
            "Simulate every placement method's network in ns-3 (802.11ac, 160 MHz, Friis, "
            "IdealWifiManager, UDP Poisson traffic from each FAP to the FGW at its demand) and "
            "compare throughput, delay and power. Needs the evaluate extra. Finished runs are kept "
            "in OUT/runs.jsonl: run the same command again to resume. Exit codes: 0 done, 1 bad "
            "input, 5 some runs failed (re-run to retry them)."
        ),
    )
    ev.add_argument(
        "--sizes",
        type=_int_list,
        default=[2, 4, 6, 8, 10, 15, 20],
        help="comma-separated N values of the bench networks (default: 2,4,6,8,10,15,20)",
    )
    ev.add_argument(
        "--networks", type=_positive_int, default=10, help="random networks per N (default 10)"
    )
    ev.add_argument(
        "--scenario",
        action="append",
        metavar="FILE",
        help="evaluate this Scenario JSON instead of the bench networks (repeatable)",
    )
    ev.add_argument(
        "--placement",
        action="append",
        metavar="NAME=FILE",
        help="also evaluate a placement made elsewhere (Placement JSON, or position and "
        "tx_power_dbm) for the one --scenario (repeatable)",
    )
    ev.add_argument(
        "--methods",
        type=_method_list_of(ALL_METHODS, allow_all=True, more=list(GATEWAY_METHODS)),
        default="all",
        help="comma-separated: exact, slsqp, gwp, centroid_pmax, centroid_exact_power (default "
        "all); exact_k2, exact_k3: two or three FGWs placed exactly, each a sink",
    )
    ev.add_argument(
        "--runs",
        type=_positive_int,
        default=20,
        help="ns-3 runs per network and method: RngRun 1..RUNS (default 20)",
    )
    ev.add_argument(
        "--rng-seed", type=int, default=20, help="ns-3 RngSeed (default 20, as in the paper)"
    )
    ev.add_argument(
        "--seed", type=int, default=2024, help="seed of the bench networks (default 2024)"
    )
    ev.add_argument(
        "--load",
        type=float,
        default=0.5,
        help="an SNR-only FAP offers LOAD x the fair share of its MCS, R/N (default 0.5)",
    )
    ev.add_argument(
        "--duration-s",
        type=float,
        default=5.0,
        help="traffic time per run in simulated s (default 5)",
    )
    ev.add_argument(
        "--packet-size", type=int, default=1400, help="UDP payload bytes (default 1400)"
    )
    ev.add_argument(
        "--implementation-loss-db",
        type=float,
        default=0.0,
        help="dB the receivers lose beyond ns-3's ideal decoder (default 0, as in the paper; "
        "about 10 lines ns-3's MCS thresholds up with the placement's MCS table)",
    )
    ev.add_argument("--min-separation-m", type=float, default=1.0)
    ev.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="local worker processes (default: one per core; each holds ns-3, about 700 MB)",
    )
    ev.add_argument(
        "--dask", metavar="ADDRESS", help="run on this Dask scheduler (tcp://host:8786) instead"
    )
    ev.add_argument(
        "--out", default="evaluate-out", help="folder for runs.jsonl, CSVs, summary and plots"
    )
    ev.add_argument(
        "--restart", action="store_true", help="discard the runs kept in OUT and start over"
    )
    ev.add_argument(
        "--report-only", action="store_true", help="rebuild the outputs from OUT without running"
    )
    ev.add_argument("--no-plot", action="store_true")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(func=cmd_evaluate)

    el = sub.add_parser(
        "evaluate-link",
        help="ns-3's throughput at each SNR beside the MCS table (one saturated FAP)",
    )
    el.add_argument(
        "--snr-range",
        type=_snr_range,
        default=(2.0, 42.0),
        help="LOW:HIGH dB in 1 dB steps (default 2:42)",
    )
    el.add_argument("--mcs-table", choices=list(MCS_TABLES), default="vht160")
    el.add_argument("--implementation-loss-db", type=float, default=0.0)
    el.add_argument(
        "--duration-s",
        type=float,
        default=0.15,
        help="saturated traffic time per SNR (default 0.15)",
    )
    el.add_argument("--csv", help="also write the curve to this CSV file")
    el.set_defaults(func=cmd_evaluate_link)
