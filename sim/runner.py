"""``fgwp-mav sim``: run a simulated fleet until interrupted, with a live status line."""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from pathlib import Path
from typing import TextIO

from fleet.modes import Flavour

from .config import SimConfig, SimConfigError, build_fleet, load_config, parse_gcs_list
from .fleet import SimFleet


def apply_flags(
    cfg: SimConfig,
    *,
    faps: int | None = None,
    gcs: str | None = None,
    flavour: str | None = None,
    origin: str | None = None,
    scenario: str | None = None,
    speed: float | None = None,
    seed: int | None = None,
    link: str | None = None,
) -> SimConfig:
    """Command-line flags override the config file's [sim] section."""
    s = cfg.sim.model_copy()
    upd: dict = {}
    if faps is not None:
        if faps < 0:
            raise SimConfigError("--faps must be >= 0")
        upd["faps"] = faps
    if gcs is not None:
        try:
            parse_gcs_list(gcs)
        except ValueError as e:
            raise SimConfigError(f"--gcs {e}") from None
        upd["gcs"] = gcs
    if flavour is not None:
        upd["flavour"] = Flavour(flavour)
    if origin is not None:
        try:
            lat, lon, alt = (float(x) for x in origin.split(","))
        except ValueError:
            raise SimConfigError(f"--origin {origin!r}: expected LAT,LON,ALT") from None
        upd["origin"] = {"lat": lat, "lon": lon, "alt": alt}
    if scenario is not None:
        upd["scenario"] = str(Path(scenario).resolve())
    if speed is not None:
        if not 0 < speed <= 1000:
            raise SimConfigError("--speed must be in (0, 1000]")
        upd["speed"] = speed
    if seed is not None:
        upd["seed"] = seed
    if link is not None:
        from fleet.transport import parse_link_url

        try:
            upd["link"] = str(parse_link_url(link))
        except ValueError as e:
            raise SimConfigError(f"--link {e}") from None
    data = cfg.model_dump()
    data["sim"] = {**s.model_dump(), **upd}
    if faps is not None and cfg.fap and faps != len(cfg.fap):
        data["fap"] = data["fap"][:faps]
    try:
        return SimConfig.model_validate(data)
    except Exception as e:
        raise SimConfigError(str(e).splitlines()[0]) from None


def status_line(fleet: SimFleet, rate_msgs_s: float) -> str:
    fgw = fleet.fgw
    parts = [f"t={fleet.clock.now():7.1f} s"]
    if fgw is not None:
        p = fgw.position_enu
        parts.append(
            f"FGW {fgw.mode} ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) {fgw.tx_power_dbm:g} dBm"
        )
    links = fleet.links()
    faps = fleet.faps
    if faps:
        served = sum(ls.served for ls in links)
        alive = sum(v.alive for v in faps)
        worst = min((ls.margin_db for ls in links), default=float("nan"))
        parts.append(
            f"FAPs {alive}/{len(faps)} up, served {served}/{len(links)}, min margin {worst:+.1f} dB"
        )
    parts.append(f"{rate_msgs_s:,.0f} msg/s out")
    return " | ".join(parts)


async def run(
    cfg: SimConfig,
    base: Path,
    *,
    duration_s: float | None = None,
    status_period_s: float = 1.0,
    out: TextIO = sys.stderr,
) -> int:
    fleet = build_fleet(cfg, base)
    await fleet.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    if fleet.link_url is not None:
        print(
            f"fgwp-mav sim: {len(fleet.vehicles)} vehicles ({cfg.sim.flavour}), all on one link "
            f"{fleet.link_url} (local {fleet.shared_link_address})",
            file=out,
            flush=True,
        )
    else:
        ids = ", ".join(f"{v.sysid}:{v.address[1]}" for v in fleet.vehicles)
        print(
            f"fgwp-mav sim: {len(fleet.vehicles)} vehicles ({cfg.sim.flavour}), sending to "
            f"{', '.join(f'{h}:{p}' for h, p in fleet.gcs_addresses)}; system:port {ids}",
            file=out,
            flush=True,
        )
    tty = out.isatty()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    try:
        async with asyncio.TaskGroup() as tg:
            runner = tg.create_task(fleet.run())
            last_n, last_t = fleet.stats.messages_sent, time.monotonic()
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    async with asyncio.timeout(status_period_s):
                        await stop.wait()
                except TimeoutError:
                    pass
                now = time.monotonic()
                rate = (fleet.stats.messages_sent - last_n) / max(now - last_t, 1e-9)
                last_n, last_t = fleet.stats.messages_sent, now
                line = status_line(fleet, rate)
                print(
                    ("\r" + line + "\x1b[K") if tty else line,
                    end="" if tty else "\n",
                    file=out,
                    flush=True,
                )
            runner.cancel()
    finally:
        fleet.close()
        if tty:
            print(file=out)
    return 0


def main(args) -> int:
    cfg, base = load_config(args.config)
    cfg = apply_flags(
        cfg,
        faps=args.faps,
        gcs=args.gcs,
        flavour=args.flavour,
        origin=args.origin,
        scenario=args.scenario,
        speed=args.speed,
        seed=args.seed,
        link=getattr(args, "link", None),
    )
    return asyncio.run(
        run(cfg, base, duration_s=args.duration_s, status_period_s=args.status_period_s)
    )
