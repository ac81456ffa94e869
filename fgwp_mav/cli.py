"""The `fgwp-mav` command."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Sequence

from pydantic import ValidationError

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_INFEASIBLE = 2
EXIT_OVER_CAPACITY = 3
EXIT_SOLVER_FAILED = 4
EXIT_RUNS_FAILED = 5
EXIT_REPLAY_DIFFERS = 6


def _validation_line(err: ValidationError) -> str:
    """One line naming the first offending field (and how many more there are)."""
    errors = err.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
    msg = first["msg"].removeprefix("Value error, ")
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc}: {msg}{more}"


def _load_json_model(path: str, model):
    """Read ``path`` ('-': standard input) as JSON into the pydantic ``model``; one-line errors."""
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as e:
        raise _BadInput(f"{path}: {e.strerror or e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise _BadInput(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise _BadInput(f"{path}: {_validation_line(e)}") from None


def _load_scenario(path: str):
    from .scenario import Scenario

    return _load_json_model(path, Scenario)


class _BadInput(Exception):
    pass


def _print_placement(placement, console) -> None:
    from rich.table import Table

    x, y, z = placement.position
    many = len(placement.positions) > 1
    console.print(
        f"[bold]{placement.status}[/bold]  {'FGW 0' if many else 'FGW'} at x={x:.3f} y={y:.3f} z={z:.3f} m  "
        f"P_T={placement.tx_power_dbm:.4f} dBm (dispatch {placement.dispatch_tx_power_dbm:g} dBm)"
    )
    if many:
        for k, ((gx, gy, gz), need) in enumerate(zip(placement.positions, placement.gateway_tx_power_dbm)):
            console.print(f"FGW {k} at x={gx:.3f} y={gy:.3f} z={gz:.3f} m, its cell needs {need:.4f} dBm")
    console.print(
        f"method {placement.method}, {placement.diagnostics.solve_time_s * 1e3:.3f} ms, "
        f"{placement.diagnostics.message}"
    )
    t = Table(show_edge=False)
    for col in ("FAP",) + (("FGW",) if many else ()) + ("Mbit/s", "need dB", "dist m", "SNR dB", "margin", "MCS", "served"):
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

    from .placement import solve
    from .scenario import PlacementStatus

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


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _int_list(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError("sizes must be positive integers")
    return vals


def _method_list_of(choices, allow_all: bool = False, more=()):
    """An argparse type: comma-separated names from ``choices`` (and ``all`` if allowed: every one
    of ``choices``) or from ``more`` (only by name), deduplicated."""
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if allow_all and items == ["all"]:
            return list(choices)
        choices_all = [*choices, *more]
        bad = [t for t in items if t not in choices_all]
        if bad or not items:
            or_all = " or all" if allow_all else ""
            raise argparse.ArgumentTypeError(
                f"unknown method {bad[0] if bad else text!r}; choose from {', '.join(choices_all)}{or_all}")
        return list(dict.fromkeys(items))

    return parse


def cmd_bench(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from .bench import run_bench, write_csv, write_markdown, write_plot

    console = Console(stderr=True)
    if args.gateways or args.end_to_end:
        _bench_gateways_and_end_to_end(args, console)
        if args.no_methods:
            return EXIT_OK
    methods = list(dict.fromkeys(["exact", *args.methods]))
    total = len(args.sizes) * len(methods) * args.networks
    with Progress(TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, disable=args.no_progress) as prog:
        task = prog.add_task("bench", total=total)
        rows = run_bench(
            sizes=args.sizes, methods=methods, networks=args.networks, seed=args.seed,
            min_separation_m=args.min_separation_m, max_seconds=args.max_seconds,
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
    t = Table(title=f"fgwp-mav bench: {args.networks} networks per N, seed {args.seed}, "
                    f"min separation {args.min_separation_m:g} m")
    for col in ("method", "N", "median ms", "95% CI ms", "x exact", "peak KiB", "x exact mem",
                "dP median dB", "dP range dB", "ok", "sep.", "note"):
        t.add_column(col, justify="right")
    for r in rows:
        if r.note.startswith("skipped"):
            t.add_row(r.method, str(r.n), *["-"] * 9, r.note)
            continue
        t.add_row(
            r.method, str(r.n), f"{r.median_ms:.4g}", f"{r.ci_low_ms:.3g}-{r.ci_high_ms:.3g}",
            f"{r.time_ratio:.3g}", f"{r.peak_mem_kib:.4g}", f"{r.mem_ratio:.3g}",
            f"{r.dp_median_db:+.2e}", f"{r.dp_min_db:+.2g}..{r.dp_max_db:+.2g}", f"{r.optimal}/{r.networks}",
            str(r.separation_binding) if r.method == "exact" else "", r.note,
        )
    Console(width=max(Console().width, 150)).print(t)
    written = [out / "bench.csv", out / "bench.md"] + ([] if args.no_plot or plot_note else [out / "bench.png"])
    console.print("wrote " + ", ".join(str(p) for p in written) + plot_note)
    return EXIT_OK


def _bench_gateways_and_end_to_end(args: argparse.Namespace, console) -> None:
    """The multi-gateway and solve()-end-to-end tables of ``fgwp-mav bench`` (bench_multi)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .bench_multi import run_end_to_end, run_multi_bench, write_multi

    gateways = args.gateways or []
    total = len(gateways) * len(args.gateway_sizes) * args.networks + (
        args.networks + 9 if args.end_to_end else 0)
    with Progress(TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, disable=args.no_progress) as prog:
        task = prog.add_task("bench", total=total)
        step = lambda label, k: prog.update(task, advance=k, description=label)  # noqa: E731
        multi = run_multi_bench(gateways, args.gateway_sizes, args.networks, args.seed,
                                min_separation_m=args.min_separation_m, progress=step) if gateways else []
        e2e = run_end_to_end(args.seed, networks=args.networks, progress=step) if args.end_to_end else []
    written = write_multi(multi, e2e, Path(args.out))
    console.print(Path(written[-1]).read_text())
    console.print("wrote " + ", ".join(str(p) for p in written))


