"""``fgwp-mav bench-service``: the daemon's own costs, against the simulated fleet.

* **plan-to-wire**: registry snapshot -> plan (exact solver) -> every PARAM_SET and the FGW's
  setpoint framed and handed to the socket, for 20 vehicles (no waiting for any answer);
* **all confirmed**: the TX power of every vehicle confirmed (PARAM_SET -> PARAM_VALUE echoes) on
  loopback, 20 vehicles;
* **daemon CPU**: the daemon with 100 vehicles sending telemetry at 10 Hz, the simulated fleet in
  another process, after the placement has converged.
* **plan-to-wire at scale**: the same chain in one process for 20, 100 and 1 000 FAPs in the paper's
  venue scaled to its density (20 FAPs in 15 x 15 x 20 m), from a snapshot of plain
  ``VehicleSnapshot`` values: plan (FAP selection, the Scenario, ``solve()``) and every PARAM_SET
  and the setpoint framed, not sent (MAVLink addresses at most 255 systems on one network, so the
  1 000 PARAM_SETs are framed for ids cycling over 2..255: framing costs the same for any id). The
  solver core's own time (``diagnostics.solve_time_s``) is reported apart.
* **calm flight**: FGW moves per hour on one recorded demand trace (one FAP's demand random-walks
  around the MCS 2 threshold, 3 x 58.5 Mbit/s, one value per planning period), replayed through the
  planner with today's move rule (``move_rule = "optimal"``, no MCS hysteresis) and with the calm
  rule, side by side in the same run (:func:`calm.replay_moves`).

Medians over repeats; the breakdown of plan-to-wire (snapshot, solve, send) is reported too.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from fleet.fleet import Fleet
from fleet.params import ParamType
from fleet.registry import Flavour, VehicleSnapshot

from ..service.config import ServiceConfig
from ..service.daemon import Daemon, fleet_config
from ..service.planner import plan
from .timing import CpuShare, gc_paused, p95


@dataclass
class ScaleRow:
    """Plan-to-wire in one process for ``faps`` FAPs (see the module docstring); medians."""

    faps: int
    venue_m: tuple[float, float, float]
    status: str
    plan_ms: float
    core_ms: float
    framing_ms: float
    plan_to_wire_ms: float
    plan_to_wire_p95_ms: float


@dataclass
class ServiceBench:
    vehicles_small: int = 20
    snapshot_ms: float = 0.0
    plan_ms: float = 0.0
    send_ms: float = 0.0
    plan_to_wire_ms: float = 0.0
    plan_to_wire_p95_ms: float = 0.0
    all_confirmed_ms: float = 0.0
    all_confirmed_p95_ms: float = 0.0
    vehicles_big: int = 100
    daemon_cpu_share: float = 0.0
    daemon_messages_per_s: float = 0.0
    calm_trace_periods: int = 0
    moves_per_hour_optimal: float = 0.0
    moves_per_hour_calm: float = 0.0
    path_m_per_hour_optimal: float = 0.0
    path_m_per_hour_calm: float = 0.0
    calm_trace: list[float] = field(default_factory=list, repr=False)
    scale: list[ScaleRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _free_port() -> int:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _sim(faps: int, port: int, extra: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fgwp_mav.cli",
            "sim",
            "--faps",
            str(faps),
            "--gcs",
            f"127.0.0.1:{port}",
            "--status-period-s",
            "30",
            *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _cfg(port: int, faps: int, decision_log: str | None = None) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "mavlink": {"listen": f"udpin:127.0.0.1:{port}"},
            "fleet": {"access_points": list(range(2, faps + 2))},
            "log": {"decision_log": decision_log},
        }
    )


async def _small(res: ServiceBench, repeats: int) -> None:
    n = res.vehicles_small
    port = _free_port()
    cfg = _cfg(port, n - 1)
    sim = _sim(n - 1, port, [])
    try:
        async with Fleet.open(fleet_config(cfg)) as fleet:
            missing = await fleet.wait_for_vehicles(range(1, n + 1), 15.0, need_position=True)
            if missing:
                res.notes.append(f"vehicles never heard: {sorted(missing)}")
                return
            await asyncio.sleep(1.5)  # demands reported
            r = cfg.radio
            snaps, plans, sends, totals = [], [], [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                snap = fleet.registry.snapshot()
                t1 = time.perf_counter()
                p = plan(cfg, snap)
                t2 = time.perf_counter()
                if p.tx_power_dbm is None or p.fgw_target_geo is None:
                    res.notes.append("no plan: " + "; ".join(p.notes))
                    return
                codec = fleet.link.codec
                for s in range(1, n + 1):
                    fleet.link.send(
                        codec.param_set_encode(
                            s,
                            r.tx_power_component,
                            r.tx_power_param.encode(),
                            p.tx_power_dbm,
                            int(ParamType.REAL32),
                        ),
                        s,
                        r.tx_power_component,
                    )
                fleet.offboard.set_target(cfg.fleet.gateway, p.fgw_target_geo)
                t3 = time.perf_counter()
                snaps.append(t1 - t0)
                plans.append(t2 - t1)
                sends.append(t3 - t2)
                totals.append(t3 - t0)
                await asyncio.sleep(0.01)
            res.snapshot_ms = statistics.median(snaps) * 1e3
            res.plan_ms = statistics.median(plans) * 1e3
            res.send_ms = statistics.median(sends) * 1e3
            res.plan_to_wire_ms = statistics.median(totals) * 1e3
            res.plan_to_wire_p95_ms = p95(totals) * 1e3
            conf = []
            for i in range(repeats // 4):
                t0 = time.perf_counter()
                out = await fleet.params.set_many(
                    [(s, r.tx_power_component) for s in range(1, n + 1)],
                    r.tx_power_param,
                    float(i % 20),
                )
                conf.append(time.perf_counter() - t0)
                if not all(x.ok for x in out.values()):
                    res.notes.append(f"run {i}: not every vehicle confirmed")
            res.all_confirmed_ms = statistics.median(conf) * 1e3
            res.all_confirmed_p95_ms = p95(conf) * 1e3
            fleet.offboard.stop(cfg.fleet.gateway)
    finally:
        sim.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            sim.wait(10)


async def _big(res: ServiceBench, seconds: float) -> None:
    n = res.vehicles_big
    port = _free_port()
    cfg = _cfg(port, n - 1)
    sim = _sim(n - 1, port, [])
    d = Daemon(cfg)
    task = asyncio.create_task(d.run())
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (
            d.state.last_outcome is None or not d.state.last_outcome.all_confirmed
        ):
            await asyncio.sleep(0.2)
        if d.state.last_outcome is None:
            res.notes.append("the daemon never dispatched")
        assert d.fleet is not None
        m0, cpu = d.fleet.link.counters["messages"], CpuShare()
        await asyncio.sleep(seconds)
        res.daemon_cpu_share = cpu.share()
        res.daemon_messages_per_s = (d.fleet.link.counters["messages"] - m0) / cpu.wall_s()
    finally:
        d.stop()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 15)
        sim.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            sim.wait(10)


CALM_FAPS = {2: (-6.0, -2.0, 10.0), 3: (5.0, -4.0, 12.0), 4: (1.0, 6.0, 9.0)}
CALM_OTHER_DEMANDS_MBPS = {3: 40.0, 4: 30.0}


def calm_trace(periods: int, seed: int = 3) -> list[float]:
    """FAP 2's demand, one value per planning period: a random walk around 58.5 Mbit/s (the MCS 2
    threshold of three FAPs sharing the channel), sigma 1.5 Mbit/s a step, kept in [52, 65]."""
    import numpy as np

    rng = np.random.default_rng(seed)
    x, out = 58.5, []
    for _ in range(periods):
        x = float(np.clip(x + rng.normal(0.0, 1.5), 52.0, 65.0))
        out.append(round(x, 3))
    return out


def calm_flight(res: ServiceBench, period_s: float = 1.0, periods: int = 3600) -> None:
    """Moves per hour, today's rule against the calm rule, on the same recorded trace."""
    from ..service.calm import replay_moves

    trace = calm_trace(periods)
    demands = [{2: x, **CALM_OTHER_DEMANDS_MBPS} for x in trace]
    hours = periods * period_s / 3600.0
    out = {}
    for rule, ratio in (("optimal", 0.0), ("calm", None)):
        planner: dict = {"move_rule": rule, "period_s": period_s}
        if ratio is not None:
            planner["mcs_down_ratio"] = ratio
        cfg = ServiceConfig.model_validate(
            {
                "fleet": {"access_points": sorted(CALM_FAPS)},
                "planner": planner,
                "log": {"decision_log": None},
            }
        )
        out[rule] = replay_moves(cfg, CALM_FAPS, demands, (0.0, 0.0, 10.0))
    res.calm_trace_periods, res.calm_trace = periods, trace
    res.moves_per_hour_optimal = out["optimal"]["moves"] / hours
    res.moves_per_hour_calm = out["calm"]["moves"] / hours
    res.path_m_per_hour_optimal = out["optimal"]["path_m"] / hours
    res.path_m_per_hour_calm = out["calm"]["path_m"] / hours


