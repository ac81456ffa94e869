"""The fleet link over real UDP on loopback, against scripted pymavlink vehicles."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pymap3d
import pytest
from aio import run, until
from helpers import ORIGIN
from scripted_vehicle import ARDUPILOT, PX4, Param, ScriptedVehicle, mavlink2, px4_int_bits

from fleet.commands import CommandStatus
from fleet.fleet import Fleet, FleetConfig
from fleet.frames import GeoPoint
from fleet.link import LinkConfig, parse_endpoint
from fleet.modes import Flavour
from fleet.offboard import ModeStatus
from fleet.params import ParamStatus, ParamType


def config(**kw) -> FleetConfig:
    link_kw = {
        k: kw.pop(k)
        for k in list(kw)
        if k in ("allowed_systems", "max_datagrams_per_s_per_peer", "conflict_window_s")
    }
    return FleetConfig(
        link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0"), **link_kw), origin=ORIGIN, **kw
    )


@contextlib.asynccontextmanager
async def fleet_and_vehicles(
    n: int = 1, autopilot: int = PX4, cfg: FleetConfig | None = None, key: bytes | None = None
):
    async with Fleet.open(cfg or config()) as fleet:
        vs = [
            await ScriptedVehicle(
                i + 1, fleet.link.local_address, autopilot=autopilot, key=key
            ).start()
            for i in range(n)
        ]
        try:
            yield fleet, vs
        finally:
            for v in vs:
                v.close()


# --- heartbeat, registry -----------------------------------------------------------------------


def test_vehicle_appears_on_autopilot_heartbeat_with_flavour_mode_and_components():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            v.heartbeat(191)  # the companion alone does not make a vehicle
            await asyncio.sleep(0.1)
            assert fleet.registry.vehicle(1) is None
            v.custom_mode = 6 << 16  # OFFBOARD
            v.base_mode = 1 | 128
            v.heartbeat(1)
            assert await until(lambda: fleet.registry.vehicle(1) is not None)
            veh = fleet.registry.vehicle(1)
            assert veh.flavour is Flavour.PX4 and veh.mode == "OFFBOARD" and veh.armed
            assert set(veh.components) == {1, 191} and veh.autopilot_component == 1
            # our GCS heartbeat reaches the vehicle (sent to where it was heard from)
            assert await until(
                lambda: any(
                    m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 255 for m in v.received
                ),
                2.5,
            )

    run(main())


def test_ardupilot_modes_are_decoded():
    async def main():
        async with fleet_and_vehicles(1, autopilot=ARDUPILOT) as (fleet, (v,)):
            v.custom_mode = 4
            v.heartbeat()
            assert await until(lambda: fleet.registry.vehicle(1) is not None)
            assert fleet.registry.vehicle(1).flavour is Flavour.ARDUPILOT
            assert fleet.registry.vehicle(1).mode == "GUIDED"

    run(main())


def test_vehicle_lost_after_heartbeat_timeout_and_back():
    async def main():
        events = []
        async with fleet_and_vehicles(
            1, cfg=config(heartbeat_timeout_s=0.3, watchdog_period_s=0.05)
        ) as (fleet, (v,)):
            fleet.registry.on_event(lambda what, veh: events.append((what, veh.system_id)))
            v.heartbeat()
            assert await until(lambda: fleet.registry.vehicle(1) is not None)
            assert await until(lambda: not fleet.registry.vehicle(1).alive, 2.0)
            v.heartbeat()
            assert await until(lambda: fleet.registry.vehicle(1).alive)
        assert events == [("appeared", 1), ("lost", 1), ("returned", 1)]

    run(main())


# --- telemetry ----------------------------------------------------------------------------------


def test_global_position_becomes_venue_enu_and_target_uses_home_altitude():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            lat, lon, alt = 41.16960, -8.67820, 112.5
            v.heartbeat()
            v.position(lat, lon, alt, rel_alt_m=12.5)  # home at 100 m AMSL
            mav = v.components[1].mav
            v.send(
                1,
                mav.position_target_global_int_encode(
                    0, 6, 0x0DF8, int(41.1688e7), int(-8.6791e7), 20.0, 0, 0, 0, 0, 0, 0, 0, 0
                ),
            )
            assert await until(
                lambda: (
                    (fleet.registry.vehicle(1) or None) is not None
                    and fleet.registry.vehicle(1).target is not None
                )
            )
            veh = fleet.registry.vehicle(1)
            e, n, u = pymap3d.geodetic2enu(
                lat, lon, alt, *[ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m]
            )
            got = veh.position.value.enu
            assert (got.east_m, got.north_m, got.up_m) == pytest.approx(
                (e, n, u), abs=0.01
            )  # degE7 = 1 cm
            assert veh.home_amsl_m == pytest.approx(100.0)
            assert veh.target.value.geo.alt_amsl_m == pytest.approx(120.0)
            snap = fleet.registry.snapshot()[1]
            assert 0.0 <= snap.position_age_s < 1.0 and snap.target_enu_m[2] == pytest.approx(
                20.0, abs=0.01
            )

    run(main())


def test_absurd_positions_and_bad_demand_are_dropped_and_counted():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            v.heartbeat()
            mav = v.components[1].mav
            v.send(1, mav.global_position_int_encode(0, int(95e7), 0, 0, 0, 0, 0, 0, 0))  # lat 95
            v.send(
                1, mav.global_position_int_encode(0, int(41e7), int(-8e7), int(1e9), 0, 0, 0, 0, 0)
            )  # 1000 km up
            v.demand(float("nan"))
            v.demand(-3.0)
            v.demand(float("inf"))
            v.demand(42.0)
            assert await until(
                lambda: (
                    fleet.registry.vehicle(1) is not None
                    and fleet.registry.vehicle(1).demand_mbps is not None
                )
            )
            c = fleet.registry.counters
            assert c["invalid_position"] == 2 and c["invalid_demand"] == 3
            veh = fleet.registry.vehicle(1)
            assert (
                veh.position is None
                and veh.demand_mbps.value == 42.0
                and veh.demand_component == 191
            )

    run(main())


def test_demand_goes_stale():
    async def main():
        async with fleet_and_vehicles(1, cfg=config(demand_stale_s=0.2)) as (fleet, (v,)):
            v.heartbeat()
            v.demand(10.0)
            assert await until(
                lambda: (
                    fleet.registry.vehicle(1) is not None
                    and fleet.registry.vehicle(1).demand_mbps is not None
                )
            )
            assert not fleet.registry.snapshot()[1].demand_stale
            await asyncio.sleep(0.3)
            assert fleet.registry.snapshot()[1].demand_stale

    run(main())


# --- parameters ---------------------------------------------------------------------------------


async def _ready(fleet, vs):
    for v in vs:
        v.heartbeat(1)
        v.heartbeat(191)
    assert await until(
        lambda: all(
            fleet.registry.vehicle(v.sysid) is not None
            and 191 in fleet.registry.vehicle(v.sysid).components
            for v in vs
        )
    )


def test_param_set_confirmed_by_echo_on_component_191():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            v.components[191].params["WIFI_TXPWR"] = Param(10.0)
            await _ready(fleet, [v])
            r = await fleet.params.set(1, 191, "WIFI_TXPWR", 13.0)
            assert r.status is ParamStatus.CONFIRMED and r.value == 13.0 and r.attempts == 1
            assert r.detail == "confirmed by echo"
            assert v.components[191].params["WIFI_TXPWR"].value == 13.0

    run(main())


def test_param_without_echo_is_confirmed_by_read_back():
    async def main():
        async with fleet_and_vehicles(1, cfg=config(param_timeout_s=0.1)) as (fleet, (v,)):
            v.components[191].params["WIFI_TXPWR"] = Param(10.0)
            v.echo_params = False
            await _ready(fleet, [v])
            r = await fleet.params.set(1, 191, "WIFI_TXPWR", 7.0)
            assert r.status is ParamStatus.CONFIRMED and r.detail == "confirmed by read-back"
            assert any(m.get_type() == "PARAM_REQUEST_READ" for m in v.received)

    run(main())


def test_param_rejected_reports_the_kept_value():
    async def main():
        async with fleet_and_vehicles(1, cfg=config(param_timeout_s=0.1, param_retries=2)) as (
            fleet,
            (v,),
        ):
            v.components[191].params["WIFI_TXPWR"] = Param(10.0)
            v.reject_params.add("WIFI_TXPWR")
            await _ready(fleet, [v])
            r = await fleet.params.set(1, 191, "WIFI_TXPWR", 25.0)
            assert r.status is ParamStatus.REJECTED and r.value == 10.0 and r.attempts == 3

    run(main())


def test_param_timeout_after_the_configured_retries():
    async def main():
        async with fleet_and_vehicles(1, cfg=config(param_timeout_s=0.05, param_retries=2)) as (
            fleet,
            (v,),
        ):
            await _ready(fleet, [v])  # no such parameter: the vehicle stays silent
            t0 = time.monotonic()
            r = await fleet.params.set(1, 191, "WIFI_TXPWR", 5.0)
            assert r.status is ParamStatus.TIMED_OUT and r.attempts == 3 and r.value is None
            assert 0.25 <= time.monotonic() - t0 < 1.5  # 3 x (set + read-back) x 50 ms
            assert sum(m.get_type() == "PARAM_SET" for m in v.received) == 3

    run(main())


@pytest.mark.parametrize("autopilot,expected_raw", [(PX4, px4_int_bits(3)), (ARDUPILOT, 3.0)])
def test_integer_param_encoding_follows_the_flavour(autopilot, expected_raw):
    async def main():
        async with fleet_and_vehicles(1, autopilot=autopilot) as (fleet, (v,)):
            v.components[1].params["COM_OBL_RC_ACT"] = Param(0.0, int(ParamType.INT32))
            await _ready(fleet, [v])
            r = await fleet.params.set(1, 1, "COM_OBL_RC_ACT", 3, ParamType.INT32)
            assert r.ok and r.value == 3
            assert v.components[1].params["COM_OBL_RC_ACT"].value == pytest.approx(
                expected_raw, abs=0, rel=0
            ) or math.isclose(
                v.components[1].params["COM_OBL_RC_ACT"].value, expected_raw, abs_tol=1e-45
            )

    run(main())


def test_twenty_vehicles_params_set_concurrently_over_a_lossy_link():
    async def main():
        async with fleet_and_vehicles(20, cfg=config(param_timeout_s=0.1, param_retries=6)) as (
            fleet,
            vs,
        ):
            for v in vs:
                v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, vs)
            for v in vs:
                v.loss = 0.3
                v.reorder = True
            t0 = time.monotonic()
            res = await fleet.params.set_many([(v.sysid, 191) for v in vs], "WIFI_TXPWR", 17.0)
            elapsed = time.monotonic() - t0
            assert all(r.ok for r in res.values()), [r for r in res.values() if not r.ok]
            assert all(v.components[191].params["WIFI_TXPWR"].value == 17.0 for v in vs)
            assert elapsed < 3.0  # concurrent: not 20 x the retries

    run(main())


# --- commands -----------------------------------------------------------------------------------


def test_command_ack_in_progress_then_accepted():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            await _ready(fleet, [v])
            v.command_script[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [
                5
            ]  # IN_PROGRESS, then (default) nothing
            task = asyncio.create_task(
                fleet.commands.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            )
            assert await until(lambda: any(m.get_type() == "COMMAND_LONG" for m in v.received))
            await asyncio.sleep(0.7)  # beyond the 0.5 s ACK timeout: IN_PROGRESS keeps it waiting
            assert not task.done()
            mav = v.components[1].mav
            v.send(
                1,
                mav.command_ack_encode(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 100, 0, 255, 190),
            )
            r = await task
            assert r.status is CommandStatus.ACCEPTED and r.progress == 50 and r.attempts == 1

    run(main())


def test_command_temporarily_rejected_is_retried():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            await _ready(fleet, [v])
            v.command_script[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [1, 1, 0]
            r = await fleet.commands.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            assert r.status is CommandStatus.ACCEPTED and r.attempts == 3

    run(main())


def test_command_without_ack_is_resent_with_rising_confirmation():
    async def main():
        async with fleet_and_vehicles(1, cfg=config(command_timeout_s=0.05, command_retries=3)) as (
            fleet,
            (v,),
        ):
            await _ready(fleet, [v])
            v.loss = 1.0  # the vehicle hears but its replies are lost
            r = await fleet.commands.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            assert r.status is CommandStatus.TIMED_OUT and r.attempts == 4
            confs = [m.confirmation for m in v.received if m.get_type() == "COMMAND_LONG"]
            assert confs == [0, 1, 2, 3]

    run(main())


def test_command_denied_is_returned_at_once():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            await _ready(fleet, [v])
            v.command_script[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [2]
            r = await fleet.commands.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            assert r.status is CommandStatus.DENIED and r.attempts == 1

    run(main())


# --- offboard -----------------------------------------------------------------------------------


def test_px4_offboard_after_one_second_of_setpoints_confirmed_from_heartbeat():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 110.0, rel_alt_m=10.0)
            await _ready(fleet, [v])
            assert await until(lambda: fleet.registry.vehicle(1).home_amsl_m is not None)
            stamps: dict[str, float] = {}

            def note(m):
                stamps.setdefault("mode", time.monotonic())

            v.on_command = note
            t0 = time.monotonic()
            fleet.offboard.set_target(1, GeoPoint(41.1688, -8.6791, 120.0))
            res = await fleet.offboard.start(1)
            assert res.status is ModeStatus.CONFIRMED, res
            assert stamps["mode"] - t0 >= 1.0  # PX4 wants > 1 s of setpoints first
            sps = [m for m in v.received if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
            assert 9 <= len(sps) <= 14  # ~10 Hz for ~1 s
            last = sps[-1]
            assert (
                last.coordinate_frame == 6
                and last.type_mask == 0x0DF8
                and last.alt == pytest.approx(20.0)
            )
            assert (last.lat_int, last.lon_int) == (411688000, -86791000)
            # a new target changes what is sent without restarting the stream
            started = fleet.offboard.streams[1].started_s
            fleet.offboard.set_target(1, GeoPoint(41.1689, -8.6792, 121.0))
            assert await until(
                lambda: (
                    [m for m in v.received if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"][
                        -1
                    ].lat_int
                    == 411689000
                )
            )
            assert fleet.offboard.streams[1].started_s == started
            hold = await fleet.offboard.hold(1)
            assert hold.ok and fleet.registry.vehicle(1).mode == "AUTO.LOITER"

    run(main())


def test_offboard_not_confirmed_when_the_heartbeat_never_shows_it():
    async def main():
        cfg = config(mode_timeout_s=0.3)
        async with fleet_and_vehicles(1, autopilot=ARDUPILOT, cfg=cfg) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 110.0)
            await _ready(fleet, [v])
            v.on_command = lambda m: setattr(
                v, "heartbeat", lambda compid=1: None
            )  # ACKs, never shows it
            fleet.offboard.set_target(1, GeoPoint(41.1688, -8.6791, 120.0))
            res = await fleet.offboard.start(1)
            assert res.status is ModeStatus.NOT_CONFIRMED and res.command.ok

    run(main())


def test_px4_offboard_not_sent_when_the_stream_stops_during_its_wait():
    """The stream stopped (``Offboard.stop``: the override latch of a non-PX4, a shutdown) while
    ``start`` waited for PX4's second of setpoints: NO_STREAM, and no DO_SET_MODE goes out (PX4
    would switch to OFFBOARD with no setpoint coming)."""

    async def main():
        async with fleet_and_vehicles(1, cfg=config(min_offboard_stream_s=0.3)) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 110.0, rel_alt_m=10.0)
            await _ready(fleet, [v])
            assert await until(lambda: fleet.registry.vehicle(1).home_amsl_m is not None)
            sent: list[int] = []
            v.on_command = lambda m: sent.append(int(m.command))
            fleet.offboard.set_target(1, GeoPoint(41.1688, -8.6791, 120.0))
            start = asyncio.create_task(fleet.offboard.start(1))
            # callbacks run in the order they were scheduled: start's first step (up to its wait
            # for the stream) runs before the stop
            asyncio.get_running_loop().call_soon(fleet.offboard.stop, 1)
            res = await start
            assert res.status is ModeStatus.NO_STREAM and "stopped" in res.detail, res
            assert mavlink2.MAV_CMD_DO_SET_MODE not in sent

    run(main())


def test_px4_offboard_waits_afresh_for_a_stream_started_again_during_its_wait():
    """The stream stopped and started again while ``start`` waited: PX4 gets ``min_stream_s`` of
    the new stream before the DO_SET_MODE, not the rest of the old one's."""

    async def main():
        async with fleet_and_vehicles(1, cfg=config(min_offboard_stream_s=0.3)) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 110.0, rel_alt_m=10.0)
            await _ready(fleet, [v])
            assert await until(lambda: fleet.registry.vehicle(1).home_amsl_m is not None)
            sent_s: list[float] = []
            v.on_command = lambda m: sent_s.append(time.monotonic())
            target = GeoPoint(41.1688, -8.6791, 120.0)
            fleet.offboard.set_target(1, target)
            fleet.offboard.streams[1].started_s -= 0.2  # 0.1 s of it left to wait for
            restarted_s: list[float] = []

            def again() -> None:
                fleet.offboard.stop(1)
                fleet.offboard.set_target(1, target)
                restarted_s.append(time.monotonic())

            start = asyncio.create_task(fleet.offboard.start(1))
            asyncio.get_running_loop().call_soon(again)  # start's first step runs first
            res = await start
            assert res.ok, res
            assert sent_s and sent_s[0] - restarted_s[0] >= 0.3

    run(main())


