"""One vehicle driven through MAVSDK 4.x (the native binding, asyncio flavour), giving the same
typed results as the pymavlink path (:mod:`fleet.registry`, :mod:`fleet.params`,
:mod:`fleet.offboard`).

    origin = GeoPoint(41.1687, -8.6790, 100.0)
    async with await MavsdkVehicle.connect("udpin://0.0.0.0:14541", origin) as v:
        pos = await v.position()                      # Timed[Position] | None, venue ENU + geodetic
        r = await v.set_param("WIFI_TXPWR", 12.0, component_id=191)   # ParamResult, never raises
        await v.set_position_target(GeoPoint(41.1688, -8.6791, 120.0))  # AMSL
        m = await v.start_offboard()                  # ModeResult, confirmed from the heartbeat

What MAVSDK 4.1.0 is, as used here (all of it checked against the installed package):

* ``from mavsdk.asyncio import Mavsdk, Configuration, ComponentType``; one ``Mavsdk`` instance per
  vehicle, configured as a GROUND_STATION (system id 245, component 190 unless told otherwise).
  Connection strings: ``udpin://HOST:PORT`` (listen; the vehicle sends to us) or
  ``udpout://HOST:PORT`` (we send first). ``udp://`` still works but is deprecated. A bad URL or a
  port in use raises at once (CONNECTION_URL_INVALID, BIND_ERROR).
* Every plugin call is a blocking C call that the asyncio flavour runs in the loop's default
  executor, so the event loop is never blocked, but a call cannot be cancelled once started: it
  ends when MAVSDK's own timeout does. MAVSDK's per-try timeout is 0.5 s: a parameter read gives
  up after 6 tries (3 s), a write after 3-6 tries, a command (mode change) after 4 (2 s). This class
  puts its own deadline around every call (``call_timeout_s``) and, on ``close()``, waits for calls
  still running in their threads before the MAVSDK instance is destroyed: destroying it under a
  running call leaves that call blocked for ever (and ``asyncio.run()`` hangs at exit). The param
  client of one component works one request at a time, so concurrent calls queue inside MAVSDK.
* The Python package does not wrap ``mavsdk_set_timeout_s``; ``mavsdk_timeout_s=`` calls the
  exported C function through ctypes to change the per-try timeout (all the figures above scale
  with it).
* MAVSDK's heartbeat timeout is 3 s (``is_connected()`` turns False).

Parameters: MAVSDK's Param plugin talks to one component, by default the autopilot (1).
``select_component(component_id, ProtocolVersion.V1)`` retargets a plugin instance; this class keeps
one plugin instance per component id, so ``component_id=191`` (the onboard computer, where
WIFI_TXPWR lives) works alongside the autopilot's parameters. Gotcha: in 4.1.0
``select_component`` raises ``ParamError(UNKNOWN)`` although it did switch the component (verified
against two different vehicles); that one result is ignored here. Only REAL32 (the float API) and
INT32 (the int API) parameters can be handled: MAVSDK reads other integer types as WRONG_TYPE and
always writes integers as INT32.

Offboard: ``set_position_global(PositionGlobalYaw(...))``, which MAVSDK streams at about 20 Hz as
SET_POSITION_TARGET_GLOBAL_INT with type mask 0x09F8: position and yaw (MAVSDK cannot leave the yaw
out, so the current heading is sent unless a yaw is given). ``offboard.start()`` and
``action.hold()`` send DO_SET_MODE (PX4: OFFBOARD 6 / AUTO.LOITER 4.3; ArduPilot: GUIDED 4 /
BRAKE 17); MAVSDK's flight mode, decoded from the heartbeat, confirms them.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import math
import struct
import time
from collections.abc import Awaitable, Callable
from typing import Any, Self, TypeVar

from .optional import MAVSDK_MISSING

try:
    from mavsdk.asyncio import (
        Autopilot,
        ComponentType,
        Configuration,
        Mavsdk,
        MavsdkConnectionError,
        System,
    )
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
    from mavsdk.asyncio.plugins.offboard import (
        OffboardAsync,
        OffboardError,
        OffboardResult,
        PositionGlobalYaw,
    )
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ProtocolVersion
    from mavsdk.asyncio.plugins.param import ParamResult as MavParamResult
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
except ImportError as e:  # the optional `mavsdk` extra
    raise ModuleNotFoundError(MAVSDK_MISSING, name="mavsdk") from e

from .frames import GeoPoint, plausible_geo
from .modes import MAV_COMP_ID_AUTOPILOT1
from .offboard import AltitudeFrame, ModeResult, ModeStatus
from .params import PARAM_ID_LEN, ParamResult, ParamStatus, ParamType
from .registry import Position, Timed

log = logging.getLogger("fleet.mavsdk")

T = TypeVar("T")

MAVSDK_DEFAULT_TIMEOUT_S = (
    0.5  # MAVSDK's per-try timeout (measured: param read = 6 tries, command = 4)
)
MAVSDK_PARAM_TRIES = 6
VELOCITY_MAX_AGE_S = 2.0  # an older velocity is not the vehicle's speed now
MAX_PLAUSIBLE_SPEED_M_S = 200.0  # a multicopter's velocity estimate beyond this is bad input

# MAVSDK param results that mean "nobody answered" (we learnt nothing about the vehicle's value);
# every other failure is the vehicle (or MAVSDK on its behalf) refusing the request.
_NO_ANSWER = frozenset(
    {
        MavParamResult.TIMEOUT,
        MavParamResult.CONNECTION_ERROR,
        MavParamResult.NO_SYSTEM,
        MavParamResult.UNKNOWN,
    }
)
_NO_VEHICLE_OFFBOARD = frozenset({OffboardResult.NO_SYSTEM, OffboardResult.CONNECTION_ERROR})
_NO_VEHICLE_ACTION = frozenset({ActionResult.NO_SYSTEM, ActionResult.CONNECTION_ERROR})

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1

# MAVSDK instances close() could not destroy because a call was still running in a thread; kept
# referenced so the garbage collector does not destroy them under that call (MAVSDK's atexit hook
# does).
_NOT_DESTROYED: list[Mavsdk] = []


def _f32(x: float) -> float:
    """``x`` as the float32 that travels in PARAM_SET / PARAM_VALUE."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def set_mavsdk_timeout(sdk: Mavsdk, timeout_s: float) -> None:
    """Set MAVSDK's per-try timeout (default 0.5 s) for every plugin of ``sdk``.

    mavsdk 4.1.0 exports ``mavsdk_set_timeout_s(mavsdk_t, double)`` from libcmavsdk but does not
    wrap it in Python; this calls it through ctypes. Verified by behaviour: at 0.3 s a parameter
    read of a silent vehicle gives up after 1.8 s (6 tries), a mode command after 1.2 s (4 tries).
    """
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"MAVSDK timeout must be a positive number of seconds, not {timeout_s!r}")
    raw = sdk._mavsdk  # the ctypes-level mavsdk.mavsdk.Mavsdk behind the asyncio wrapper
    fn = raw._lib.mavsdk_set_timeout_s
    fn.argtypes = [ctypes.c_void_p, ctypes.c_double]
    fn.restype = None
    fn(raw._handle, float(timeout_s))


