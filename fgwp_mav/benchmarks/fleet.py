"""``fgwp-mav bench-fleet``: the fleet link's throughput, CPU and latency, side by side with
pymavlink's decoder alone, in one run.

* decoder alone: pymavlink ``parse_buffer`` over a mix of fleet datagrams (the baseline);
* receive path in process: the same datagrams through :meth:`MavLink.datagram_received` with the
  registry and the param/command clients attached (decoder + our accounting + dispatch);
* receive path over UDP: N vehicles (N sockets in a second process) blast the mix at the link for
  a few seconds; messages handled per CPU-second of the receiving process (one core);
* setpoint streaming: N vehicles' offboard streams at ``rate`` Hz; CPU share of one core;
* parameters: PARAM_SET round trip to one vehicle (median, p95), and the TX power of all N vehicles
  confirmed at once (median over repeats).

The vehicles' process answers PARAM_SET / PARAM_REQUEST_READ on component 191 and counts the
setpoints it gets, so each figure is checked, not just timed.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.codec import new_codec, parse_datagram
from fleet.fleet import Fleet, FleetConfig
from fleet.frames import GeoPoint
from fleet.link import LinkConfig, parse_endpoint
from fleet.modes import PX4_MAIN_OFFBOARD, px4_custom_mode
from fleet.offboard import TYPE_MASK_POSITION_ONLY

from .timing import CpuShare, p95

ORIGIN = GeoPoint(41.1687, -8.6790, 100.0)
# a PX4 quadrotor in OFFBOARD, armed; its onboard computer
_AUTOPILOT_HEARTBEAT = (
    mavlink2.MAV_TYPE_QUADROTOR,
    mavlink2.MAV_AUTOPILOT_PX4,
    mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED,
    px4_custom_mode(PX4_MAIN_OFFBOARD),
    mavlink2.MAV_STATE_ACTIVE,
)
_ONBOARD_HEARTBEAT = (
    mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink2.MAV_AUTOPILOT_INVALID,
    0,
    0,
    mavlink2.MAV_STATE_ACTIVE,
)


def traffic_mix(n_vehicles: int) -> list[bytes]:
    """One second's worth of what a FAP fleet sends, per vehicle: HEARTBEAT x2 components,
    GLOBAL_POSITION_INT x10, POSITION_TARGET_GLOBAL_INT x4, SYS_STATUS, NAMED_VALUE_FLOAT."""
    out = []
    for s in range(1, n_vehicles + 1):
        ap = new_codec(s, 1)
        cc = new_codec(s, 191)
        frames = [
            (ap, ap.heartbeat_encode(*_AUTOPILOT_HEARTBEAT)),
            (cc, cc.heartbeat_encode(*_ONBOARD_HEARTBEAT)),
        ]
        frames += [
            (
                ap,
                ap.global_position_int_encode(
                    i * 100, 411687000 + s * 10, -86790000 + i, 110000, 10000, 0, 0, 0, 0
                ),
            )
            for i in range(10)
        ]
        frames += [
            (
                ap,
                ap.position_target_global_int_encode(
                    i,
                    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    TYPE_MASK_POSITION_ONLY,
                    411688000,
                    -86791000,
                    20.0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                ),
            )
            for i in range(4)
        ]
        frames.append((ap, ap.sys_status_encode(0, 0, 0, 500, 11000, -1, 80, 0, 0, 0, 0, 0, 0)))
        frames.append((cc, cc.named_value_float_encode(0, b"DEM_MBPS", 30.0 + s)))
        for codec, f in frames:
            out.append(f.pack(codec))
            codec.seq = (codec.seq + 1) % 256
    return out


def decoder_alone_msgs_per_s(datagrams: list[bytes], min_time_s: float = 1.0) -> float:
    """Baseline: pymavlink's decoder alone, one datagram at a time (CPU time)."""
    mav = new_codec(robust_parsing=True)
    n = 0
    t0 = time.process_time()
    while time.process_time() - t0 < min_time_s:
        for d in datagrams:
            msgs = mav.parse_buffer(d)
            n += len(msgs) if msgs else 0
    return n / (time.process_time() - t0)