def test_px4_hold_asked_during_the_offboard_wait_is_the_last_mode_sent():
    """A hold asked while ``start`` waits for PX4's second of setpoints goes out after the OFFBOARD,
    not before it (which the OFFBOARD would undo): the mode asked for last is the one the FGW is
    left in, as if the two calls were serialised."""

    async def main():
        async with fleet_and_vehicles(1, cfg=config(min_offboard_stream_s=0.3)) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 110.0, rel_alt_m=10.0)
            await _ready(fleet, [v])
            assert await until(lambda: fleet.registry.vehicle(1).home_amsl_m is not None)
            modes: list[int] = []  # PX4 main mode of each DO_SET_MODE (6 OFFBOARD, 4 AUTO)
            v.on_command = lambda m: modes.append(int(m.param2))
            fleet.offboard.set_target(1, GeoPoint(41.1688, -8.6791, 120.0))
            # tasks run their first step in the order they were created: start is waiting for
            # the stream when the hold is asked
            start = asyncio.create_task(fleet.offboard.start(1))
            hold = asyncio.create_task(fleet.offboard.hold(1, fresh=True))
            rs, rh = await asyncio.gather(start, hold)
            assert rs.ok and rh.ok, (rs, rh)
            assert modes == [6, 4]
            assert fleet.registry.vehicle(1).mode == "AUTO.LOITER"

    run(main())


