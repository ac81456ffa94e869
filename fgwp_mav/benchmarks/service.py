"""``fgwp-mav bench-service``: the daemon's own costs, against the simulated fleet.

* **plan-to-wire**: registry snapshot -> plan (exact solver) -> every PARAM_SET and the FGW's
  setpoint framed and handed to the socket, for 20 vehicles (no waiting for any answer);
* **all confirmed**: the TX power of every vehicle confirmed (PARAM_SET -> PARAM_VALUE echoes) on
  loopback, 20 vehicles;
* **daemon CPU**: the daemon with 100 vehicles sending telemetry at 10 Hz, the simulated fleet in
  another process, after the placement has converged.
* **plan-to-wire at scale**: the same chain in one process for 20, 100 and 1 000 FAPs in the paper's
  venue scaled to its density (20 FAPs in 15 x 15 x 20 m), from a snapshot of plain
  ``VehicleSnapshot`` values: ``plan()`` (FAP selection, the Scenario, ``solve()``), then the
  daemon's own calls: ``fleet.params.set_many`` (every first PARAM_SET framed in one batch) until
  the last PARAM_SET is handed to the link's transport, and ``Offboard.set_target`` (a new stream:
  the FGW's setpoint framed at once). The fleet link is the real one over a transport that takes
  the frames and sends nothing (:class:`_FrameSink`: the framing is measured, not the socket).
  MAVLink has at most 255 systems on one network, so the 1 001 targets are distinct (system,
  component) pairs (:func:`scale_targets`; framing costs the same for any address). Beside it,
  interleaved, the baseline: the FAP rules one FAP at a time and one ``set()`` task per target
  framing through pymavlink's encoder (``set_many`` before the batch). Wall clock and this
  thread's CPU clock; the parts of ``plan()`` timed apart (CPU clock), the solver core
  (``diagnostics.solve_time_s``) apart.
* **calm flight**: FGW moves per hour on one recorded demand trace (one FAP's demand random-walks
  around the MCS 2 threshold, 3 x 58.5 Mbit/s, one value per planning period), replayed through the
  planner with today's move rule (``move_rule = "optimal"``, no MCS hysteresis) and with the calm
  rule, side by side in the same run (:func:`calm.replay_moves`).

Medians over repeats; the breakdown of plan-to-wire (snapshot, solve, send) is reported too.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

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
    # the parts of plan(), each timed apart on the same snapshot in the same repeat, CPU clock
    select_ms: float = 0.0
    scenario_ms: float = 0.0
    solve_ms: float = 0.0  # solve() end to end (core_ms is its core)
    setpoint_ms: float = (
        0.0  # of framing_ms: the FGW's setpoint (Offboard.set_target, a new stream)
    )
    # the baseline, side by side: the selection one FAP at a time, one set() task per PARAM_SET
    # through pymavlink's encoder (set_many before the batch)
    baseline_select_ms: float = 0.0
    baseline_framing_ms: float = 0.0
    baseline_plan_to_wire_ms: float = 0.0
    baseline_plan_to_wire_p95_ms: float = 0.0
    # the same chains on this thread's CPU clock (the machine is shared: wall time includes the
    # moments another process had the core)
    plan_to_wire_cpu_ms: float = 0.0
    plan_to_wire_cpu_p95_ms: float = 0.0
    baseline_plan_to_wire_cpu_ms: float = 0.0
    # framing every PARAM_SET alone (CPU clock): fleet.codec.pack_param_sets, and pymavlink's
    # encoder (param_set_encode, then fleet.codec.pack) frame by frame
    packer_ms: float = 0.0
    encoder_ms: float = 0.0
    # not in the chain: those frames sent through a UDP socket on loopback, one sendto each
    socket_ms: float = 0.0
    repeats: int = 0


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
    # [planner] solver_kernel of the run: "numba" loads the compiled kernels before any timing,
    # as the daemon does at start-up
    solver_kernel: str = "numpy"
    kernel_warm_up_s: float = 0.0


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
                fleet.link.send_param_sets(  # set_many's first writes, framed in one batch
                    [(s, r.tx_power_component) for s in range(1, n + 1)],
                    r.tx_power_param.encode(),
                    p.tx_power_dbm,
                    int(ParamType.REAL32),
                )
                fleet.offboard.set_target(cfg.fleet.gateways[0], p.fgw_target_geo)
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
            fleet.offboard.stop(cfg.fleet.gateways[0])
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
            # "auto": every vehicle with a demand but the FGW (ids beyond 255 are no MAVLink system
            # a config may name; the bench's are distinct (system, component) pairs on the wire)
            "fleet": {"access_points": "auto"},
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


class _FrameSink:
    """A fleet-link end that takes every frame and sends nothing (the framing is measured, not the
    socket): the time the ``expect``-th PARAM_SET was handed to it, and an event then."""

    url: Any = None
    local_address: Any = ("bench", 0)

    def __init__(self) -> None:
        from fleet.transport import TransportStats

        self.stats = TransportStats()
        self.expect, self.param_sets, self.last_s, self.last_cpu_s = 0, 0, 0.0, 0.0
        self.done = asyncio.Event()

    def reset(self, expect: int) -> None:
        self.expect, self.param_sets, self.last_s, self.last_cpu_s = expect, 0, 0.0, 0.0
        self.done.clear()

    async def start(self, on_receive: Any, on_state: Any) -> None:
        pass

    def send(self, data: bytes, peer: Any) -> None:
        self.stats.tx_frames += 1
        if data[7:10] == _PARAM_SET_ID:
            self.param_sets += 1
            if self.param_sets == self.expect:
                self.last_s, self.last_cpu_s = time.perf_counter(), time.thread_time()
                self.done.set()

    def default_peers(self) -> list[Any]:
        return [("vehicles", 0)]

    def close(self) -> None:
        pass


_PARAM_SET_ID = (23).to_bytes(3, "little")


def scale_targets(n: int) -> list[tuple[int, int]]:
    """The FGW (system 1) and ``n`` FAPs as ``n + 1`` distinct MAVLink (system, component)
    addresses: MAVLink has at most 255 systems on one network, so the FAPs' systems cycle over
    2..255 and their components count the cycles (framing costs the same for any address)."""
    return [(1, 1)] + [(2 + k % 254, 1 + k // 254) for k in range(n)]


async def _one_by_one(params: Any, targets: list[tuple[int, int]], name: str, value: float) -> None:
    """The baseline: ``set_many`` as it was, one ``set()`` task per target, each framing its
    PARAM_SET through pymavlink's encoder when it starts."""
    async with asyncio.TaskGroup() as tg:
        for s, c in targets:
            tg.create_task(params.set(s, c, name, value))


