"""Concurrent calls on one :class:`fleet.mavsdk_backend.MavsdkVehicle` behave as if serialised.

A real MAVSDK cannot be made to interleave two calls at a chosen point, so these tests give the
vehicle fake Offboard / Action / Telemetry plugins and a fake ``System`` (monkeypatched into
``fleet.mavsdk_backend``). Each fake call can be held at a :class:`Gate` until the test opens it,
and the vehicle's command lock is replaced by a :class:`SpyLock` that says when a second caller has
to wait its turn: every interleaving is driven by events, none by time.

The interleavings are the ones the service can produce: the dispatcher's ``start_offboard``
restarting a stream MAVSDK stopped while the operator-override latch streams the FGW's own
position (``SafePort._on_position`` -> ``MavsdkPort.set_fgw_target``, a task of its own), or a
transition cancelled with its MAVSDK call still running in its thread, followed by the next one.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable
from typing import Any

import pytest

pytest.importorskip(
    "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
)

import aio
from helpers import ORIGIN
from mavsdk.asyncio import Autopilot
from mavsdk.asyncio.plugins.offboard import OffboardError, OffboardResult, PositionGlobalYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode

import fleet.mavsdk_backend as backend
from fleet.frames import GeoPoint
from fleet.mavsdk_backend import MavsdkVehicle
from fleet.offboard import AltitudeFrame, ModeResult, ModeStatus

pytestmark = pytest.mark.timeout(30)

T0 = GeoPoint(41.16880, -8.67910, 120.0)  # the dispatcher's target
T1 = GeoPoint(41.16890, -8.67920, 121.0)  # a later one (e.g. the latched hold-where-it-is stream)


def run(coro: Any) -> Any:
    return aio.run(coro, 10.0)


class Gate:
    """Holds one fake MAVSDK call until the test opens it; ``entered`` is set when it is made."""

    def __init__(self) -> None:
        self.entered = asyncio.Event()
        self.opened = asyncio.Event()


class SpyLock(asyncio.Lock):
    """The vehicle's command lock, telling the test when a caller found it taken."""

    def __init__(self) -> None:
        super().__init__()
        self.contended = asyncio.Event()

    async def acquire(self) -> bool:
        if self.locked():
            self.contended.set()
        return await super().acquire()


class FakeMavsdk:
    """MAVSDK as the vehicle sees it: the offboard stream, the modes it was asked for, and gates.

    ``trace`` lists what reached the "vehicle" in order: ``("setpoint", lat)``, ``"start"``,
    ``"hold"``; a mode command shows its mode at once, as the heartbeat would."""

    def __init__(self) -> None:
        self.vehicle: MavsdkVehicle | None = None
        self.active = True  # MAVSDK's offboard is_active (False: it stopped its stream)
        self.active_answers: dict[int, bool] = {}  # is_active's answer by call number
        self.start_error: OffboardResult | None = None  # offboard.start raises OffboardError
        self.setpoint_error: OffboardResult | None = None  # set_position_global raises
        self.trace: list[Any] = []
        self.gates: dict[tuple[str, int], Gate] = {}
        self.calls: dict[str, int] = {}
        self.called_s: dict[tuple[str, int], float] = {}  # when each call was made

    def gate(self, method: str, n: int) -> Gate:
        """The gate of call number ``n`` (from 0) of ``method``."""
        return self.gates.setdefault((method, n), Gate())

    async def _enter(self, method: str) -> int:
        n = self.calls.get(method, 0)
        self.calls[method] = n + 1
        self.called_s[(method, n)] = time.monotonic()
        g = self.gates.get((method, n))
        if g is not None:
            g.entered.set()
            await g.opened.wait()
        return n

    async def show(self, mode: FlightMode) -> None:
        v = self.vehicle
        assert v is not None
        async with v._mode_changed:  # what _watch_flight_mode does with MAVSDK's flight mode
            v._mode = mode
            v._mode_changed.notify_all()

    # Offboard
    async def set_position_global(self, sp: PositionGlobalYaw) -> None:
        await self._enter("set_position_global")
        if self.setpoint_error is not None:
            raise OffboardError(self.setpoint_error, "set_position_global()")
        self.trace.append(("setpoint", sp.lat_deg))
        self.active = True

    async def is_active(self) -> bool:
        n = await self._enter("is_active")
        return self.active_answers.get(n, self.active)

    async def start(self) -> None:
        await self._enter("start")
        if self.start_error is not None:
            raise OffboardError(self.start_error, "start()")
        self.trace.append("start")
        await self.show(FlightMode.OFFBOARD)

    # Action
    async def hold(self) -> None:
        await self._enter("hold")
        self.trace.append("hold")
        await self.show(FlightMode.HOLD)

    # System
    async def is_connected(self) -> bool:
        return True

    # Mavsdk
    def destroy(self) -> None:
        pass

    def setpoints(self) -> list[float]:
        return [t[1] for t in self.trace if isinstance(t, tuple)]


