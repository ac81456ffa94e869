"""``fgwp-mav bench-fleet --links``: the receive path's cost over each transport, as a ratio to
pymavlink's bare decoder measured in the same run (these machines are noisy; a ratio holds).

For each case a second process blasts the same fleet traffic mix at the link for a few seconds,
and the receiving process counts MAVLink messages handled (decoded, deduplicated, routed and
dispatched to the registry and the clients) per CPU-second of its own:

* ``udp``: N vehicle sockets to one ``udpin`` link (the field's Wi-Fi case);
* ``udp+forward``: the same with one ``forward`` endpoint (a second ground station) receiving
  every frame again, unchanged;
* ``tcp``: one TCP stream carrying every vehicle (SITL, mavlink-router in front);
* ``pty``: one pseudo-terminal carrying every vehicle (a telemetry radio on a serial port);
* ``udp+forward+tlog``: ``udp+forward`` with every frame also recorded by the tlog recorder
  (:mod:`fleet.tlog`, its writer thread's CPU counted: the whole process's CPU time is measured).

``udp+tlog`` (the tlog without forwarding) is a further case for ``run_links_bench(cases=...)``.
``observer_factory`` adds a further raw frame observer to the link in every case.

The machine is noisy (other processes share its cores), so the cases run interleaved: ``rounds``
rounds of (the bare decoder, then every case), each case's figure the median of its rounds, and
every ratio one of medians measured in the same run.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import socket
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.fleet import Fleet, FleetConfig
from fleet.link import LinkConfig, RawObserver
from fleet.transport import LinkUrl, parse_link_url

from .fleet import ORIGIN, decoder_alone_msgs_per_s, traffic_mix

CASES = ("udp", "udp+forward", "udp+forward+tlog", "tcp", "pty")


@dataclass
class LinkCase:
    """One case over every round: its median rate, the ratios of medians, the rounds' rates."""

    name: str
    msgs_handled: int = 0  # over every round
    msgs_per_cpu_s: float = 0.0  # the median of the rounds
    ratio_to_decoder: float = 0.0  # median / the decoder's median
    ratio_to_udp: float = 0.0  # median / the udp case's median (0: udp not run)
    forwarded_frames: int = 0  # datagrams sent to the forward endpoint, over every round
    rounds_msgs_per_cpu_s: list[float] = field(default_factory=list)
    note: str = ""


@dataclass
class LinksBenchResult:
    vehicles: int
    seconds: float
    rounds: int = 1
    decoder_alone_msgs_per_s: float = 0.0  # the median of the rounds
    decoder_rounds_msgs_per_s: list[float] = field(default_factory=list)
    cases: list[LinkCase] = field(default_factory=list)