def link_in_process_msgs_per_s(
    datagrams: list[bytes], n_vehicles: int, min_time_s: float = 1.0
) -> float:
    """Our receive path without sockets: decoder + accounting + registry + clients (CPU time)."""

    async def main() -> float:
        cfg = FleetConfig(link=LinkConfig(max_datagrams_per_s_per_peer=1e12), origin=ORIGIN)
        fleet = Fleet(cfg)
        addrs = [("127.0.0.1", 30000 + i) for i in range(n_vehicles)]
        per = max(1, len(datagrams) // n_vehicles)
        t0 = time.process_time()
        while time.process_time() - t0 < min_time_s:
            for i, d in enumerate(datagrams):
                fleet.link.datagram_received(d, addrs[i // per % n_vehicles])
        return fleet.link.counters["messages"] / (time.process_time() - t0)

    return asyncio.run(main())


# --- the vehicles' process ---------------------------------------------------------------------


class _Vehicle(asyncio.DatagramProtocol):
    def __init__(self, sysid: int, gcs: tuple[str, int], stats: dict[str, int], received: Any):
        self.sysid, self.gcs, self.stats, self.received = sysid, gcs, stats, received
        self.ap = new_codec(sysid, 1)
        self.cc = new_codec(sysid, 191)
        self.rx = new_codec(robust_parsing=True)
        self.txpwr = 0.0
        self.t: Any = None

    def connection_made(self, transport: Any) -> None:
        self.t = transport

    def send(self, codec: Any, msg: Any) -> None:
        self.t.sendto(msg.pack(codec), self.gcs)
        codec.seq = (codec.seq + 1) % 256

    def heartbeat(self) -> None:
        self.send(self.ap, self.ap.heartbeat_encode(*_AUTOPILOT_HEARTBEAT))
        self.send(self.cc, self.cc.heartbeat_encode(*_ONBOARD_HEARTBEAT))
        self.send(
            self.ap,
            self.ap.global_position_int_encode(0, 411687000, -86790000, 110000, 10000, 0, 0, 0, 0),
        )

    def datagram_received(self, data: bytes, addr: Any) -> None:
        msgs, _ = parse_datagram(self.rx, data)
        for m in msgs:
            t = m.get_type()
            if t == "SET_POSITION_TARGET_GLOBAL_INT":
                self.received.value += 1
            elif t in ("PARAM_SET", "PARAM_REQUEST_READ") and m.target_component == 191:
                if t == "PARAM_SET":
                    self.txpwr = m.param_value
                real32 = mavlink2.MAV_PARAM_TYPE_REAL32
                self.send(
                    self.cc, self.cc.param_value_encode(b"WIFI_TXPWR", self.txpwr, real32, 1, 0)
                )


def _vehicles_main(
    gcs: tuple[str, int],
    n: int,
    blast_s: float,
    run_s: float,
    datagrams: list[bytes],
    out: Any,
    ready: Any,
    received: Any,
    go: Any,
) -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        stats = {"blasted": 0}
        vs = []
        for i in range(n):

            def factory(i: int = i) -> _Vehicle:
                return _Vehicle(i + 1, gcs, stats, received)

            _, v = await loop.create_datagram_endpoint(factory, local_addr=("127.0.0.1", 0))
            vs.append(v)
        for v in vs:
            v.heartbeat()
        last_hb_start = time.monotonic()
        ready.set()
        while not go.is_set():  # the parent has heard every vehicle
            await asyncio.sleep(0.01)
            if time.monotonic() - last_hb_start > 0.5:
                last_hb_start = time.monotonic()
                for v in vs:
                    v.heartbeat()
        t_end = time.monotonic() + run_s
        t_blast = time.monotonic() + blast_s
        last_hb = time.monotonic()
        k = 0
        per = max(1, len(datagrams) // n)
        while time.monotonic() < t_end:
            if time.monotonic() < t_blast:
                for _ in range(200):  # a burst, then let the loop breathe
                    v = vs[(k // per) % n]
                    v.t.sendto(datagrams[k % len(datagrams)], gcs)
                    k += 1
                stats["blasted"] = k
                await asyncio.sleep(0)
                if time.monotonic() >= t_blast:
                    out.put(dict(stats))
            else:
                await asyncio.sleep(0.05)
            if time.monotonic() - last_hb > 0.5:
                last_hb = time.monotonic()
                for v in vs:
                    v.heartbeat()

    asyncio.run(main())


@dataclass
class FleetBenchResult:
    vehicles: int
    decoder_alone_msgs_per_s: float = 0.0
    link_in_process_msgs_per_s: float = 0.0
    udp_msgs_handled: int = 0
    udp_msgs_sent: int = 0
    udp_msgs_per_cpu_s: float = 0.0
    udp_msgs_per_wall_s: float = 0.0
    setpoint_rate_hz: float = 10.0
    setpoint_cpu_share: float = 0.0
    setpoints_sent_per_vehicle_per_s: float = 0.0
    setpoints_received_per_vehicle_per_s: float = 0.0
    param_rtt_median_ms: float = 0.0
    param_rtt_p95_ms: float = 0.0
    param_all_confirmed_median_ms: float = 0.0
    param_all_confirmed_runs: list[float] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


async def _udp_phases(
    res: FleetBenchResult, datagrams: list[bytes], seconds: float, rate_hz: float
) -> None:
    n = res.vehicles
    cfg = FleetConfig(
        link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")),
        origin=ORIGIN,
        setpoint_rate_hz=rate_hz,
        param_timeout_s=0.2,
        param_retries=5,
    )
    ctx = mp.get_context("spawn")
    async with Fleet.open(cfg) as fleet:
        gcs = fleet.link.local_address
        # phase 1: blast, then phase 2: setpoints, then phase 3: params (the process keeps
        # answering)
        out, ready, go, received = (
            ctx.Queue(),
            ctx.Event(),
            ctx.Event(),
            ctx.Value("q", 0, lock=False),
        )
        total_s = seconds + seconds + 2.0 + 30.0
        proc = ctx.Process(
            target=_vehicles_main,
            args=(gcs, n, seconds, total_s, datagrams, out, ready, received, go),
            daemon=True,
        )
        proc.start()
        try:
            while not ready.is_set():
                await asyncio.sleep(0.05)
            missing = await fleet.wait_for_vehicles(range(1, n + 1), timeout_s=10.0)
            if missing:
                res.notes.append(f"vehicles never heard: {sorted(missing)}")
            go.set()
            m0, share = fleet.link.counters["messages"], CpuShare()
            await asyncio.sleep(seconds)
            res.udp_msgs_handled = fleet.link.counters["messages"] - m0
            cpu, wall = share.cpu_s(), share.wall_s()
            res.udp_msgs_per_cpu_s = res.udp_msgs_handled / cpu
            res.udp_msgs_per_wall_s = res.udp_msgs_handled / wall
            await asyncio.sleep(0.5)  # the blast is over
            # setpoints for every vehicle
            for s in range(1, n + 1):
                fleet.offboard.set_target(s, GeoPoint(41.1688, -8.6791, 120.0))
            await asyncio.sleep(0.2)
            sent0, got0 = fleet.offboard.counters["setpoints"], received.value
            share = CpuShare()
            await asyncio.sleep(seconds)
            cpu, wall = share.cpu_s(), share.wall_s()
            res.setpoint_cpu_share = cpu / wall
            res.setpoints_sent_per_vehicle_per_s = (
                (fleet.offboard.counters["setpoints"] - sent0) / n / wall
            )
            res.setpoints_received_per_vehicle_per_s = (received.value - got0) / n / wall
            for s in range(1, n + 1):
                fleet.offboard.stop(s)
            # parameter round trips
            rtts = []
            for i in range(200):
                t = time.perf_counter()
                r = await fleet.params.set(1, 191, "WIFI_TXPWR", float(i % 20))
                rtts.append((time.perf_counter() - t) * 1e3)
                if not r.ok:
                    res.notes.append(f"param set to vehicle 1 not confirmed: {r.status}")
                    break
            rtts.sort()
            res.param_rtt_median_ms = statistics.median(rtts)
            res.param_rtt_p95_ms = p95(rtts)
            runs = []
            for i in range(15):
                t = time.perf_counter()
                rs = await fleet.params.set_many(
                    [(s, 191) for s in range(1, n + 1)], "WIFI_TXPWR", float(i)
                )
                runs.append((time.perf_counter() - t) * 1e3)
                bad = [k for k, r in rs.items() if not r.ok]
                if bad:
                    res.notes.append(f"run {i}: {len(bad)} vehicles not confirmed")
            res.param_all_confirmed_runs = runs
            res.param_all_confirmed_median_ms = statistics.median(runs)
        finally:
            proc.terminate()
            proc.join(5)
            try:
                res.udp_msgs_sent = out.get(timeout=0.1).get("blasted", 0)
            except Exception:
                res.notes.append("the vehicles' process did not report how much it sent")


def run_fleet_bench(
    vehicles: int = 100, seconds: float = 3.0, rate_hz: float = 10.0
) -> FleetBenchResult:
    res = FleetBenchResult(vehicles=vehicles, setpoint_rate_hz=rate_hz)
    datagrams = traffic_mix(vehicles)
    res.decoder_alone_msgs_per_s = decoder_alone_msgs_per_s(datagrams)
    res.link_in_process_msgs_per_s = link_in_process_msgs_per_s(datagrams, vehicles)
    asyncio.run(_udp_phases(res, datagrams, seconds, rate_hz))
    return res


def write_fleet_bench(res: FleetBenchResult, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j = out_dir / "bench-fleet.json"
    j.write_text(json.dumps(asdict(res), indent=2) + "\n")
    md = out_dir / "bench-fleet.md"
    md.write_text(markdown(res))
    return [j, md]


def markdown(r: FleetBenchResult) -> str:
    return (
        "\n".join(
            [
                f"| measure ({r.vehicles} vehicles) | value | target |",
                "|---|---:|---:|",
                "| pymavlink decoder alone (baseline) | "
                f"{r.decoder_alone_msgs_per_s:,.0f} msg/s | |",
                f"| our receive path, in process | {r.link_in_process_msgs_per_s:,.0f} msg/s "
                f"({r.link_in_process_msgs_per_s / r.decoder_alone_msgs_per_s:.0%} of the "
                "decoder) | |",
                f"| our receive path over UDP, per CPU-second | {r.udp_msgs_per_cpu_s:,.0f} msg/s "
                "| ≥ 20,000 |",
                f"| our receive path over UDP, per wall-second | {r.udp_msgs_per_wall_s:,.0f} "
                f"msg/s ({r.udp_msgs_handled:,} of {r.udp_msgs_sent:,} sent) | |",
                f"| setpoint streams at {r.setpoint_rate_hz:g} Hz: CPU share of one core | "
                f"{r.setpoint_cpu_share:.1%} | < 10 % |",
                "| setpoints per vehicle per second, sent / received | "
                f"{r.setpoints_sent_per_vehicle_per_s:.2f} / "
                f"{r.setpoints_received_per_vehicle_per_s:.2f} | {r.setpoint_rate_hz:g} |",
                f"| PARAM_SET round trip, median (p95) | {r.param_rtt_median_ms:.2f} ms "
                f"({r.param_rtt_p95_ms:.2f} ms) | ≤ 5 ms |",
                f"| TX power of all {r.vehicles} vehicles confirmed, median of "
                f"{len(r.param_all_confirmed_runs)} | {r.param_all_confirmed_median_ms:.1f} ms "
                "| ≤ 100 ms |",
            ]
            + ([""] + [f"note: {n}" for n in r.notes] if r.notes else [])
        )
        + "\n"
    )