def fake_vehicle(monkeypatch: pytest.MonkeyPatch, **kw: Any) -> tuple[MavsdkVehicle, FakeMavsdk]:
    """A PX4 FGW in HOLD through the fake MAVSDK; no background task runs (the test shows the
    modes). ``kw``: MavsdkVehicle's settings (min_offboard_stream_s 0 unless given)."""
    fake = FakeMavsdk()
    for plugin in ("TelemetryAsync", "OffboardAsync", "ActionAsync"):
        monkeypatch.setattr(backend, plugin, lambda system: fake)
    settings: dict[str, Any] = dict(
        system_id=1,
        autopilot=Autopilot.PX4,
        call_timeout_s=5.0,
        mode_timeout_s=1.0,
        min_offboard_stream_s=0.0,
        altitude_frame=AltitudeFrame.AMSL,
        mavsdk_timeout_s=0.5,
    )
    settings.update(kw)
    v = MavsdkVehicle(fake, fake, "fake://fgw", ORIGIN, **settings)  # type: ignore[arg-type]
    fake.vehicle = v
    v._mode = FlightMode.HOLD
    v._command_lock = SpyLock()
    return v, fake


async def blocked_or_done(v: MavsdkVehicle, task: asyncio.Task, *more: asyncio.Event) -> None:
    """Wait until ``task`` has ended, waits for the vehicle's command lock, or one of ``more`` is
    set (no time passes: each is an event)."""
    lock = v._command_lock
    assert isinstance(lock, SpyLock)
    events: Iterable[asyncio.Event] = (lock.contended, *more)
    waiters = {asyncio.ensure_future(e.wait()) for e in events}
    try:
        await asyncio.wait({task, *waiters}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waiters:
            w.cancel()


def test_a_second_start_offboard_during_a_stream_restart_waits_its_turn(monkeypatch):
    """The review's case: the first start_offboard restarts the stream MAVSDK stopped; a second one
    during that restart used to see "no stream" (NO_STREAM) although a target was set."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        await v.set_position_target(T0)
        fake.active = False  # MAVSDK stopped its stream (a heartbeat without OFFBOARD)
        restart = fake.gate("set_position_global", 1)
        a = asyncio.create_task(v.start_offboard())
        await restart.entered.wait()  # a is restarting the stream
        b = asyncio.create_task(v.start_offboard())
        await blocked_or_done(v, b)
        restart.opened.set()
        ra, rb = await asyncio.gather(a, b)
        assert ra.status is ModeStatus.CONFIRMED, ra
        assert rb.status is ModeStatus.CONFIRMED, rb  # was NO_STREAM
        assert rb.detail == "already in mode"  # after a, as if the calls were serialised
        assert fake.trace == [("setpoint", T0.lat_deg), ("setpoint", T0.lat_deg), "start"]
        assert v.counters["stream_restarted"] == 1
        await v.close()

    run(main())


def test_a_second_start_offboard_never_raises_when_the_first_restarts_the_stream(monkeypatch):
    """The second start_offboard passed the "stream started" check before the first, restarting,
    cleared it; MAVSDK then said the stream was active: it used to hit ``assert started is not
    None`` (AssertionError into the service). Now it waits its turn and returns a ModeResult."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        await v.set_position_target(T0)
        fake.active_answers = {0: False, 1: True}
        first_check, second_check = fake.gate("is_active", 0), fake.gate("is_active", 1)
        restart = fake.gate("set_position_global", 1)
        a = asyncio.create_task(v.start_offboard())
        await first_check.entered.wait()
        b = asyncio.create_task(v.start_offboard())
        await blocked_or_done(v, b, second_check.entered)  # b asks is_active too, or waits
        first_check.opened.set()  # "not active": a restarts the stream
        await restart.entered.wait()
        second_check.opened.set()  # "active": the restart's setpoint is out, a not back yet
        await blocked_or_done(v, b)
        restart.opened.set()
        ra, rb = await asyncio.gather(a, b, return_exceptions=True)
        assert isinstance(ra, ModeResult) and ra.status is ModeStatus.CONFIRMED, ra
        assert isinstance(rb, ModeResult) and rb.status is ModeStatus.CONFIRMED, rb
        assert fake.trace.count("start") == 1
        await v.close()

    run(main())


def test_a_setpoint_during_a_stream_restart_is_the_one_streamed(monkeypatch):
    """While start_offboard restarts the stream with the target it had, a new target is set (the
    latched PX4 stream of the FGW's own position): the new one must be what MAVSDK streams and
    what ``target`` says, not the restart's stale one landing after it."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        await v.set_position_target(T0)
        fake.active = False
        restart = fake.gate("set_position_global", 1)
        a = asyncio.create_task(v.start_offboard())
        await restart.entered.wait()
        b = asyncio.create_task(v.set_position_target(T1))
        await blocked_or_done(v, b)
        restart.opened.set()
        ra, _ = await asyncio.gather(a, b)
        assert ra.ok, ra
        assert fake.setpoints()[-1] == T1.lat_deg  # was T0: the restart's landed last
        assert v.target == T1
        await v.close()

    run(main())


def test_a_hold_asked_during_start_offboard_is_the_last_mode_sent(monkeypatch):
    """A hold asked while start_offboard is under way (checking the stream) goes out after the
    offboard command, not before it: the later request wins, as if the calls were serialised."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        await v.set_position_target(T0)
        check = fake.gate("is_active", 0)
        a = asyncio.create_task(v.start_offboard())
        await check.entered.wait()
        b = asyncio.create_task(v.hold(fresh=True))  # as MavsdkPort.hold_fgw asks it
        await blocked_or_done(v, b)
        check.opened.set()
        ra, rb = await asyncio.gather(a, b)
        assert ra.ok and rb.ok, (ra, rb)
        assert [t for t in fake.trace if isinstance(t, str)] == ["start", "hold"]
        assert v.flight_mode is FlightMode.HOLD
        await v.close()

    run(main())


def test_a_setpoint_never_overtakes_one_whose_caller_stopped_waiting(monkeypatch):
    """A set_position_target cancelled (MavsdkPort.set_fgw_target cancels the previous one) leaves
    its MAVSDK call running in its thread; the next setpoint goes out only after it, so the stream
    ends on the newer target."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        first = fake.gate("set_position_global", 0)
        a = asyncio.create_task(v.set_position_target(T0))
        await first.entered.wait()
        a.cancel()
        await asyncio.gather(a, return_exceptions=True)
        b = asyncio.create_task(v.set_position_target(T1))
        # the loop runs callbacks in the order they were scheduled: b's first step (up to its first
        # wait) runs before the gate opens
        asyncio.get_running_loop().call_soon(first.opened.set)
        await b
        assert fake.setpoints() == [T0.lat_deg, T1.lat_deg]
        assert v.target == T1
        await v.close()

    run(main())


def test_a_restarted_stream_streams_min_offboard_stream_s_before_the_px4_switch(monkeypatch):
    """The stream MAVSDK stopped is restarted; PX4 gets ``min_offboard_stream_s`` of the new
    stream before offboard.start, however long ago the first one started."""

    async def main():
        v, fake = fake_vehicle(monkeypatch, min_offboard_stream_s=0.2)
        await v.set_position_target(T0)
        assert v._stream_started_s is not None
        v._stream_started_s -= 10.0  # streamed long ago, then MAVSDK stopped it
        fake.active = False
        a = await v.start_offboard()
        assert a.ok, a
        assert v.counters["stream_restarted"] == 1
        restarted_s = fake.called_s[("set_position_global", 1)]
        assert fake.called_s[("start", 0)] - restarted_s >= 0.2
        await v.close()

    run(main())


def test_failures_while_restarting_the_stream_are_mode_results(monkeypatch):
    """MAVSDK refusing the restart's setpoint, or not answering in time, is a typed ModeResult,
    never an exception into the service; nothing is switched."""

    async def main():
        v, fake = fake_vehicle(monkeypatch)
        await v.set_position_target(T0)
        fake.active = False
        fake.setpoint_error = OffboardResult.CONNECTION_ERROR
        r = await v.start_offboard()
        assert r.status is ModeStatus.NO_VEHICLE and "CONNECTION_ERROR" in r.detail, r
        fake.setpoint_error = OffboardResult.COMMAND_DENIED
        r = await v.start_offboard()
        assert r.status is ModeStatus.REJECTED and "COMMAND_DENIED" in r.detail, r
        fake.setpoint_error = None
        late = fake.gate("set_position_global", 3)
        v.call_timeout_s = 0.05  # our deadline passes while MAVSDK holds the call
        r = await v.start_offboard()
        assert r.status is ModeStatus.REJECTED and "no MAVSDK result" in r.detail, r
        assert "start" not in fake.trace
        late.opened.set()
        v.call_timeout_s = 5.0
        r = await v.start_offboard()  # the stream comes back and the switch goes through
        assert r.ok, r
        await v.close()

    run(main())