async def _plan_and_send(
    cfg: ServiceConfig,
    snap: dict[int, VehicleSnapshot],
    send: Any,
    marks: dict[str, Any],
    sink: _FrameSink,
) -> None:
    """The daemon's chain in one step, as the dispatcher awaits it: ``plan()``, then ``await
    send(power)`` (``set_many``: every first PARAM_SET out before it waits for an echo). The
    clocks before and after the plan, and the plan, go to ``marks``; without a plan nothing is
    sent (``sink`` is told at once)."""
    marks["c0"], marks["t0"] = time.thread_time(), time.perf_counter()
    p = plan(cfg, dict(snap))
    marks["c1"], marks["t1"] = time.thread_time(), time.perf_counter()
    marks["plan"] = p
    if p.tx_power_dbm is not None and p.fgw_target_geo is not None:
        await send(p.tx_power_dbm)
    else:
        sink.done.set()


async def _wire(sink: _FrameSink, chain: Any, n: int) -> tuple[float, float]:
    """Run ``chain`` (a coroutine sending ``n`` PARAM_SETs) until the last one is on the wire;
    that moment (perf_counter, and this thread's CPU clock). Then it is cancelled (no vehicle
    answers)."""
    sink.reset(n)
    task = asyncio.ensure_future(chain)
    try:
        await asyncio.wait_for(sink.done.wait(), 30)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return sink.last_s, sink.last_cpu_s