# --- routing and bad input ------------------------------------------------------------------------


def test_reply_goes_to_the_component_address_and_a_second_address_is_a_conflict():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            await _ready(fleet, [v])
            twin = await ScriptedVehicle(
                1, fleet.link.local_address
            ).start()  # same ids, other socket
            try:
                twin.heartbeat(1)
                assert await until(lambda: fleet.link.counters["address_conflict"] == 1)
                assert fleet.link.components[(1, 1)].address == v.address  # not flip-flopped
                assert fleet.link.components[(1, 1)].conflict_address == twin.address
                assert fleet.link.addresses_for(1, 1) == [v.address]
            finally:
                twin.close()

    run(main())


def test_garbage_unknown_systems_and_floods_are_counted_and_others_still_served():
    async def main():
        cfg = config(allowed_systems=frozenset({1, 2}), max_datagrams_per_s_per_peer=200.0)
        async with fleet_and_vehicles(2, cfg=cfg) as (fleet, (v1, v2)):
            v2.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, [v1, v2])
            stranger = await ScriptedVehicle(9, fleet.link.local_address).start()
            try:
                stranger.heartbeat()
                mav = v1.components[1].mav
                good = mav.heartbeat_encode(2, 12, 1, 0, 4).pack(mav)
                v1.send_raw(b"\x00\x01garbage\xfe\xfd")  # random bytes
                v1.send_raw(good[:-3])  # truncated
                bad = bytearray(good)
                bad[-1] ^= 0xFF
                v1.send_raw(bytes(bad))  # CRC error
                v1.send_raw(
                    b"\xfd\x00\x00\x00\x00\x01\x01\x39\x30\x00" + b"\x00\x00"
                )  # msg id 12345
                for _ in range(40):  # a flood from one address (in bursts the socket buffer holds)
                    for _ in range(50):
                        v1.send_raw(good)
                    await asyncio.sleep(0.002)
                r = await fleet.params.set(
                    2, 191, "WIFI_TXPWR", 3.0
                )  # the other vehicle is unaffected
                assert r.ok
                await asyncio.sleep(0.1)
                c = fleet.link.counters
                assert c["unknown_system"] >= 1 and fleet.registry.vehicle(9) is None
                assert c["bad_crc"] >= 1 and c["truncated"] >= 1 and c["bad_prefix"] >= 1
                assert c["unknown_msg_id"] >= 1 and c["flood"] >= 1000
                assert fleet.link.peers[v1.address].dropped["flood"] == c["flood"]
                assert c["handler_error"] == 0
            finally:
                stranger.close()

    run(main())


