"""The simulated fleet on the transport seam: ``--gcs A:P,B:P`` reaches both ground stations, the
whole fleet on one TCP link in both directions (``fgwp-mav sim --link tcpin://…`` as a real
process), and a sim behind a TCP client link that the fleet serves."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import subprocess
import sys

from aio import free_tcp_port, run, until
from helpers import ORIGIN

from fleet import Fleet, FleetConfig, LinkConfig
from fleet.transport import LinkUrl, UdpTransport, parse_link_url
from sim.config import SimConfig, SimConfigError, build_fleet
from sim.runner import apply_flags


def test_sim_gcs_list_sends_to_every_ground_station(tmp_path):
    async def main():
        heard: dict[int, set[int]] = {0: set(), 1: set()}
        stations = [UdpTransport(LinkUrl("udpin", "127.0.0.1", 0)) for _ in range(2)]
        for i, gs in enumerate(stations):
            await gs.start(
                lambda data, peer, i=i: heard[i].add(data[5]) if data[:1] == b"\xfd" else None,
                lambda what, peer: None,
            )
        gcs = ",".join(f"127.0.0.1:{gs.local_address[1]}" for gs in stations)
        cfg = apply_flags(SimConfig(), faps=2, gcs=gcs, speed=5.0)
        sim = build_fleet(cfg, tmp_path)
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            assert await until(lambda: heard[0] >= {1, 2, 3} and heard[1] >= {1, 2, 3}, 5.0)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()
            for gs in stations:
                gs.close()

    run(main())
    for bad in ("127.0.0.1:1,nothing", "127.0.0.1:14550,tcpin://127.0.0.1:5"):
        try:
            apply_flags(SimConfig(), gcs=bad)
        except SimConfigError as e:
            assert str(e).startswith("--gcs")
        else:
            raise AssertionError(f"{bad!r} accepted")


def test_sim_process_on_one_tcp_server_link_is_dispatchable_over_tcpout():
    port = free_tcp_port()
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fgwp_mav.cli",
            "sim",
            "--faps",
            "3",
            "--speed",
            "2",
            "--link",
            f"tcpin://127.0.0.1:{port}",
            "--duration-s",
            "60",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:

        async def main():
            url = parse_link_url(
                f"tcpout://127.0.0.1:{port}"
            )  # started before the sim listens: it retries
            async with Fleet.open(
                FleetConfig(link=LinkConfig(links=(url,)), origin=ORIGIN)
            ) as fleet:
                missing = await fleet.wait_for_vehicles({1, 2, 3, 4}, 20.0, need_position=True)
                assert not missing
                for s in (1, 2, 3, 4):
                    assert fleet.link.components[(s, 1)].link == str(url)
                results = await fleet.params.set_many(
                    [(s, 191) for s in (2, 3, 4)], "WIFI_TXPWR", 7.0
                )
                assert all(r.ok for r in results.values()), results
                assert fleet.link.links[str(url)].stats.rx_frames > 20

        run(main(), 40.0)
    finally:
        p.send_signal(signal.SIGINT)
        try:
            out, err = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
    assert "all on one link tcpin://127.0.0.1" in out + err, (out, err)


def test_sim_as_a_tcp_client_of_the_fleet_reconnects_when_the_fleet_restarts(tmp_path):
    async def main():
        port = free_tcp_port()
        cfg = apply_flags(SimConfig(), faps=1, speed=5.0, link=f"tcpout://127.0.0.1:{port}")
        server = parse_link_url(f"tcpin://127.0.0.1:{port}")
        fleet_cfg = FleetConfig(link=LinkConfig(links=(server,)), origin=ORIGIN)
        sim = build_fleet(cfg, tmp_path)
        await sim.start()  # nobody listens yet: the sim keeps trying
        task = asyncio.create_task(sim.run())
        try:
            for _ in range(2):  # the fleet restarts: the sim's client link reconnects
                async with Fleet.open(fleet_cfg) as fleet:
                    assert not await fleet.wait_for_vehicles({1, 2}, 10.0)
                    assert (await fleet.params.set(2, 191, "WIFI_TXPWR", 5.0)).ok
            assert sim.shared_link.transport.stats.reconnects >= 1
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()

    run(main(), 40.0)


def test_the_simulated_fleet_on_one_serial_line_a_pty(tmp_path):
    import os
    import tty

    from test_links import PtyLine

    async def main():
        master, slave = os.openpty()
        tty.setraw(slave)
        line = PtyLine(master)  # the ground side of the radio: the pty master
        sim = build_fleet(
            apply_flags(SimConfig(), faps=2, speed=5.0, link=f"serial://{os.ttyname(slave)}:57600"),
            tmp_path,
        )
        url = LinkUrl("serial", device="/dev/radio-ground-side", baud=57600)
        cfg = FleetConfig(
            link=LinkConfig(links=(url,)), origin=ORIGIN, transport_factory=lambda u: line.port()
        )
        try:
            async with Fleet.open(cfg) as fleet:
                line.start()
                await sim.start()
                task = asyncio.create_task(sim.run())
                try:
                    assert not await fleet.wait_for_vehicles({1, 2, 3}, 10.0, need_position=True)
                    assert {c.link for c in fleet.link.components.values()} == {str(url)}
                    rs = await fleet.params.set_many([(2, 191), (3, 191)], "WIFI_TXPWR", 9.0)
                    assert all(r.ok for r in rs.values()), rs
                    assert (
                        sim.shared_link.transport.stats.rx_frames >= 2
                    )  # PARAM_SETs came over the line
                finally:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
        finally:
            sim.close()
            line.close()
            os.close(slave)

    run(main(), 40.0)
