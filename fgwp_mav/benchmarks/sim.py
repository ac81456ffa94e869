"""``fgwp-mav bench-sim``: what the simulated fleet costs. Targets: 100 vehicles in real time
with under 50 % of one core, and 1 000 vehicles at 10x real time with reduced telemetry rates.

Each run sends to a UDP socket nobody reads (the kernel drops what overflows), measures this
process's CPU time over wall time, and checks that the telemetry went out at the configured rates
(messages per simulated second against the rates' own sum), so a fleet that falls behind shows.
"""

from __future__ import annotations

import asyncio
import json
import socket
from dataclasses import asdict, dataclass
from pathlib import Path

from fleet.frames import GeoPoint
from sim.demand import Constant
from sim.fleet import SimFleet, TelemetryRates, measure
from sim.vehicle import VehicleSpec

ORIGIN = GeoPoint(41.1687, -8.6790, 100.0)


@dataclass
class SimBenchRow:
    vehicles: int
    speed: float
    rates: str
    wall_s: float
    cpu_share: float
    messages_per_sim_s: float
    expected_per_sim_s: float
    late_steps: int
    physics_steps: int


def expected_rate(n: int, r: TelemetryRates) -> float:
    per = 2 * r.heartbeat_hz + 2 * r.position_hz + 2 * r.status_hz + r.home_hz
    faps = n - 1
    return n * per + faps * r.demand_hz  # targets: only vehicles that have one (none here)


async def _one(
    n: int, speed: float, rates: TelemetryRates, wall_s: float, sink: tuple[str, int]
) -> SimBenchRow:
    specs = [VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 10.0))]
    specs += [
        VehicleSpec(
            1 + (i - 1) % 250,
            start_enu_m=(float(i % 30), float(i // 30), 8.0),
            demand=Constant(10.0),
        )
        for i in range(2, n + 1)
    ]
    fleet = SimFleet(
        specs, gcs=[sink], origin=ORIGIN, speed=speed, rates=rates, unique_ids=n <= 250
    )
    m = await measure(fleet, wall_s)
    name = "full" if rates == TelemetryRates() else "reduced"
    return SimBenchRow(
        n,
        speed,
        name,
        m.wall_s,
        m.cpu_share,
        m.messages_per_sim_s,
        expected_rate(n, rates),
        fleet.stats.late_steps,
        fleet.stats.steps,
    )


def run_sim_bench(cases: list[tuple[int, float, str]], wall_s: float = 5.0) -> list[SimBenchRow]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    addr = sink.getsockname()[:2]
    try:
        return [
            asyncio.run(
                _one(
                    n,
                    speed,
                    TelemetryRates() if r == "full" else TelemetryRates.reduced(),
                    wall_s,
                    addr,
                )
            )
            for n, speed, r in cases
        ]
    finally:
        sink.close()


def markdown(rows: list[SimBenchRow]) -> str:
    out = [
        "| vehicles | speed | telemetry | CPU (share of one core) | messages per sim-s (expected) "
        "| late steps |",
        "|---:|---:|---|---:|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r.vehicles} | {r.speed:g}x | {r.rates} | {r.cpu_share:.1%} | "
            f"{r.messages_per_sim_s:,.0f} ({r.expected_per_sim_s:,.0f}) | {r.late_steps} of "
            f"{r.physics_steps} |"
        )
    return "\n".join(out) + "\n"


def write(rows: list[SimBenchRow], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j, md = out_dir / "bench-sim.json", out_dir / "bench-sim.md"
    j.write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n")
    md.write_text(markdown(rows))
    return [j, md]