def _blast_main(
    kind: str,
    target: Any,
    n: int,
    seconds: float,
    datagrams: list[bytes],
    info: Any,
    ready: Any,
    go: Any,
    done: Any,
    stop: Any,
) -> None:
    """The sending process: blocking sockets / pty writes in a plain loop, as fast as it can.
    ``done`` is set when the last write is through; a TCP or pty sender then keeps its end open
    until ``stop`` (the receiver closed its link first), at most 5 s."""
    if kind == "pty":
        master, slave = os.openpty()
        import tty

        tty.setraw(slave)
        info.put(os.ttyname(slave))
        ready.set()
        go.wait(30)
        blob = b"".join(datagrams)
        t_end = time.monotonic() + seconds
        sent = 0
        while time.monotonic() < t_end:
            os.write(master, blob)  # blocks when the line is full, as a radio's buffer would
            sent += len(datagrams)
        info.put(sent)
        done.set()
        stop.wait(5)
        os.close(master)
        os.close(slave)
        return
    if kind == "tcp":
        s = socket.create_connection(target)
        ready.set()
        go.wait(30)
        blob = b"".join(datagrams)
        t_end = time.monotonic() + seconds
        sent = 0
        while time.monotonic() < t_end:
            s.sendall(blob)
            sent += len(datagrams)
        info.put(sent)
        done.set()
        stop.wait(5)
        s.close()
        return
    socks = []
    for _ in range(n):
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        u.bind(("127.0.0.1", 0))
        socks.append(u)
    ready.set()
    go.wait(30)
    per = max(1, len(datagrams) // n)
    t_end = time.monotonic() + seconds
    sent = 0
    while time.monotonic() < t_end:
        for k, d in enumerate(datagrams):
            try:
                socks[(k // per) % n].sendto(d, target)
            except BlockingIOError:
                pass
        sent += len(datagrams)
        time.sleep(0)  # let the receiver have the core now and then (2 cores, shared)
    info.put(sent)
    done.set()
    for u in socks:
        u.close()


async def _case(
    kind: str,
    n: int,
    seconds: float,
    datagrams: list[bytes],
    observer_factory: Callable[[], RawObserver] | None,
) -> tuple[LinkCase, tuple[int, int] | None]:
    """One round of one case: its rate, and the tlog's (records, dropped) when it records."""
    ctx = mp.get_context("spawn")
    info, ready, go, done, stop = ctx.Queue(), ctx.Event(), ctx.Event(), ctx.Event(), ctx.Event()
    res = LinkCase(kind)
    forward_sink = None
    links: tuple[LinkUrl, ...] = ()
    forward: tuple[LinkUrl, ...] = ()
    proc = None
    if kind == "pty":
        proc = ctx.Process(
            target=_blast_main,
            args=(kind, None, n, seconds, datagrams, info, ready, go, done, stop),
            daemon=True,
        )
        proc.start()
        slave = await asyncio.to_thread(info.get, True, 20)
        links = (parse_link_url(f"serial://{slave}:115200"),)
    elif kind == "tcp":
        links = (parse_link_url("tcpin://127.0.0.1:0"),)
    else:
        links = (parse_link_url("udpin://127.0.0.1:0"),)
    if kind.startswith("udp+forward"):
        forward_sink = socket.socket(
            socket.AF_INET, socket.SOCK_DGRAM
        )  # a station that reads nothing
        forward_sink.bind(("127.0.0.1", 0))
        forward = (LinkUrl("udpout", "127.0.0.1", forward_sink.getsockname()[1]),)
    cfg = FleetConfig(
        link=LinkConfig(links=links, forward=forward, max_datagrams_per_s_per_peer=1e12),
        origin=ORIGIN,
    )
    recorder = None
    tlog_dir = None
    tlog_counts: tuple[int, int] | None = None
    try:
        async with Fleet.open(cfg) as fleet:
            if observer_factory is not None:
                fleet.link.raw_observers.append(observer_factory())
            if kind.endswith("+tlog"):
                import tempfile

                from fleet.tlog import TlogConfig, TlogRecorder

                tlog_dir = tempfile.TemporaryDirectory(prefix="fgwp-bench-tlog-")
                recorder = TlogRecorder(
                    TlogConfig(Path(tlog_dir.name), max_mb=1e6, min_free_mb=0.0)
                )
                recorder.attach(fleet.link, fleet.registry)
                recorder.start()
            if proc is None:
                target = fleet.link.local_address
                proc = ctx.Process(
                    target=_blast_main,
                    args=(kind, target, n, seconds, datagrams, info, ready, go, done, stop),
                    daemon=True,
                )
                proc.start()
            while not ready.is_set():
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.2)  # the TCP connection accepted
            m0, c0 = fleet.link.counters["messages"], time.process_time()
            go.set()
            await asyncio.sleep(seconds)
            res.msgs_handled = fleet.link.counters["messages"] - m0
            res.msgs_per_cpu_s = res.msgs_handled / max(time.process_time() - c0, 1e-9)
            res.forwarded_frames = sum(
                i.stats.tx_frames for i in fleet.link.links.values() if i.forward
            )
            if recorder is not None:
                recorder.stop()  # inside the measured process, after the measured window
                c = recorder.counters
                tlog_counts = (c["records"], c["dropped_queue_full"])
            # still reading until the sender's last write is through: a full pty would block it
            # (and its process) until the join below gave up
            await asyncio.to_thread(done.wait, 5)
    finally:
        stop.set()  # the link is closed: the sender may close its end
        if tlog_dir is not None:
            tlog_dir.cleanup()
        if proc is not None:
            proc.join(5)
            if proc.is_alive():
                proc.terminate()
        if forward_sink is not None:
            forward_sink.close()
    return res, tlog_counts


def run_links_bench(
    vehicles: int = 100,
    seconds: float = 3.0,
    cases: tuple[str, ...] = CASES,
    observer_factory: Callable[[], RawObserver] | None = None,
    rounds: int = 3,
) -> LinksBenchResult:
    """``rounds`` rounds of (the decoder baseline, then each case); each figure the median of its
    rounds, the ratios of medians (to the decoder and to the ``udp`` case)."""
    res = LinksBenchResult(vehicles, seconds, rounds)
    datagrams = traffic_mix(vehicles)
    by_name = {kind: LinkCase(kind) for kind in cases}
    tlog_counts_by_kind: dict[str, list[int]] = {}  # (records, dropped) over the rounds
    nothing: set[str] = set()
    for _ in range(rounds):
        res.decoder_rounds_msgs_per_s.append(decoder_alone_msgs_per_s(datagrams))
        for kind in cases:
            c, tlog_counts = asyncio.run(
                _case(kind, vehicles, seconds, datagrams, observer_factory)
            )
            agg = by_name[kind]
            agg.msgs_handled += c.msgs_handled
            agg.forwarded_frames += c.forwarded_frames
            agg.rounds_msgs_per_cpu_s.append(c.msgs_per_cpu_s)
            if c.msgs_handled == 0:
                nothing.add(kind)
            if tlog_counts is not None:
                total = tlog_counts_by_kind.setdefault(kind, [0, 0])
                total[0] += tlog_counts[0]
                total[1] += tlog_counts[1]
    res.decoder_alone_msgs_per_s = statistics.median(res.decoder_rounds_msgs_per_s)
    udp = statistics.median(by_name["udp"].rounds_msgs_per_cpu_s) if "udp" in by_name else 0.0
    for kind in cases:
        agg = by_name[kind]
        agg.msgs_per_cpu_s = statistics.median(agg.rounds_msgs_per_cpu_s)
        agg.ratio_to_decoder = agg.msgs_per_cpu_s / res.decoder_alone_msgs_per_s
        agg.ratio_to_udp = agg.msgs_per_cpu_s / udp if udp else 0.0
        if kind in tlog_counts_by_kind:
            records, dropped = tlog_counts_by_kind[kind]
            agg.note = f"{records:,} tlog records, {dropped:,} dropped (queue full)"
        if kind in nothing:
            agg.note = (agg.note + "; " if agg.note else "") + "nothing arrived in a round"
        res.cases.append(agg)
    return res


def markdown(r: LinksBenchResult) -> str:
    lines = [
        f"| receive path ({r.vehicles} vehicles, {r.seconds:g} s each, median of {r.rounds} "
        "interleaved rounds) | msg per CPU-s | of the bare decoder | against udp |",
        "|---|---:|---:|---:|",
        f"| pymavlink decoder alone (baseline) | {r.decoder_alone_msgs_per_s:,.0f} | 100 % | |",
    ]
    for c in r.cases:
        extra = f" ({c.forwarded_frames:,} forwarded)" if c.name.startswith("udp+forward") else ""
        against = f"{c.ratio_to_udp:.2f}" if c.ratio_to_udp else ""
        lines.append(
            f"| {c.name}{extra} | {c.msgs_per_cpu_s:,.0f} | {c.ratio_to_decoder:.0%} | {against} |"
            + (f" {c.note}" if c.note else "")
        )
    return "\n".join(lines) + "\n"
