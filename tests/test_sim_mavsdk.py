"""MAVSDK 4.x (the native binding, asyncio flavour) as the ground station of a simulated PX4
vehicle.

The simulator (:mod:`sim`) claims to play PX4 towards a real MAVLink client. Here the client is
MAVSDK itself, over real UDP on 127.0.0.1: MAVSDK listens (``udpin``) on a free port and the
simulated vehicle sends its telemetry there (its GCS address), as PX4 SITL does. Checked through
MAVSDK's own plugins:

* System / Info: an autopilot is found and identified as PX4 (heartbeat autopilot field; MAVSDK's
  ``autopilot_type()``), a multicopter with components 1 and 191, its AUTOPILOT_VERSION read.
* Param: floats and (PX4 byte-wise) integers of the autopilot read and set; WIFI_TXPWR of the
  onboard computer (component 191) through ``select_component``; a refused write; the sim's state.
* Telemetry: position (GLOBAL_POSITION_INT) against the sim's true position, flight mode, armed,
  in-air and landed state.
* Offboard (raw plugin): NO_SETPOINT_SET, PX4's refusal before > 1 s of setpoints,
  ``set_position_global`` + ``start`` flies the vehicle to the target, ``stop`` puts it in Hold
  (AUTO.LOITER) and ends the stream, and silence (the plugin destroyed without ``stop``, or the
  vehicle's inbound link cut) makes it leave OFFBOARD for AUTO.LOITER after COM_OF_LOSS_T, the value
  MAVSDK set.
* Action: arm, takeoff (to the takeoff altitude MAVSDK set), no disarm in the air, land.
* fleet.mavsdk_backend.MavsdkVehicle (our wrapper) against the same simulated vehicle.

MAVSDK gotchas respected (see fleet/mavsdk_backend.py): udpin needs a concrete port; a MAVSDK
instance is destroyed only once no call of it is still running in an executor thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

pytest.importorskip(
    "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
)

import aio
from aio import free_udp_port, run
from helpers import ORIGIN
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, System, Vehicle
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    OffboardError,
    OffboardResult,
    PositionGlobalYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ProtocolVersion
from mavsdk.asyncio.plugins.param import ParamResult as MavParamResult
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic, geodetic_to_enu
from fleet.mavsdk_backend import MavsdkVehicle, set_mavsdk_timeout
from fleet.offboard import ModeStatus
from fleet.params import ParamStatus
from sim.faults import LinkFaults
from sim.fleet import SimFleet
from sim.vehicle import SimVehicle, VehicleSpec

pytestmark = pytest.mark.timeout(60)  # also catches a hang after asyncio.run's own deadline

SPEED = 3.0  # simulated seconds per real second
MAVSDK_TRY_S = (
    0.2  # MAVSDK's per-try timeout (default 0.5 s); loopback answers come in milliseconds
)
SIM_UID = 0x5A1E000000000000  # the sim's AUTOPILOT_VERSION uid, plus the system id

_NOT_DESTROYED: list[
    Mavsdk
] = []  # instances with a call still running at teardown (never destroyed)


def until(
    pred: Callable[[], bool], timeout_s: float = 3.0, step_s: float = 0.005
) -> Awaitable[bool]:
    """:func:`aio.until`, polling twice as often (mode changes are short-lived here)."""
    return aio.until(pred, timeout_s, step_s)


def geo(e: float, n: float, u: float) -> GeoPoint:
    return enu_to_geodetic(EnuPoint(e, n, u), ORIGIN)


def dist(v: SimVehicle, enu: tuple[float, float, float]) -> float:
    return float(np.linalg.norm(v.position_enu - np.asarray(enu, float)))


def settled(v: SimVehicle, enu: tuple[float, float, float], tol_m: float = 0.02) -> bool:
    return dist(v, enu) < tol_m and float(np.linalg.norm(v.fleet.vel[v.idx])) < 0.01


class Calls:
    """Runs MAVSDK plugin calls as tracked tasks, so teardown can wait for the ones still blocking
    in an executor thread (destroying MAVSDK under them would leave them blocked for ever)."""

    def __init__(self) -> None:
        self.inflight: set[asyncio.Task] = set()

    async def __call__(self, coro: Awaitable[Any], timeout_s: float = 6.0) -> Any:
        task = asyncio.ensure_future(coro)
        self.inflight.add(task)
        task.add_done_callback(self.inflight.discard)
        return await asyncio.wait_for(asyncio.shield(task), timeout_s)

    async def drain(self, timeout_s: float) -> bool:
        if self.inflight:
            await asyncio.wait(set(self.inflight), timeout=timeout_s)
        return not self.inflight


class Watch:
    """MAVSDK Telemetry subscriptions kept running in the background: the latest value of each,
    every flight-mode change and every position with its arrival time."""

    def __init__(self, tel: TelemetryAsync):
        self.latest: dict[str, Any] = {}
        self.modes: list[FlightMode] = []
        self.positions: list[tuple[float, Any]] = []  # (time.monotonic(), telemetry.Position)
        subs = {
            "mode": tel.subscribe_flight_mode(),
            "position": tel.subscribe_position(),
            "armed": tel.subscribe_armed(),
            "in_air": tel.subscribe_in_air(),
            "landed": tel.subscribe_landed_state(),
            "home": tel.subscribe_home(),
        }
        self.tasks = [asyncio.create_task(self._follow(k, g)) for k, g in subs.items()]

    async def _follow(self, name: str, gen: Any) -> None:
        async for x in gen:
            self.latest[name] = x
            if name == "mode" and (not self.modes or self.modes[-1] != x):
                self.modes.append(x)
            elif name == "position":
                self.positions.append((time.monotonic(), x))

    @property
    def mode(self) -> FlightMode | None:
        return self.latest.get("mode")

    async def position_after(self, t: float, timeout_s: float = 2.0) -> Any:
        """The first position MAVSDK delivered after ``time.monotonic()`` ``t``."""
        assert await until(lambda: bool(self.positions) and self.positions[-1][0] > t, timeout_s)
        return next(p for at, p in self.positions if at > t)

    async def close(self) -> None:
        for t in self.tasks:
            t.cancel()  # the generators' finally blocks unsubscribe
        await asyncio.gather(*self.tasks, return_exceptions=True)


class Session:
    def __init__(self, sim: SimFleet, system: System, watch: Watch, calls: Calls):
        self.sim, self.system, self.watch, self.mav = sim, system, watch, calls
        self.v = sim.by_id[1]

    async def sim_time_when(self, pred: Callable[[], bool], timeout_s: float) -> float | None:
        """The simulated time at which ``pred`` was first seen true (polled every 5 ms real)."""
        return self.sim.clock.now() if await until(pred, timeout_s) else None

    async def check_position(self) -> None:
        """A MAVSDK position sent after now equals the sim's true position (the vehicle is
        still)."""
        v, sim = self.v, self.sim
        assert (
            float(np.linalg.norm(sim.vel[v.idx])) < 0.01
        )  # still: no timing error in the comparison
        p = await self.watch.position_after(time.monotonic())
        lat, lon, alt = (float(a[0]) for a in sim.geodetic(v.position_enu[None, :]))
        assert (
            abs(p.latitude_deg - lat) <= 1e-7 and abs(p.longitude_deg - lon) <= 1e-7
        )  # 1e-7 deg: about 1 cm
        assert p.absolute_altitude_m == pytest.approx(
            alt, abs=0.005
        )  # mm on the wire, float32 in MAVSDK
        assert p.relative_altitude_m == pytest.approx(v.position_enu[2] - v.home_enu[2], abs=0.005)
        e = geodetic_to_enu(
            GeoPoint(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m), ORIGIN
        )
        assert np.linalg.norm(np.array([e.east_m, e.north_m, e.up_m]) - v.position_enu) < 0.02


@contextlib.asynccontextmanager
async def sim_and_mavsdk(spec: VehicleSpec, speed: float = SPEED):
    """One simulated vehicle whose GCS is a MAVSDK ground station listening on a free port."""
    port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    calls, watch, task, sim = Calls(), None, None, None
    try:
        set_mavsdk_timeout(sdk, MAVSDK_TRY_S)
        await sdk.add_any_connection(
            f"udpin://127.0.0.1:{port}"
        )  # listening before the vehicle talks
        sim = SimFleet([spec], gcs=[("127.0.0.1", port)], origin=ORIGIN, speed=speed)
        await sim.start()
        task = asyncio.create_task(sim.run())
        system = await sdk.first_autopilot(timeout_s=5.0)  # None on timeout
        assert system is not None, "MAVSDK heard no autopilot from the simulated vehicle"
        watch = Watch(TelemetryAsync(system))
        assert await until(
            lambda: {"mode", "position", "armed", "in_air", "landed"} <= set(watch.latest), 3.0
        )
        yield Session(sim, system, watch, calls)
    finally:
        if watch is not None:
            await watch.close()
        if await calls.drain(6 * MAVSDK_TRY_S * max(1, len(calls.inflight)) + 1.0):
            sdk.destroy()
        else:
            _NOT_DESTROYED.append(
                sdk
            )  # a call is still running: destroying now would hang it for ever
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if sim is not None:
            sim.close()


def no_sim_errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The simulator logs (and survives) any exception raised while handling a message."""
    return [
        r.getMessage()
        for r in caplog.records
        if r.name.startswith("sim") and r.levelno >= logging.ERROR
    ]