SCALE_FAPS = (20, 100, 1000)


def scale_snapshot(n: int, seed: int = 7) -> tuple[ServiceConfig, dict[int, VehicleSnapshot]]:
    """``n`` armed, flying FAPs (ids 2..n+1) with fresh positions and demands, in the paper's venue
    scaled to its density; the demands take 2-10 % of a fair share of the channel at its top MCS
    each."""
    import numpy as np

    from ..radio import MCS_TABLES

    scale = (n / 20) ** (1 / 3)
    lo, hi = [-7.5 * scale, -7.5 * scale, 5.0], [7.5 * scale, 7.5 * scale, 5.0 + 20.0 * scale]
    cfg = ServiceConfig.model_validate(
        {
            "venue": {"min": lo, "max": hi},
            "fleet": {"access_points": list(range(2, n + 2))},
            "log": {"decision_log": None},
        }
    )
    rng = np.random.default_rng(seed)
    pos = rng.uniform(lo, hi, (n, 3))
    share_mbps = MCS_TABLES[cfg.radio.mcs_table].capacity_bps / 1e6 / n
    dem = rng.uniform(0.02, 0.1, n) * share_mbps
    snap = {
        sid: VehicleSnapshot(
            sid,
            Flavour.PX4,
            "OFFBOARD",
            True,
            True,
            (float(pos[i, 0]), float(pos[i, 1]), float(pos[i, 2])),
            0.1,
            None,
            None,
            float(dem[i]),
            0.2,
            False,
            landed=False,
        )
        for i, sid in enumerate(range(2, n + 2))
    }
    return cfg, snap