def route_mavsdk_logs(logger: logging.Logger | None = None) -> None:
    """Send MAVSDK's own log lines (printed to stderr by default, in colour) to ``logger``.

    Process-wide: MAVSDK has one log callback for all instances. The callback runs on MAVSDK's
    threads (Python logging is thread-safe). Undo with :func:`unroute_mavsdk_logs`.
    """
    from mavsdk import LogLevel, log_subscribe

    target = logger or log
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def on_log(level: Any, message: str, file: str | None, line: int) -> bool:
        target.log(levels.get(level, logging.INFO), "mavsdk: %s (%s:%s)", message, file, line)
        return True  # do not print it as well

    log_subscribe(on_log)


def unroute_mavsdk_logs() -> None:
    """MAVSDK prints its log lines itself again."""
    from mavsdk import log_unsubscribe

    log_unsubscribe()


_RECHECK_S = 0.25  # how often the systems are looked at again between MAVSDK's new-system events


async def _autopilot_of(sdk: Mavsdk, system_id: int) -> System:
    """The System ``system_id`` once MAVSDK knows it has an autopilot (cancel it for a timeout).

    Woken by MAVSDK's new-system events; MAVSDK has no event for "this system now has an
    autopilot" (a system first heard through another component gains it later), so the systems
    are also looked at again every :data:`_RECHECK_S`."""
    events = sdk.on_new_system()
    woken: asyncio.Future[Any] = asyncio.ensure_future(anext(events))
    try:
        while True:
            for system in await sdk.get_systems():
                if (
                    await system.get_system_id() == system_id
                    and await system.has_autopilot()
                    and await system.is_connected()
                ):
                    return system
            await asyncio.wait({woken}, timeout=_RECHECK_S)
            if woken.done():
                woken = asyncio.ensure_future(anext(events))
    finally:
        woken.cancel()
        with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
            await woken
        await events.aclose()