def cmd_bench_fleet(args: argparse.Namespace) -> int:
    from rich.console import Console

    from fleet.bench import markdown, run_fleet_bench, write_fleet_bench

    if args.vehicles < 1 or args.vehicles > 250:
        raise _BadInput("--vehicles must be in 1..250 (MAVLink system ids)")
    if args.seconds <= 0 or args.rate_hz <= 0:
        raise _BadInput("--seconds and --rate-hz must be positive")
    console = Console(stderr=True)
    if args.links:  # the receive path over each transport, as ratios to the bare decoder
        from dataclasses import asdict

        from fleet import bench_links

        console.print(f"fgwp-mav bench-fleet --links: {args.vehicles} vehicles, {args.seconds:g} s per case ...")
        lres = bench_links.run_links_bench(args.vehicles, args.seconds)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench-links.json").write_text(json.dumps(asdict(lres), indent=2) + "\n")
        (out / "bench-links.md").write_text(bench_links.markdown(lres))
        print(bench_links.markdown(lres))
        return EXIT_OK
    console.print(f"fgwp-mav bench-fleet: {args.vehicles} vehicles, {args.seconds:g} s per phase ...")
    res = run_fleet_bench(args.vehicles, args.seconds, args.rate_hz)
    written = write_fleet_bench(res, Path(args.out))
    print(markdown(res))
    console.print("wrote " + ", ".join(str(p) for p in written))
    return EXIT_OK