# --- airborne PX4: identity, parameters, telemetry, offboard start / stop / silence ---------------


def test_mavsdk_sees_px4_sets_params_reads_position_and_flies_offboard(caplog):
    caplog.set_level(logging.ERROR, logger="sim")

    async def main():
        async with sim_and_mavsdk(VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 10.0))) as s:
            v, mav, w, system = s.v, s.mav, s.watch, s.system

            # 1. an autopilot, identified as PX4 from its heartbeat; its AUTOPILOT_VERSION read
            assert await system.get_system_id() == 1
            assert await system.has_autopilot()
            assert await system.autopilot_type() == Autopilot.PX4
            assert await system.vehicle_type() == Vehicle.MULTICOPTER  # MAV_TYPE_QUADROTOR
            assert sorted(await mav(system.component_ids())) == [1, 191]
            info = InfoAsync(system)
            ver = await mav(info.get_version())
            assert (ver.flight_sw_major, ver.flight_sw_minor, ver.flight_sw_patch) == (1, 14, 0)
            assert (await mav(info.get_identification())).legacy_uid == SIM_UID + 1
            # PX4 custom modes decoded: AUTO.LOITER is MAVSDK's HOLD; armed, in the air
            assert w.mode == FlightMode.HOLD and v.mode == "AUTO.LOITER"
            assert w.latest["armed"] is True and w.latest["in_air"] is True
            assert w.latest["landed"] == LandedState.IN_AIR

            # 2. parameters of the autopilot (component 1, MAVSDK's default)
            p1 = ParamAsync(system)
            assert await mav(p1.get_param_float("COM_OF_LOSS_T")) == 1.0
            assert (
                await mav(p1.set_param_float("COM_OF_LOSS_T", 2.0)) == MavParamResult.SUCCESS
            )  # echo matched
            assert v.params[1]["COM_OF_LOSS_T"].value == 2.0
            assert await mav(p1.get_param_float("COM_OF_LOSS_T")) == 2.0
            # integers: PX4 sends them byte-wise in the float field, and MAVSDK decodes them so for
            # PX4
            assert await mav(p1.get_param_int("SYS_AUTOSTART")) == 4001
            await mav(p1.set_param_int("NAV_DLL_ACT", 2))
            assert v.params[1]["NAV_DLL_ACT"].value == 2
            with pytest.raises(ParamError) as err:  # an INT32 parameter read as a float
                await mav(p1.get_param_float("NAV_DLL_ACT"))
            assert err.value.result == MavParamResult.WRONG_TYPE

            # the onboard computer's WIFI_TXPWR: a second plugin instance selected to component 191
            p191 = ParamAsync(system)
            try:
                await mav(p191.select_component(191, ProtocolVersion.V1))
            except (
                ParamError
            ) as e:  # mavsdk 4.1.0 reports UNKNOWN although it did select the component
                assert e.result == MavParamResult.UNKNOWN
            assert await mav(p191.get_param_float("WIFI_TXPWR")) == 20.0
            assert await mav(p191.set_param_float("WIFI_TXPWR", 12.0)) == MavParamResult.SUCCESS
            assert v.params[191]["WIFI_TXPWR"].value == 12.0 and s.sim.tx_powers_dbm()[1] == 12.0
            assert float(s.sim.txpwr[v.idx]) == 12.0  # what the radio model uses
            # out of the radio's range (0..20 dBm): the vehicle echoes the value it kept, MAVSDK
            # fails
            with pytest.raises(ParamError):
                await mav(p191.set_param_float("WIFI_TXPWR", 25.0))
            assert v.params[191]["WIFI_TXPWR"].value == 12.0
            assert await mav(p191.get_param_float("WIFI_TXPWR")) == 12.0
            assert (
                await mav(p1.get_param_float("COM_OF_LOSS_T")) == 2.0
            )  # p1 still talks to component 1

            # 3. telemetry: position equals the sim's true one
            await s.check_position()

            # 4. offboard through MAVSDK's own plugin
            off = OffboardAsync(system)
            with pytest.raises(OffboardError) as err:
                await mav(off.start())
            assert err.value.result == OffboardResult.NO_SETPOINT_SET  # MAVSDK's own check
            target = (6.0, -4.0, 14.0)
            g = geo(*target)
            rel_alt = g.alt_amsl_m - v.home_amsl_m()
            await mav(
                off.set_position_global(
                    PositionGlobalYaw(
                        g.lat_deg, g.lon_deg, rel_alt, 90.0, PositionGlobalYaw.AltitudeType.REL_HOME
                    )
                )
            )
            # MAVSDK switches at once; PX4 wants > 1 s of setpoints first (TEMPORARILY_REJECTED)
            with pytest.raises(OffboardError) as err:
                await mav(off.start())
            assert err.value.result == OffboardResult.COMMAND_DENIED
            assert v.counters.get("offboard_rejected") == 1 and v.mode == "AUTO.LOITER"
            await asyncio.sleep(s.sim.clock.real_s(1.3))
            assert (
                dist(v, (0.0, 0.0, 10.0)) < 0.01
            )  # setpoints alone (in AUTO.LOITER) do not move it
            assert await mav(off.start()) == OffboardResult.SUCCESS
            assert v.mode == "OFFBOARD"  # switched before it acknowledged
            assert await until(lambda: w.mode == FlightMode.OFFBOARD)
            assert await mav(off.is_active())
            n0 = len(w.positions)
            assert await until(lambda: settled(v, target), 8.0)
            assert dist(v, target) < 0.05  # 1e-7 deg on the wire: about 1 cm
            # the position stream followed the flight: fixes in between start and target
            enus = [
                geodetic_to_enu(
                    GeoPoint(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m), ORIGIN
                )
                for _, p in w.positions[n0:]
            ]
            between = [
                e for e in enus if 1.0 < math.dist((e.east_m, e.north_m, e.up_m), target) < 6.0
            ]
            assert len(between) >= 3
            await s.check_position()

            # stop(): MAVSDK asks for Hold (PX4: AUTO.LOITER) and ends its setpoint stream
            assert await mav(off.stop()) == OffboardResult.SUCCESS
            assert v.mode == "AUTO.LOITER" and v.offboard_lost == 0  # commanded, not a loss
            assert await until(lambda: w.mode == FlightMode.HOLD)
            last = v.last_setpoint_s
            await asyncio.sleep(0.3)
            assert v.last_setpoint_s == last  # no setpoints after stop()
            assert not await mav(off.is_active())
            assert settled(v, target, 0.05)  # holds where it was

            # silence: the stream ends without stop() (the Offboard plugin destroyed; MAVSDK stays
            # up)
            target2 = (-5.0, 3.0, 12.0)
            g2 = geo(*target2)
            off2 = OffboardAsync(system)
            await mav(
                off2.set_position_global(
                    PositionGlobalYaw(
                        g2.lat_deg,
                        g2.lon_deg,
                        g2.alt_amsl_m - v.home_amsl_m(),
                        0.0,
                        PositionGlobalYaw.AltitudeType.REL_HOME,
                    )
                )
            )
            await asyncio.sleep(s.sim.clock.real_s(1.3))
            assert await mav(off2.start()) == OffboardResult.SUCCESS and v.mode == "OFFBOARD"
            assert await until(lambda: settled(v, target2), 8.0)
            off2.destroy()  # no call of it is running
            t_left = await s.sim_time_when(lambda: v.mode != "OFFBOARD", 3.0)
            assert t_left is not None and v.mode == "AUTO.LOITER" and v.offboard_lost == 1
            silent_for = t_left - v.last_setpoint_s
            assert (
                2.0 < silent_for < 2.6
            )  # COM_OF_LOSS_T as MAVSDK set it (2 s, not the default 1 s)
            assert await until(lambda: w.mode == FlightMode.HOLD)
            assert settled(v, target2, 0.05)
            assert w.modes[-4:] == [
                FlightMode.OFFBOARD,
                FlightMode.HOLD,
                FlightMode.OFFBOARD,
                FlightMode.HOLD,
            ]
            assert await system.is_connected()
        assert not no_sim_errors(caplog)

    run(main())