class MavsdkVehicle:
    """One vehicle (the first autopilot heard on one connection) through MAVSDK. Build with
    :meth:`connect`; leave with :meth:`close` or ``async with``.

    Background tasks (all cancelled by :meth:`close`): the position, heading and flight-mode
    subscriptions of MAVSDK's Telemetry plugin. No call blocks the event loop; every call has a
    deadline.

    Concurrency: :meth:`set_position_target`, :meth:`start_offboard` and :meth:`hold`, called from
    several coroutines on one vehicle, behave as if called one after the other in the order they
    were called (one ``asyncio.Lock`` per vehicle, held for the whole operation, including
    ``start_offboard``'s stream restart, its PX4 stream wait and the wait for the heartbeat). So
    the target set last is the one streamed, and the mode asked for last is the last mode command
    sent (a hold asked during a ``start_offboard`` goes out after its offboard command). A caller
    may wait for its turn up to a whole ``start_offboard`` (``min_offboard_stream_s`` + 3 x
    ``call_timeout_s`` + ``mode_timeout_s`` at worst); its own deadlines start when its turn
    comes. A caller that stops waiting (cancelled, or past its deadline) leaves its MAVSDK call
    running in its thread; the next offboard or mode call starts only once that one ended (within
    its own deadline, else TimeoutError / REJECTED), so MAVSDK gets them in order too. Parameter
    calls are independent of these (one at a time per parameter).
    """

    def __init__(
        self,
        sdk: Mavsdk,
        system: System,
        url: str,
        origin: GeoPoint,
        *,
        system_id: int,
        autopilot: Autopilot,
        call_timeout_s: float,
        mode_timeout_s: float,
        min_offboard_stream_s: float,
        altitude_frame: AltitudeFrame,
        mavsdk_timeout_s: float,
    ):
        """Use :meth:`connect`."""
        self.url = url
        self.origin = origin
        self.autopilot = autopilot
        self.call_timeout_s = call_timeout_s
        self.mode_timeout_s = mode_timeout_s
        self.min_offboard_stream_s = min_offboard_stream_s
        self.altitude_frame = AltitudeFrame(altitude_frame)
        self.mavsdk_timeout_s = mavsdk_timeout_s
        self.counters: dict[str, int] = {}
        self._sdk = sdk
        self._system = system
        self._system_id = system_id
        self._telemetry = TelemetryAsync(system)
        self._offboard = OffboardAsync(system)
        self._action = ActionAsync(system)
        self._params: dict[int, ParamAsync] = {}
        self._param_locks: dict[tuple[int, str], asyncio.Lock] = {}
        self._plugin_lock = asyncio.Lock()
        self._position: Timed[Position] | None = None
        self._positioned = asyncio.Event()  # set by the first plausible position
        self._home_amsl_m: float | None = None
        self._heading_deg: float | None = None
        self._velocity_ned: Timed[tuple[float, float, float]] | None = None
        self._mode: FlightMode | None = None
        self._mode_changed = asyncio.Condition()
        self._stream_started_s: float | None = None  # set with _target, after MAVSDK took it
        self._target: GeoPoint | None = None
        # one offboard/mode operation at a time (set_position_target, start_offboard, hold): see
        # "Concurrency" in the class docstring
        self._command_lock = asyncio.Lock()
        self._last_command: asyncio.Task | None = None  # the last call of _call_in_order
        self._tasks: set[asyncio.Task] = set()
        self._inflight: set[asyncio.Task] = set()
        self._closed = False

    # --- lifecycle ---------------------------------------------------------------------------
    @classmethod
    async def connect(
        cls,
        url: str,
        origin: GeoPoint,
        *,
        timeout_s: float = 10.0,
        call_timeout_s: float | None = None,
        mavsdk_timeout_s: float | None = None,
        mode_timeout_s: float = 3.0,
        min_offboard_stream_s: float = 1.0,
        altitude_frame: AltitudeFrame = AltitudeFrame.AMSL,
        gcs_system_id: int | None = None,
        system_id: int | None = None,
        gcs_component_id: int | None = None,
    ) -> MavsdkVehicle:
        """Open ``url`` (``udpin://HOST:PORT`` or ``udpout://HOST:PORT``) and wait up to
        ``timeout_s`` for the first autopilot heartbeat on it (with ``system_id``: the autopilot
        of that system, whatever else is heard on the URL, e.g. a router forwarding a fleet).

        Raises :class:`TimeoutError` naming the URL when no autopilot appears, and
        :class:`ConnectionError` when MAVSDK cannot open the URL (invalid, port in use).

        ``mavsdk_timeout_s``: MAVSDK's per-try timeout (None: leave its default, 0.5 s).
        ``call_timeout_s``: our deadline around each MAVSDK call (None: 6 x the per-try timeout
        + 1 s, so MAVSDK's own timeout normally comes first). ``mode_timeout_s``: how long a mode
        change may take to show in the heartbeat. ``min_offboard_stream_s``: how long setpoints are
        streamed before a PX4 is switched to OFFBOARD. ``altitude_frame``: how targets are sent
        (see :meth:`set_position_target`). ``gcs_system_id``: our MAVLink system id (MAVSDK's
        default for a ground station is 245; ArduPilot's GCS failsafe listens to SYSID_MYGCS, 255
        by default).
        """
        per_try = MAVSDK_DEFAULT_TIMEOUT_S if mavsdk_timeout_s is None else mavsdk_timeout_s
        call_timeout = (
            MAVSDK_PARAM_TRIES * per_try + 1.0 if call_timeout_s is None else call_timeout_s
        )
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        if gcs_system_id is not None:
            cfg.system_id = gcs_system_id
        if gcs_component_id is not None:
            cfg.component_id = gcs_component_id
        sdk = await asyncio.to_thread(Mavsdk, cfg)  # starts MAVSDK's threads: about 10 ms
        try:
            if mavsdk_timeout_s is not None:
                set_mavsdk_timeout(sdk, mavsdk_timeout_s)
            try:
                async with asyncio.timeout(call_timeout):
                    await sdk.add_any_connection(url)
            except MavsdkConnectionError as e:
                raise ConnectionError(f"MAVSDK could not open {url!r}: {e}") from e
            except TimeoutError:
                raise TimeoutError(f"MAVSDK did not open {url} within {call_timeout:g} s") from None
            try:
                # first_autopilot has its own timeout; the outer one only guards against a hang
                async with asyncio.timeout(timeout_s + (1.0 if system_id is None else 0.0)):
                    system = await (
                        sdk.first_autopilot(timeout_s=timeout_s)
                        if system_id is None
                        else _autopilot_of(sdk, system_id)
                    )
            except TimeoutError:
                system = None
            if system is None:
                which = (
                    "no autopilot" if system_id is None else f"no autopilot of system {system_id}"
                )
                raise TimeoutError(f"{which} heard on {url} within {timeout_s:g} s")
            system_id = await system.get_system_id()
            autopilot = await system.autopilot_type()
            vehicle = cls(
                sdk,
                system,
                url,
                origin,
                system_id=system_id,
                autopilot=autopilot,
                call_timeout_s=call_timeout,
                mode_timeout_s=mode_timeout_s,
                min_offboard_stream_s=min_offboard_stream_s,
                altitude_frame=altitude_frame,
                mavsdk_timeout_s=per_try,
            )
        except BaseException:
            await asyncio.shield(asyncio.to_thread(sdk.destroy))
            raise
        vehicle._start()
        log.info("%s: system %d (%s) connected", url, system_id, autopilot.name)
        return vehicle

    def _start(self) -> None:
        for name, coro in (
            ("position", self._watch_position()),
            ("heading", self._watch_heading()),
            ("velocity", self._watch_velocity()),
            ("flight-mode", self._watch_flight_mode()),
        ):
            task = asyncio.create_task(coro, name=f"mavsdk-{self._system_id}-{name}")
            task.add_done_callback(self._task_done)
            self._tasks.add(task)

    def _task_done(self, task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            self._count("task_failed")
            log.error("%s: %s failed", self.url, task.get_name(), exc_info=task.exception())

    async def close(self) -> None:
        """Cancel the background tasks, let MAVSDK calls still running in their threads end (each
        within MAVSDK's own timeout, 6 x ``mavsdk_timeout_s``), then destroy the MAVSDK instance.
        Idempotent."""
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        if self._inflight:
            # Destroying MAVSDK under a call still blocking in an executor thread leaves that call
            # blocked for ever (and asyncio.run() then hangs at exit, waiting for the thread).
            # MAVSDK's own timeout ends every call; its param client works one request at a time.
            bound = len(self._inflight) * MAVSDK_PARAM_TRIES * self.mavsdk_timeout_s + 1.0
            _, pending = await asyncio.wait(set(self._inflight), timeout=bound)
            if pending:
                log.error(
                    "%s: %d MAVSDK call(s) still running %.1f s after close; the MAVSDK instance "
                    "is left to MAVSDK's exit hook",
                    self.url,
                    len(pending),
                    bound,
                )
                _NOT_DESTROYED.append(self._sdk)
                return
        await asyncio.to_thread(self._sdk.destroy)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- state ---------------------------------------------------------------------------------
    @property
    def system_id(self) -> int:
        """The vehicle's MAVLink system id."""
        return self._system_id

    @property
    def flight_mode(self) -> FlightMode | None:
        """The latest flight mode MAVSDK decoded from the heartbeat (None: none heard yet)."""
        return self._mode

    @property
    def target(self) -> GeoPoint | None:
        """The position target being streamed (AMSL), None before :meth:`set_position_target`."""
        return self._target

    @property
    def home_amsl_m(self) -> float | None:
        """Home altitude AMSL, from the latest position (absolute minus relative altitude)."""
        return self._home_amsl_m

    async def is_connected(self) -> bool:
        """MAVSDK's view: heartbeats heard within its 3 s timeout."""
        return await self._system.is_connected()

    async def position(self) -> Timed[Position] | None:
        """The latest global position (MAVSDK Telemetry ``position``, from GLOBAL_POSITION_INT) in
        the venue frame and as geodetic AMSL, stamped with ``time.monotonic()`` when the event loop
        took it from MAVSDK's callback. None until a plausible one arrived (implausible ones, e.g.
        the NaNs MAVSDK reports before a fix, are dropped and counted)."""
        return self._position

    async def wait_position(self, timeout_s: float) -> bool:
        """Wait (woken by the position subscription) for the first plausible position; False if
        none came within ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._positioned.wait()
        except TimeoutError:
            return False
        return True

    def _count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    async def _watch_position(self) -> None:
        async for p in self._telemetry.subscribe_position():
            now = time.monotonic()
            lat, lon, alt = (
                float(p.latitude_deg),
                float(p.longitude_deg),
                float(p.absolute_altitude_m),
            )
            why = plausible_geo(lat, lon, alt)
            if why is not None:
                self._count("invalid_position")
                log.debug("%s: position dropped: %s", self.url, why)
                continue
            self._position = Timed(Position(GeoPoint(lat, lon, alt), self.origin), now)
            rel = float(p.relative_altitude_m)
            if math.isfinite(rel):
                self._home_amsl_m = alt - rel
            self._count("positions")
            self._positioned.set()

    async def _watch_heading(self) -> None:
        async for h in self._telemetry.subscribe_heading():
            if math.isfinite(h.heading_deg):
                self._heading_deg = float(h.heading_deg)

    async def _watch_velocity(self) -> None:
        async for v in self._telemetry.subscribe_velocity_ned():
            vel = (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s))
            if all(math.isfinite(x) and abs(x) < MAX_PLAUSIBLE_SPEED_M_S for x in vel):
                self._velocity_ned = Timed(vel, time.monotonic())
            else:
                self._count("invalid_velocity")

    def speed_m_s(self, max_age_s: float = VELOCITY_MAX_AGE_S) -> float | None:
        """The vehicle's own ground speed in 3-D (MAVSDK Telemetry ``velocity_ned``, from
        GLOBAL_POSITION_INT), None when none came within ``max_age_s``."""
        v = self._velocity_ned
        if v is None or time.monotonic() - v.at_s > max_age_s:
            return None
        return math.sqrt(sum(x * x for x in v.value))

    async def _watch_flight_mode(self) -> None:
        async for m in self._telemetry.subscribe_flight_mode():
            async with self._mode_changed:
                self._mode = m
                self._mode_changed.notify_all()

    async def _wait_mode(self, want: FlightMode, timeout_s: float) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                async with self._mode_changed:
                    await self._mode_changed.wait_for(lambda: self._mode == want)
            return True
        except TimeoutError:
            return False

    # --- MAVSDK calls ----------------------------------------------------------------------------
    def _require_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.url}: vehicle closed")

    def _submit(self, make: Callable[[], Awaitable[T]]) -> asyncio.Task[T]:
        """Start one MAVSDK plugin call, tracked until it ends in its executor thread (so that
        :meth:`close` can wait for it)."""
        self._require_open()
        task: asyncio.Task[T] = asyncio.ensure_future(make())
        self._inflight.add(task)

        def done(t: asyncio.Task) -> None:
            self._inflight.discard(t)
            if not t.cancelled():
                t.exception()  # retrieved: a late failure is not "never retrieved"

        task.add_done_callback(done)
        return task

    async def _call(self, make: Callable[[], Awaitable[T]], timeout_s: float) -> T:
        """Run one MAVSDK plugin call with a deadline. Past it we stop waiting (TimeoutError), but
        the call goes on in its executor thread until MAVSDK's own timeout; it stays tracked so
        :meth:`close` can wait for it."""
        task = self._submit(make)
        async with asyncio.timeout(max(timeout_s, 0.0)):
            return await asyncio.shield(task)

    async def _call_in_order(self, make: Callable[[], Awaitable[T]], timeout_s: float) -> T:
        """:meth:`_call` for the offboard and mode calls (setpoint, ``is_active``, ``start``,
        ``hold``), made only under :attr:`_command_lock`: it starts only once the previous such
        call has ended in its thread, within the same deadline. A caller that stopped waiting
        (cancelled, or past its deadline) releases the lock while its call still runs; without
        this the next call could overtake it in MAVSDK (an old setpoint landing after a new
        one)."""
        t0 = time.monotonic()
        prev = self._last_command
        if prev is not None and not prev.done():
            self._count("waited_for_previous_call")
            await asyncio.wait({prev}, timeout=max(timeout_s, 0.0))
            if not prev.done():
                raise TimeoutError(
                    f"the previous MAVSDK offboard/mode call still running after {timeout_s:g} s"
                )
        task = self._submit(make)
        self._last_command = task
        left = timeout_s - (time.monotonic() - t0)
        async with asyncio.timeout(max(left, 0.0)):
            return await asyncio.shield(task)

    # --- parameters ------------------------------------------------------------------------------
    def _check_param(self, name: str, ptype: ParamType) -> ParamType:
        self._require_open()
        if not name or len(name) > PARAM_ID_LEN:
            raise ValueError(f"parameter name {name!r} must have 1 to {PARAM_ID_LEN} characters")
        ptype = ParamType(ptype)
        if ptype not in (ParamType.REAL32, ParamType.INT32):
            raise ValueError(
                f"{name}: MAVSDK 4.1's Param plugin handles REAL32 and INT32 parameters only, "
                f"not {ptype.name} (it reads other integer types as WRONG_TYPE and writes "
                f"integers as INT32)"
            )
        return ptype

    async def _param_plugin(self, component_id: int, timeout_s: float) -> ParamAsync:
        """The Param plugin instance talking to ``component_id`` (one per component)."""
        if not 1 <= component_id <= 255:
            raise ValueError(f"component id {component_id} out of 1..255")
        async with self._plugin_lock:
            plugin = self._params.get(component_id)
            if plugin is None:
                new = ParamAsync(self._system)
                try:
                    await self._call(
                        lambda: new.select_component(component_id, ProtocolVersion.V1), timeout_s
                    )
                except ParamError as e:
                    # mavsdk 4.1.0 reports UNKNOWN from select_component although the component is
                    # selected (checked: reads then reach that component and only it)
                    if e.result != MavParamResult.UNKNOWN:
                        raise
                plugin = self._params[component_id] = new
            return plugin

    async def _read(
        self, plugin: ParamAsync, name: str, ptype: ParamType, timeout_s: float
    ) -> float | int:
        if ptype is ParamType.REAL32:
            return float(await self._call(lambda: plugin.get_param_float(name), timeout_s))
        return int(await self._call(lambda: plugin.get_param_int(name), timeout_s))

    def _result(
        self,
        status: ParamStatus,
        component_id: int,
        name: str,
        requested: float | None,
        value: float | None,
        attempts: int,
        t0: float,
        detail: str,
    ) -> ParamResult:
        if status is not ParamStatus.CONFIRMED:
            self._count(f"param_{status}")
        return ParamResult(
            status,
            self._system_id,
            component_id,
            name,
            requested,
            value,
            attempts,
            time.monotonic() - t0,
            detail,
        )

    async def get_param(
        self,
        name: str,
        ptype: ParamType = ParamType.REAL32,
        *,
        component_id: int = MAV_COMP_ID_AUTOPILOT1,
        timeout_s: float | None = None,
    ) -> ParamResult:
        """Read a parameter of ``component_id`` (1: the autopilot; 191: the onboard computer).

        Outcomes (never raised; only a bad name or an unsupported ``ptype`` raises ValueError):

        * CONFIRMED, ``value`` = what the vehicle holds: MAVSDK got a PARAM_VALUE of that type.
        * REJECTED, ``value`` None: the vehicle answered but refused: MAVSDK's DOES_NOT_EXIST
          (a PARAM_ERROR reply: no such parameter), WRONG_TYPE (it is not of ``ptype``),
          COMPONENT_NOT_FOUND, READ_FAIL, FAILED, ... (``detail`` names it). A vehicle that stays
          silent about an unknown name (PX4, ArduPilot, our scripted vehicle) gives TIMED_OUT.
        * TIMED_OUT, ``value`` None: no answer: MAVSDK's TIMEOUT (after its 6 tries), NO_SYSTEM,
          CONNECTION_ERROR, UNKNOWN, or our own deadline ``timeout_s`` (default
          ``call_timeout_s``) passed first.

        ``attempts`` counts our MAVSDK calls (MAVSDK's own retries are not visible).
        """
        ptype = self._check_param(name, ptype)
        timeout = self.call_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        try:
            plugin = await self._param_plugin(component_id, timeout)
            value = await self._read(plugin, name, ptype, timeout - (time.monotonic() - t0))
        except ParamError as e:
            status = ParamStatus.TIMED_OUT if e.result in _NO_ANSWER else ParamStatus.REJECTED
            return self._result(
                status, component_id, name, None, None, 1, t0, f"MAVSDK {e.result.name}"
            )
        except TimeoutError:
            return self._result(
                ParamStatus.TIMED_OUT,
                component_id,
                name,
                None,
                None,
                1,
                t0,
                f"no answer within {timeout:g} s",
            )
        return self._result(ParamStatus.CONFIRMED, component_id, name, None, value, 1, t0, "read")

    async def set_param(
        self,
        name: str,
        value: float,
        ptype: ParamType = ParamType.REAL32,
        *,
        component_id: int = MAV_COMP_ID_AUTOPILOT1,
        timeout_s: float | None = None,
    ) -> ParamResult:
        """Write a parameter of ``component_id`` and confirm it; ``timeout_s`` (default twice
        ``call_timeout_s``) bounds the write and the read-back together.

        MAVSDK's set returns SUCCESS only when the vehicle echoed the value asked for, so SUCCESS
        gives CONFIRMED ("confirmed by echo"). Any failure is followed by a read-back, as the
        pymavlink ParamClient does (a vehicle may not echo, and MAVSDK reports an echo of the
        *old* value, a refusal, as TIMEOUT after retrying):

        * read-back equals the value asked for -> CONFIRMED ("confirmed by read-back");
        * read-back differs -> REJECTED, ``value`` = what the vehicle kept;
        * read-back fails -> REJECTED with ``value`` None when the write was refused outright
          (TYPE_MISMATCH, WRONG_TYPE, DOES_NOT_EXIST, VALUE_OUT_OF_RANGE, READ_ONLY,
          PERMISSION_DENIED, FAILED, ...), else TIMED_OUT (no answer at all).

        REAL32 values are compared as the float32 that travels on the wire; INT32 values must fit
        in 32 bits (ValueError otherwise). MAVSDK encodes integers itself (bytewise for PX4 and
        MAVSDK peers, cast for ArduPilot).
        """
        ptype = self._check_param(name, ptype)
        if ptype is ParamType.REAL32:
            want: float | int = _f32(float(value))
        else:
            want = int(value)
            if not INT32_MIN <= want <= INT32_MAX:
                raise ValueError(f"{name}: {value!r} does not fit in INT32")
        timeout = 2 * self.call_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()

        def left() -> float:
            return timeout - (time.monotonic() - t0)

        key = (component_id, name)
        lock = self._param_locks.setdefault(key, asyncio.Lock())
        async with lock:
            first: str
            refused = False
            try:
                plugin = await self._param_plugin(component_id, left())
            except ParamError as e:
                status = ParamStatus.TIMED_OUT if e.result in _NO_ANSWER else ParamStatus.REJECTED
                return self._result(
                    status,
                    component_id,
                    name,
                    value,
                    None,
                    0,
                    t0,
                    f"MAVSDK select_component: {e.result.name}",
                )
            except TimeoutError:
                return self._result(
                    ParamStatus.TIMED_OUT,
                    component_id,
                    name,
                    value,
                    None,
                    0,
                    t0,
                    f"MAVSDK select_component: no answer within {timeout:g} s",
                )
            try:
                if ptype is ParamType.REAL32:
                    await self._call(lambda: plugin.set_param_float(name, float(want)), left())
                else:
                    await self._call(lambda: plugin.set_param_int(name, int(want)), left())
                return self._result(
                    ParamStatus.CONFIRMED,
                    component_id,
                    name,
                    value,
                    want,
                    1,
                    t0,
                    "confirmed by echo",
                )
            except ParamError as e:
                first, refused = e.result.name, e.result not in _NO_ANSWER
            except TimeoutError:
                first = f"no answer within {timeout:g} s"
            if left() <= 0:
                status = ParamStatus.REJECTED if refused else ParamStatus.TIMED_OUT
                return self._result(
                    status, component_id, name, value, None, 1, t0, f"MAVSDK set: {first}"
                )
            try:
                held = await self._read(plugin, name, ptype, left())
            except ParamError as e:
                status = (
                    ParamStatus.REJECTED
                    if refused or e.result not in _NO_ANSWER
                    else ParamStatus.TIMED_OUT
                )
                return self._result(
                    status,
                    component_id,
                    name,
                    value,
                    None,
                    2,
                    t0,
                    f"MAVSDK set: {first}; read-back: {e.result.name}",
                )
            except TimeoutError:
                status = ParamStatus.REJECTED if refused else ParamStatus.TIMED_OUT
                return self._result(
                    status,
                    component_id,
                    name,
                    value,
                    None,
                    2,
                    t0,
                    f"MAVSDK set: {first}; read-back: no answer in time",
                )
            if held == want:
                return self._result(
                    ParamStatus.CONFIRMED,
                    component_id,
                    name,
                    value,
                    held,
                    2,
                    t0,
                    f"confirmed by read-back (MAVSDK set: {first})",
                )
            return self._result(
                ParamStatus.REJECTED,
                component_id,
                name,
                value,
                held,
                2,
                t0,
                f"vehicle holds {held!r} after writing {value!r} (MAVSDK set: {first})",
            )

    # --- offboard ---------------------------------------------------------------------------------
    async def set_position_target(self, target: GeoPoint, *, yaw_deg: float | None = None) -> None:
        """Stream ``target`` (geodetic, altitude AMSL) as the offboard position setpoint from now
        on.

        MAVSDK sends it at about 20 Hz as SET_POSITION_TARGET_GLOBAL_INT until the vehicle is
        closed; a new target replaces what the next tick sends. With ``altitude_frame`` AMSL (the
        default) it goes out as MAVSDK ``AltitudeType.AMSL`` (MAV_FRAME_GLOBAL_INT, 5, the
        altitude unchanged); with RELATIVE as ``REL_HOME`` (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 6)
        minus the home altitude from telemetry (RuntimeError before a position was heard).
        MAVSDK carries the altitude as float32 (about 10 micrometres at 100 m).

        MAVSDK always commands a yaw (type mask 0x09F8): ``yaw_deg`` (degrees from north), else
        the vehicle's latest heading, else 0 (north) when no heading was heard yet.
        Raises ValueError for an implausible target, MAVSDK's OffboardError if it refuses and
        TimeoutError past ``call_timeout_s`` (the target then stays what it was).

        Waits for its turn behind a :meth:`start_offboard` or :meth:`hold` under way (see the class
        docstring): a target set during a stream restart is the one streamed afterwards.
        """
        self._require_open()
        why = plausible_geo(target.lat_deg, target.lon_deg, target.alt_amsl_m)
        if why is not None:
            raise ValueError(f"target {target}: {why}")
        async with self._command_lock:
            await self._stream(target, yaw_deg)

    async def _stream(
        self, target: GeoPoint, yaw_deg: float | None, *, restart: bool = False
    ) -> float:
        """Send ``target`` to MAVSDK's stream; the stream's start time (now when ``restart`` or
        when none was running). The state changes only once MAVSDK took the setpoint. Called
        under :attr:`_command_lock` (by :meth:`set_position_target` and :meth:`start_offboard`)."""
        if self.altitude_frame is AltitudeFrame.RELATIVE:
            if self._home_amsl_m is None:
                raise RuntimeError(
                    f"system {self._system_id}: no home altitude yet (no position heard) "
                    "for a relative-altitude target"
                )
            alt, kind = (
                target.alt_amsl_m - self._home_amsl_m,
                PositionGlobalYaw.AltitudeType.REL_HOME,
            )
        else:
            alt, kind = target.alt_amsl_m, PositionGlobalYaw.AltitudeType.AMSL
        yaw = (
            yaw_deg
            if yaw_deg is not None
            else (self._heading_deg if self._heading_deg is not None else 0.0)
        )
        setpoint = PositionGlobalYaw(target.lat_deg, target.lon_deg, alt, yaw, kind)
        await self._call_in_order(
            lambda: self._offboard.set_position_global(setpoint), self.call_timeout_s
        )
        started = self._stream_started_s
        if restart or started is None:
            started = self._stream_started_s = time.monotonic()
        self._target = target
        return started

    def _failed(self, mode: str, what: str, e: Exception, t0: float) -> ModeResult:
        """A MAVSDK failure (``e``) of the call ``what`` on the way to ``mode``, as a ModeResult."""
        if isinstance(e, OffboardError):
            if e.result == OffboardResult.NO_SETPOINT_SET:
                status = ModeStatus.NO_STREAM
            elif e.result in _NO_VEHICLE_OFFBOARD:
                status = ModeStatus.NO_VEHICLE
            else:
                status = ModeStatus.REJECTED
            detail = f"MAVSDK {what}: {e.result.name}"
        elif isinstance(e, ActionError):
            status = (
                ModeStatus.NO_VEHICLE if e.result in _NO_VEHICLE_ACTION else ModeStatus.REJECTED
            )
            detail = f"MAVSDK {what}: {e.result.name}"
        else:  # TimeoutError: our deadline, or the previous call still running
            status = ModeStatus.REJECTED
            why = f" ({e})" if str(e) else ""
            detail = f"MAVSDK {what}: no MAVSDK result within {self.call_timeout_s:g} s{why}"
        return ModeResult(status, self._system_id, mode, time.monotonic() - t0, detail=detail)

    async def _change_mode(
        self,
        mode: str,
        want: FlightMode,
        call: Callable[[], Awaitable[Any]],
        timeout_s: float | None,
        t0: float,
        fresh: bool = False,
    ) -> ModeResult:
        """Send the mode command ``call`` and confirm ``want`` from the heartbeat. Called under
        :attr:`_command_lock`."""
        if self._mode == want and not fresh:
            return ModeResult(
                ModeStatus.CONFIRMED, self._system_id, mode, 0.0, detail="already in mode"
            )
        what = "offboard.start" if mode == "offboard" else "action.hold"
        try:
            await self._call_in_order(call, self.call_timeout_s)
        except (OffboardError, ActionError, TimeoutError) as e:
            return self._failed(mode, what, e, t0)
        ok = await self._wait_mode(want, self.mode_timeout_s if timeout_s is None else timeout_s)
        return ModeResult(
            ModeStatus.CONFIRMED if ok else ModeStatus.NOT_CONFIRMED,
            self._system_id,
            mode,
            time.monotonic() - t0,
            detail="heartbeat shows the mode"
            if ok
            else f"accepted, but the heartbeat never showed {want.name} (last: "
            f"{self._mode.name if self._mode is not None else 'none'})",
        )

    async def start_offboard(self, *, timeout_s: float | None = None) -> ModeResult:
        """Switch to offboard control (MAVSDK ``offboard.start()``: DO_SET_MODE PX4 OFFBOARD, or
        GUIDED on ArduPilot), confirmed when MAVSDK's flight mode, decoded from the heartbeat,
        reads OFFBOARD within ``timeout_s`` (default ``mode_timeout_s``).

        A PX4 is switched only after ``min_offboard_stream_s`` of streaming (MAVSDK itself does not
        wait); a stream MAVSDK stopped meanwhile (it does on a heartbeat without OFFBOARD) is
        started again first, with the target set last.

        NO_STREAM: no target set yet; NO_VEHICLE: MAVSDK has no connected system (or says so when
        the stream is restarted); REJECTED: MAVSDK's COMMAND_DENIED / FAILED / TIMEOUT / BUSY (in
        ``detail``) or our deadline, for the mode command or for restarting the stream;
        NOT_CONFIRMED: accepted but the heartbeat did not show it in time. Never raises for what
        MAVSDK or the vehicle do. Holds the command lock throughout (see the class docstring).
        """
        self._require_open()
        t0 = time.monotonic()
        async with self._command_lock:
            target, started = self._target, self._stream_started_s
            if target is None or started is None:
                return ModeResult(
                    ModeStatus.NO_STREAM,
                    self._system_id,
                    "offboard",
                    0.0,
                    detail="set a target first: PX4 needs setpoints before OFFBOARD",
                )
            if not await self.is_connected():
                return ModeResult(
                    ModeStatus.NO_VEHICLE,
                    self._system_id,
                    "offboard",
                    0.0,
                    detail="MAVSDK: no heartbeat within its 3 s timeout",
                )
            if self._mode != FlightMode.OFFBOARD:
                # MAVSDK stops its setpoint stream on an autopilot heartbeat that does not show
                # OFFBOARD (more than 3 s after its last start), so a target set while another FGW
                # was being switched may no longer stream: stream it again, afresh
                try:
                    active = await self._call_in_order(
                        self._offboard.is_active, self.call_timeout_s
                    )
                    if not active:
                        started = await self._stream(target, None, restart=True)
                        self._count("stream_restarted")
                except (OffboardError, TimeoutError) as e:
                    return self._failed("offboard", "restarting the setpoint stream", e, t0)
            if self.autopilot == Autopilot.PX4 and self._mode != FlightMode.OFFBOARD:
                wait = self.min_offboard_stream_s - (time.monotonic() - started)
                if wait > 0:
                    await asyncio.sleep(wait)
            return await self._change_mode(
                "offboard", FlightMode.OFFBOARD, self._offboard.start, timeout_s, t0
            )

    async def hold(self, *, timeout_s: float | None = None, fresh: bool = False) -> ModeResult:
        """Hold position (MAVSDK ``action.hold()``: DO_SET_MODE PX4 AUTO.LOITER), confirmed when the
        flight mode reads HOLD. MAVSDK keeps streaming the last setpoint meanwhile (as the
        pymavlink Offboard does); ``start_offboard()`` goes back to it. Results as for
        :meth:`start_offboard` (COMMAND_DENIED etc. -> REJECTED). ``fresh``: sent even when the
        flight mode already reads HOLD (the caller confirms it from a fresh heartbeat). Waits for
        its turn behind a :meth:`start_offboard` under way, so the hold is the mode sent last."""
        self._require_open()
        t0 = time.monotonic()
        async with self._command_lock:
            if not await self.is_connected():
                return ModeResult(
                    ModeStatus.NO_VEHICLE,
                    self._system_id,
                    "hold",
                    0.0,
                    detail="MAVSDK: no heartbeat within its 3 s timeout",
                )
            return await self._change_mode(
                "hold", FlightMode.HOLD, self._action.hold, timeout_s, t0, fresh
            )
