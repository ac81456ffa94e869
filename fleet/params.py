"""The parameter micro-service, client side: set with confirmation, read back, retries.

PARAM_SET is answered by a PARAM_VALUE broadcast carrying the value the vehicle now holds (the old
one when it refused). Without an echo in time the value is read back with PARAM_REQUEST_READ
before the write is retried (ArduPilot may not echo). Expected outcomes come back as a typed
:class:`ParamResult`, never as exceptions: confirmed, rejected (with the value the vehicle kept),
or timed out.

Integer parameters travel in the float field: PX4 copies the integer's bytes (byte-wise), ArduPilot
casts. The encoding follows the target system's flavour unless given.

A PARAM_VALUE whose value cannot be a value (NaN or infinite for a REAL32, or for anything
ArduPilot casts) is not an answer: it is dropped, counted (``counters["invalid_value"]`` and
:attr:`ParamClient.invalid`, the daemon's ``fgwp_input_invalid_total``) and logged naming the
parameter, the system, component and address; the write is retried, and times out with that
reason. (Taken as a value, a NaN TX power compares as neither below nor above any power: the
UAV would never be raised.)
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .link import Address, MavLink
from .modes import Flavour
from .ratelimit import RateLimitedLog

log = logging.getLogger("fleet.params")

PARAM_ID_LEN = 16


class ParamType(IntEnum):
    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


class Encoding(StrEnum):
    BYTEWISE = "bytewise"  # PX4: the integer's bytes in the float
    CAST = "cast"  # ArduPilot: the integer's value as a float


class ParamStatus(StrEnum):
    CONFIRMED = "confirmed"
    REJECTED = "rejected"
    TIMED_OUT = "timed_out"
    REFUSED = "refused"  # not sent: the system's identity is in conflict (two vehicles, one id)
    DRY_RUN = "dry_run"  # not sent: a dry run (the service's, fgwp_mav/service/dry_run.py)


_INT_FMT = {
    ParamType.UINT8: "<B",
    ParamType.INT8: "<b",
    ParamType.UINT16: "<H",
    ParamType.INT16: "<h",
    ParamType.UINT32: "<I",
    ParamType.INT32: "<i",
}


@dataclass(frozen=True)
class ParamResult:
    status: ParamStatus
    system_id: int
    component_id: int
    name: str
    requested: float | int | None
    value: float | int | None  # what the vehicle holds, as last heard (None: never heard)
    attempts: int
    elapsed_s: float
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is ParamStatus.CONFIRMED


def encoding_for(flavour: Flavour) -> Encoding:
    """ArduPilot casts; PX4 and everything else (MAVSDK's param server among them) copy the bytes,
    the encoding the MAVLink parameter protocol describes as the default."""
    return Encoding.CAST if flavour is Flavour.ARDUPILOT else Encoding.BYTEWISE


def encode_value(value: float | int, ptype: ParamType, encoding: Encoding) -> float:
    """The float that goes in PARAM_SET.param_value."""
    if ptype is ParamType.REAL32:
        return float(value)
    iv = int(value)
    if encoding is Encoding.CAST:
        return float(iv)
    raw = struct.pack(_INT_FMT[ptype], iv).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_value(raw: float, ptype: ParamType, encoding: Encoding) -> float | int:
    """The parameter's value from PARAM_VALUE.param_value."""
    if ptype is ParamType.REAL32:
        return raw
    if encoding is Encoding.CAST:
        return int(raw) if math.isfinite(raw) else 0
    b = struct.pack("<f", raw)
    size = struct.calcsize(_INT_FMT[ptype])
    return struct.unpack(_INT_FMT[ptype], b[:size])[0]


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same_value(a: float | int, b: float | int, ptype: ParamType) -> bool:
    if ptype is ParamType.REAL32:
        try:
            return _f32(float(a)) == _f32(float(b))
        except (OverflowError, struct.error):
            return False
    return int(a) == int(b)


_FLOAT_TYPES = (mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_REAL64)


def _reported_type(reported: int, asked: ParamType) -> ParamType:
    """Decode with the type the vehicle says it holds (a write of the wrong type is answered
    with the old value in its own type); fall back to the type asked for."""
    try:
        return ParamType(reported)
    except ValueError:
        return asked


def _name(raw: Any) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")


class ParamClient:
    """Set and read parameters of many vehicles concurrently."""

    def __init__(
        self,
        link: MavLink,
        *,
        flavour_of: Callable[[int], Flavour] = lambda s: Flavour.OTHER,
        timeout_s: float = 0.5,
        retries: int = 3,
        clock: Callable[[], float] = time.monotonic,
        refuse: Callable[[int], str | None] = lambda s: None,
    ):
        """``refuse(system_id)``: a reason not to talk to that system at all (None: go ahead)."""
        self.link = link
        self.flavour_of = flavour_of
        self.refuse = refuse
        self.timeout_s = timeout_s
        self.retries = retries
        self.clock = clock
        self.counters: Counter = Counter()
        self._waiters: dict[tuple[int, int, str], list[asyncio.Future]] = {}
        self._locks: dict[tuple[int, int, str], asyncio.Lock] = {}
        # writes of each parameter holding or waiting for its lock (set_many batches only the idle)
        self._busy: Counter = Counter()
        self.last_values: dict[tuple[int, int, str], tuple[float, int, float]] = {}  # raw, type, t
        self.invalid: Counter[tuple[str, str]] = Counter()  # (message, field) -> values dropped
        self.last_invalid: dict[tuple[int, int, str], str] = {}  # why the last answer was unusable
        self._warn = RateLimitedLog(log, 10.0, clock=clock)
        link.subscribe(self._on_param_value, ("PARAM_VALUE",))

    def _on_param_value(self, m: Any, addr: Address, now: float) -> None:
        key = (m.get_srcSystem(), m.get_srcComponent(), _name(m.param_id))
        raw = float(m.param_value)
        if not math.isfinite(raw) and (
            int(m.param_type) in _FLOAT_TYPES
            or encoding_for(self.flavour_of(key[0])) is Encoding.CAST
        ):
            why = f"param_value {raw!r} is not finite (param_type {int(m.param_type)})"
            self.counters["invalid_value"] += 1
            self.invalid[("PARAM_VALUE", "param_value")] += 1
            self.last_invalid[key] = why
            self._warn.warning(
                ("invalid", key),
                "PARAM_VALUE.param_value from system %d component %d at %s:%s: %s: %s dropped "
                "(%d so far)",
                key[0],
                key[1],
                addr[0],
                addr[1],
                key[2],
                why,
                self.counters["invalid_value"],
            )
            return
        self.last_values[key] = (float(m.param_value), int(m.param_type), now)
        for fut in self._waiters.pop(key, ()):
            if not fut.done():
                fut.set_result((float(m.param_value), int(m.param_type)))

    def _invalid_note(self, key: tuple[int, int, str]) -> str:
        """What a timeout's detail adds when answers came but none was usable."""
        why = self.last_invalid.pop(key, None)
        return f" with a usable value (the last answer: {why})" if why else ""

    async def _wait_value(
        self, key: tuple[int, int, str], send: Callable[[], int], timeout_s: float
    ):
        fut = self._expect(key)
        send()
        return await self._await_value(key, fut, timeout_s)

    def _expect(self, key: tuple[int, int, str]) -> asyncio.Future:
        """A future for the next PARAM_VALUE of ``key`` (registered before the request is sent)."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._waiters.setdefault(key, []).append(fut)
        return fut

    async def _await_value(self, key: tuple[int, int, str], fut: asyncio.Future, timeout_s: float):
        """(raw value, type) from ``fut`` (:meth:`_expect`), None after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError:
            return None
        finally:
            self._forget(key, fut)

    def _forget(self, key: tuple[int, int, str], fut: asyncio.Future) -> None:
        lst = self._waiters.get(key)
        if lst and fut in lst:
            lst.remove(fut)
            if not lst:
                del self._waiters[key]

    def _lock(self, key: tuple[int, int, str]) -> asyncio.Lock:
        lock = self._locks.get(key)
        if lock is None:
            lock = self._locks[key] = asyncio.Lock()
        return lock

    async def set(
        self,
        system_id: int,
        component_id: int,
        name: str,
        value: float | int,
        ptype: ParamType = ParamType.REAL32,
        *,
        encoding: Encoding | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> ParamResult:
        """Write a parameter and confirm it (echo, else read-back); retry as configured."""
        if len(name) > PARAM_ID_LEN:
            raise ValueError(f"parameter name {name!r} is longer than {PARAM_ID_LEN} characters")
        why = self.refuse(system_id)
        if why is not None:
            self.counters["refused"] += 1
            return ParamResult(
                ParamStatus.REFUSED, system_id, component_id, name, value, None, 0, 0.0, why
            )
        enc = encoding or encoding_for(self.flavour_of(system_id))
        timeout = self.timeout_s if timeout_s is None else timeout_s
        tries = (self.retries if retries is None else retries) + 1
        key = (system_id, component_id, name)
        t0 = self.clock()
        self._busy[key] += 1
        try:
            async with self._lock(key):
                return await self._set_held(
                    system_id, component_id, name, value, ptype, enc, timeout, tries, t0
                )
        finally:
            self._idle(key)

    def _idle(self, key: tuple[int, int, str]) -> None:
        self._busy[key] -= 1
        if not self._busy[key]:
            del self._busy[key]

    async def _set_held(
        self,
        system_id: int,
        component_id: int,
        name: str,
        value: float | int,
        ptype: ParamType,
        enc: Encoding,
        timeout: float,
        tries: int,
        t0: float,
        first_echo: asyncio.Future | None = None,
    ) -> ParamResult:
        """:meth:`set`'s write, confirm and retry, its key's lock held. ``first_echo``: the first
        attempt's PARAM_SET was already sent (:meth:`set_many`) and this future awaits its echo."""
        key = (system_id, component_id, name)
        raw = encode_value(value, ptype, enc)
        codec = self.link.codec
        kept: float | int | None = None
        detail = ""
        for attempt in range(1, tries + 1):
            self.counters["set_sent"] += 1
            if attempt > 1:
                self.counters["set_retry"] += 1
            if attempt == 1 and first_echo is not None:
                got = await self._await_value(key, first_echo, timeout)
            else:
                msg = codec.param_set_encode(
                    system_id, component_id, name.encode(), raw, int(ptype)
                )
                got = await self._wait_value(
                    key, functools.partial(self.link.send, msg, system_id, component_id), timeout
                )
            how = "echo"
            if got is None:  # no echo: read it back before writing again
                self.counters["readback"] += 1
                req = codec.param_request_read_encode(system_id, component_id, name.encode(), -1)
                got = await self._wait_value(
                    key, functools.partial(self.link.send, req, system_id, component_id), timeout
                )
                how = "read-back"
            if got is None:
                detail = f"no PARAM_VALUE after {attempt} attempt(s)" + self._invalid_note(key)
                continue
            held = decode_value(got[0], _reported_type(got[1], ptype), enc)
            kept = held
            if same_value(held, value, ptype):
                return ParamResult(
                    ParamStatus.CONFIRMED,
                    system_id,
                    component_id,
                    name,
                    value,
                    held,
                    attempt,
                    self.clock() - t0,
                    f"confirmed by {how}",
                )
            detail = f"vehicle holds {held!r} after writing {value!r}"
        status = ParamStatus.TIMED_OUT if kept is None else ParamStatus.REJECTED
        self.counters[f"set_{status}"] += 1
        self._warn.warning(
            (system_id, component_id, name, status),
            "system %d component %d: %s = %r %s (%s)",
            system_id,
            component_id,
            name,
            value,
            status,
            detail,
        )
        return ParamResult(
            status, system_id, component_id, name, value, kept, tries, self.clock() - t0, detail
        )

    async def get(
        self,
        system_id: int,
        component_id: int,
        name: str,
        ptype: ParamType = ParamType.REAL32,
        *,
        encoding: Encoding | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> ParamResult:
        """Read a parameter (PARAM_REQUEST_READ by name)."""
        why = self.refuse(system_id)
        if why is not None:
            self.counters["refused"] += 1
            return ParamResult(
                ParamStatus.REFUSED, system_id, component_id, name, None, None, 0, 0.0, why
            )
        enc = encoding or encoding_for(self.flavour_of(system_id))
        timeout = self.timeout_s if timeout_s is None else timeout_s
        tries = (self.retries if retries is None else retries) + 1
        key = (system_id, component_id, name)
        t0 = self.clock()
        for attempt in range(1, tries + 1):
            req = self.link.codec.param_request_read_encode(
                system_id, component_id, name.encode(), -1
            )
            got = await self._wait_value(
                key, partial(self.link.send, req, system_id, component_id), timeout
            )
            if got is not None:
                return ParamResult(
                    ParamStatus.CONFIRMED,
                    system_id,
                    component_id,
                    name,
                    None,
                    decode_value(got[0], _reported_type(got[1], ptype), enc),
                    attempt,
                    self.clock() - t0,
                    "read",
                )
        return ParamResult(
            ParamStatus.TIMED_OUT,
            system_id,
            component_id,
            name,
            None,
            None,
            tries,
            self.clock() - t0,
            f"no PARAM_VALUE after {tries} request(s)" + self._invalid_note(key),
        )

    async def set_many(
        self,
        targets: Iterable[tuple[int, int]],
        name: str,
        value: float | int,
        ptype: ParamType = ParamType.REAL32,
        *,
        encoding: Encoding | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> dict[tuple[int, int], ParamResult]:
        """The same parameter on many (system, component) at once; every result, keyed.

        The first PARAM_SET of every target is framed in one batch and sent before anything waits
        (:meth:`MavLink.send_param_sets`; the frames are those :meth:`set` sends); then each target
        is confirmed and retried as :meth:`set` does. A target refused, or with a write of the
        same parameter still under way, goes through :meth:`set` (after that write)."""
        targets = list(dict.fromkeys(targets))
        kw: dict[str, Any] = {"encoding": encoding, "timeout_s": timeout_s, "retries": retries}
        timeout = self.timeout_s if timeout_s is None else timeout_s
        tries = (self.retries if retries is None else retries) + 1
        # batched: not refused, and no write of the same parameter holding or waiting for its lock
        # (so its lock is free and taken at once, below, before anything can run in between);
        # ids a frame cannot hold go through set(), which raises as it always did
        busy, refuse = self._busy, self.refuse
        batched = (
            [
                t
                for t in targets
                if (*t, name) not in busy
                and 0 <= t[0] <= 255
                and 0 <= t[1] <= 255
                and refuse(t[0]) is None
            ]
            if len(name) <= PARAM_ID_LEN
            else []
        )
        groups: dict[float, list[tuple[int, int]]] = {}
        enc_of: dict[tuple[int, int], Encoding] = {}
        try:
            if ptype is ParamType.REAL32:  # the frame does not depend on the encoding
                groups[encode_value(value, ptype, Encoding.CAST)] = batched
            else:
                enc_of = {t: encoding or encoding_for(self.flavour_of(t[0])) for t in batched}
                for t in batched:
                    groups.setdefault(encode_value(value, ptype, enc_of[t]), []).append(t)
            for raw in groups:
                struct.pack("<f", raw)  # what a frame cannot hold raises in set(), as before
        except (OverflowError, struct.error, TypeError, ValueError):
            batched, groups = [], {}
        t0 = self.clock()
        for raw, group in groups.items():
            if group:
                self.link.send_param_sets(group, name.encode(), raw, int(ptype))
        if not enc_of:
            enc_of = {t: encoding or encoding_for(self.flavour_of(t[0])) for t in batched}
        # no PARAM_VALUE can be handled before this coroutine yields: waiting for the echoes and
        # taking the locks (free, so without yielding) right after the sends misses nothing
        echoes = {t: self._expect((*t, name)) for t in batched}
        for t in batched:
            busy[(*t, name)] += 1
            await self._lock((*t, name)).acquire()

        def release(t: tuple[int, int], _: asyncio.Task) -> None:
            # a done callback: runs even for a task cancelled before it started
            key = (*t, name)
            self._forget(key, echoes[t])
            self._lock(key).release()
            self._idle(key)

        async with asyncio.TaskGroup() as tg:
            tasks = {}
            for t in targets:
                if t in echoes:
                    tasks[t] = tg.create_task(
                        self._set_held(
                            t[0], t[1], name, value, ptype, enc_of[t], timeout, tries, t0, echoes[t]
                        )
                    )
                    tasks[t].add_done_callback(functools.partial(release, t))
                else:
                    tasks[t] = tg.create_task(self.set(t[0], t[1], name, value, ptype, **kw))
        return {t: task.result() for t, task in tasks.items()}
