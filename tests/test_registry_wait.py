"""Registry.wait_for: woken by the message that makes the predicate true (same event-loop turn),
times out with the predicate's last value, never polls, filters by system, and is what
Fleet.wait_for_vehicles and the mode confirmation wait on."""

from __future__ import annotations

import asyncio
import time

import pytest
from aio import run
from helpers import ORIGIN
from pymavlink.dialects.v20 import common as mavlink2

from fleet import Fleet, FleetConfig, LinkConfig, MavLink, Registry
from fleet.codec import new_codec, pack
from fleet.modes import is_offboard, px4_custom_mode

ADDR = ("127.0.0.1", 14600)
CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def heartbeat(codec, custom_mode: int = 0) -> bytes:
    msg = codec.heartbeat_encode(
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_AUTOPILOT_PX4,
        CUSTOM,
        custom_mode,
        mavlink2.MAV_STATE_ACTIVE,
    )
    return pack(msg, codec)


def position(codec) -> bytes:
    msg = codec.global_position_int_encode(0, 411687000, -86790000, 110000, 10000, 0, 0, 0, 0)
    return pack(msg, codec)


class Counting:
    """A predicate that counts its evaluations."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self):
        self.calls += 1
        return self.fn()


async def _registered(reg: Registry, n: int = 1) -> None:
    for _ in range(100):
        if len(reg._waiters) >= n:
            return
        await asyncio.sleep(0)
    raise AssertionError("the waiter never registered")


def test_wakes_in_the_turn_of_the_heartbeat_that_makes_it_true():
    async def main():
        fleet = Fleet(FleetConfig(origin=ORIGIN))
        reg, link = fleet.registry, fleet.link
        ap = new_codec(2, 1)
        pred = Counting(lambda: reg.vehicle(2))
        task = asyncio.create_task(reg.wait_for(pred, timeout_s=10.0))
        await _registered(reg)
        await asyncio.sleep(0.3)  # nothing heard: no evaluation in between (no polling)
        assert pred.calls == 1 and not task.done()
        t0 = time.monotonic()
        link.datagram_received(heartbeat(ap), ADDR)
        got = await task
        latency_s = time.monotonic() - t0
        assert got is reg.vehicle(2) and pred.calls == 2
        assert latency_s < 0.05, latency_s  # the same turn: no 20-50 ms polling period in between
        assert reg._waiters == [] and link.counters["handler_error"] == 0

    run(main())


def test_times_out_with_the_last_value_and_evaluates_only_on_messages():
    async def main():
        fleet = Fleet(FleetConfig(origin=ORIGIN))
        reg, link = fleet.registry, fleet.link
        other = new_codec(3, 1)
        pred = Counting(lambda: (v := reg.vehicle(2)) is not None and v.position is not None)
        loop = asyncio.get_running_loop()
        for i in range(5):  # five messages of another system: evaluated on each (no system filter)
            loop.call_later(0.02 * (i + 1), link.datagram_received, heartbeat(other), ADDR)
        t0 = time.monotonic()
        assert await reg.wait_for(pred, timeout_s=0.3) is False
        elapsed = time.monotonic() - t0
        assert 0.3 <= elapsed < 3.0
        assert pred.calls == 1 + 5 + 1  # now, each message, the timeout
        assert reg._waiters == []

    run(main())


def test_a_system_filter_skips_other_systems_and_an_error_is_the_waiters():
    async def main():
        fleet = Fleet(FleetConfig(origin=ORIGIN))
        reg, link = fleet.registry, fleet.link
        two, three = new_codec(2, 1), new_codec(3, 1)
        pred = Counting(lambda: reg.vehicle(2) is not None and reg.vehicle(2).position is not None)
        task = asyncio.create_task(reg.wait_for(pred, 10.0, system_id=2))
        await _registered(reg)
        for _ in range(4):
            link.datagram_received(heartbeat(three), ADDR)
        assert pred.calls == 1
        link.datagram_received(heartbeat(two), ("127.0.0.1", 14601))
        link.datagram_received(position(two), ("127.0.0.1", 14601))
        assert await task is True and pred.calls == 3

        def broken() -> bool:
            if reg.vehicle(4) is not None:
                raise ValueError("predicate failed")
            return False

        task = asyncio.create_task(reg.wait_for(broken, 10.0))
        await _registered(reg)
        # never raises into the receive path: the waiter gets the error
        link.datagram_received(heartbeat(new_codec(4, 1)), ("127.0.0.1", 14602))
        with pytest.raises(ValueError, match="predicate failed"):
            await task
        assert link.counters["handler_error"] == 0 and reg._waiters == []

    run(main())


def test_a_lost_vehicle_wakes_and_a_cancelled_wait_leaves_nothing_behind():
    async def main():
        now = [0.0]
        reg = Registry(ORIGIN, heartbeat_timeout_s=3.0, clock=lambda: now[0])
        link = MavLink(LinkConfig(), clock=lambda: now[0])
        reg.attach(link)
        link.datagram_received(heartbeat(new_codec(5, 1)), ADDR)
        assert reg.vehicle(5).alive
        task = asyncio.create_task(reg.wait_for(lambda: not reg.vehicle(5).alive, 10.0))
        await _registered(reg)
        now[0] = 10.0
        reg.check_timeouts()  # the watchdog finds it lost: wakes the waiter
        assert await asyncio.wait_for(task, 1.0) is True
        task = asyncio.create_task(reg.wait_for(lambda: False, 10.0))
        await _registered(reg)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert reg._waiters == []

    run(main())


def test_fleet_wait_for_vehicles_and_the_mode_confirmation_wake_on_the_registry():
    async def main():
        fleet = Fleet(FleetConfig(origin=ORIGIN))
        link = fleet.link
        ap = new_codec(2, 1)
        loop = asyncio.get_running_loop()
        loop.call_later(0.05, link.datagram_received, heartbeat(ap), ADDR)
        loop.call_later(0.10, link.datagram_received, position(ap), ADDR)
        t0 = time.monotonic()
        assert await fleet.wait_for_vehicles({2}, timeout_s=10.0, need_position=True) == set()
        assert time.monotonic() - t0 < 5.0
        assert await fleet.wait_for_vehicles({2, 9}, timeout_s=0.1) == {9}
        offboard = px4_custom_mode(6)
        heard_after = fleet.offboard.clock()
        loop.call_later(0.05, link.datagram_received, heartbeat(ap), ADDR)  # not yet offboard
        loop.call_later(0.10, link.datagram_received, heartbeat(ap, offboard), ADDR)
        t0 = time.monotonic()
        assert await fleet.offboard._wait_mode(2, is_offboard, 10.0, heard_after)
        assert time.monotonic() - t0 < 5.0
        assert not await fleet.offboard._wait_mode(2, lambda *a: False, 0.1)

    run(main())