def _service_config(path: str | None):
    import logging

    from .service.config import ConfigError, load_config

    try:
        cfg = load_config(path)
    except ConfigError as e:
        raise _BadInput(str(e)) from None
    except ValueError as e:  # e.g. an endpoint string
        raise _BadInput(str(e).splitlines()[0]) from None
    fmt = ('{"t":"%(asctime)s","level":"%(levelname)s","logger":"%(name)s","msg":"%(message)s"}'
           if cfg.log.format == "json" else "%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.basicConfig(level=cfg.log.level.upper(), format=fmt)
    return cfg


def cmd_daemon(args: argparse.Namespace) -> int:
    import asyncio

    from .service.daemon import run_daemon
    from .service.locate import config_path
    from .service.startup import StartupError

    cfg = _service_config(config_path(args.config))
    try:
        return asyncio.run(run_daemon(cfg, live=not args.no_live and sys.stdout.isatty()))
    except StartupError as e:
        raise _BadInput(str(e)) from None
    except OSError as e:
        raise _BadInput(f"cannot open {cfg.mavlink.listen}: {e}") from None


def cmd_dispatch(args: argparse.Namespace) -> int:
    import asyncio
    import json as _json

    from rich.console import Console

    from .service.locate import config_path
    from .service.oneshot import dispatch_once, summary_table

    cfg = _service_config(config_path(args.config))
    if args.timeout <= 0:
        raise _BadInput("--timeout must be positive")
    try:
        res = asyncio.run(dispatch_once(cfg, args.timeout, args.wait_arrival))
    except OSError as e:
        raise _BadInput(f"cannot open {cfg.mavlink.listen}: {e}") from None
    if args.json:
        print(_json.dumps({"exit_code": res.exit_code, "reason": res.reason, **res.summary}, default=str))
    else:
        Console(width=max(Console().width, 120)).print(summary_table(res))
    if res.exit_code:
        print(f"fgwp-mav dispatch: {res.reason}", file=sys.stderr)
    return res.exit_code


def cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from .service.demo import print_summary, run_demo

    web = None if args.web == "off" else args.web
    if (args.config is None) != (args.sim_config is None):
        print("fgwp-mav demo: --config and --sim-config go together", file=sys.stderr)
        return 1
    summary = asyncio.run(run_demo(args.duration_s, args.speed, Path(args.out), live=sys.stdout.isatty(),
                                   web_listen=web, config=args.config and Path(args.config),
                                   sim_config=args.sim_config and Path(args.sim_config)))
    print_summary(summary)
    return 0 if all(summary["served"].values()) else 2


def cmd_bench_service(args: argparse.Namespace) -> int:
    from .service.bench import markdown, run_service_bench, write

    if args.repeats < 4 or args.seconds <= 0 or not 2 <= args.small <= 250 or not 2 <= args.big <= 250:
        raise _BadInput("--repeats >= 4, --seconds > 0, --small and --big in 2..250")
    res = run_service_bench(args.repeats, args.seconds, args.small, args.big)
    written = write(res, Path(args.out))
    print(markdown(res))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return EXIT_OK if not res.notes else 4


def cmd_bench_soak(args: argparse.Namespace) -> int:
    import asyncio

    from .service.soak import markdown, run_soak, write

    seconds = args.seconds if args.seconds is not None else args.minutes * 60.0
    if seconds < 20 or not 1 <= args.faps <= 250:
        raise _BadInput("--minutes/--seconds: at least 20 s; --faps in 1..250")
    res = asyncio.run(run_soak(args.faps, seconds, Path(args.out), seed=args.seed, progress=True))
    written = write(res, Path(args.out))
    print(markdown(res))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    ok = (res["links"]["below_snr_outside_windows"] == 0 and res["daemon"]["final_exit"] == 0
          and res["decision_log"]["torn_or_unparsable"] == 0)
    return EXIT_OK if ok else 4


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from sim.bench import markdown, run_sim_bench, write

    cases = []
    for item in args.cases.split(","):
        try:
            n, speed, rates = item.split(":")
            cases.append((int(n), float(speed), rates))
            if rates not in ("full", "reduced") or not 1 <= int(n) <= 5000 or float(speed) <= 0:
                raise ValueError
        except ValueError:
            raise _BadInput(f"--cases {item!r}: expected VEHICLES:SPEED:full|reduced") from None
    rows = run_sim_bench(cases, args.seconds)
    written = write(rows, Path(args.out))
    print(markdown(rows))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return EXIT_OK


def cmd_sim(args: argparse.Namespace) -> int:
    from sim.config import SimConfigError
    from sim.runner import main as sim_main

    try:
        return sim_main(args)
    except SimConfigError as e:
        raise _BadInput(str(e)) from None
    except OSError as e:  # e.g. a fixed port already in use
        raise _BadInput(f"cannot open the vehicles' sockets: {e}") from None


def cmd_replay(args: argparse.Namespace) -> int:
    from .service.replay import ReplayError, plan_json, plan_line, read_recorded_decisions, replay, summary_json, summary_line

    cfg = _service_config(args.config)
    if cfg.log.level != "debug":  # the replayed registry's "appeared"/"lost" lines are not news
        import logging

        logging.getLogger("fleet").setLevel(logging.WARNING)
    if args.speed is not None and args.speed <= 0:
        raise _BadInput("--speed must be positive")
    try:
        decisions = read_recorded_decisions(args.decisions) if args.decisions else None
        out = (lambda rp: print(json.dumps(plan_json(rp), default=str), flush=True)) if args.json else \
            (lambda rp: print(plan_line(rp), flush=True))
        res = replay(cfg, args.tlog, decisions, method=args.method, speed=None if args.fast else (args.speed or 1.0),
                     on_plan=out)
    except ReplayError as e:
        raise _BadInput(str(e)) from None
    print(json.dumps({"summary": summary_json(res, args.method)}) if args.json else summary_line(res, args.method))
    return EXIT_REPLAY_DIFFERS if res.compared > res.matching else EXIT_OK


def _sigterm_as_interrupt(signum, frame) -> None:
    # SIGTERM ends a sweep like Ctrl-C: the workers are stopped and finished runs stay in the store
    raise KeyboardInterrupt


def _load_given_placement(path: str):
    from .evaluate.sweep import GivenPlacement

    return _load_json_model(path, GivenPlacement)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .evaluate import report
    from .evaluate.netsim import NetworkSetup
    from .evaluate.sweep import EvaluationError, RunStore, Settings, bench_cases, plan_runs, run_evaluation, NetworkCase

    console = Console(stderr=True)
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    try:
        setup = NetworkSetup(packet_size_bytes=args.packet_size, duration_s=args.duration_s, rng_seed=args.rng_seed,
                             implementation_loss_db=args.implementation_loss_db)
        settings = Settings(seed=args.seed, load=args.load, min_separation_m=args.min_separation_m, setup=setup)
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
        console.print(f"[yellow]warning[/yellow]: {store.unreadable_lines} unreadable lines in {store.path} "
                      "were skipped (left in the file); their runs are simulated again")
    if args.report_only:
        records = [store.records[p.key] for p in planned if store.done(p)]
        console.print(f"{len(records)} of {len(planned)} runs are in {store.path}")
        outcome = None
    else:
        label = "evaluate" if not args.dask else f"evaluate on {args.dask}"
        with Progress(TextColumn("{task.description:<34}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TimeRemainingColumn(), console=console, disable=args.no_progress) as prog:
            task = prog.add_task(label, total=len(planned))

            def progress(done: int, total: int, what: str) -> None:
                prog.update(task, completed=done, description=what[:34])

            try:
                outcome = run_evaluation(planned, store, workers=args.workers, dask_address=args.dask, progress=progress)
            except EvaluationError as e:
                raise _BadInput(str(e)) from None
            finally:
                store.close()
        records = outcome.records
        console.print(f"{outcome.ran} runs simulated, {outcome.reused} kept from {store.path}, "
                      f"{len(outcome.failed)} failed")
        for key, why in outcome.failed[:10]:
            console.print(f"[red]failed[/red] {key[0]} {key[1]} run {key[2]}: {why}")
    if not records:
        console.print("no finished runs to report")
        return EXIT_RUNS_FAILED if outcome and outcome.failed else EXIT_OK
    title = (f"fgwp-mav evaluate: load {settings.load:g}, {setup.duration_s:g} s, "
             f"{len({r['run'] for r in records})} runs"
             + (f", implementation loss {setup.implementation_loss_db:g} dB" if setup.implementation_loss_db else ""))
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

    from .evaluate.netsim import NetworkSetup, link_curve
    from .radio import MCS_TABLES

    try:
        setup = NetworkSetup(mcs_table=args.mcs_table, duration_s=args.duration_s,
                             implementation_loss_db=args.implementation_loss_db)
    except ValueError as e:
        raise _BadInput(str(e)) from None
    lo, hi = args.snr_range
    table = MCS_TABLES[args.mcs_table]
    snrs = [lo + i for i in range(int(hi - lo) + 1)]
    curve = link_curve(snrs, setup)
    t = Table(title=f"one saturated FAP in ns-3 ({args.mcs_table}, implementation loss {args.implementation_loss_db:g} dB) "
                    f"beside the {table.name} MCS table")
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
        raise argparse.ArgumentTypeError(f"{text!r}: LOW must not exceed HIGH (at most 200 dB apart)")
    return lo, hi


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .bench import PAPER_SIZES, SCALE_SIZES
    from .evaluate.sweep import ALL_METHODS, GATEWAY_METHODS
    from .placement import METHODS

    p = argparse.ArgumentParser(prog="fgwp-mav", description="Flying-gateway placement (F-GWP) for flying networks.")
    p.add_argument("--version", action="version", version=f"fgwp-mav {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("solve", help="place the FGW for a scenario JSON file", description=(
        "Exit codes: 0 optimal, 1 bad input, 2 infeasible (p_max not enough), "
        "3 demand exceeds capacity, 4 a baseline solver failed."))
    s.add_argument("scenario", help="Scenario JSON file ('-' for standard input)")
    s.add_argument("--method", choices=["exact", "slsqp", "gwp"], default="exact")
    s.add_argument("--json", action="store_true", help="print the Placement as JSON")
    s.add_argument("--gateways", type=_positive_int, default=None,
                   help="number of FGWs (overrides the scenario's 'gateways')")
    s.set_defaults(func=cmd_solve)

    b = sub.add_parser("bench", help="the paper's computational evaluation, all methods side by side")
    b.add_argument("--sizes", type=_int_list, default=list(PAPER_SIZES + SCALE_SIZES),
                   help="comma-separated N values (default: 2,4,6,8,10,15,20,100,1000,10000)")
    b.add_argument("--methods", type=_method_list_of(list(METHODS)), default=["exact", "slsqp", "gwp"],
                   help="comma-separated methods (exact is always run: it is the reference)")
    b.add_argument("--networks", type=int, default=10, help="random networks per N (default 10)")
    b.add_argument("--seed", type=int, default=2024)
    b.add_argument("--min-separation-m", type=float, default=1.0)
    b.add_argument("--max-seconds", type=float, default=60.0,
                   help="skip a baseline at a size whose estimated run exceeds this (default 60)")
    b.add_argument("--min-time-s", type=float, default=0.2,
                   help="time each exact solve by repeating it for at least this long")
    b.add_argument("--out", default="bench-out", help="folder for bench.csv, bench.md and bench.png")
    b.add_argument("--no-plot", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.add_argument("--gateways", type=_int_list, default=None,
                   help="also bench K FGWs, e.g. 2,3 (bench-multi.md): time, gap, power saved vs K = 1")
    b.add_argument("--gateway-sizes", type=_int_list, default=[10, 20, 50, 100],
                   help="N values of the multi-gateway bench (default 10,20,50,100)")
    b.add_argument("--end-to-end", action="store_true",
                   help="also time solve() end to end against the core and SLSQP, and N = 10 000 (bench-multi.md)")
    b.add_argument("--no-methods", action="store_true",
                   help="with --gateways / --end-to-end: skip the per-method table")
    b.set_defaults(func=cmd_bench)

    f = sub.add_parser("bench-fleet", help="the MAVLink fleet link: receive rate, setpoint CPU, param round trips")
    f.add_argument("--vehicles", type=int, default=100)
    f.add_argument("--seconds", type=float, default=3.0, help="length of the receive and setpoint phases")
    f.add_argument("--rate-hz", type=float, default=10.0, help="setpoint rate per vehicle")
    f.add_argument("--out", default="bench-out", help="folder for bench-fleet.json and bench-fleet.md")
    f.add_argument("--links", action="store_true",
                   help="instead: the receive path over udp, udp+forward, tcp and a pty (bench-links.json/.md)")
    f.set_defaults(func=cmd_bench_fleet)

    bsv = sub.add_parser("bench-service", help="the daemon: plan-to-wire latency, confirmations, CPU at 100 vehicles")
    bsv.add_argument("--repeats", type=int, default=200)
    bsv.add_argument("--seconds", type=float, default=10.0, help="length of the CPU measurement")
    bsv.add_argument("--small", type=int, default=20, help="vehicles for the latency figures")
    bsv.add_argument("--big", type=int, default=100, help="vehicles for the CPU figure")
    bsv.add_argument("--out", default="bench-out")
    bsv.set_defaults(func=cmd_bench_service)

    bs = sub.add_parser("bench-sim", help="the simulated fleet's CPU cost at scale")
    bs.add_argument("--cases", default="100:1:full,1000:10:reduced",
                    help="comma-separated VEHICLES:SPEED:full|reduced (default 100:1:full,1000:10:reduced)")
    bs.add_argument("--seconds", type=float, default=5.0, help="real seconds per case")
    bs.add_argument("--out", default="bench-out")
    bs.set_defaults(func=cmd_bench_sim)

    sk = sub.add_parser("bench-soak", help="the daemon against the simulated fleet under a fault schedule, measured",
                        description="Exit codes: 0 every check held, 1 bad arguments, 4 a link below its SNR outside "
                                    "the documented windows, a torn decision-log line, or the daemon's exit not 0.")
    sk.add_argument("--faps", type=int, default=100)
    sk.add_argument("--minutes", type=float, default=5.0)
    sk.add_argument("--seconds", type=float, help="the run's length in seconds (instead of --minutes)")
    sk.add_argument("--seed", type=int, default=1)
    sk.add_argument("--out", default="soak-out")
    sk.set_defaults(func=cmd_bench_soak)

    dmn = sub.add_parser("daemon", help="the edge daemon: telemetry -> F-GWP -> setpoints and TX power")
    dmn.add_argument("--config", help="TOML service configuration (default: $FGWP_CONFIG, else "
                     "/etc/fgwp-mav/config.toml if it exists, else the built-in demo fleet's)")
    dmn.add_argument("--no-live", action="store_true", help="no live status view (logs only)")
    dmn.set_defaults(func=cmd_daemon)

    dsp = sub.add_parser("dispatch", help="one shot: wait for the FAPs, plan, dispatch, confirm, exit", description=(
        "Exit codes: 0 all confirmed, 1 bad configuration, 2 plan infeasible / over capacity (p_max dispatched), "
        "3 FAPs or FGW not heard in time, 4 not everything confirmed, 6 operator override (the FGW was "
        "switched away from offboard while dispatch ran: it stopped at once and left the mode alone), "
        "7 the FGW not fit to fly (preflight: failsafe audit, fence, battery, landed; nothing sent)."))
    dsp.add_argument("--config", help="TOML service configuration (default: as for the daemon)")
    dsp.add_argument("--json", action="store_true")
    dsp.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the FAPs (default 10)")
    dsp.add_argument("--wait-arrival", action="store_true", help="also wait until the FGW is at its target")
    dsp.set_defaults(func=cmd_dispatch)

    dm = sub.add_parser("demo", help="the daemon against the built-in simulated fleet, live; summary and PNG")
    dm.add_argument("--duration-s", type=float, default=40.0)
    dm.add_argument("--speed", type=float, default=2.0, help="simulated seconds per real second")
    dm.add_argument("--out", default="demo-out")
    dm.add_argument("--web", default="127.0.0.1:8080", help="HOST:PORT of the operator's page while the demo "
                    "runs (another port if taken; 'off': none)")
    dm.add_argument("--config", default=None, help="a service config (e.g. configs/two-gateways.toml) instead "
                    "of the built-in demo's; with --sim-config")
    dm.add_argument("--sim-config", default=None, help="the sim fleet for --config (e.g. "
                    "configs/sim-two-gateways.toml)")
    dm.set_defaults(func=cmd_demo)

    rp = sub.add_parser("replay", help="re-plan a recorded run (tlog) offline, beside its decision log", description=(
        "Feed the fleet's frames of RUN.tlog through the registry and the planner (nothing is sent) and print the "
        "plans, each beside the decision the run recorded (with --decisions: planned at those instants). "
        "Exit codes: 0 done (all as recorded), 1 bad input, 6 some replayed plans differ from the recorded ones."))
    rp.add_argument("tlog", nargs="+", help="the run's .tlog file(s), in order (rotated files of one run)")
    rp.add_argument("--config", help="TOML service configuration to replay under (default: the built-in one)")
    rp.add_argument("--decisions", help="the run's decision log (JSONL): plan at its instants and compare")
    rp.add_argument("--method", choices=["exact", "slsqp", "gwp"], default="exact")
    pace = rp.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, help="recorded seconds per real second (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    rp.add_argument("--json", action="store_true", help="one JSON object per plan, then a summary")
    rp.set_defaults(func=cmd_replay)

    m = sub.add_parser("sim", help="run a simulated MAVLink fleet (FGW = system 1, FAPs = 2..N+1) until interrupted")
    m.add_argument("--config", help="TOML fleet description (faults, profiles; see configs/sim-fleet.toml)")
    m.add_argument("--faps", type=int, help="number of FAPs (0: a lone vehicle on the ground, for a MAVSDK client)")
    m.add_argument("--gcs", help="HOST:PORT[,HOST:PORT...] the vehicles send to (default 127.0.0.1:14550)")
    m.add_argument("--link", help="one link for the whole fleet instead of a UDP socket each: tcpin://HOST:PORT, "
                                  "tcpout://HOST:PORT, serial:///dev/DEVICE:BAUD (e.g. a pty)")
    m.add_argument("--flavour", choices=["px4", "ardupilot"])
    m.add_argument("--origin", help="LAT,LON,ALT of the venue origin (alt in metres AMSL)")
    m.add_argument("--scenario", help="Scenario JSON: FAPs hover at its positions with its demands")
    m.add_argument("--speed", type=float, help="simulated seconds per real second (default 1)")
    m.add_argument("--seed", type=int)
    m.add_argument("--duration-s", type=float, help="stop after this many real seconds")
    m.add_argument("--status-period-s", type=float, default=1.0)
    m.set_defaults(func=cmd_sim)

    ev = sub.add_parser("evaluate", help="the paper's network evaluation in ns-3: throughput and delay per method",
                        description=(
        "Simulate every placement method's network in ns-3 (802.11ac, 160 MHz, Friis, IdealWifiManager, "
        "UDP Poisson traffic from each FAP to the FGW at its demand) and compare throughput, delay and "
        "power. Needs the evaluate extra. Finished runs are kept in OUT/runs.jsonl: run the same command "
        "again to resume. Exit codes: 0 done, 1 bad input, 5 some runs failed (re-run to retry them)."))
    ev.add_argument("--sizes", type=_int_list, default=[2, 4, 6, 8, 10, 15, 20],
                    help="comma-separated N values of the bench networks (default: 2,4,6,8,10,15,20)")
    ev.add_argument("--networks", type=int, default=10, help="random networks per N (default 10)")
    ev.add_argument("--scenario", action="append", metavar="FILE",
                    help="evaluate this Scenario JSON instead of the bench networks (repeatable)")
    ev.add_argument("--placement", action="append", metavar="NAME=FILE",
                    help="also evaluate a placement made elsewhere (Placement JSON, or position and tx_power_dbm) "
                         "for the one --scenario (repeatable)")
    ev.add_argument("--methods", type=_method_list_of(ALL_METHODS, allow_all=True, more=list(GATEWAY_METHODS)),
                    default="all",
                    help="comma-separated: exact, slsqp, gwp, centroid_pmax, centroid_exact_power (default all); "
                         "exact_k2, exact_k3: two or three FGWs placed exactly, each a sink")
    ev.add_argument("--runs", type=int, default=20, help="ns-3 runs per network and method: RngRun 1..RUNS (default 20)")
    ev.add_argument("--rng-seed", type=int, default=20, help="ns-3 RngSeed (default 20, as in the paper)")
    ev.add_argument("--seed", type=int, default=2024, help="seed of the bench networks (default 2024)")
    ev.add_argument("--load", type=float, default=0.5,
                    help="an SNR-only FAP offers LOAD x the fair share of its MCS, R/N (default 0.5)")
    ev.add_argument("--duration-s", type=float, default=5.0, help="traffic time per run in simulated s (default 5)")
    ev.add_argument("--packet-size", type=int, default=1400, help="UDP payload bytes (default 1400)")
    ev.add_argument("--implementation-loss-db", type=float, default=0.0,
                    help="dB the receivers lose beyond ns-3's ideal decoder (default 0, as in the paper; "
                         "about 10 lines ns-3's MCS thresholds up with the placement's MCS table)")
    ev.add_argument("--min-separation-m", type=float, default=1.0)
    ev.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: one per core; each holds ns-3, about 700 MB)")
    ev.add_argument("--dask", metavar="ADDRESS", help="run on this Dask scheduler (tcp://host:8786) instead")
    ev.add_argument("--out", default="evaluate-out", help="folder for runs.jsonl, CSVs, summary and plots")
    ev.add_argument("--restart", action="store_true", help="discard the runs kept in OUT and start over")
    ev.add_argument("--report-only", action="store_true", help="rebuild the outputs from OUT without running")
    ev.add_argument("--no-plot", action="store_true")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(func=cmd_evaluate)

    el = sub.add_parser("evaluate-link", help="ns-3's throughput at each SNR beside the MCS table (one saturated FAP)")
    el.add_argument("--snr-range", type=_snr_range, default=(2.0, 42.0), help="LOW:HIGH dB in 1 dB steps (default 2:42)")
    el.add_argument("--mcs-table", choices=["vht160", "vht80", "vht40", "vht20"], default="vht160")
    el.add_argument("--implementation-loss-db", type=float, default=0.0)
    el.add_argument("--duration-s", type=float, default=0.15, help="saturated traffic time per SNR (default 0.15)")
    el.add_argument("--csv", help="also write the curve to this CSV file")
    el.set_defaults(func=cmd_evaluate_link)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "networks", 1) < 1:
        parser.error("--networks must be at least 1")
    if getattr(args, "runs", 1) < 1:
        parser.error("--runs must be at least 1")
    if getattr(args, "workers", None) is not None and args.workers < 1:
        parser.error("--workers must be at least 1")
    try:
        return int(args.func(args))
    except _BadInput as e:
        print(f"fgwp-mav {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
