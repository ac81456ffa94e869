"""``fgwp-mav demo`` (``make demo``): the daemon against the built-in simulated fleet, live.

No hardware and no configuration: an FGW and five FAPs over the paper's 15 x 15 x 20 m venue at
Porto City Park, in this process but over real UDP on loopback. On the way a demand rises, a FAP's
own placement algorithm moves it, and a FAP's link turns lossy; the daemon re-plans each time,
make-before-break. At the end: a summary and ``demo-out/demo.png`` (the venue from above and from
the side: FAPs, their links coloured by margin, the FGW's path and final position). While it
runs, the operator's web page is served (``--web``, default ``127.0.0.1:8080``; its URL is printed).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from fleet.frames import GeoPoint
from sim.demand import Constant, Piecewise
from sim.faults import FaultEvent
from sim.fleet import SimFleet
from sim.vehicle import VehicleSpec

from ..types import DEMO_ORIGIN
from .config import ServiceConfig
from .daemon import Daemon
from .harness import daemon_against_sim
from .observe import Observer
from .view import status_table
from .web import WebServer

DEMO_FAPS = [  # system id, position (ENU m), demand profile (Mbit/s against simulated s), own moves
    (2, (-5.0, -4.0, 8.0), Constant(40.0), []),
    (3, (5.5, -3.0, 10.0), Piecewise([(0.0, 30.0), (20.0, 90.0)]), []),
    (4, (1.0, 6.0, 9.0), Constant(50.0), [(35.0, (3.5, 5.0, 12.0))]),
    (5, (-6.0, 5.0, 20.0), Constant(25.0), []),
    (6, (6.0, 6.5, 18.0), Constant(35.0), []),
]


def demo_config(decision_log: str | None) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "mavlink": {"listen": "udpin:127.0.0.1:0"},
            "fleet": {"gateway": 1, "access_points": [s for s, *_ in DEMO_FAPS]},
            "planner": {"period_s": 1.0},
            "log": {"decision_log": decision_log},
        }
    )


def demo_fleet(gcs: tuple[str, int], speed: float) -> SimFleet:
    specs = [VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 6.0))]
    specs += [VehicleSpec(s, start_enu_m=p, demand=d, moves=list(m)) for s, p, d, m in DEMO_FAPS]
    events = [FaultEvent(50.0, 5, "link", 15.0, {"loss": 0.2, "delay_s": 0.05, "jitter_s": 0.05})]
    return SimFleet(
        specs,
        gcs=[gcs],
        origin=GeoPoint(DEMO_ORIGIN.lat, DEMO_ORIGIN.lon, DEMO_ORIGIN.alt),
        speed=speed,
        events=events,
    )


async def _demo_page(daemon: Daemon, obs: Observer, listen: str | None) -> WebServer | None:
    """The operator's page for the demo on ``listen`` (another free port if that one is taken)."""
    if listen is None:
        return None
    srv = WebServer(daemon, obs, listen)
    try:
        await srv.start()
    except OSError:
        await srv.close()
        srv = WebServer(daemon, obs, f"{srv.host}:0")
        await srv.start()
    print(f"fgwp-mav demo: the operator's page is at {srv.url} while the demo runs", flush=True)
    return srv


def demo_from_configs(
    config: Path, sim_config: Path, decision_log: str, speed: float
) -> tuple[ServiceConfig, Callable[[tuple[str, int]], SimFleet]]:
    """The demo of a service config (any number of FGWs) and the sim config of its fleet: the
    service listens on a free loopback port and logs to ``decision_log``; the sim runs at
    ``speed`` and sends to the service."""
    from sim.config import build_fleet
    from sim.config import load_config as load_sim_config

    from .config import load_config

    cfg = load_config(config)
    cfg.mavlink.listen = "udpin:127.0.0.1:0"
    cfg.log.decision_log = decision_log
    sim_cfg, base = load_sim_config(sim_config)
    sim_cfg.sim.speed = speed
    fgws = {
        v.system_id or 1 for v in (sim_cfg.fgw if isinstance(sim_cfg.fgw, list) else [sim_cfg.fgw])
    }
    if fgws != set(cfg.fleet.gateways):
        raise ValueError(
            f"{sim_config}: the sim's FGWs {sorted(fgws)} are not the service's gateway "
            f"{cfg.fleet.gateways} ({config})"
        )
    return cfg, lambda gcs: build_fleet(sim_cfg, base, gcs=[gcs])


