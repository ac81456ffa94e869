"""The MAVLink mission protocol, client side, for any ``mission_type`` (the service uses it for the
geofence, ``MAV_MISSION_TYPE_FENCE``): upload, download and clear, with timeouts and retries like
:mod:`fleet.params`, MAVSDK-style typed results (:class:`MissionResult`), never exceptions for
expected outcomes.

* **upload**: MISSION_COUNT; the vehicle asks for each item (MISSION_REQUEST_INT, or the
  deprecated MISSION_REQUEST, which is answered the same way), we answer with MISSION_ITEM_INT;
  its MISSION_ACK ends the transfer (ACCEPTED, or the error it names).
* **download**: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT per item ->
  MISSION_ITEM_INT; our MISSION_ACK (ACCEPTED) ends it.
* **clear**: MISSION_CLEAR_ALL -> MISSION_ACK.

On a timeout the last message is sent again (COUNT, the item last asked for, the request), up to
``retries`` times per step; every step that makes progress restarts the budget. Replies are
awaited on a per-vehicle queue fed by the link's receive path (no polling). One transfer per
(system, component) at a time.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .link import Address, MavLink

log = logging.getLogger("fleet.mission")

MISSION_MESSAGES = (
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
)


class MissionStatus(StrEnum):
    OK = "ok"
    REJECTED = "rejected"  # the vehicle answered with an error MISSION_ACK
    TIMED_OUT = "timed_out"


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT (x, y in degrees * 1e7 for global frames)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0

    @classmethod
    def from_message(cls, m: Any) -> MissionItem:
        return cls(
            int(m.seq),
            int(m.frame),
            int(m.command),
            float(m.param1),
            float(m.param2),
            float(m.param3),
            float(m.param4),
            int(m.x),
            int(m.y),
            float(m.z),
        )

    def same(self, other: MissionItem, tol: float = 1e-4) -> bool:
        """Equal as a vehicle stores it (floats to ``tol``; NaN equals NaN)."""

        def eq(a: float, b: float) -> bool:
            return (a != a and b != b) or abs(a - b) <= tol

        return (self.seq, self.frame, self.command, self.x, self.y) == (
            other.seq,
            other.frame,
            other.command,
            other.x,
            other.y,
        ) and all(
            eq(a, b)
            for a, b in (
                (self.param1, other.param1),
                (self.param2, other.param2),
                (self.param3, other.param3),
                (self.param4, other.param4),
                (self.z, other.z),
            )
        )


@dataclass(frozen=True)
class MissionResult:
    status: MissionStatus
    operation: str  # upload | download | clear
    system_id: int
    component_id: int
    mission_type: int
    items: tuple[MissionItem, ...] = ()  # downloaded (download) or sent (upload)
    resent: int = 0  # retransmissions after a timeout
    elapsed_s: float = 0.0
    detail: str = ""
    ack: int | None = None  # the MAV_MISSION_RESULT the vehicle answered

    @property
    def ok(self) -> bool:
        return self.status is MissionStatus.OK


def result_name(code: int | None) -> str:
    if code is None:
        return "none"
    e = mavlink2.enums["MAV_MISSION_RESULT"].get(code)
    return e.name if e is not None else str(code)


class MissionClient:
    """Mission-protocol transfers with many vehicles, one at a time per vehicle."""

    def __init__(
        self,
        link: MavLink,
        *,
        timeout_s: float = 0.5,
        retries: int = 5,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.link = link
        self.timeout_s = timeout_s
        self.retries = retries
        self.clock = clock
        self.counters: Counter = Counter()
        self._queues: dict[tuple[int, int], asyncio.Queue] = {}
        self._locks: dict[tuple[int, int], asyncio.Lock] = {}
        link.subscribe(self._on_message, MISSION_MESSAGES)

    def _on_message(self, m: Any, addr: Address, now: float) -> None:
        q = self._queues.get((m.get_srcSystem(), m.get_srcComponent()))
        if q is None or getattr(m, "target_system", 0) not in (0, self.link.config.system_id):
            return
        q.put_nowait(m)

    def _lock(self, key: tuple[int, int]) -> asyncio.Lock:
        lock = self._locks.get(key)
        if lock is None:
            lock = self._locks[key] = asyncio.Lock()
        return lock

    async def _next(self, q: asyncio.Queue, mission_type: int, timeout_s: float) -> Any | None:
        """The next reply of this mission type, or None at the timeout."""
        deadline = self.clock() + timeout_s
        while True:
            left = deadline - self.clock()
            if left <= 0:
                return None
            try:
                async with asyncio.timeout(left):
                    m = await q.get()
            except TimeoutError:
                return None
            if getattr(m, "mission_type", 0) == mission_type:
                return m
            self.counters["other_mission_type"] += 1

    async def _session(
        self,
        system_id: int,
        component_id: int,
        operation: str,
        mission_type: int,
        run: Callable[[asyncio.Queue, Callable[[Any], None]], Any],
    ) -> MissionResult:
        key = (system_id, component_id)
        t0 = self.clock()

        def send(msg: Any) -> None:
            self.link.send(msg, system_id, component_id)

        async with self._lock(key):
            q: asyncio.Queue = asyncio.Queue()
            self._queues[key] = q
            try:
                res: MissionResult = await run(q, send)
            finally:
                self._queues.pop(key, None)
        res = MissionResult(
            res.status,
            operation,
            system_id,
            component_id,
            mission_type,
            res.items,
            res.resent,
            self.clock() - t0,
            res.detail,
            res.ack,
        )
        self.counters[f"{operation}_{res.status}"] += 1
        if not res.ok:
            log.warning(
                "system %d component %d: mission %s (type %d) %s: %s",
                system_id,
                component_id,
                operation,
                mission_type,
                res.status,
                res.detail,
            )
        return res

    @staticmethod
    def _result(
        status: MissionStatus,
        detail: str,
        items: tuple[MissionItem, ...] = (),
        resent: int = 0,
        ack: int | None = None,
    ) -> MissionResult:
        return MissionResult(status, "", 0, 0, 0, items, resent, 0.0, detail, ack)

    async def upload(
        self,
        system_id: int,
        component_id: int,
        items: list[MissionItem],
        mission_type: int = mavlink2.MAV_MISSION_TYPE_FENCE,
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> MissionResult:
        """Send ``items`` (their ``seq`` must be 0..N-1) and wait for the vehicle's MISSION_ACK."""
        items = list(items)
        if [it.seq for it in items] != list(range(len(items))):
            raise ValueError("mission items must be numbered 0..N-1 in order")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        budget = self.retries if retries is None else retries
        codec = self.link.codec
        n = len(items)

        async def run(q: asyncio.Queue, send: Callable[[Any], None]) -> MissionResult:
            last = codec.mission_count_encode(system_id, component_id, n, mission_type)
            send(last)
            left, resent, asked = budget, 0, -1
            while True:
                m = await self._next(q, mission_type, timeout)
                if m is None:
                    if left <= 0:
                        return self._result(
                            MissionStatus.TIMED_OUT,
                            f"no answer after item {asked} ({resent} resent)",
                            tuple(items),
                            resent,
                        )
                    left, resent = left - 1, resent + 1
                    send(last)
                    continue
                t = m.get_type()
                if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                    seq = int(m.seq)
                    if not 0 <= seq < n:
                        self.counters["request_out_of_range"] += 1
                        continue
                    if t == "MISSION_REQUEST":
                        self.counters["request_not_int"] += 1
                    if seq > asked:
                        left = budget  # progress
                    asked = max(asked, seq)
                    it = items[seq]
                    last = codec.mission_item_int_encode(
                        system_id,
                        component_id,
                        it.seq,
                        it.frame,
                        it.command,
                        0,
                        1,
                        it.param1,
                        it.param2,
                        it.param3,
                        it.param4,
                        it.x,
                        it.y,
                        it.z,
                        mission_type,
                    )
                    send(last)
                elif t == "MISSION_ACK":
                    if m.type == mavlink2.MAV_MISSION_ACCEPTED and asked == n - 1:
                        return self._result(
                            MissionStatus.OK, f"{n} item(s) accepted", tuple(items), resent, m.type
                        )
                    if m.type == mavlink2.MAV_MISSION_ACCEPTED:
                        self.counters["early_ack"] += 1  # e.g. the ACK of an earlier transfer
                        continue
                    return self._result(
                        MissionStatus.REJECTED,
                        f"vehicle answered {result_name(m.type)} after item {asked}",
                        tuple(items),
                        resent,
                        m.type,
                    )

        return await self._session(system_id, component_id, "upload", mission_type, run)

    async def download(
        self,
        system_id: int,
        component_id: int,
        mission_type: int = mavlink2.MAV_MISSION_TYPE_FENCE,
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> MissionResult:
        """Read the vehicle's plan of ``mission_type``."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        budget = self.retries if retries is None else retries
        codec = self.link.codec

        async def run(q: asyncio.Queue, send: Callable[[Any], None]) -> MissionResult:
            resent = 0

            async def ask(msg: Any, want: str, seq: int | None = None) -> Any | None:
                nonlocal resent
                send(msg)
                for attempt in range(budget + 1):
                    if attempt:
                        resent += 1
                        send(msg)
                    while True:
                        m = await self._next(q, mission_type, timeout)
                        if m is None:
                            break
                        if (
                            m.get_type() == "MISSION_ACK"
                            and m.type != mavlink2.MAV_MISSION_ACCEPTED
                        ):
                            return m
                        if m.get_type() == want and (seq is None or int(m.seq) == seq):
                            return m
                return None

            c = await ask(
                codec.mission_request_list_encode(system_id, component_id, mission_type),
                "MISSION_COUNT",
            )
            if c is None:
                return self._result(MissionStatus.TIMED_OUT, "no MISSION_COUNT", resent=resent)
            if c.get_type() == "MISSION_ACK":
                return self._result(
                    MissionStatus.REJECTED,
                    f"vehicle answered {result_name(c.type)}",
                    resent=resent,
                    ack=c.type,
                )
            got: list[MissionItem] = []
            for seq in range(int(c.count)):
                m = await ask(
                    codec.mission_request_int_encode(system_id, component_id, seq, mission_type),
                    "MISSION_ITEM_INT",
                    seq,
                )
                if m is None:
                    return self._result(
                        MissionStatus.TIMED_OUT, f"no item {seq} of {c.count}", tuple(got), resent
                    )
                if m.get_type() == "MISSION_ACK":
                    return self._result(
                        MissionStatus.REJECTED,
                        f"vehicle answered {result_name(m.type)} for item {seq}",
                        tuple(got),
                        resent,
                        m.type,
                    )
                got.append(MissionItem.from_message(m))
            send(
                codec.mission_ack_encode(
                    system_id, component_id, mavlink2.MAV_MISSION_ACCEPTED, mission_type
                )
            )
            return self._result(MissionStatus.OK, f"{len(got)} item(s)", tuple(got), resent)

        return await self._session(system_id, component_id, "download", mission_type, run)

    async def clear(
        self,
        system_id: int,
        component_id: int,
        mission_type: int = mavlink2.MAV_MISSION_TYPE_FENCE,
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> MissionResult:
        """Remove the vehicle's plan of ``mission_type``."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        budget = self.retries if retries is None else retries
        msg = self.link.codec.mission_clear_all_encode(system_id, component_id, mission_type)

        async def run(q: asyncio.Queue, send: Callable[[Any], None]) -> MissionResult:
            for attempt in range(budget + 1):
                send(msg)
                while True:
                    m = await self._next(q, mission_type, timeout)
                    if m is None:
                        break
                    if m.get_type() == "MISSION_ACK":
                        status = (
                            MissionStatus.OK
                            if m.type == mavlink2.MAV_MISSION_ACCEPTED
                            else MissionStatus.REJECTED
                        )
                        return self._result(
                            status,
                            f"vehicle answered {result_name(m.type)}",
                            resent=attempt,
                            ack=m.type,
                        )
            return self._result(MissionStatus.TIMED_OUT, "no MISSION_ACK", resent=budget)

        return await self._session(system_id, component_id, "clear", mission_type, run)
