"""MAVSDK 4.x (the native binding) against our fleet code, both ways, over real UDP on loopback.

a. Our pymavlink Fleet against a vehicle played by MAVSDK's server-side plugins (an AUTOPILOT
   Mavsdk instance with telemetry_server, param_server and action_server, connecting udpout to our
   ephemeral udpin port). It runs in the same process and event loop: MAVSDK does its I/O on its own
   threads and the asyncio flavour runs its blocking calls in executor threads, so nothing stalls.
b. fleet.mavsdk_backend.MavsdkVehicle against the scripted pymavlink vehicle
(tests/scripted_vehicle.py)
   and against the MAVSDK vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import pymap3d
import pytest

pytest.importorskip(
    "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
)

import aio
from aio import free_udp_port, until
from helpers import ORIGIN
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action_server import ActionServerAsync, AllowableFlightModes
from mavsdk.asyncio.plugins.action_server import FlightMode as ServerFlightMode
from mavsdk.asyncio.plugins.param_server import ParamServerAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode
from mavsdk.asyncio.plugins.telemetry_server import (
    Heading,
    Position,
    TelemetryServerAsync,
    VelocityNed,
)
from scripted_vehicle import PX4, Param, ScriptedVehicle, px4_int_bits

from fleet.fleet import Fleet, FleetConfig
from fleet.frames import GeoPoint
from fleet.link import LinkConfig, parse_endpoint
from fleet.mavsdk_backend import MavsdkVehicle, route_mavsdk_logs, unroute_mavsdk_logs
from fleet.modes import Flavour, px4_custom_mode
from fleet.offboard import AltitudeFrame, ModeStatus
from fleet.params import Encoding, ParamStatus, ParamType

pytestmark = pytest.mark.timeout(
    30
)  # per test, also catching a hang after asyncio.run's own deadline

HERE = (41.16960, -8.67820, 112.5, 12.5)  # lat, lon, alt AMSL, alt above home (home at 100 m)


def run(coro, timeout_s: float = 20.0):
    """Every test here has a 20 s overall deadline."""
    return aio.run(coro, timeout_s)


async def position_where(mv: MavsdkVehicle, pred=lambda p: True, timeout_s: float = 3.0):
    """The vehicle's position() once it satisfies ``pred`` (None if it never does in time)."""
    deadline = time.monotonic() + timeout_s
    while True:
        p = await mv.position()
        if p is not None and pred(p):
            return p
        if time.monotonic() >= deadline:
            return None
        await asyncio.sleep(0.01)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def enu(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    return pymap3d.geodetic2enu(lat, lon, alt, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m)


# --- a vehicle played by MAVSDK's server plugins ------------------------------------------------


@dataclass
class MavsdkSim:
    """A MAVSDK AUTOPILOT instance: component 1 (autopilot) and 191 (companion), 10 Hz position."""

    sdk: Mavsdk
    params1: ParamServerAsync
    params191: ParamServerAsync
    telemetry: TelemetryServerAsync
    action: ActionServerAsync
    position: list[float] = field(default_factory=lambda: list(HERE))
    heading_deg: float = 90.0
    mode_requests: list[tuple[str, str]] = field(
        default_factory=list
    )  # (result, mode) per DO_SET_MODE
    running: bool = True

    async def publish(self) -> None:
        # stopped by the flag, not cancelled: a call cancelled while in its executor thread would
        # still be running there when the instance is destroyed
        while self.running:
            lat, lon, alt, rel = self.position
            await self.telemetry.publish_position(
                Position(lat, lon, alt, rel), VelocityNed(0.0, 0.0, 0.0), Heading(self.heading_deg)
            )
            await asyncio.sleep(0.1)

    async def watch_modes(self) -> None:
        async for result, mode in self.action.subscribe_flight_mode_change():
            self.mode_requests.append((result.name, mode.name))


@contextlib.asynccontextmanager
async def mavsdk_sim(url: str, system_id: int = 7):
    cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
    cfg.system_id = system_id
    sdk = Mavsdk(cfg)
    tasks: list[asyncio.Task] = []
    try:
        sc1 = await sdk.server_component()  # the autopilot, component 1
        sc191 = await sdk.server_component_by_id(191)  # a second component: heartbeats on its own
        sim = MavsdkSim(
            sdk,
            ParamServerAsync(sc1),
            ParamServerAsync(sc191),
            TelemetryServerAsync(sc1),
            ActionServerAsync(sc1),
        )
        # params must be provided before a client lists them (then the indices are locked)
        await sim.params1.provide_param_float("MPC_XY_VEL", 5.0)
        await sim.params1.provide_param_int("COM_OBL_RC_ACT", 0)
        await sim.params191.provide_param_float("WIFI_TXPWR", 10.0)
        # DO_SET_MODE is refused (TEMPORARILY_REJECTED) unless the mode is allowed
        await sim.action.set_allowable_flight_modes(AllowableFlightModes(*[True] * 7))
        tasks = [asyncio.create_task(sim.publish()), asyncio.create_task(sim.watch_modes())]
        await sdk.add_any_connection(url)
        yield sim
    finally:
        if tasks:
            sim.running = False
            tasks[1].cancel()  # an async generator: unsubscribes on the loop when cancelled
            await asyncio.gather(*tasks, return_exceptions=True)
        sdk.destroy()


def fleet_config(**kw: Any) -> FleetConfig:
    return FleetConfig(
        link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")), origin=ORIGIN, **kw
    )


# --- a. our pymavlink fleet against the MAVSDK vehicle ------------------------------------------


def test_fleet_sees_a_mavsdk_vehicle_its_components_position_and_mode():
    async def main():
        async with Fleet.open(fleet_config()) as fleet:
            port = fleet.link.local_address[1]
            async with mavsdk_sim(f"udpout://127.0.0.1:{port}", system_id=7) as sim:
                assert await until(
                    lambda: (
                        fleet.registry.vehicle(7) is not None
                        and fleet.registry.vehicle(7).position is not None
                    ),
                    3.0,
                )
                veh = fleet.registry.vehicle(7)
                assert veh.alive and veh.autopilot_component == 1
                # MAVSDK's heartbeat says MAV_TYPE_GENERIC / MAV_AUTOPILOT_GENERIC: no PX4/ArduPilot
                # flavour
                assert veh.flavour is Flavour.OTHER and veh.components[1].autopilot == 0
                # component 191 appears from its own heartbeat, as a non-autopilot
                # (MAV_AUTOPILOT_INVALID)
                assert await until(lambda: 191 in veh.components, 2.5)
                assert not veh.components[191].is_autopilot and veh.autopilot_component == 1
                # position from telemetry_server (GLOBAL_POSITION_INT), in the venue frame
                got = veh.position.value.enu
                assert got.as_tuple() == pytest.approx(enu(*HERE[:3]), abs=0.01)  # degE7 = 1 cm
                assert veh.home_amsl_m == pytest.approx(100.0, abs=1e-3)
                # it follows a moving vehicle
                sim.position = [41.16990, -8.67700, 130.0, 30.0]
                assert await until(
                    lambda: veh.position.value.geo.alt_amsl_m == pytest.approx(130.0, abs=1e-3)
                )
                assert veh.position.value.enu.as_tuple() == pytest.approx(
                    enu(41.16990, -8.67700, 130.0), abs=0.01
                )
                assert 0.0 <= time.monotonic() - veh.position.at_s < 0.5
                # the mode and armed state action_server puts in its heartbeat (PX4 encoding)
                await sim.action.set_flight_mode(ServerFlightMode.OFFBOARD)
                await sim.action.set_armed_state(True)
                assert await until(lambda: veh.armed, 2.5)
                assert veh.components[1].custom_mode == px4_custom_mode(6)
                assert veh.mode == f"CUSTOM({px4_custom_mode(6)})"  # flavour OTHER: not decoded
                # our GCS heartbeat reached MAVSDK: it knows system 255
                ids = {await s.get_system_id() for s in await sim.sdk.get_systems()}
                assert 255 in ids

    run(main())


def test_fleet_params_against_mavsdk_param_server():
    async def main():
        async with Fleet.open(fleet_config(param_timeout_s=0.1, param_retries=1)) as fleet:
            port = fleet.link.local_address[1]
            async with mavsdk_sim(f"udpout://127.0.0.1:{port}") as sim:
                assert await until(
                    lambda: (
                        fleet.registry.vehicle(7) is not None
                        and 191 in fleet.registry.vehicle(7).components
                    ),
                    3.0,
                )
                # a float on the companion component: confirmed by param_server's PARAM_VALUE echo
                r = await fleet.params.set(7, 191, "WIFI_TXPWR", 13.0)
                assert r.status is ParamStatus.CONFIRMED and r.value == 13.0 and r.attempts == 1
                assert r.detail == "confirmed by echo"
                assert await sim.params191.retrieve_param_float("WIFI_TXPWR") == 13.0
                g = await fleet.params.get(7, 191, "WIFI_TXPWR")
                assert g.status is ParamStatus.CONFIRMED and g.value == 13.0
                # a float on the autopilot component, not exactly representable
                r = await fleet.params.set(7, 1, "MPC_XY_VEL", 0.1)
                assert r.ok and r.value == f32(0.1)
                assert await sim.params1.retrieve_param_float("MPC_XY_VEL") == pytest.approx(0.1)
                # each component serves only its own parameters: component 1 answers PARAM_ERROR
                # (DOES_NOT_EXIST), which our client does not read, so it times out
                t0 = time.monotonic()
                r = await fleet.params.get(7, 1, "WIFI_TXPWR")
                assert (
                    r.status is ParamStatus.TIMED_OUT
                    and r.value is None
                    and time.monotonic() - t0 < 1.0
                )
                r = await fleet.params.set(7, 191, "NO_SUCH", 1.0)
                assert r.status is ParamStatus.TIMED_OUT and r.value is None
                # a write of the wrong type is refused (PARAM_ERROR TYPE_MISMATCH, no PARAM_VALUE):
                # our read-back finds the value kept
                r = await fleet.params.set(7, 191, "WIFI_TXPWR", 25, ParamType.INT32)
                assert (
                    r.status is ParamStatus.REJECTED
                    and r.value == 13
                    and r.detail.startswith("vehicle holds")
                )
                assert await sim.params191.retrieve_param_float("WIFI_TXPWR") == 13.0
                # integers: param_server is bytewise (PX4 style) only
                r = await fleet.params.set(
                    7, 1, "COM_OBL_RC_ACT", 3, ParamType.INT32, encoding=Encoding.BYTEWISE
                )
                assert r.ok and r.value == 3
                assert await sim.params1.retrieve_param_int("COM_OBL_RC_ACT") == 3
                # a GENERIC autopilot (flavour OTHER) gets the byte-wise default too: the value the
                # vehicle holds is the one written (with CAST it would hold the bits of 3.0f and
                # echo them back, "confirming" a value it does not hold)
                r = await fleet.params.set(7, 1, "COM_OBL_RC_ACT", 4, ParamType.INT32)
                assert r.ok and r.value == 4
                assert await sim.params1.retrieve_param_int("COM_OBL_RC_ACT") == 4

    run(main())


# --- b. MavsdkVehicle -----------------------------------------------------------------------------


class PumpedVehicle(ScriptedVehicle):
    """The scripted PX4 vehicle with heartbeats (1 and 191) and GLOBAL_POSITION_INT at 10 Hz, and a
    way to keep reporting an old mode (to see a mode change never confirmed)."""

    frozen_mode: tuple[int, int] | None = None
    where: tuple[float, float, float, float] = HERE
    hdg_cdeg: int = 9000
    velocity_ned_cm_s: tuple[int, int, int] = (0, 0, 0)

    def heartbeat(self, compid: int = 1) -> None:
        if self.frozen_mode is not None and compid == 1:
            keep = (self.base_mode, self.custom_mode)
            self.base_mode, self.custom_mode = self.frozen_mode
            super().heartbeat(compid)
            self.base_mode, self.custom_mode = keep
        else:
            super().heartbeat(compid)

    async def pump(self) -> None:
        while True:
            self.heartbeat(1)
            self.heartbeat(191)
            lat, lon, alt, rel = self.where
            mav = self.components[1].mav
            self.send(
                1,
                mav.global_position_int_encode(
                    0,
                    round(lat * 1e7),
                    round(lon * 1e7),
                    round(alt * 1000),
                    round(rel * 1000),
                    *self.velocity_ned_cm_s,
                    self.hdg_cdeg,
                ),
            )
            await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def scripted_and_mavsdk(**connect_kw: Any):
    port = free_udp_port()
    v = await PumpedVehicle(3, ("127.0.0.1", port), autopilot=PX4).start()
    v.components[1].params["MPC_XY_VEL"] = Param(5.0)
    v.components[1].params["COM_OBL_RC_ACT"] = Param(0.0, int(ParamType.INT32))
    v.components[191].params["WIFI_TXPWR"] = Param(10.0)
    pump = asyncio.create_task(v.pump())
    try:
        connect_kw.setdefault("mavsdk_timeout_s", 0.1)  # MAVSDK's per-try timeout: 0.5 s by default
        async with await MavsdkVehicle.connect(
            f"udpin://127.0.0.1:{port}", ORIGIN, timeout_s=5.0, **connect_kw
        ) as mv:
            yield v, mv
    finally:
        pump.cancel()
        await asyncio.gather(pump, return_exceptions=True)
        v.close()


def test_mavsdk_vehicle_connect_timeout_names_the_url_and_bad_urls_fail_clearly(caplog):
    async def main():
        port = free_udp_port()
        url = f"udpin://127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=f"no autopilot heard on {url}"):
            await MavsdkVehicle.connect(url, ORIGIN, timeout_s=0.3)
        assert 0.3 <= time.monotonic() - t0 < 2.0
        with pytest.raises(ConnectionError, match="CONNECTION_URL_INVALID"):
            await MavsdkVehicle.connect("udpin://nonsense", ORIGIN, timeout_s=0.3)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
            busy.bind(("127.0.0.1", 0))
            with pytest.raises(ConnectionError, match="BIND_ERROR"):
                await MavsdkVehicle.connect(
                    f"udpin://127.0.0.1:{busy.getsockname()[1]}", ORIGIN, timeout_s=0.3
                )

    caplog.set_level(logging.INFO, logger="fleet.mavsdk")
    route_mavsdk_logs()
    try:
        run(main())
    finally:
        unroute_mavsdk_logs()
    # MAVSDK's own log lines went to Python logging
    assert any("MAVSDK version: v4.1.0" in r.getMessage() for r in caplog.records)
    assert any(
        "Bind error" in r.getMessage() and r.levelno == logging.ERROR for r in caplog.records
    )


def test_mavsdk_vehicle_position_and_params_against_the_scripted_px4():
    async def main():
        async with scripted_and_mavsdk() as (v, mv):
            assert mv.system_id == 3 and mv.autopilot is Autopilot.PX4
            # position: GLOBAL_POSITION_INT -> MAVSDK telemetry -> venue ENU
            pos = await position_where(mv)
            assert pos is not None and pos.value.enu.as_tuple() == pytest.approx(
                enu(*HERE[:3]), abs=0.01
            )
            assert pos.value.geo.lat_deg == pytest.approx(HERE[0], abs=1e-7)
            assert 0.0 <= time.monotonic() - pos.at_s < 0.5
            assert mv.home_amsl_m == pytest.approx(100.0, abs=1e-3)
            # its speed (velocity_ned, from GLOBAL_POSITION_INT's vx, vy, vz): what a detour's
            # waypoint waits on before the next leg
            v.velocity_ned_cm_s = (120, -50, 30)
            want = math.sqrt(1.2**2 + 0.5**2 + 0.3**2)
            deadline = time.monotonic() + 3.0
            while abs((mv.speed_m_s() or 0.0) - want) > 1e-3 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert mv.speed_m_s() == pytest.approx(want, abs=1e-3)
            assert mv.speed_m_s(max_age_s=0.0) is None  # an old velocity is not its speed now
            v.where = (41.16900, -8.68000, 105.0, 5.0)
            pos = await position_where(mv, lambda p: abs(p.value.geo.alt_amsl_m - 105.0) < 1e-3)
            assert pos is not None and pos.value.enu.as_tuple() == pytest.approx(
                enu(41.169, -8.68, 105.0), abs=0.01
            )

            # reads, on the autopilot and (select_component) on the companion computer
            r = await mv.get_param("MPC_XY_VEL")
            assert r.status is ParamStatus.CONFIRMED and r.value == 5.0 and r.component_id == 1
            r = await mv.get_param("WIFI_TXPWR", component_id=191)
            assert r.status is ParamStatus.CONFIRMED and r.value == 10.0 and r.component_id == 191
            reads = [m for m in v.received if m.get_type() == "PARAM_REQUEST_READ"]
            assert [(m.param_id, m.target_system, m.target_component) for m in reads[-2:]] == [
                ("MPC_XY_VEL", 3, 1),
                ("WIFI_TXPWR", 3, 191),
            ]
            v.components[191].params["WIFI_TXPWR"] = Param(11.0)  # changed on board: no stale cache
            assert (await mv.get_param("WIFI_TXPWR", component_id=191)).value == 11.0
            # the autopilot does not have it and stays silent: MAVSDK gives up after 6 tries
            t0 = time.monotonic()
            r = await mv.get_param("WIFI_TXPWR")
            assert (
                r.status is ParamStatus.TIMED_OUT
                and r.value is None
                and r.detail == "MAVSDK TIMEOUT"
            )
            assert 0.5 <= time.monotonic() - t0 < 1.5  # 6 x 0.1 s
            # our own deadline comes first when it is shorter
            r = await mv.get_param("NO_SUCH", timeout_s=0.05)
            assert r.status is ParamStatus.TIMED_OUT and r.detail.startswith("no answer within")

            # writes
            r = await mv.set_param("WIFI_TXPWR", 13.0, component_id=191)
            assert (
                r.status is ParamStatus.CONFIRMED
                and r.value == 13.0
                and r.detail == "confirmed by echo"
            )
            assert v.components[191].params["WIFI_TXPWR"].value == 13.0
            last_set = [m for m in v.received if m.get_type() == "PARAM_SET"][-1]
            assert (last_set.param_id, last_set.target_component, last_set.param_type) == (
                "WIFI_TXPWR",
                191,
                9,
            )
            # refused: the vehicle echoes the value it kept (MAVSDK calls that TIMEOUT); read-back
            # says which
            v.reject_params.add("WIFI_TXPWR")
            r = await mv.set_param("WIFI_TXPWR", 25.0, component_id=191)
            assert r.status is ParamStatus.REJECTED and r.value == 13.0 and r.attempts == 2
            assert "MAVSDK set: TIMEOUT" in r.detail
            assert v.components[191].params["WIFI_TXPWR"].value == 13.0
            v.reject_params.clear()
            # no echo at all, but reads are answered: confirmed by read-back
            v.echo_params = False
            r = await mv.set_param("WIFI_TXPWR", 7.5, component_id=191)
            assert (
                r.status is ParamStatus.CONFIRMED
                and r.value == 7.5
                and r.detail.startswith("confirmed by read-back")
            )
            v.echo_params = True
            # nobody answers
            r = await mv.set_param("NO_SUCH", 1.0, timeout_s=3.0)
            assert r.status is ParamStatus.TIMED_OUT and r.value is None
            # INT32: MAVSDK encodes it bytewise for a PX4
            r = await mv.set_param("COM_OBL_RC_ACT", 3, ParamType.INT32)
            assert r.ok and r.value == 3
            assert v.components[1].params["COM_OBL_RC_ACT"].value == px4_int_bits(3)
            assert (await mv.get_param("COM_OBL_RC_ACT", ParamType.INT32)).value == 3
            # reading it as a float: the vehicle answered with another type
            r = await mv.get_param("COM_OBL_RC_ACT")
            assert r.status is ParamStatus.REJECTED and r.detail == "MAVSDK WRONG_TYPE"
            with pytest.raises(ValueError, match="REAL32 and INT32"):
                await mv.get_param("COM_OBL_RC_ACT", ParamType.UINT8)
            with pytest.raises(ValueError, match="characters"):
                await mv.set_param("A_NAME_LONGER_THAN_16", 1.0)

    run(main())


def test_mavsdk_vehicle_offboard_and_hold_against_the_scripted_px4():
    async def main():
        async with scripted_and_mavsdk(mode_timeout_s=0.5) as (v, mv):
            r = await mv.start_offboard()
            assert r.status is ModeStatus.NO_STREAM
            assert await until(lambda: mv.flight_mode is not None and mv._heading_deg == 90.0)
            n0 = len(v.received)
            t0 = time.monotonic()
            target = GeoPoint(41.16880, -8.67910, 120.0)
            await mv.set_position_target(target)

            def setpoints(since: int = n0) -> list:
                return [
                    m
                    for m in v.received[since:]
                    if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
                ]

            assert await until(lambda: len(setpoints()) > 0, 1.0)
            sp = setpoints()[-1]
            assert (sp.target_system, sp.target_component, sp.coordinate_frame) == (
                3,
                1,
                5,
            )  # GLOBAL_INT: AMSL
            assert (sp.lat_int, sp.lon_int, sp.alt) == (411688000, -86791000, 120.0)
            assert sp.type_mask == 0x09F8  # position + yaw: MAVSDK always sends a yaw
            assert sp.yaw == pytest.approx(math.radians(90.0), abs=1e-4)  # the heading it had

            stamps: dict[str, float] = {}
            v.on_command = lambda m: stamps.setdefault(f"cmd{m.command}", time.monotonic())
            res = await mv.start_offboard()
            assert res.status is ModeStatus.CONFIRMED, res
            assert stamps["cmd176"] - t0 >= 1.0  # a PX4 gets > 1 s of setpoints first
            assert v.custom_mode == px4_custom_mode(6) and mv.flight_mode is FlightMode.OFFBOARD
            rate = len(setpoints()) / (stamps["cmd176"] - t0)
            assert 15.0 <= rate <= 30.0  # MAVSDK streams at about 20 Hz
            # a new target changes what is streamed
            await mv.set_position_target(GeoPoint(41.16890, -8.67920, 121.0), yaw_deg=180.0)
            assert await until(lambda: setpoints()[-1].lat_int == 411689000, 1.0)
            assert setpoints()[-1].yaw == pytest.approx(math.pi, abs=1e-4)
            assert (await mv.start_offboard()).detail == "already in mode"

            res = await mv.hold()
            assert res.status is ModeStatus.CONFIRMED, res
            assert v.custom_mode == px4_custom_mode(4, 3) and mv.flight_mode is FlightMode.HOLD

            # refused: DO_SET_MODE answered MAV_RESULT_DENIED
            v.command_script[176] = [2]
            res = await mv.start_offboard()
            assert res.status is ModeStatus.REJECTED and "COMMAND_DENIED" in res.detail
            assert v.custom_mode == px4_custom_mode(4, 3)
            # accepted, but the heartbeat keeps showing HOLD
            v.frozen_mode = (v.base_mode, v.custom_mode)
            res = await mv.start_offboard()
            assert res.status is ModeStatus.NOT_CONFIRMED and "HOLD" in res.detail
            assert 0.5 <= res.elapsed_s < 1.5

    run(main())


def test_mavsdk_vehicle_concurrent_offboard_calls_against_the_scripted_px4():
    """Against MAVSDK itself: two start_offboard, a new target and a hold at once on one vehicle
    end as if called one after the other, in that order (no deadlock, every mode call a
    ModeResult): the hold is the last mode command, the new target the one streamed. On the
    code before the per-vehicle lock the hold went out during the PX4 stream wait and the
    OFFBOARD after it undid it (tests/test_mavsdk_concurrency.py drives each interleaving)."""

    async def main():
        async with scripted_and_mavsdk(mode_timeout_s=1.0, min_offboard_stream_s=0.3) as (v, mv):
            assert await until(lambda: mv.flight_mode is not None)
            modes: list[int] = []  # PX4 main mode of each DO_SET_MODE (6 OFFBOARD, 4 AUTO)
            v.on_command = lambda m: modes.append(int(m.param2)) if m.command == 176 else None
            await mv.set_position_target(GeoPoint(41.16880, -8.67910, 120.0))
            later = GeoPoint(41.16890, -8.67920, 121.0)
            # tasks start in the order they were created (the first takes the lock at once)
            ra, rb, _, rh = await asyncio.gather(
                asyncio.create_task(mv.start_offboard()),
                asyncio.create_task(mv.start_offboard()),
                asyncio.create_task(mv.set_position_target(later)),
                asyncio.create_task(mv.hold(fresh=True)),
            )
            assert ra.status is ModeStatus.CONFIRMED, ra
            assert rb.status is ModeStatus.CONFIRMED and rb.detail == "already in mode", rb
            assert rh.status is ModeStatus.CONFIRMED, rh
            assert modes == [6, 4]
            assert v.custom_mode == px4_custom_mode(4, 3) and mv.flight_mode is FlightMode.HOLD
            assert mv.target == later
            n = len(v.received)
            assert await until(
                lambda: any(
                    m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" for m in v.received[n:]
                ),
                1.0,
            )
            sp = [m for m in v.received if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"][-1]
            assert (sp.lat_int, sp.lon_int) == (411689000, -86792000)

    run(main())


def test_mavsdk_vehicle_with_relative_altitude_targets():
    async def main():
        async with scripted_and_mavsdk(altitude_frame=AltitudeFrame.RELATIVE) as (v, mv):
            assert await until(lambda: mv.home_amsl_m is not None)
            n0 = len(v.received)
            await mv.set_position_target(
                GeoPoint(41.16880, -8.67910, 120.0)
            )  # AMSL in, 20 m above home out
            assert await until(
                lambda: any(
                    m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" for m in v.received[n0:]
                )
            )
            sp = [m for m in v.received[n0:] if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"][
                -1
            ]
            assert sp.coordinate_frame == 6 and sp.alt == pytest.approx(20.0, abs=1e-3)
            with pytest.raises(ValueError, match="lat"):
                await mv.set_position_target(GeoPoint(95.0, 0.0, 100.0))

    run(main())


def test_mavsdk_vehicle_against_the_mavsdk_vehicle():
    async def main():
        port = free_udp_port()
        async with mavsdk_sim(f"udpout://127.0.0.1:{port}", system_id=9) as sim:
            async with await MavsdkVehicle.connect(
                f"udpin://127.0.0.1:{port}",
                ORIGIN,
                timeout_s=5.0,
                mavsdk_timeout_s=0.1,
                mode_timeout_s=1.5,
            ) as mv:
                assert mv.system_id == 9 and mv.autopilot is Autopilot.GENERIC
                pos = await position_where(mv)
                assert pos is not None and pos.value.enu.as_tuple() == pytest.approx(
                    enu(*HERE[:3]), abs=0.01
                )
                # params: the companion component and the autopilot, both served by param_server
                r = await mv.set_param("WIFI_TXPWR", 12.0, component_id=191)
                assert r.status is ParamStatus.CONFIRMED and r.value == 12.0
                assert await sim.params191.retrieve_param_float("WIFI_TXPWR") == 12.0
                r = await mv.get_param("MPC_XY_VEL")
                assert r.ok and r.value == 5.0
                # param_server answers PARAM_ERROR for what it does not have: an explicit refusal
                r = await mv.get_param("WIFI_TXPWR")  # not on component 1
                assert (
                    r.status is ParamStatus.REJECTED
                    and r.value is None
                    and r.detail == "MAVSDK DOES_NOT_EXIST"
                )
                r = await mv.set_param("NO_SUCH", 1.0, component_id=191)
                assert r.status is ParamStatus.REJECTED and "DOES_NOT_EXIST" in r.detail
                r = await mv.set_param(
                    "COM_OBL_RC_ACT", 2.0
                )  # an INT32 parameter written as a float
                assert (
                    r.status is ParamStatus.REJECTED
                    and r.value is None
                    and "TYPE_MISMATCH" in r.detail
                )
                assert await sim.params1.retrieve_param_int("COM_OBL_RC_ACT") == 0
                r = await mv.set_param("COM_OBL_RC_ACT", 4, ParamType.INT32)
                assert r.ok and await sim.params1.retrieve_param_int("COM_OBL_RC_ACT") == 4

                # offboard: action_server accepts OFFBOARD once allowed, and shows it in its
                # heartbeat
                await mv.set_position_target(GeoPoint(41.16880, -8.67910, 120.0))
                res = await mv.start_offboard()
                assert res.status is ModeStatus.CONFIRMED, res
                assert res.elapsed_s < 1.5  # GENERIC autopilot: no PX4 streaming wait
                assert ("SUCCESS", "OFFBOARD") in sim.mode_requests
                # MAVSDK 4.1's action_server refuses HOLD (AUTO.LOITER) whatever is allowed
                res = await mv.hold()
                assert res.status is ModeStatus.REJECTED and "COMMAND_DENIED" in res.detail
                assert ("COMMAND_DENIED", "HOLD") in sim.mode_requests
                assert mv.flight_mode is FlightMode.OFFBOARD

    run(main())


def test_close_cancels_the_subscriptions_and_waits_for_running_calls():
    async def main():
        async with scripted_and_mavsdk() as (_, mv):
            assert await position_where(mv) is not None
            tasks = set(mv._tasks)
            # position, heading, velocity, flight mode
            assert len(tasks) == 4 and not any(t.done() for t in tasks)
            r = await mv.get_param("NO_SUCH", timeout_s=0.05)  # MAVSDK keeps trying for 0.6 s
            assert r.status is ParamStatus.TIMED_OUT and len(mv._inflight) == 1
            t0 = time.monotonic()
            await mv.close()
            assert time.monotonic() - t0 >= 0.3  # waited for the call before destroying MAVSDK
            assert not mv._inflight and all(t.done() for t in tasks)
            assert (await mv.position()) is not None  # the last value stays readable
            with pytest.raises(RuntimeError, match="closed"):
                await mv.get_param("MPC_XY_VEL")
            await mv.close()  # idempotent (and the context manager closes again)

    run(main())