async def run_demo(
    duration_s: float = 40.0,
    speed: float = 2.0,
    out_dir: Path = Path("demo-out"),
    live: bool = True,
    web_listen: str | None = "127.0.0.1:8080",
    config: Path | None = None,
    sim_config: Path | None = None,
) -> dict[str, Any]:
    """The demo: the built-in fleet, or with ``config`` and ``sim_config`` a service config (one
    or several FGWs) against the sim fleet of ``sim_config``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    make_fleet: Callable[[tuple[str, int]], SimFleet] = partial(demo_fleet, speed=speed)
    if config is not None and sim_config is not None:
        cfg, make_fleet = demo_from_configs(
            config, sim_config, str(out_dir / "decisions.jsonl"), speed
        )
    else:
        cfg = demo_config(str(out_dir / "decisions.jsonl"))
    (out_dir / "decisions.jsonl").unlink(missing_ok=True)
    async with daemon_against_sim(
        cfg, make_fleet, speed=speed, ready_timeout_s=30.0, stop_timeout_s=15.0
    ) as (
        daemon,
        sim,
        task,
    ):
        path, paths, moving = await _watch(daemon, sim, task, duration_s, live, web_listen)
    return _summarise(daemon, sim, path, paths, moving, out_dir)


async def _watch(
    daemon: Daemon,
    sim: SimFleet,
    task: asyncio.Task[None],
    duration_s: float,
    live: bool,
    web_listen: str | None,
) -> tuple[
    list[tuple[float, float, float]], dict[int, list[tuple[float, float, float]]], dict[int, float]
]:
    """The demo while it runs: the live view, the web page, the FGW's path and each FAP's lowest
    margin while the FGW moves."""
    obs = Observer(daemon)
    obs_task = asyncio.create_task(obs.run())
    page = await _demo_page(daemon, obs, web_listen)
    # the lowest margin of each FAP while the FGW moves (make-before-break), apart from the
    # moments between an event (a demand rise, a FAP's own move) and the re-plan that answers it
    moving: dict[int, float] = {}
    watch: dict[str, Any] = {"on": False}  # "served": each FAP served when the move began

    def on_phase(name: str, _p: Any) -> None:
        if name == "moving":
            watch["on"] = True
            start = {ls.fap_id: ls.served for ls in sim.links()}
            watch["served"] = start
        elif name == "done":
            watch["on"] = False

    assert daemon.dispatcher is not None
    daemon.dispatcher.on_phase = on_phase
    path: list[tuple[float, float, float]] = []
    paths: dict[int, list[tuple[float, float, float]]] = {v.sysid: [] for v in sim.fgws}
    t0 = time.monotonic()
    live_cm = contextlib.nullcontext()
    if live:
        from rich.live import Live

        live_cm = Live(status_table(daemon, obs), refresh_per_second=4)  # type: ignore[assignment]
    try:
        with live_cm as lv:
            while time.monotonic() - t0 < duration_s and not task.done():
                await asyncio.sleep(0.2)
                if sim.fgw is not None:
                    path.append(tuple(float(x) for x in sim.fgw.position_enu))  # type: ignore[arg-type]
                for v in sim.fgws:
                    paths[v.sysid].append(tuple(float(x) for x in v.position_enu))  # type: ignore[arg-type]
                if watch["on"]:
                    for ls in sim.links():
                        if watch.get("served", {}).get(ls.fap_id):
                            moving[ls.fap_id] = min(moving.get(ls.fap_id, math.inf), ls.margin_db)
                if lv is not None:
                    lv.update(status_table(daemon, obs))
    finally:
        if page is not None:
            await page.close()
        obs_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await obs_task
    return path, paths, moving


def _summarise(
    daemon: Daemon,
    sim: SimFleet,
    path: list[tuple[float, float, float]],
    paths: dict[int, list[tuple[float, float, float]]],
    moving: dict[int, float],
    out_dir: Path,
) -> dict[str, Any]:
    """The demo's summary (also written to summary.json) and its picture, once both have stopped."""
    links = sim.links()
    summary = {
        "simulated_s": round(sim.clock.now(), 1),
        "plans": daemon.state.plans,
        "dispatches": daemon.state.dispatches,
        "final_plan": {
            "status": daemon.state.last_plan.status if daemon.state.last_plan else None,
            "fgw_target_enu_m": daemon.state.last_plan.fgw_target_enu_m
            if daemon.state.last_plan
            else None,
            "tx_power_dbm": daemon.state.last_plan.tx_power_dbm if daemon.state.last_plan else None,
        },
        "fgw_final_enu_m": path[-1] if path else None,
        "fgw_mode_after_stop": sim.fgw.mode if sim.fgw else None,
        "fgws_final_enu_m": {
            v.sysid: paths[v.sysid][-1] if paths[v.sysid] else None for v in sim.fgws
        },  # every FGW
        "fgws_mode_after_stop": {v.sysid: v.mode for v in sim.fgws},
        "tx_power_dbm": sim.tx_powers_dbm(),
        "served": {ls.fap_id: ls.served for ls in links},
        "margin_db": {ls.fap_id: round(ls.margin_db, 2) for ls in links},
        "lowest_margin_during_run_db": {
            k: round(v, 2) for k, v in sim.monitor.min_margin_db.items()
        },
        "lowest_margin_while_moving_db": {k: round(v, 2) for k, v in moving.items()},
        "ever_unserved_samples": dict(sim.monitor.unserved_samples),
        "alarms": daemon.state.alarms,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    try:
        plot_demo(sim, path, out_dir / "demo.png", daemon, paths)
        summary["picture"] = str(out_dir / "demo.png")
    except ImportError:
        summary["picture"] = None
    return summary


def plot_demo(
    sim: SimFleet,
    path: list[tuple[float, float, float]],
    png: Path,
    daemon: Daemon,
    paths: dict[int, list[tuple[float, float, float]]] | None = None,
) -> None:
    """The venue from above and from the side: the FAPs, each one's link to its serving (nearest)
    FGW coloured by margin, every FGW's path (``paths``, else the one FGW's ``path``) and final
    position."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    cfg = daemon.cfg
    links = {ls.fap_id: ls for ls in sim.links()}
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    norm = colors.Normalize(vmin=-3.0, vmax=15.0)
    cmap = cm.RdYlGn
    paths = paths if paths else ({sim.fgw.sysid: path} if sim.fgw else {})
    fgws = sim.fgws
    for ax, (i, j), name in zip(
        axes,
        [(0, 1), (0, 2)],
        ["from above (east, north)", "from the side (east, up)"],
        strict=True,
    ):
        lo, hi = cfg.venue.min, cfg.venue.max
        ax.add_patch(
            plt.Rectangle(
                (lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ls="--", color="grey"
            )
        )
        for v in sim.faps:
            p = v.position_enu
            ls = links.get(v.sysid)
            fgw = min(
                (g.position_enu for g in fgws),
                key=lambda q: float(np.linalg.norm(q - p)),
                default=None,
            )
            if fgw is not None and ls is not None:
                ax.plot(
                    [p[i], fgw[i]], [p[j], fgw[j]], color=cmap(norm(ls.margin_db)), lw=2.5, zorder=1
                )
            ax.scatter(p[i], p[j], s=80, marker="^", color="tab:blue", zorder=3)
            ax.annotate(
                f"FAP {v.sysid}" + (f"\n{ls.margin_db:+.1f} dB" if ls else ""),
                (p[i], p[j]),
                textcoords="offset points",
                xytext=(6, 4),
                fontsize=8,
            )
        for g in fgws:
            name_g = "FGW" if len(fgws) == 1 else f"FGW {g.sysid}"
            P = np.array(paths.get(g.sysid) or np.zeros((0, 3)))
            if len(P):
                ax.plot(
                    P[:, i], P[:, j], color="black", lw=1, ls=":", label=f"{name_g} path", zorder=2
                )
            q = g.position_enu
            ax.scatter(
                q[i],
                q[j],
                s=160,
                marker="*",
                color="gold",
                edgecolor="black",
                zorder=4,
                label=f"{name_g} final ({g.tx_power_dbm:g} dBm)",
            )
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlabel("m")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.colorbar(
        cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, label="link margin (dB)", shrink=0.8
    )
    fig.suptitle("fgwp-mav demo: F-GWP placement on the simulated fleet")
    fig.savefig(png, dpi=110)
    plt.close(fig)


def print_summary(s: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"fgwp-mav demo: {s['plans']} plans, {s['dispatches']} dispatches over "
        f"{s['simulated_s']} simulated s"
    )
    for c in (
        "FAP",
        "served",
        "margin now (dB)",
        "lowest while the FGW moved (dB)",
        "lowest overall (dB)",
    ):
        t.add_column(c, justify="right")
    for k in sorted(s["served"]):
        t.add_row(
            str(k),
            "yes" if s["served"][k] else "NO",
            f"{s['margin_db'][k]:+.2f}",
            f"{s['lowest_margin_while_moving_db'].get(k, math.nan):+.2f}",
            f"{s['lowest_margin_during_run_db'].get(k, math.nan):+.2f}",
        )
    fp = s["final_plan"]
    tgt = fp.get("fgw_target_enu_m")
    t.caption = (
        f"final plan {fp.get('status')}: FGW at "
        + ("({:.2f}, {:.2f}, {:.2f}) m".format(*tgt) if tgt else "-")
        + f", {fp.get('tx_power_dbm')} dBm on every UAV; FGW after stop: "
        f"{s['fgw_mode_after_stop']}; "
        + f"picture: {s.get('picture')}. 'Lowest overall' includes the moments between an event "
        + "(a demand rise, a FAP's own move) and the re-plan that answers it."
    )
    Console().print(t)
