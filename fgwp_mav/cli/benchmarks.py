"""`fgwp-mav bench-fleet`, `bench-service`, `bench-sim` and `bench-soak`: the measured benchmarks of
the link, the daemon, the sim and a soak."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .common import EXIT_OK, _BadInput


def cmd_bench_fleet(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ..benchmarks.fleet import markdown, run_fleet_bench, write_fleet_bench

    if args.vehicles < 1 or args.vehicles > 250:
        raise _BadInput("--vehicles must be in 1..250 (MAVLink system ids)")
    if args.seconds <= 0 or args.rate_hz <= 0:
        raise _BadInput("--seconds and --rate-hz must be positive")
    if args.rounds < 1:
        raise _BadInput("--rounds must be at least 1")
    console = Console(stderr=True)
    if args.links:  # the receive path over each transport, as ratios to the bare decoder
        from dataclasses import asdict

        from ..benchmarks import links as bench_links

        console.print(
            f"fgwp-mav bench-fleet --links: {args.vehicles} vehicles, {args.seconds:g} s per case, "
            f"{args.rounds} interleaved rounds ..."
        )
        lres = bench_links.run_links_bench(args.vehicles, args.seconds, rounds=args.rounds)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench-links.json").write_text(json.dumps(asdict(lres), indent=2) + "\n")
        (out / "bench-links.md").write_text(bench_links.markdown(lres))
        print(bench_links.markdown(lres))
        return EXIT_OK
    console.print(
        f"fgwp-mav bench-fleet: {args.vehicles} vehicles, {args.seconds:g} s per phase ..."
    )
    res = run_fleet_bench(args.vehicles, args.seconds, args.rate_hz)
    written = write_fleet_bench(res, Path(args.out))
    print(markdown(res))
    console.print("wrote " + ", ".join(str(p) for p in written))
    return EXIT_OK


def cmd_bench_service(args: argparse.Namespace) -> int:
    from ..benchmarks.service import markdown, run_service_bench, write

    if (
        args.repeats < 4
        or args.seconds <= 0
        or not 2 <= args.small <= 250
        or not 2 <= args.big <= 250
        or args.calm_periods < 1
    ):
        raise _BadInput(
            "--repeats >= 4, --seconds > 0, --small and --big in 2..250, --calm-periods >= 1"
        )
    from ..service.startup import StartupError

    try:
        res = run_service_bench(
            args.repeats,
            args.seconds,
            args.small,
            args.big,
            solver_kernel=args.solver_kernel,
            calm_periods=args.calm_periods,
        )
    except StartupError as e:
        raise _BadInput(str(e)) from None
    written = write(res, Path(args.out))
    print(markdown(res))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return EXIT_OK if not res.notes else 4


def cmd_bench_soak(args: argparse.Namespace) -> int:
    import asyncio

    from ..benchmarks.soak import markdown, run_soak, write

    seconds = args.seconds if args.seconds is not None else args.minutes * 60.0
    if seconds < 20 or not 1 <= args.faps <= 250:
        raise _BadInput("--minutes/--seconds: at least 20 s; --faps in 1..250")
    res = asyncio.run(run_soak(args.faps, seconds, Path(args.out), seed=args.seed, progress=True))
    written = write(res, Path(args.out))
    print(markdown(res))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    ok = (
        res["links"]["below_snr_outside_windows"] == 0
        and res["daemon"]["final_exit"] == 0
        and res["decision_log"]["torn_or_unparsable"] == 0
    )
    return EXIT_OK if ok else 4


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from ..benchmarks.sim import markdown, run_sim_bench, write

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


def register(sub: argparse._SubParsersAction) -> None:
    """Add `bench-fleet`, `bench-service`, `bench-sim` and `bench-soak`."""

    f = sub.add_parser(
        "bench-fleet", help="the MAVLink fleet link: receive rate, setpoint CPU, param round trips"
    )
    f.add_argument("--vehicles", type=int, default=100)
    f.add_argument(
        "--seconds", type=float, default=3.0, help="length of the receive and setpoint phases"
    )
    f.add_argument("--rate-hz", type=float, default=10.0, help="setpoint rate per vehicle")
    f.add_argument(
        "--out", default="bench-out", help="folder for bench-fleet.json and bench-fleet.md"
    )
    f.add_argument(
        "--links",
        action="store_true",
        help="instead: the receive path over udp, udp+forward, tcp and a pty "
        "(bench-links.json/.md)",
    )
    f.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="with --links: interleaved rounds of every case; each figure is the median",
    )
    f.set_defaults(func=cmd_bench_fleet)

    bsv = sub.add_parser(
        "bench-service", help="the daemon: plan-to-wire latency, confirmations, CPU at 100 vehicles"
    )
    bsv.add_argument("--repeats", type=int, default=200)
    bsv.add_argument("--seconds", type=float, default=10.0, help="length of the CPU measurement")
    bsv.add_argument("--small", type=int, default=20, help="vehicles for the latency figures")
    bsv.add_argument("--big", type=int, default=100, help="vehicles for the CPU figure")
    bsv.add_argument(
        "--calm-periods",
        type=int,
        default=3600,
        help="planning periods (1 s) of the calm-flight trace (default 3600: an hour)",
    )
    bsv.add_argument(
        "--solver-kernel",
        choices=("numpy", "numba"),
        default="numpy",
        help="as [planner] solver_kernel: numba loads the compiled kernels before any timing",
    )
    bsv.add_argument("--out", default="bench-out")
    bsv.set_defaults(func=cmd_bench_service)

    bs = sub.add_parser("bench-sim", help="the simulated fleet's CPU cost at scale")
    bs.add_argument(
        "--cases",
        default="100:1:full,1000:10:reduced",
        help="comma-separated VEHICLES:SPEED:full|reduced (default 100:1:full,1000:10:reduced)",
    )
    bs.add_argument("--seconds", type=float, default=5.0, help="real seconds per case")
    bs.add_argument("--out", default="bench-out")
    bs.set_defaults(func=cmd_bench_sim)

    sk = sub.add_parser(
        "bench-soak",
        help="the daemon against the simulated fleet under a fault schedule, measured",
        description="Exit codes: 0 every check held, 1 bad arguments, 4 a link below its SNR "
        "outside the documented windows, a torn decision-log line, or the daemon's exit not 0.",
    )
    sk.add_argument("--faps", type=int, default=100)
    sk.add_argument("--minutes", type=float, default=5.0)
    sk.add_argument(
        "--seconds", type=float, help="the run's length in seconds (instead of --minutes)"
    )
    sk.add_argument("--seed", type=int, default=1)
    sk.add_argument("--out", default="soak-out")
    sk.set_defaults(func=cmd_bench_soak)
