"""The command micro-service, client side: COMMAND_LONG / COMMAND_INT and their COMMAND_ACK.

A command without an ACK in time is resent, COMMAND_LONG with ``confirmation`` + 1 each time.
IN_PROGRESS means "keep waiting" (longer, no resend); TEMPORARILY_REJECTED means "try again later"
(a short pause, then again, a few times). ACCEPTED means the vehicle is doing it, not that it is
done: callers confirm the effect elsewhere (a mode from the heartbeat). Outcomes are typed
(:class:`CommandResult`), never exceptions.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .link import Address, MavLink
from .ratelimit import RateLimitedLog

log = logging.getLogger("fleet.commands")

# in MAVLink's common.xml (a long-running command cancelled), not in the pymavlink dialect used
MAV_RESULT_CANCELLED = 6


class CommandStatus(StrEnum):
    ACCEPTED = "accepted"
    TEMPORARILY_REJECTED = "temporarily_rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"
    FAILED = "failed"
    CANCELLED = "cancelled"
    TIMED_OUT = "timed_out"
    REFUSED = "refused"  # not sent: the system's identity is in conflict (two vehicles, one id)


_FROM_RESULT = {
    mavlink2.MAV_RESULT_ACCEPTED: CommandStatus.ACCEPTED,
    mavlink2.MAV_RESULT_TEMPORARILY_REJECTED: CommandStatus.TEMPORARILY_REJECTED,
    mavlink2.MAV_RESULT_DENIED: CommandStatus.DENIED,
    mavlink2.MAV_RESULT_UNSUPPORTED: CommandStatus.UNSUPPORTED,
    mavlink2.MAV_RESULT_FAILED: CommandStatus.FAILED,
    MAV_RESULT_CANCELLED: CommandStatus.CANCELLED,
}


@dataclass(frozen=True)
class CommandResult:
    status: CommandStatus
    command: int
    system_id: int
    component_id: int
    attempts: int
    elapsed_s: float
    progress: int | None = None  # last IN_PROGRESS percentage (255: unknown)
    result_param2: int | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is CommandStatus.ACCEPTED


class CommandClient:
    """Send commands to many vehicles; one outstanding command per (target, command id)."""

    def __init__(
        self,
        link: MavLink,
        *,
        timeout_s: float = 0.5,
        retries: int = 3,
        in_progress_timeout_s: float = 5.0,
        busy_retries: int = 3,
        busy_delay_s: float = 0.3,
        clock: Callable[[], float] = time.monotonic,
        refuse: Callable[[int], str | None] = lambda s: None,
    ):
        """``refuse(system_id)``: a reason not to command that system at all (None: go ahead)."""
        self.link = link
        self.refuse = refuse
        self.timeout_s = timeout_s
        self.retries = retries
        self.in_progress_timeout_s = in_progress_timeout_s
        self.busy_retries = busy_retries
        self.busy_delay_s = busy_delay_s
        self.clock = clock
        self.counters: Counter = Counter()
        self._acks: dict[tuple[int, int, int], asyncio.Queue] = {}
        self._locks: dict[tuple[int, int, int], asyncio.Lock] = {}
        self._warn = RateLimitedLog(log, 10.0, clock=clock)
        link.subscribe(self._on_ack, ("COMMAND_ACK",))

    def _on_ack(self, m: Any, addr: Address, now: float) -> None:
        target = getattr(m, "target_system", 0)
        if target not in (0, self.link.config.system_id):
            return  # another ground station's
        q = self._acks.get((m.get_srcSystem(), m.get_srcComponent(), int(m.command)))
        if q is not None:
            q.put_nowait(m)
        else:
            self.counters["ack_unexpected"] += 1

    async def command_long(
        self,
        system_id: int,
        component_id: int,
        command: int,
        params: Sequence[float] = (),
        **kw: Any,
    ) -> CommandResult:
        """COMMAND_LONG with up to seven params."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        codec = self.link.codec

        def build(confirmation: int) -> Any:
            return codec.command_long_encode(
                system_id, component_id, command, confirmation % 256, *p[:7]
            )

        return await self._run(system_id, component_id, command, build, **kw)

    async def command_int(
        self,
        system_id: int,
        component_id: int,
        command: int,
        params: Sequence[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        frame: int = 0,
        **kw: Any,
    ) -> CommandResult:
        """COMMAND_INT: params 1-4, then x/y (degE7 or scaled) and z."""
        p = [float(v) for v in params] + [0.0] * (4 - len(params))
        codec = self.link.codec

        def build(confirmation: int) -> Any:
            return codec.command_int_encode(
                system_id, component_id, frame, command, 0, 0, *p[:4], int(x), int(y), float(z)
            )

        return await self._run(system_id, component_id, command, build, **kw)

    async def _run(
        self,
        system_id: int,
        component_id: int,
        command: int,
        build: Callable[[int], Any],
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> CommandResult:
        why = self.refuse(system_id)
        if why is not None:
            self.counters["refused"] += 1
            return CommandResult(
                CommandStatus.REFUSED, command, system_id, component_id, 0, 0.0, detail=why
            )
        key = (system_id, component_id, command)
        timeout = self.timeout_s if timeout_s is None else timeout_s
        sends_left = (self.retries if retries is None else retries) + 1
        busy_left = self.busy_retries
        lock = self._locks.setdefault(key, asyncio.Lock())
        t0 = self.clock()
        attempts = 0
        progress = None
        async with lock:
            q: asyncio.Queue = asyncio.Queue()
            self._acks[key] = q
            try:
                while sends_left > 0:
                    attempts += 1
                    sends_left -= 1
                    self.counters["sent"] += 1
                    self.link.send(build(attempts - 1), system_id, component_id)
                    deadline = self.clock() + timeout
                    while True:
                        try:
                            async with asyncio.timeout(max(0.0, deadline - self.clock())):
                                ack = await q.get()
                        except TimeoutError:
                            ack = None
                        if ack is None:
                            break  # resend
                        result = int(ack.result)
                        if result == mavlink2.MAV_RESULT_IN_PROGRESS:
                            progress = int(getattr(ack, "progress", 255))
                            deadline = self.clock() + self.in_progress_timeout_s
                            continue
                        if result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and busy_left > 0:
                            busy_left -= 1
                            sends_left = max(sends_left, 1)
                            await asyncio.sleep(self.busy_delay_s)
                            break
                        status = _FROM_RESULT.get(result, CommandStatus.FAILED)
                        self.counters[f"result_{status}"] += 1
                        return CommandResult(
                            status,
                            command,
                            system_id,
                            component_id,
                            attempts,
                            self.clock() - t0,
                            progress,
                            getattr(ack, "result_param2", None),
                            f"MAV_RESULT {result}",
                        )
                self.counters["result_timed_out"] += 1
                self._warn.warning(
                    (system_id, component_id, command),
                    "system %d component %d: command %d timed out after %d attempt(s)",
                    system_id,
                    component_id,
                    command,
                    attempts,
                )
                return CommandResult(
                    CommandStatus.TIMED_OUT,
                    command,
                    system_id,
                    component_id,
                    attempts,
                    self.clock() - t0,
                    progress,
                    None,
                    f"no COMMAND_ACK after {attempts} attempt(s)",
                )
            finally:
                self._acks.pop(key, None)