class _Udp:
    """A UDP socket pair on loopback: what handing the frames to a socket costs (not in the chain:
    the chain's transport takes them and sends nothing)."""

    def __init__(self) -> None:
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", 0))
        self.rx.setblocking(False)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.setblocking(False)
        self.to = self.rx.getsockname()

    def send_all(self, frames: list[bytes]) -> float:
        """CPU seconds to ``sendto`` every frame (then what arrived is read and dropped)."""
        c0 = time.thread_time()
        for f in frames:
            with contextlib.suppress(BlockingIOError):  # a full buffer drops, as UDP would
                self.tx.sendto(f, self.to)
        c1 = time.thread_time()
        with contextlib.suppress(BlockingIOError):
            while True:
                self.rx.recv(512)
        return c1 - c0

    def close(self) -> None:
        self.rx.close()
        self.tx.close()


async def _plan_at_scale(res: ServiceBench, sizes: tuple[int, ...], repeats: int) -> None:
    udp = _Udp()
    try:
        for n in sizes:
            if not await _plan_at_size(res, n, repeats, udp):
                return
    finally:
        udp.close()


async def _plan_at_size(res: ServiceBench, n: int, repeats: int, udp: _Udp) -> bool:
    """One row of :attr:`ServiceBench.scale` (False: no plan, in ``res.notes``)."""
    import gc

    from fleet.codec import new_codec, pack, pack_param_sets

    from ..placement import solve
    from ..service.fap_select import select_faps_one_by_one
    from ..service.planner import scenario_for, select_faps

    codec, real32 = new_codec(255, 190), int(ParamType.REAL32)
    cfg, snap = scale_snapshot(n)
    r = cfg.radio
    name, param_id = r.tx_power_param, r.tx_power_param.encode()
    targets = scale_targets(n)
    sink = _FrameSink()
    cols: dict[str, list[float]] = {
        k: []
        for k in (
            "plan select scenario solve core framing setpoint total select_base framing_base "
            "total_base cpu cpu_base framing_cpu_base packer encoder socket"
        ).split()
    }
    status = ""
    async with Fleet.open(fleet_config(cfg), transport=sink) as fleet:
        params, gw = fleet.params, cfg.fleet.gateways[0]
        with gc_paused():  # collected between repeats, not inside one
            for i in range(repeats):
                for baseline in (i % 2 == 1, i % 2 == 0):  # which goes first alternates
                    gc.collect(0)
                    marks: dict[str, Any] = {}
                    send = (
                        functools.partial(_one_by_one, params, targets, name)
                        if baseline
                        else functools.partial(params.set_many, targets, name)
                    )
                    t2, c2 = await _wire(
                        sink, _plan_and_send(cfg, snap, send, marks, sink), len(targets)
                    )
                    p, t0, t1, c0, c1 = (marks[k] for k in ("plan", "t0", "t1", "c0", "c1"))
                    if p.tx_power_dbm is None or p.fgw_target_geo is None:
                        res.notes.append(f"{n} FAPs: no plan: " + "; ".join(p.notes))
                        return False
                    fleet.offboard.stop(gw)
                    c3, t3 = time.thread_time(), time.perf_counter()
                    fleet.offboard.set_target(gw, p.fgw_target_geo)  # a new stream: sent now
                    c4, t4 = time.thread_time(), time.perf_counter()
                    frame_s, setpoint_s = t2 - t1, t4 - t3
                    if baseline:
                        cols["framing_base"].append(frame_s + setpoint_s)
                        cols["framing_cpu_base"].append(c2 - c1 + c4 - c3)
                        continue
                    cols["cpu"].append(c1 - c0 + c2 - c1 + c4 - c3)
                    plan_cpu_s = c1 - c0
                    status = p.status
                    cols["plan"].append(t1 - t0)
                    cols["core"].append(p.solve_time_s)
                    cols["framing"].append(frame_s + setpoint_s)
                    cols["setpoint"].append(setpoint_s)
                    cols["total"].append(t1 - t0 + frame_s + setpoint_s)
                # the parts of plan(), each timed apart on the same snapshot, on both clocks
                clocks = []
                for clock in (time.perf_counter, time.thread_time):
                    t0 = clock()
                    faps, _ = select_faps(cfg, dict(snap))
                    t1 = clock()
                    select_faps_one_by_one(cfg, dict(snap))
                    t2 = clock()
                    sc = scenario_for(cfg, faps)
                    t3 = clock()
                    solve(sc)
                    t4 = clock()
                    clocks.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3))
                (sel, sel_base, _, _), (sel_cpu, sel_base_cpu, scen_cpu, solve_cpu) = clocks
                cols["select"].append(sel_cpu)  # the parts as reported: on the CPU clock
                cols["select_base"].append(sel_base_cpu)
                cols["scenario"].append(scen_cpu)
                cols["solve"].append(solve_cpu)
                # the framing alone: the batch packer, pymavlink's encoder frame by frame, and
                # what sending the frames through a UDP socket would add
                power = p.tx_power_dbm
                c0 = time.thread_time()
                frames = pack_param_sets(codec, targets, param_id, power, real32)
                c1 = time.thread_time()
                for ts, tc in targets:
                    pack(codec.param_set_encode(ts, tc, param_id, power, real32), codec)
                c2 = time.thread_time()
                cols["packer"].append(c1 - c0)
                cols["encoder"].append(c2 - c1)
                cols["socket"].append(udp.send_all(frames))
                # the baseline chain: today's with the selection one FAP at a time and the
                # framing one set() task per target (the same repeat's figures, each clock)
                cols["total_base"].append(
                    cols["total"][-1] - sel - cols["framing"][-1] + sel_base
                    + cols["framing_base"][-1]
                )  # fmt: skip
                cols["cpu_base"].append(
                    plan_cpu_s - sel_cpu + sel_base_cpu + cols["framing_cpu_base"][-1]
                )
        fleet.offboard.stop(gw)
    med = {k: statistics.median(v) * 1e3 for k, v in cols.items()}
    (lx, ly, lz), (hx, hy, hz) = cfg.venue.min, cfg.venue.max
    res.scale.append(
        ScaleRow(
            n,
            (float(hx - lx), float(hy - ly), float(hz - lz)),
            status,
            med["plan"],
            med["core"],
            med["framing"],
            med["total"],
            p95(cols["total"]) * 1e3,
            select_ms=med["select"],
            scenario_ms=med["scenario"],
            solve_ms=med["solve"],
            setpoint_ms=med["setpoint"],
            baseline_select_ms=med["select_base"],
            baseline_framing_ms=med["framing_base"],
            baseline_plan_to_wire_ms=med["total_base"],
            baseline_plan_to_wire_p95_ms=p95(cols["total_base"]) * 1e3,
            plan_to_wire_cpu_ms=med["cpu"],
            plan_to_wire_cpu_p95_ms=p95(cols["cpu"]) * 1e3,
            baseline_plan_to_wire_cpu_ms=med["cpu_base"],
            packer_ms=med["packer"],
            encoder_ms=med["encoder"],
            socket_ms=med["socket"],
            repeats=repeats,
        )
    )
    return True