def plan_at_scale(
    res: ServiceBench, sizes: tuple[int, ...] = SCALE_FAPS, repeats: int = 50
) -> None:
    """Plan-to-wire in one process at each size (see the module docstring)."""
    import gc

    from pymavlink.dialects.v20 import common as mavlink2

    from fleet.codec import new_codec, pack

    codec = new_codec(255, 190)
    for n in sizes:
        cfg, snap = scale_snapshot(n)
        r = cfg.radio
        param = r.tx_power_param.encode()
        plans, cores, frames, totals = [], [], [], []
        status = ""
        with gc_paused():  # collected between repeats, not inside one
            for _ in range(repeats):
                gc.collect(0)
                t0 = time.perf_counter()
                p = plan(cfg, dict(snap))
                t1 = time.perf_counter()
                if p.tx_power_dbm is None or p.fgw_target_geo is None:
                    res.notes.append(f"{n} FAPs: no plan: " + "; ".join(p.notes))
                    break
                for s in range(1, n + 2):
                    pack(
                        codec.param_set_encode(
                            2 + (s - 2) % 254 if s > 1 else 1,
                            r.tx_power_component,
                            param,
                            p.tx_power_dbm,
                            int(ParamType.REAL32),
                        ),
                        codec,
                    )
                g = p.fgw_target_geo
                pack(
                    codec.set_position_target_global_int_encode(
                        0,
                        cfg.fleet.gateway,
                        1,
                        mavlink2.MAV_FRAME_GLOBAL_INT,
                        0b0000_1111_1111_1000,
                        int(round(g.lat_deg * 1e7)),
                        int(round(g.lon_deg * 1e7)),
                        float(g.alt_amsl_m),
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                    ),
                    codec,
                )
                t2 = time.perf_counter()
                status = p.status
                plans.append(t1 - t0)
                cores.append(p.solve_time_s)
                frames.append(t2 - t1)
                totals.append(t2 - t0)
        if totals:
            res.scale.append(
                ScaleRow(
                    n,
                    tuple(float(b - a) for a, b in zip(cfg.venue.min, cfg.venue.max, strict=True)),
                    status,
                    statistics.median(plans) * 1e3,
                    statistics.median(cores) * 1e3,
                    statistics.median(frames) * 1e3,
                    statistics.median(totals) * 1e3,
                    p95(totals) * 1e3,
                )
            )


