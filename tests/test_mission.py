"""The fence side of the MAVLink mission protocol: our client (fleet.mission) against the simulated
vehicles (sim.mission), with loss on the link, and both against an independent implementation
(MAVSDK 4.x's geofence plugin as the ground station; skipped without the mavsdk extra) and a
pymavlink-scripted vehicle; the sim enforcing the uploaded fence."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math

import pymap3d
import pytest
from aio import free_udp_port, run, until
from helpers import ORIGIN
from pymavlink.dialects.v20 import common as mavlink2

from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.preflight import fence_contains_venue, venue_fence_items
from fleet.fleet import Fleet, FleetConfig
from fleet.link import LinkConfig, parse_endpoint
from fleet.mission import MissionItem, MissionStatus
from fleet.params import ParamType
from sim.faults import LinkFaults
from sim.fleet import SimFleet
from sim.mission import inside_polygon
from sim.vehicle import VehicleSpec

pytestmark = pytest.mark.timeout(60)

FENCE = mavlink2.MAV_MISSION_TYPE_FENCE


@contextlib.asynccontextmanager
async def fleet_and_sim(
    flavour: str = "px4",
    link: LinkFaults | None = None,
    extra_gcs=(),
    speed: float = 4.0,
    start_enu=(0.0, 0.0, 12.0),
    params=None,
):
    cfg = FleetConfig(
        link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")),
        origin=ORIGIN,
        param_timeout_s=0.3,
        param_retries=8,
    )
    async with Fleet.open(cfg) as fleet:
        spec = VehicleSpec(
            1,
            flavour=flavour,
            role="fgw",
            start_enu_m=start_enu,
            link=link or LinkFaults(),
            params=dict(params or {}),
        )
        sim = SimFleet(
            [spec], gcs=[fleet.link.local_address, *extra_gcs], origin=ORIGIN, speed=speed
        )
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            assert not await fleet.wait_for_vehicles({1}, 10.0, need_position=True)
            yield fleet, sim
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()


def square(cx: float, cy: float, half_m: float) -> list[MissionItem]:
    out = []
    for seq, (x, y) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
        lat, lon, _ = pymap3d.enu2geodetic(
            cx + x * half_m, cy + y * half_m, 0.0, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m
        )
        out.append(
            MissionItem(
                seq,
                mavlink2.MAV_FRAME_GLOBAL_INT,
                mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                4.0,
                x=int(round(lat * 1e7)),
                y=int(round(lon * 1e7)),
            )
        )
    return out


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_fence_upload_download_clear_with_the_sim(flavour):
    async def main():
        async with fleet_and_sim(flavour) as (fleet, sim):
            items = venue_fence_items(ServiceConfig())
            up = await fleet.mission.upload(1, 1, items)
            assert up.ok and up.resent == 0, up
            assert [it.seq for it in sim.fgw.fence.items] == [0, 1, 2, 3]
            down = await fleet.mission.download(1, 1)
            assert down.ok and len(down.items) == 4
            assert all(a.same(b) for a, b in zip(items, down.items, strict=True))
            assert fence_contains_venue(down.items, ServiceConfig())[0]
            clr = await fleet.mission.clear(1, 1)
            assert clr.ok and sim.fgw.fence.items == []
            assert (await fleet.mission.download(1, 1)).items == ()
            # a bad plan is refused with the vehicle's error, and the old fence stays
            await fleet.mission.upload(1, 1, items)
            bad = [MissionItem(0, 0, mavlink2.MAV_CMD_NAV_WAYPOINT)]
            r = await fleet.mission.upload(1, 1, bad)
            assert (
                r.status is MissionStatus.REJECTED and r.ack == mavlink2.MAV_MISSION_INVALID_PARAM1
            ), r
            assert len(sim.fgw.fence.items) == 4

    run(main(), 40)


def test_fence_transfers_converge_over_a_lossy_link():
    async def main():
        async with fleet_and_sim(link=LinkFaults(loss=0.3, duplicate=0.1, reorder=0.1)) as (
            fleet,
            sim,
        ):
            items = square(0.0, 0.0, 40.0) + [
                MissionItem(
                    4,
                    mavlink2.MAV_FRAME_GLOBAL_INT,
                    mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT,
                    x=int(round(ORIGIN.lat_deg * 1e7)),
                    y=int(round(ORIGIN.lon_deg * 1e7)),
                )
            ]
            resent = 0
            for _ in range(2):
                up = await fleet.mission.upload(1, 1, items, timeout_s=0.15, retries=10)
                assert up.ok, up
                down = await fleet.mission.download(1, 1, timeout_s=0.15, retries=10)
                assert down.ok and all(a.same(b) for a, b in zip(items, down.items, strict=True)), (
                    down
                )
                resent += up.resent + down.resent
            assert resent > 0  # the loss was real, and the retries made up for it
            assert [it.command for it in sim.fgw.fence.items] == [it.command for it in items]

    run(main(), 50)


def test_no_vehicle_times_out_with_a_typed_result():
    async def main():
        cfg = FleetConfig(
            link=LinkConfig(
                listen=parse_endpoint("udpin:127.0.0.1:0"),
                peers=(parse_endpoint(f"udpout:127.0.0.1:{free_udp_port()}"),),
            ),
            origin=ORIGIN,
        )
        async with Fleet.open(cfg) as fleet:
            r = await fleet.mission.upload(7, 1, square(0, 0, 10), timeout_s=0.05, retries=2)
            assert r.status is MissionStatus.TIMED_OUT and r.resent == 2 and not r.ok
            d = await fleet.mission.download(7, 1, timeout_s=0.05, retries=1)
            assert d.status is MissionStatus.TIMED_OUT

    run(main(), 10)


@pytest.mark.parametrize(
    "flavour,param,action,mode",
    [
        ("px4", "GF_ACTION", 3, "AUTO.RTL"),
        ("ardupilot", "FENCE_ACTION", 2, "LAND"),
    ],
)
def test_sim_enforces_the_uploaded_fence(flavour, param, action, mode):
    """A vehicle flown out of the polygon does its fence action and reports the breach."""

    async def main():
        enable = {"FENCE_ENABLE": 1} if flavour == "ardupilot" else {}
        async with fleet_and_sim(flavour, params={param: action, **enable}, speed=6.0) as (
            fleet,
            sim,
        ):
            assert (await fleet.mission.upload(1, 1, square(0.0, 0.0, 10.0))).ok
            v = sim.fgw
            assert v.fence.breach(v.position_enu) is None
            import numpy as np

            v.set_target(np.array([25.0, 0.0, 12.0]))  # a fly-away
            assert await until(lambda: v.mode == mode, 15.0), v.mode
            assert v.fence.breach_count == 1 and v.position_enu[0] > 10.0
            st = fleet.registry.vehicle(1).statustexts
            assert await until(lambda: any("Geofence breach" in s.text for s in st), 5.0), list(st)
            assert any(s.severity == mavlink2.MAV_SEVERITY_CRITICAL for s in st)
            # the altitude limit too (ArduPilot by FENCE_ALT_MAX, PX4 by GF_MAX_VER_DIST)
            alt_param = "GF_MAX_VER_DIST" if flavour == "px4" else "FENCE_ALT_MAX"
            assert (await fleet.params.set(1, 1, alt_param, 10.0, ParamType.REAL32)).ok
            assert "altitude" in (v.fence.breach(np.array([0.0, 0.0, 12.0])) or "")

    run(main(), 50)


def test_inside_polygon_rule():
    import numpy as np

    sq = np.array([(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)])
    assert inside_polygon(0.0, 0.0, sq) and inside_polygon(1.0, 0.0, sq)
    assert not inside_polygon(1.5, 0.0, sq) and not inside_polygon(0.0, -2.0, sq)
    cfg = ServiceConfig()
    assert fence_contains_venue(venue_fence_items(cfg), cfg)[0]
    assert not fence_contains_venue(square(0.0, 0.0, 5.0), cfg)[0]  # smaller than the venue
    assert not fence_contains_venue(square(30.0, 0.0, 20.0), cfg)[0]  # elsewhere
    assert fence_contains_venue(square(0.0, 0.0, 50.0), cfg)[0]


def test_against_mavsdk_geofence_both_ways():
    """MAVSDK (an independent client) uploads a fence to the sim, we download it; we upload the
    venue fence, MAVSDK downloads it."""
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.geofence import (
        FenceType,
        GeofenceAsync,
        GeofenceData,
        Point,
        Polygon,
    )

    async def main():
        port = free_udp_port()
        async with fleet_and_sim(extra_gcs=[("127.0.0.1", port)]) as (fleet, sim):
            async with Mavsdk(
                Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            ) as sdk:
                await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
                system = await sdk.first_autopilot(timeout_s=10)
                gf = GeofenceAsync(system)
                pts = []
                for e, n in ((-30, -30), (30, -30), (30, 30), (-30, 30), (0, 45)):
                    lat, lon, _ = pymap3d.enu2geodetic(
                        e, n, 0.0, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m
                    )
                    pts.append(Point(float(lat), float(lon)))
                await gf.upload_geofence(
                    GeofenceData(polygons=[Polygon(pts, FenceType.INCLUSION)], circles=[])
                )
                assert len(sim.fgw.fence.items) == 5
                down = await fleet.mission.download(1, 1)
                assert down.ok and len(down.items) == 5
                assert all(
                    it.command == mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
                    and int(it.param1) == 5
                    for it in down.items
                )
                for it, p in zip(down.items, pts, strict=True):
                    assert math.isclose(it.x * 1e-7, p.latitude_deg, abs_tol=2e-7)
                    assert math.isclose(it.y * 1e-7, p.longitude_deg, abs_tol=2e-7)
                assert fence_contains_venue(down.items, ServiceConfig())[0]
                # the other way: ours up, MAVSDK's download
                items = venue_fence_items(ServiceConfig())
                assert (await fleet.mission.upload(1, 1, items)).ok
                got = await gf.download_geofence()
                assert len(got.polygons) == 1 and len(got.polygons[0].points) == 4
                for it, p in zip(items, got.polygons[0].points, strict=True):
                    assert math.isclose(it.x * 1e-7, p.latitude_deg, abs_tol=2e-7)
                    assert math.isclose(it.y * 1e-7, p.longitude_deg, abs_tol=2e-7)

    logging.getLogger("mavsdk").setLevel(logging.WARNING)
    run(main(), 50)


class _OldStyleVehicle(asyncio.DatagramProtocol):
    """A pymavlink-scripted vehicle that asks for fence items with the deprecated MISSION_REQUEST,
    asks for item 0 twice (as a vehicle whose first answer was lost would), and ACKs."""

    def __init__(self):
        self.mav = mavlink2.MAVLink(None, srcSystem=9, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.got: list = []
        self.count = 0
        self.asked_twice = False

    def connection_made(self, transport):
        self.t = transport

    def send(self, msg, addr):
        self.t.sendto(msg.pack(self.mav), addr)

    def datagram_received(self, data, addr):
        for m in self.rx.parse_buffer(data) or []:
            t = m.get_type()
            if t == "MISSION_COUNT" and m.mission_type == FENCE:
                self.count, self.got = m.count, []
                self.send(
                    self.mav.mission_request_encode(
                        m.get_srcSystem(), m.get_srcComponent(), 0, FENCE
                    ),
                    addr,
                )
            elif t == "MISSION_ITEM_INT" and m.mission_type == FENCE:
                if m.seq == len(self.got):
                    self.got.append(m)
                if m.seq == 0 and not self.asked_twice:
                    self.asked_twice = True
                    self.send(
                        self.mav.mission_request_encode(
                            m.get_srcSystem(), m.get_srcComponent(), 0, FENCE
                        ),
                        addr,
                    )
                    continue
                if len(self.got) < self.count:
                    self.send(
                        self.mav.mission_request_encode(
                            m.get_srcSystem(), m.get_srcComponent(), len(self.got), FENCE
                        ),
                        addr,
                    )
                else:
                    self.send(
                        self.mav.mission_ack_encode(
                            m.get_srcSystem(),
                            m.get_srcComponent(),
                            mavlink2.MAV_MISSION_ACCEPTED,
                            FENCE,
                        ),
                        addr,
                    )


def test_upload_to_a_scripted_vehicle_answering_mission_request():
    async def main():
        loop = asyncio.get_running_loop()
        t, veh = await loop.create_datagram_endpoint(_OldStyleVehicle, local_addr=("127.0.0.1", 0))
        try:
            port = t.get_extra_info("sockname")[1]
            cfg = FleetConfig(
                link=LinkConfig(
                    listen=parse_endpoint("udpin:127.0.0.1:0"),
                    peers=(parse_endpoint(f"udpout:127.0.0.1:{port}"),),
                ),
                origin=ORIGIN,
            )
            async with Fleet.open(cfg) as fleet:
                items = venue_fence_items(ServiceConfig())
                r = await fleet.mission.upload(9, 1, items)
                assert r.ok, r
                assert (
                    fleet.mission.counters["request_not_int"] >= 5
                )  # 4 items + the repeated request
                assert [m.seq for m in veh.got] == [0, 1, 2, 3]
                assert all(
                    MissionItem.from_message(m).same(it)
                    for m, it in zip(veh.got, items, strict=True)
                )
        finally:
            t.close()

    run(main(), 15)