def plan_at_scale(
    res: ServiceBench, sizes: tuple[int, ...] = SCALE_FAPS, repeats: int = 50
) -> None:
    """Plan-to-wire in one process at each size (see the module docstring), today's chain and
    the baseline's side by side, interleaved."""
    asyncio.run(_plan_at_scale(res, sizes, repeats))


def run_service_bench(
    repeats: int = 200,
    seconds: float = 10.0,
    small: int = 20,
    big: int = 100,
    solver_kernel: str = "numpy",
) -> ServiceBench:
    """Every figure of the module docstring. ``solver_kernel = "numba"``: as the daemon with that
    key, the compiled kernels are loaded first (:func:`fgwp_mav.service.daemon.warm_solver_kernel`)
    and every solve of the run uses them."""
    res = ServiceBench(vehicles_small=small, vehicles_big=big, solver_kernel=solver_kernel)
    if solver_kernel == "numba":
        from ..service.daemon import warm_solver_kernel

        res.kernel_warm_up_s = asyncio.run(warm_solver_kernel())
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
                "| snapshot -> plan -> every PARAM_SET and the setpoint sent, "
                f"{r.vehicles_small} vehicles | "
                f"{r.plan_to_wire_ms:.2f} ms | {r.plan_to_wire_p95_ms:.2f} ms | <= 5 ms |",
                "|   of which: snapshot / plan (exact) / framing and send | "
                f"{r.snapshot_ms:.2f} / {r.plan_ms:.2f} / "
                f"{r.send_ms:.2f} ms | | |",
                f"| every TX power confirmed, {r.vehicles_small} vehicles on loopback | "
                f"{r.all_confirmed_ms:.1f} ms | "
                f"{r.all_confirmed_p95_ms:.1f} ms | <= 50 ms |",
                f"| daemon CPU, {r.vehicles_big} vehicles at 10 Hz telemetry "
                f"({r.daemon_messages_per_s:,.0f} msg/s) | "
                f"{r.daemon_cpu_share:.1%} of one core | | < 25 % |",
                "| FGW moves per hour, demand dithering around an MCS threshold "
                f"({r.calm_trace_periods} periods): "
                "today's rule / calm flight | "
                f"{r.moves_per_hour_optimal:.0f} / {r.moves_per_hour_calm:.0f} "
                f"({r.path_m_per_hour_optimal:.0f} m / {r.path_m_per_hour_calm:.0f} m flown) "
                "| | calm <= 1 |",
            ]
            + [
                f"| plan-to-wire in one process, {x.faps} FAPs ({x.venue_m[0]:.0f} x "
                f"{x.venue_m[1]:.0f} x {x.venue_m[2]:.0f} m, {x.status}): plan / framing "
                f"| {x.plan_to_wire_ms:.2f} ms "
                f"({x.plan_ms:.2f} / {x.framing_ms:.2f}) | {x.plan_to_wire_p95_ms:.2f} ms | "
                + ("<= 5 ms |" if x.faps == 1000 else "|")
                for x in r.scale
            ]
            + _scale_table(r)
            + ([""] + [f"note: {x}" for x in r.notes] if r.notes else [])
        )
        + "\n"
    )


