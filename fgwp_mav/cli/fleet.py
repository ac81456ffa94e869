"""`fgwp-mav sim`: a simulated MAVLink fleet."""

from __future__ import annotations

import argparse

from .common import _BadInput


def cmd_sim(args: argparse.Namespace) -> int:
    from sim.config import SimConfigError
    from sim.runner import main as sim_main

    try:
        return sim_main(args)
    except SimConfigError as e:
        raise _BadInput(str(e)) from None
    except OSError as e:  # e.g. a fixed port already in use
        raise _BadInput(f"cannot open the vehicles' sockets: {e}") from None


def register(sub: argparse._SubParsersAction) -> None:
    """Add `sim`."""

    m = sub.add_parser(
        "sim",
        help="run a simulated MAVLink fleet (FGW = system 1, FAPs = 2..N+1) until interrupted",
    )
    m.add_argument(
        "--config", help="TOML fleet description (faults, profiles; see configs/sim-fleet.toml)"
    )
    m.add_argument(
        "--faps",
        type=int,
        help="number of FAPs (0: a lone vehicle on the ground, for a MAVSDK client)",
    )
    m.add_argument(
        "--gcs", help="HOST:PORT[,HOST:PORT...] the vehicles send to (default 127.0.0.1:14550)"
    )
    m.add_argument(
        "--link",
        help="one link for the whole fleet instead of a UDP socket each: tcpin://HOST:PORT, "
        "tcpout://HOST:PORT, serial:///dev/DEVICE:BAUD (e.g. a pty)",
    )
    m.add_argument("--flavour", choices=["px4", "ardupilot"])
    m.add_argument("--origin", help="LAT,LON,ALT of the venue origin (alt in metres AMSL)")
    m.add_argument("--scenario", help="Scenario JSON: FAPs hover at its positions with its demands")
    m.add_argument("--speed", type=float, help="simulated seconds per real second (default 1)")
    m.add_argument("--seed", type=int)
    m.add_argument("--duration-s", type=float, help="stop after this many real seconds")
    m.add_argument("--status-period-s", type=float, default=1.0)
    m.set_defaults(func=cmd_sim)