def test_udpout_peer_gets_our_heartbeat_first_and_answers():
    async def main():
        v = await ScriptedVehicle(4, None).start()  # listens; knows nobody yet
        try:
            cfg = FleetConfig(
                link=LinkConfig(peers=(parse_endpoint(f"udpout:127.0.0.1:{v.address[1]}"),)),
                origin=ORIGIN,
            )
            async with Fleet.open(cfg) as fleet:
                assert await until(lambda: v.gcs is not None, 2.5)  # our 1 Hz heartbeat reached it
                v.components[191].params["WIFI_TXPWR"] = Param(1.0)
                v.heartbeat(1)
                v.heartbeat(191)
                assert await until(lambda: fleet.registry.vehicle(4) is not None)
                r = await fleet.params.set(4, 191, "WIFI_TXPWR", 9.0)
                assert r.ok
        finally:
            v.close()

    run(main())


def test_command_int_and_ardupilot_guided_arm_takeoff():
    async def main():
        async with fleet_and_vehicles(1, autopilot=ARDUPILOT) as (fleet, (v,)):
            v.position(41.1687, -8.6790, 100.5, rel_alt_m=0.5)
            await _ready(fleet, [v])
            r = await fleet.commands.command_int(
                1, 1, 192, [-1, 1, 0, 0], x=411688000, y=-86791000, z=20.0, frame=6
            )
            assert r.ok  # MAV_CMD_DO_REPOSITION, acknowledged
            cmd_int = [m for m in v.received if m.get_type() == "COMMAND_INT"][-1]
            assert (cmd_int.x, cmd_int.y, cmd_int.frame) == (411688000, -86791000, 6)
            fleet.offboard.set_target(1, GeoPoint(41.1688, -8.6791, 120.0))
            res = await fleet.offboard.start(1)  # ArduPilot: no 1 s wait needed
            assert res.ok and fleet.registry.vehicle(1).mode == "GUIDED" and res.elapsed_s < 0.9
            assert (await fleet.offboard.arm(1)).ok
            t = await fleet.offboard.takeoff(1, 15.0)
            assert t.ok
            takeoff = [m for m in v.received if m.get_type() == "COMMAND_LONG" and m.command == 22][
                -1
            ]
            assert takeoff.param7 == pytest.approx(15.0)  # ArduPilot: relative to home

    run(main())


def test_per_vehicle_link_statistics_count_sequence_gaps_as_loss():
    async def main():
        async with fleet_and_vehicles(1) as (fleet, (v,)):
            v.heartbeat(1)
            assert await until(lambda: fleet.registry.vehicle(1) is not None)
            mav = v.components[1].mav
            for i in range(10):
                msg = mav.heartbeat_encode(2, 12, 1, 0, 4)
                if i in (3, 4, 7):  # never sent: three sequence numbers missing
                    msg.pack(mav)
                    mav.seq = (mav.seq + 1) % 256
                    continue
                v.send(1, msg)
            assert await until(lambda: fleet.vehicle_link_stats(1).packets == 8)
            st = fleet.vehicle_link_stats(1)
            assert st.lost == 3 and st.loss_ratio == pytest.approx(3 / 11) and st.components == [1]
            assert 0 <= st.last_seen_age_s < 1.0 and not st.address_conflict

    run(main())