def _scale_table(r: ServiceBench) -> list[str]:
    """The plan-to-wire at scale table: today's chain and the baseline side by side."""
    if not r.scale:
        return []
    return [
        "",
        "Plan-to-wire in one process: today's chain and the baseline (the selection one FAP at a "
        "time, one set() task per PARAM_SET through pymavlink's encoder), interleaved; medians "
        "(ms), wall clock and this thread's CPU clock; the parts of plan() timed apart on the same "
        "snapshot (CPU clock). Solver: "
        + (
            f'the compiled kernels (`[planner] solver_kernel = "numba"`, loaded in '
            f"{r.kernel_warm_up_s:.2f} s before any timing)."
            if r.solver_kernel == "numba"
            else 'the numpy path (`[planner] solver_kernel = "numpy"`, the default).'
        ),
        "",
        "| FAPs | plan-to-wire | p95 | CPU | select | scenario | solve() | of which core "
        "| framing (setpoint) | baseline plan-to-wire | p95 | CPU | baseline select "
        "| baseline framing | packer / encoder alone | UDP sendto (not in the chain) | repeats |",
        "|" + "---:|" * 17,
    ] + [
        f"| {x.faps} | {x.plan_to_wire_ms:.2f} | {x.plan_to_wire_p95_ms:.2f} "
        f"| {x.plan_to_wire_cpu_ms:.2f} | {x.select_ms:.2f} | {x.scenario_ms:.2f} "
        f"| {x.solve_ms:.2f} | {x.core_ms:.2f} | {x.framing_ms:.2f} ({x.setpoint_ms:.3f}) "
        f"| {x.baseline_plan_to_wire_ms:.2f} | {x.baseline_plan_to_wire_p95_ms:.2f} "
        f"| {x.baseline_plan_to_wire_cpu_ms:.2f} | {x.baseline_select_ms:.2f} "
        f"| {x.baseline_framing_ms:.2f} | {x.packer_ms:.2f} / {x.encoder_ms:.2f} "
        f"| {x.socket_ms:.2f} | {x.repeats} |"
        for x in r.scale
    ]


def write(r: ServiceBench, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j, md = out_dir / "bench-service.json", out_dir / "bench-service.md"
    j.write_text(json.dumps(asdict(r), indent=2) + "\n")
    md.write_text(markdown(r))
    return [j, md]


if __name__ == "__main__":  # pragma: no cover
    print(markdown(run_service_bench()))