def run_service_bench(
    repeats: int = 200, seconds: float = 10.0, small: int = 20, big: int = 100
) -> ServiceBench:
    res = ServiceBench(vehicles_small=small, vehicles_big=big)
    asyncio.run(_small(res, repeats))
    plan_at_scale(res, repeats=max(repeats // 4, 5))
    asyncio.run(_big(res, seconds))
    calm_flight(res)
    return res


def markdown(r: ServiceBench) -> str:
    return (
        "\n".join(
            [
                "| measure | median | p95 | target |",
                "|---|---:|---:|---:|",
                f"| snapshot -> plan -> every PARAM_SET and the setpoint sent, {r.vehicles_small} "
                f"vehicles | {r.plan_to_wire_ms:.2f} ms | {r.plan_to_wire_p95_ms:.2f} "
                "ms | <= 5 ms |",
                f"|   of which: snapshot / plan (exact) / framing and send | {r.snapshot_ms:.2f} / "
                f"{r.plan_ms:.2f} / {r.send_ms:.2f} ms | | |",
                f"| every TX power confirmed, {r.vehicles_small} vehicles on loopback | "
                f"{r.all_confirmed_ms:.1f} ms | {r.all_confirmed_p95_ms:.1f} ms | <= 50 ms |",
                f"| daemon CPU, {r.vehicles_big} vehicles at 10 Hz telemetry "
                f"({r.daemon_messages_per_s:,.0f} msg/s) | {r.daemon_cpu_share:.1%} of one core "
                "| | < 25 % |",
                "| FGW moves per hour, demand dithering around an MCS threshold "
                f"({r.calm_trace_periods} periods): today's rule / calm flight | "
                f"{r.moves_per_hour_optimal:.0f} / {r.moves_per_hour_calm:.0f} "
                f"({r.path_m_per_hour_optimal:.0f} m / {r.path_m_per_hour_calm:.0f} m flown) | "
                "| calm <= 1 |",
            ]
            + [
                f"| plan-to-wire in one process, {x.faps} FAPs ({x.venue_m[0]:.0f} x "
                f"{x.venue_m[1]:.0f} x {x.venue_m[2]:.0f} m, {x.status}): plan / of which the "
                f"solver core / framing | {x.plan_to_wire_ms:.2f} ms ({x.plan_ms:.2f} / "
                f"{x.core_ms:.2f} / {x.framing_ms:.2f}) | {x.plan_to_wire_p95_ms:.2f} ms | "
                + ("<= 5 ms |" if x.faps == 1000 else "|")
                for x in r.scale
            ]
            + ([""] + [f"note: {x}" for x in r.notes] if r.notes else [])
        )
        + "\n"
    )


def write(r: ServiceBench, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j, md = out_dir / "bench-service.json", out_dir / "bench-service.md"
    j.write_text(json.dumps(asdict(r), indent=2) + "\n")
    md.write_text(markdown(r))
    return [j, md]


if __name__ == "__main__":  # pragma: no cover
    print(markdown(run_service_bench()))
