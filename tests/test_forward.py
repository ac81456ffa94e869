"""Living beside another ground station (issue 14 part 2): the fleet's frames forwarded unchanged to
a second ground station (a real pymavlink connection), its requests routed back to the fleet by
target (or dropped and counted when read-only), and MAVProxy between the sim and ``dispatch``."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from aio import free_udp_port, run
from helpers import ORIGIN, cli, start, stop

from fleet import Fleet, FleetConfig, LinkConfig
from fleet.codec import import_mavutil
from fleet.transport import parse_link_url
from sim.fleet import SimFleet
from sim.vehicle import VehicleSpec

mavutil = import_mavutil()

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def specs(n_faps: int = 3) -> list[VehicleSpec]:
    out = [VehicleSpec(system_id=1, role="fgw", start_enu_m=(0.0, 0.0, 10.0))]
    out += [
        VehicleSpec(system_id=s, role="fap", start_enu_m=(float(s), -2.0, 8.0))
        for s in range(2, 2 + n_faps)
    ]
    return out


@contextlib.asynccontextmanager
async def fleet_with_forward(forward_commands: bool = True):
    port = free_udp_port()
    gs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=254, source_component=190
    )
    cfg = FleetConfig(
        link=LinkConfig(
            listen=parse_link_url("udpin://127.0.0.1:0"),
            forward=(parse_link_url(f"udpout://127.0.0.1:{port}"),),
            forward_commands=forward_commands,
        ),
        origin=ORIGIN,
    )
    async with Fleet.open(cfg) as fleet:
        sim = SimFleet(specs(), gcs=[fleet.link.local_address], origin=ORIGIN, speed=2.0)
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            assert not await fleet.wait_for_vehicles({1, 2, 3, 4}, 10.0)
            yield fleet, sim, gs
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()
            gs.close()


def _drain(gs, seconds: float, want=None) -> list:
    """Read the ground station's socket (blocking: run in a thread) for ``seconds`` or until
    ``want``."""
    got, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = gs.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        got.append(m)
        if want is not None and want(m):
            break
    return got


def test_a_second_ground_station_sees_every_vehicle_and_reads_a_fap_parameter_through_us():
    async def main():
        async with fleet_with_forward() as (fleet, sim, gs):
            fwd = next(n for n, i in fleet.link.links.items() if i.forward)
            heard: set[bytes] = set()  # the raw frame observers see what came in from the fleet
            fleet.link.raw_observers.append(
                lambda direction, data, name, t: (
                    heard.add(bytes(data)) if direction == "rx" and name != fwd else None
                )
            )
            msgs = await asyncio.to_thread(_drain, gs, 3.0)
            assert len(msgs) > 100 and all(
                bytes(m.get_msgbuf()) in heard for m in msgs[-100:]
            )  # byte for byte
            beats = {m.get_srcSystem() for m in msgs if m.get_type() == "HEARTBEAT"}
            assert beats >= {1, 2, 3, 4}
            assert any(
                m.get_type() == "GLOBAL_POSITION_INT" for m in msgs
            )  # telemetry too, frames unchanged
            assert fleet.link.links[fwd].stats.tx_frames > 20

            def read_param():
                gs.mav.param_request_read_send(3, 191, b"WIFI_TXPWR", -1)
                return _drain(
                    gs, 5.0, lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 3
                )

            got = await asyncio.to_thread(read_param)
            pv = [m for m in got if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 3]
            assert pv and pv[-1].param_id == "WIFI_TXPWR" and pv[-1].get_srcComponent() == 191
            assert pv[-1].param_value == pytest.approx(float(sim.by_id[3].tx_power_dbm))
            assert fleet.link.counters["forwarded_in"] >= 1
            assert (
                fleet.params.counters["set_sent"] == 0
            )  # it was the other station's read, not ours

    run(main(), 40.0)


def test_a_read_only_forward_endpoint_has_its_commands_dropped_and_counted():
    async def main():
        async with fleet_with_forward(forward_commands=False) as (fleet, sim, gs):
            await asyncio.to_thread(
                _drain, gs, 1.0
            )  # it has heard us (mavutil answers the last sender)
            before = float(sim.by_id[2].tx_power_dbm)

            def try_write():
                gs.mav.param_set_send(2, 191, b"WIFI_TXPWR", 3.0, 9)
                return _drain(
                    gs, 1.5, lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 2
                )

            got = await asyncio.to_thread(try_write)
            assert not [m for m in got if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 2]
            assert float(sim.by_id[2].tx_power_dbm) == before
            assert (
                fleet.link.counters["forward_dropped"] >= 1
                and fleet.link.counters["forwarded_in"] == 0
            )

    run(main(), 40.0)


@pytest.mark.skipif(
    not MAVPROXY.exists() and not os.environ.get("FGWP_MAV_REQUIRE_PEERS"),
    reason="mavproxy.py is not installed beside this Python (`make test` installs it)",
)
def test_dispatch_converges_through_mavproxy_between_the_sim_and_us(tmp_path):
    assert MAVPROXY.exists(), f"FGWP_MAV_REQUIRE_PEERS is set but {MAVPROXY} is missing"
    master, daemon_port = free_udp_port(), free_udp_port()
    sim_toml = tmp_path / "sim.toml"
    sim_toml.write_text(
        textwrap.dedent(f"""
        [sim]
        link = "udpout://127.0.0.1:{master}"
        speed = 3.0
        [fgw]
        position = [0.0, 0.0, 6.0]
        [[fap]]
        system_id = 2
        position = [-6.0, -5.0, 8.0]
        demand = {{ kind = "constant", mbps = 120.0 }}
        [[fap]]
        system_id = 3
        position = [6.0, -4.0, 20.0]
        demand = {{ kind = "constant", mbps = 90.0 }}
    """)
    )
    svc = tmp_path / "service.toml"
    svc.write_text(
        textwrap.dedent(f"""
        [mavlink]
        listen = "udpin:127.0.0.1:{daemon_port}"
        [fleet]
        gateway = 1
        access_points = [2, 3]
        [log]
        decision_log = "{tmp_path / "decisions.jsonl"}"
    """)
    )
    proxy = subprocess.Popen(
        [
            sys.executable,
            str(MAVPROXY),
            "--master",
            f"udpin:127.0.0.1:{master}",
            "--out",
            f"udpout:127.0.0.1:{daemon_port}",
            "--daemon",
            "--non-interactive",
            "--nowait",
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sim = start("sim", "--config", str(sim_toml), "--status-period-s", "5")
    try:
        r = cli(
            "dispatch",
            "--config",
            str(svc),
            "--json",
            "--wait-arrival",
            "--timeout",
            "20",
            timeout_s=120,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        out = json.loads(r.stdout)
        assert out["all_confirmed"] and out["arrived"] and set(out["confirmed"]) == {"1", "2", "3"}
    finally:
        for p in (sim, proxy):
            stop(p)