# --- on the ground: arm and take off with Action, offboard, link silence, land --------------------


def test_mavsdk_arms_takes_off_flies_offboard_and_lands_a_grounded_px4(caplog):
    caplog.set_level(logging.ERROR, logger="sim")

    async def main():
        home = (3.0, 4.0, 0.0)
        async with sim_and_mavsdk(
            VehicleSpec(1, role="fgw", start_enu_m=home, airborne=False)
        ) as s:
            v, mav, w, system = s.v, s.mav, s.watch, s.system
            assert v.mode == "AUTO.READY" and not v.armed
            assert (
                w.mode == FlightMode.READY
                and w.latest["armed"] is False
                and w.latest["in_air"] is False
            )
            assert w.latest["landed"] == LandedState.ON_GROUND
            await s.check_position()
            assert await until(lambda: "home" in w.latest, 3.0)
            home_pos = w.latest["home"]  # HOME_POSITION
            assert home_pos.relative_altitude_m == 0.0
            assert home_pos.absolute_altitude_m == pytest.approx(v.home_amsl_m(), abs=0.005)
            assert abs(home_pos.latitude_deg - geo(*home).lat_deg) <= 1e-7

            act = ActionAsync(system)
            assert await mav(act.get_takeoff_altitude()) == 2.5  # PX4's MIS_TAKEOFF_ALT
            await mav(act.set_takeoff_altitude(4.0))
            assert v.params[1]["MIS_TAKEOFF_ALT"].value == 4.0
            await mav(act.arm())  # COMPONENT_ARM_DISARM, param 2 NaN: not forced
            assert v.armed and await until(lambda: w.latest["armed"] is True)
            await mav(act.takeoff())
            assert v.mode == "AUTO.TAKEOFF"
            assert await until(lambda: w.latest["in_air"] is True)
            assert await until(lambda: settled(v, (3.0, 4.0, 4.0)), 6.0)  # the altitude MAVSDK set
            assert await until(lambda: w.mode == FlightMode.HOLD)  # PX4 loiters after takeoff
            assert v.mode == "AUTO.LOITER"
            assert FlightMode.TAKEOFF in w.modes  # its heartbeat showed AUTO.TAKEOFF meanwhile
            # PX4 does not disarm in the air unless forced (MAVSDK's disarm is not forced)
            with pytest.raises(ActionError) as err:
                await mav(act.disarm())
            assert err.value.result == ActionResult.COMMAND_DENIED
            assert v.armed

            # offboard, AMSL altitude this time (MAV_FRAME_GLOBAL_INT)
            off = OffboardAsync(system)
            target = (-3.0, 6.0, 8.0)
            g = geo(*target)
            await mav(
                off.set_position_global(
                    PositionGlobalYaw(
                        g.lat_deg, g.lon_deg, g.alt_amsl_m, 0.0, PositionGlobalYaw.AltitudeType.AMSL
                    )
                )
            )
            await asyncio.sleep(s.sim.clock.real_s(1.3))
            assert await mav(off.start()) == OffboardResult.SUCCESS and v.mode == "OFFBOARD"
            assert await until(lambda: settled(v, target), 8.0)
            await s.check_position()

            # silence on the link: the vehicle hears nothing (MAVSDK still streams), so after
            # COM_OF_LOSS_T (1 s) it holds; its telemetry still reaches MAVSDK
            v.pipe_in.faults = LinkFaults(loss=1.0)
            t_left = await s.sim_time_when(lambda: v.mode != "OFFBOARD", 3.0)
            assert t_left is not None and v.mode == "AUTO.LOITER" and v.offboard_lost == 1
            assert 1.0 < t_left - v.last_setpoint_s < 1.6
            assert await until(lambda: w.mode == FlightMode.HOLD)
            # the link back: setpoints arrive again, but PX4 does not go back to OFFBOARD by itself
            last = v.last_setpoint_s
            v.pipe_in.faults = LinkFaults()
            assert await until(lambda: v.last_setpoint_s > last, 1.0)
            await asyncio.sleep(s.sim.clock.real_s(1.5))
            assert v.mode == "AUTO.LOITER" and w.mode == FlightMode.HOLD
            assert settled(v, target, 0.05)
            assert await mav(off.stop()) == OffboardResult.SUCCESS  # ends MAVSDK's stream

            await mav(act.land())
            assert v.mode == "AUTO.LAND"
            assert await until(lambda: w.mode == FlightMode.LAND)
            assert await until(lambda: v.landed and not v.armed, 8.0)
            assert v.position_enu[2] == pytest.approx(v.home_enu[2], abs=0.06)
            assert await until(lambda: w.latest["armed"] is False and w.latest["in_air"] is False)
            assert await until(lambda: w.latest["landed"] == LandedState.ON_GROUND)
        assert not no_sim_errors(caplog)

    run(main())


