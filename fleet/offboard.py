"""Offboard position control: setpoint streams, the PX4 OFFBOARD / ArduPilot GUIDED switch, and
arm, takeoff and hold helpers.

One ticker task sends every stream's SET_POSITION_TARGET_GLOBAL_INT (position-only type mask
0x0DF8) at ``rate_hz``; changing a target changes what the next tick sends, it never restarts the
stream. PX4 is switched to OFFBOARD only after at least ``min_stream_s`` of streaming (PX4 wants
more than 1 s at more than 2 Hz), and every mode change is confirmed from the heartbeat's custom
mode, not from the ACK alone.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from pymavlink.dialects.v20 import common as mavlink2

from .commands import CommandClient, CommandResult
from .frames import GeoPoint
from .link import MavLink
from .modes import MAV_COMP_ID_AUTOPILOT1, Flavour, is_hold, is_offboard, set_mode_params
from .registry import Registry

log = logging.getLogger("fleet.offboard")

# 0x0DF8: position only (velocity, acceleration, yaw and yaw rate ignored)
TYPE_MASK_POSITION_ONLY = (
    mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


class AltitudeFrame(StrEnum):
    RELATIVE = "relative"  # metres above home (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    AMSL = "amsl"  # metres above mean sea level (MAV_FRAME_GLOBAL_INT)


class ModeStatus(StrEnum):
    CONFIRMED = "confirmed"  # the heartbeat shows the mode
    REJECTED = "rejected"  # the command was not accepted
    NOT_CONFIRMED = "not_confirmed"  # accepted, but the heartbeat did not show it in time
    NO_VEHICLE = "no_vehicle"  # no autopilot heard for that system
    NO_STREAM = "no_stream"  # offboard asked before any setpoint was set


@dataclass(frozen=True)
class ModeResult:
    status: ModeStatus
    system_id: int
    mode: str
    elapsed_s: float
    command: CommandResult | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is ModeStatus.CONFIRMED


@dataclass
class SetpointStream:
    system_id: int
    component_id: int
    target: GeoPoint  # AMSL
    started_s: float
    sent: int = 0
    skipped: int = 0  # ticks with nothing sent (relative frame without a home altitude yet)


class Offboard:
    """Setpoint streams for many vehicles and the mode changes around them."""

    def __init__(
        self,
        link: MavLink,
        registry: Registry,
        commands: CommandClient,
        *,
        rate_hz: float = 10.0,
        altitude_frame: AltitudeFrame = AltitudeFrame.RELATIVE,
        min_stream_s: float = 1.0,
        mode_timeout_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.link, self.registry, self.commands = link, registry, commands
        self.rate_hz = rate_hz
        self.altitude_frame = AltitudeFrame(altitude_frame)
        self.min_stream_s = min_stream_s
        self.mode_timeout_s = mode_timeout_s
        self.clock = clock
        self.streams: dict[int, SetpointStream] = {}
        self.counters: Counter = Counter()
        self.ticked_s: float | None = None
        self._t0 = clock()
        self._mode_locks: dict[int, asyncio.Lock] = {}

    # --- streams ---
    def set_target(
        self, system_id: int, target: GeoPoint, component_id: int = MAV_COMP_ID_AUTOPILOT1
    ) -> None:
        """Stream ``target`` (AMSL) to the vehicle from now on; starts a stream if none runs."""
        s = self.streams.get(system_id)
        if s is None:
            self.streams[system_id] = SetpointStream(system_id, component_id, target, self.clock())
            self._send(self.streams[system_id])  # the first setpoint at once
        else:
            s.target = target

    def stop(self, system_id: int) -> None:
        self.streams.pop(system_id, None)

    def _send(self, s: SetpointStream) -> None:
        if self.registry.identity_conflict(s.system_id) is not None:  # two vehicles claim this id
            s.skipped += 1
            self.counters["refused"] += 1
            return
        if self.altitude_frame is AltitudeFrame.RELATIVE:
            v = self.registry.systems.get(s.system_id)
            if v is None or v.home_amsl_m is None:
                s.skipped += 1
                self.counters["no_home"] += 1
                return
            frame, alt = (
                mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                s.target.alt_amsl_m - v.home_amsl_m,
            )
        else:
            frame, alt = mavlink2.MAV_FRAME_GLOBAL_INT, s.target.alt_amsl_m
        t_ms = int((self.clock() - self._t0) * 1000) & 0xFFFFFFFF
        msg = self.link.codec.set_position_target_global_int_encode(
            t_ms,
            s.system_id,
            s.component_id,
            frame,
            TYPE_MASK_POSITION_ONLY,
            int(round(s.target.lat_deg * 1e7)),
            int(round(s.target.lon_deg * 1e7)),
            float(alt),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self.link.send(msg, s.system_id, s.component_id)
        s.sent += 1
        self.counters["setpoints"] += 1

    def tick(self) -> None:
        """Send one setpoint on every stream."""
        for s in list(self.streams.values()):
            self._send(s)

    async def run(self) -> None:
        """The ticker: one tick every 1 / rate_hz, on a fixed schedule (no drift)."""
        period = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += period
            self.tick()
            self.ticked_s = time.monotonic()  # the ticker's heartbeat (the service's watchdog)
            delay = next_t - loop.time()
            if delay < 0:  # fell behind (a stalled loop): skip ahead, do not burst
                self.counters["tick_late"] += 1
                next_t = loop.time()
                delay = 0
            await asyncio.sleep(delay)

    # --- modes ---
    async def _wait_mode(
        self,
        system_id: int,
        check: Callable[[Flavour, int, int], bool],
        timeout_s: float,
        heard_after_s: float = -float("inf"),
    ) -> bool:
        """Does a heartbeat heard after ``heard_after_s`` pass ``check`` within ``timeout_s``?
        Woken by the registry on each of the system's messages (no polling)."""

        def shows_mode() -> bool:
            v = self.registry.vehicle(system_id)
            ap = v.autopilot if v else None
            return (
                v is not None
                and ap is not None
                and ap.last_heartbeat_s > heard_after_s
                and check(v.flavour, ap.base_mode, ap.custom_mode)
            )

        return await self.registry.wait_for(shows_mode, timeout_s, system_id=system_id)

    async def _set_mode(
        self,
        system_id: int,
        mode: str,
        check: Callable[[Flavour, int, int], bool],
        timeout_s: float | None,
        fresh: bool = False,
    ) -> ModeResult:
        t0 = self.clock()
        v = self.registry.vehicle(system_id)
        if v is None or v.autopilot_component is None:
            return ModeResult(
                ModeStatus.NO_VEHICLE, system_id, mode, 0.0, detail="no autopilot heartbeat heard"
            )
        why = self.registry.identity_conflict(system_id)
        if why is not None:  # two vehicles claim this id: its mode says nothing of either
            return ModeResult(ModeStatus.REJECTED, system_id, mode, 0.0, detail=why)
        ap = v.autopilot
        if not fresh and ap is not None and check(v.flavour, ap.base_mode, ap.custom_mode):
            return ModeResult(ModeStatus.CONFIRMED, system_id, mode, 0.0, detail="already in mode")
        try:
            params = set_mode_params(v.flavour, mode)
        except ValueError as e:
            return ModeResult(ModeStatus.REJECTED, system_id, mode, 0.0, detail=str(e))
        res = await self.commands.command_long(
            system_id, v.autopilot_component, mavlink2.MAV_CMD_DO_SET_MODE, params
        )
        if not res.ok:
            return ModeResult(
                ModeStatus.REJECTED,
                system_id,
                mode,
                self.clock() - t0,
                res,
                f"DO_SET_MODE {res.status}",
            )
        ok = await self._wait_mode(
            system_id,
            check,
            self.mode_timeout_s if timeout_s is None else timeout_s,
            t0 if fresh else -float("inf"),
        )
        status = ModeStatus.CONFIRMED if ok else ModeStatus.NOT_CONFIRMED
        detail = (
            (
                "a heartbeat heard after the command shows the mode"
                if fresh
                else "heartbeat shows the mode"
            )
            if ok
            else "ACK accepted, heartbeat never showed the mode"
        )
        return ModeResult(status, system_id, mode, self.clock() - t0, res, detail)

    async def confirm_hold(
        self, system_id: int, heard_after_s: float, timeout_s: float | None = None
    ) -> bool:
        """Does a heartbeat heard after ``heard_after_s`` (this clock) show hold, within the
        timeout?"""
        return await self._wait_mode(
            system_id,
            is_hold,
            self.mode_timeout_s if timeout_s is None else timeout_s,
            heard_after_s,
        )

    def _mode_lock(self, system_id: int) -> asyncio.Lock:
        """One mode change at a time per vehicle: :meth:`start` and :meth:`hold` on one system
        behave as if called one after the other (a hold asked while ``start`` waits for the PX4
        stream goes out after its OFFBOARD, so the mode asked for last is the one sent last)."""
        return self._mode_locks.setdefault(system_id, asyncio.Lock())

    async def start(self, system_id: int, timeout_s: float | None = None) -> ModeResult:
        """Switch to offboard control (PX4 OFFBOARD, ArduPilot GUIDED), after enough streaming.

        NO_STREAM when no stream runs, also when it was stopped (:meth:`stop`) while a PX4 waited
        for ``min_stream_s`` of it; a stream started afresh meanwhile is waited for afresh. Waits
        for its turn behind a mode change of the same vehicle under way (:meth:`_mode_lock`)."""
        async with self._mode_lock(system_id):
            waited: SetpointStream | None = None
            while True:
                s = self.streams.get(system_id)
                if s is None:
                    return ModeResult(
                        ModeStatus.NO_STREAM,
                        system_id,
                        "offboard",
                        0.0,
                        detail="the setpoint stream was stopped while PX4 waited for it"
                        if waited is not None
                        else "set a target first: PX4 needs setpoints before OFFBOARD",
                    )
                v = self.registry.vehicle(system_id)
                if s is waited or v is None or v.flavour is not Flavour.PX4:
                    break
                wait = self.min_stream_s - (self.clock() - s.started_s)
                if wait <= 0:
                    break
                await asyncio.sleep(wait)
                waited = s
            return await self._set_mode(system_id, "offboard", is_offboard, timeout_s)

    async def hold(
        self, system_id: int, timeout_s: float | None = None, *, fresh: bool = False
    ) -> ModeResult:
        """Hold position (PX4 AUTO.LOITER, ArduPilot LOITER), confirmed from the heartbeat.
        ``fresh``: always send the command (never "already in mode" from a cached heartbeat) and
        confirm only from a heartbeat received after it was sent. Waits for its turn behind a
        :meth:`start` of the same vehicle under way (:meth:`_mode_lock`)."""
        async with self._mode_lock(system_id):
            return await self._set_mode(system_id, "hold", is_hold, timeout_s, fresh)

    async def arm(self, system_id: int, arm: bool = True) -> CommandResult:
        v = self.registry.vehicle(system_id)
        comp = v.autopilot_component if v and v.autopilot_component else MAV_COMP_ID_AUTOPILOT1
        return await self.commands.command_long(
            system_id, comp, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0]
        )

    async def takeoff(self, system_id: int, altitude_rel_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_rel_m`` above home (param 7; PX4 reads it as AMSL
        when given a lat/lon, so none is given)."""
        v = self.registry.vehicle(system_id)
        comp = v.autopilot_component if v and v.autopilot_component else MAV_COMP_ID_AUTOPILOT1
        alt = altitude_rel_m
        if v is not None and v.flavour is Flavour.PX4 and v.home_amsl_m is not None:
            alt = v.home_amsl_m + altitude_rel_m  # PX4: param 7 is AMSL
        nan = float("nan")
        return await self.commands.command_long(
            system_id, comp, mavlink2.MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, nan, nan, nan, alt]
        )
