"""`fgwp-mav daemon`, `dispatch`, `demo` and `replay`: the edge service, one-shot, against the
built-in sim, and offline."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .common import EXIT_OK, EXIT_REPLAY_DIFFERS, _BadInput, _service_config


def _dry_run(cfg: Any, dry_run: bool) -> Any:
    """``cfg`` with ``[dispatch] dry_run = true`` when ``--dry-run`` was given (one line and exit 1
    when it cannot run dry: ``fgw_backend = "mavsdk"``)."""
    if not dry_run:
        return cfg
    from ..service.config import ConfigError, with_dry_run

    try:
        return with_dry_run(cfg)
    except ConfigError as e:
        raise _BadInput(str(e)) from None


def cmd_daemon(args: argparse.Namespace) -> int:
    import asyncio

    from ..service.daemon import run_daemon
    from ..service.locate import config_path
    from ..service.startup import StartupError

    cfg = _dry_run(_service_config(config_path(args.config)), args.dry_run)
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

    from ..service.locate import config_path
    from ..service.oneshot import dispatch_once, summary_table

    cfg = _dry_run(_service_config(config_path(args.config)), args.dry_run)
    if args.timeout <= 0:
        raise _BadInput("--timeout must be positive")
    try:
        res = asyncio.run(dispatch_once(cfg, args.timeout, args.wait_arrival))
    except OSError as e:
        raise _BadInput(f"cannot open {cfg.mavlink.listen}: {e}") from None
    if args.json:
        print(
            _json.dumps(
                {"exit_code": res.exit_code, "reason": res.reason, **res.summary}, default=str
            )
        )
    else:
        Console(width=max(Console().width, 120)).print(summary_table(res))
    if res.exit_code:
        print(f"fgwp-mav dispatch: {res.reason}", file=sys.stderr)
    return res.exit_code


def cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from ..service.demo import print_summary, run_demo

    web = None if args.web == "off" else args.web
    if (args.config is None) != (args.sim_config is None):
        print("fgwp-mav demo: --config and --sim-config go together", file=sys.stderr)
        return 1
    summary = asyncio.run(
        run_demo(
            args.duration_s,
            args.speed,
            Path(args.out),
            live=sys.stdout.isatty(),
            web_listen=web,
            config=args.config and Path(args.config),
            sim_config=args.sim_config and Path(args.sim_config),
        )
    )
    print_summary(summary)
    return 0 if all(summary["served"].values()) else 2


def cmd_replay(args: argparse.Namespace) -> int:
    from ..service.replay import (
        ReplayError,
        plan_json,
        plan_line,
        read_recorded_decisions,
        replay,
        summary_json,
        summary_line,
    )

    cfg = _service_config(args.config)
    if cfg.log.level != "debug":  # the replayed registry's "appeared"/"lost" lines are not news
        import logging

        logging.getLogger("fleet").setLevel(logging.WARNING)
    if args.speed is not None and args.speed <= 0:
        raise _BadInput("--speed must be positive")
    try:
        decisions = read_recorded_decisions(args.decisions) if args.decisions else None
        out = (
            (lambda rp: print(json.dumps(plan_json(rp), default=str), flush=True))
            if args.json
            else (lambda rp: print(plan_line(rp), flush=True))
        )
        res = replay(
            cfg,
            args.tlog,
            decisions,
            method=args.method,
            speed=None if args.fast else (args.speed or 1.0),
            on_plan=out,
        )
    except ReplayError as e:
        raise _BadInput(str(e)) from None
    print(
        json.dumps({"summary": summary_json(res, args.method)})
        if args.json
        else summary_line(res, args.method)
    )
    return EXIT_REPLAY_DIFFERS if res.compared > res.matching else EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    """Add `daemon`, `dispatch`, `demo` and `replay`."""
    from ..placement import METHODS

    dmn = sub.add_parser(
        "daemon", help="the edge daemon: telemetry -> F-GWP -> setpoints and TX power"
    )
    dmn.add_argument(
        "--config",
        help="TOML service configuration (default: $FGWP_CONFIG, else "
        "/etc/fgwp-mav/config.toml if it exists, else the built-in demo fleet's)",
    )
    dmn.add_argument("--no-live", action="store_true", help="no live status view (logs only)")
    dmn.add_argument(
        "--dry-run",
        action="store_true",
        help="plan, read and show everything, command nothing ([dispatch] dry_run = true): no "
        "setpoint, mode command, PARAM_SET or fence upload is sent",
    )
    dmn.set_defaults(func=cmd_daemon)

    dsp = sub.add_parser(
        "dispatch",
        help="one shot: wait for the FAPs, plan, dispatch, confirm, exit",
        description=(
            "Exit codes: 0 all confirmed, 1 bad configuration, 2 plan infeasible / over capacity "
            "(p_max dispatched), 3 FAPs or an FGW not heard in time, 4 not everything confirmed, "
            "6 operator override "
            "(an FGW was switched away from offboard while dispatch ran: it stopped at once and "
            "left the mode alone), 7 an FGW not fit to fly (preflight: failsafe audit, fence, "
            "battery, landed; nothing sent). "
            "With several FGWs ([fleet] gateway = [1, 8]) every FGW is flown and waited for."
        ),
    )
    dsp.add_argument("--config", help="TOML service configuration (default: as for the daemon)")
    dsp.add_argument("--json", action="store_true")
    dsp.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for the FAPs (default 10)"
    )
    dsp.add_argument(
        "--wait-arrival",
        action="store_true",
        help="also wait until the FGW is at its target (always, with several FGWs)",
    )
    dsp.add_argument(
        "--dry-run",
        action="store_true",
        help="plan once and print what it would do, send no command (exit 0, or 2 infeasible, "
        "7 not fit to fly)",
    )
    dsp.set_defaults(func=cmd_dispatch)

    dm = sub.add_parser(
        "demo", help="the daemon against the built-in simulated fleet, live; summary and PNG"
    )
    dm.add_argument("--duration-s", type=float, default=40.0)
    dm.add_argument("--speed", type=float, default=2.0, help="simulated seconds per real second")
    dm.add_argument("--out", default="demo-out")
    dm.add_argument(
        "--web",
        default="127.0.0.1:8080",
        help="HOST:PORT of the operator's page while the demo "
        "runs (another port if taken; 'off': none)",
    )
    dm.add_argument(
        "--config",
        default=None,
        help="a service config (e.g. configs/two-gateways.toml) instead "
        "of the built-in demo's; with --sim-config",
    )
    dm.add_argument(
        "--sim-config",
        default=None,
        help="the sim fleet for --config (e.g. configs/sim-two-gateways.toml)",
    )
    dm.set_defaults(func=cmd_demo)

    rp = sub.add_parser(
        "replay",
        help="re-plan a recorded run (tlog) offline, beside its decision log",
        description=(
            "Feed the fleet's frames of RUN.tlog through the registry and the planner (nothing is "
            "sent) and print the plans, each beside the decision the run recorded (with "
            "--decisions: planned at those instants). Exit codes: 0 done (all as recorded), 1 bad "
            "input, 6 some replayed plans differ from the recorded ones."
        ),
    )
    rp.add_argument(
        "tlog", nargs="+", help="the run's .tlog file(s), in order (rotated files of one run)"
    )
    rp.add_argument(
        "--config", help="TOML service configuration to replay under (default: the built-in one)"
    )
    rp.add_argument(
        "--decisions", help="the run's decision log (JSONL): plan at its instants and compare"
    )
    rp.add_argument("--method", choices=list(METHODS), default="exact")
    pace = rp.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, help="recorded seconds per real second (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    rp.add_argument("--json", action="store_true", help="one JSON object per plan, then a summary")
    rp.set_defaults(func=cmd_replay)