# --- our MavsdkVehicle wrapper against the simulated PX4 ------------------------------------------


def test_mavsdk_vehicle_wrapper_against_the_simulated_px4(caplog):
    caplog.set_level(logging.ERROR, logger="sim")

    async def main():
        port = free_udp_port()
        sim = SimFleet(
            [VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 10.0))],
            gcs=[("127.0.0.1", port)],
            origin=ORIGIN,
            speed=SPEED,
        )
        await sim.start()
        task = asyncio.create_task(sim.run())
        v = sim.by_id[1]
        try:
            async with await MavsdkVehicle.connect(
                f"udpin://127.0.0.1:{port}",
                ORIGIN,
                timeout_s=5.0,
                mavsdk_timeout_s=MAVSDK_TRY_S,
                mode_timeout_s=2.0,
            ) as mv:
                assert mv.system_id == 1 and mv.autopilot is Autopilot.PX4
                assert await until(lambda: mv.flight_mode is FlightMode.HOLD, 3.0)
                deadline = time.monotonic() + 3.0
                while (fix := await mv.position()) is None and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                assert fix is not None
                pos = fix.value
                assert np.allclose(pos.enu.as_tuple(), v.position_enu, atol=0.02)
                r = await mv.get_param("COM_OF_LOSS_T")
                assert r.status is ParamStatus.CONFIRMED and r.value == 1.0
                r = await mv.set_param("WIFI_TXPWR", 7.0, component_id=191)
                assert (
                    r.status is ParamStatus.CONFIRMED and v.params[191]["WIFI_TXPWR"].value == 7.0
                )
                r = await mv.set_param(
                    "WIFI_TXPWR", 30.0, component_id=191
                )  # the radio's range is 0..20
                assert r.status is ParamStatus.REJECTED and r.value == 7.0
                assert v.params[191]["WIFI_TXPWR"].value == 7.0

                target = (-4.0, 5.0, 13.0)
                await mv.set_position_target(geo(*target))  # AMSL
                res = await mv.start_offboard()  # streams 1 s (3 simulated) first, for PX4
                assert res.status is ModeStatus.CONFIRMED, res
                assert v.mode == "OFFBOARD" and not v.counters.get("offboard_rejected")
                assert await until(lambda: settled(v, target), 8.0)
                res = await mv.hold()  # MAVSDK action.hold(): DO_SET_MODE AUTO.LOITER
                assert res.status is ModeStatus.CONFIRMED, res
                assert v.mode == "AUTO.LOITER" and v.offboard_lost == 0
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()
        assert not no_sim_errors(caplog)

    run(main())
