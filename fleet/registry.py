"""The vehicle registry: who is out there, in what mode, where, with what demand, and how fresh.

Fed by :class:`fleet.link.MavLink` (HEARTBEAT, GLOBAL_POSITION_INT, POSITION_TARGET_GLOBAL_INT,
NAMED_VALUE_FLOAT; for health SYS_STATUS, BATTERY_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE and
STATUSTEXT, stored as they come: the last :data:`STATUSTEXT_KEEP` texts per vehicle are kept and
logged, at most :data:`STATUSTEXT_LOG_BURST` per 10 s per vehicle). A vehicle appears on its first
autopilot heartbeat (``autopilot`` other than MAV_AUTOPILOT_INVALID), is lost after
``heartbeat_timeout_s`` without one, and comes back when heartbeats return. Components (autopilot 1,
onboard computer 191, ...) are tracked apart.

Positions are kept in the venue frame (ENU metres around ``origin``) and as geodetic points. A
vehicle's target (POSITION_TARGET_GLOBAL_INT: where its own controller, e.g. the FAP placement
algorithm, is sending it) is converted the same way. LOCAL_POSITION_NED is ignored on purpose.

Identity: a vehicle's flavour is fixed by its first autopilot HEARTBEAT (or AUTOPILOT_VERSION); a
later heartbeat claiming another autopilot is an alarm and is not applied, never a
re-classification. Two different AUTOPILOT_VERSION uids for one system id are an alarm naming both,
and :meth:`Registry.identity_conflict` refuses that system to every command path until
:meth:`Registry.resolve_identity` (an operator's decision).

Implausible values (NaN, out-of-range lat/lon/alt, a home altitude (``relative_alt``) beyond
+/-20 km, negative or non-finite demand, a demand above ``max_demand_mbps``) are dropped, counted
in :attr:`Registry.counters` (by kind) and :attr:`Registry.invalid` (by message and field: the
daemon's ``fgwp_input_invalid_total``), and logged naming the message and field, the system and
the address it came from (rate-limited per system, message and field, with a count of what was
suppressed). So are enum values outside their enum (EXTENDED_SYS_STATE.landed_state,
GPS_RAW_INT.fix_type: the last valid value is kept; a fix_type of 200 is no 3D fix). Status texts
are logged with their control characters escaped (a text is the vehicle's, not a line of our
log); one that was not UTF-8 or held control characters, or a severity outside MAV_SEVERITY, is
counted the same way.

Waiting on state: ``await registry.wait_for(predicate, timeout_s)`` returns as soon as a message
the registry applied (or a vehicle lost) makes ``predicate()`` true, without polling; with no one
waiting the receive path pays one list test per message.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from pymavlink.dialects.v20 import common as mavlink2

from .frames import MAX_ABS_ALT_M, EnuPoint, GeoPoint, geodetic_to_enu, implausible_geo_field
from .link import Address, MavLink
from .listeners import notify
from .modes import (
    MAV_AUTOPILOT_INVALID,
    MAV_MODE_FLAG_SAFETY_ARMED,
    Flavour,
    decode_mode,
    flavour_of,
)
from .ratelimit import RateLimitedLog

log = logging.getLogger("fleet.registry")

T = TypeVar("T")

DEMAND_NAME = "DEM_MBPS"
POSITION_IGNORE_BITS = (
    mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
STATUSTEXT_KEEP = 20
STATUSTEXT_LOG_BURST = 5
_SEVERITY_LEVEL = (
    logging.CRITICAL,
    logging.CRITICAL,
    logging.CRITICAL,
    logging.ERROR,
    logging.WARNING,
    logging.INFO,
    logging.INFO,
    logging.DEBUG,
)  # MAV_SEVERITY 0 (emergency) .. 7 (debug)


@dataclass(frozen=True)
class StatusText:
    """One STATUSTEXT: MAV_SEVERITY (0 emergency .. 7 debug), the text, when (registry clock)."""

    severity: int
    text: str
    t: float


@dataclass(frozen=True)
class Timed(Generic[T]):
    """A value and when it was received (the registry's clock, seconds)."""

    value: T
    at_s: float

    def age_s(self, now_s: float) -> float:
        return now_s - self.at_s


class Position:
    """A position in both frames; the venue (ENU) one is computed when first asked for, so the
    receive path only stores what arrived. ``velocity_ned_m_s``: the vehicle's own velocity
    estimate that came with it (GLOBAL_POSITION_INT's vx, vy, vz), None when none came."""

    __slots__ = ("geo", "_origin", "_enu", "velocity_ned_m_s")

    def __init__(
        self,
        geo: GeoPoint,
        origin: GeoPoint,
        velocity_ned_m_s: tuple[float, float, float] | None = None,
    ):
        self.geo = geo
        self._origin = origin
        self._enu: EnuPoint | None = None
        self.velocity_ned_m_s = velocity_ned_m_s

    @property
    def speed_m_s(self) -> float | None:
        """The vehicle's reported ground speed in 3-D (m/s), None when it reported no velocity."""
        v = self.velocity_ned_m_s
        return None if v is None else math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)

    @property
    def enu(self) -> EnuPoint:
        if self._enu is None:
            self._enu = geodetic_to_enu(self.geo, self._origin)
        return self._enu

    def __repr__(self) -> str:
        return f"Position(geo={self.geo!r})"


@dataclass
class ComponentState:
    component_id: int
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    first_seen_s: float
    last_heartbeat_s: float
    alive: bool = True

    @property
    def is_autopilot(self) -> bool:
        return self.autopilot != MAV_AUTOPILOT_INVALID


@dataclass
class VehicleState:
    """Everything the registry knows of one system."""

    system_id: int
    components: dict[int, ComponentState] = field(default_factory=dict)
    flavour: Flavour = Flavour.OTHER
    autopilot_component: int | None = None
    known: bool = False  # an autopilot heartbeat was heard
    alive: bool = False
    times_lost: int = 0
    position: Timed[Position] | None = None
    home_amsl_m: float | None = None
    target: Timed[Position] | None = None
    demand_mbps: Timed[float] | None = None
    demand_component: int | None = None
    battery_pct: float | None = None
    battery_v: float | None = None
    gps_fix: int | None = None  # GPS_FIX_TYPE (3: 3D fix)
    satellites: int | None = None
    sensors_present: int | None = None
    sensors_enabled: int | None = None
    sensors_health: int | None = None
    landed_state: int | None = None  # MAV_LANDED_STATE, from EXTENDED_SYS_STATE
    statustexts: deque[StatusText] = field(default_factory=lambda: deque(maxlen=STATUSTEXT_KEEP))
    statustext_log: tuple[float, int] = (0.0, 0)  # start of the 10 s window, texts logged in it

    @property
    def sensors_healthy(self) -> bool | None:
        """Every present and enabled sensor healthy (None: no SYS_STATUS yet)."""
        if (
            self.sensors_health is None
            or self.sensors_present is None
            or self.sensors_enabled is None
        ):
            return None
        return not (self.sensors_present & self.sensors_enabled & ~self.sensors_health)

    @property
    def landed(self) -> bool | None:
        if self.landed_state is None or self.landed_state == mavlink2.MAV_LANDED_STATE_UNDEFINED:
            return None
        return self.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND

    uid: int | None = None  # AUTOPILOT_VERSION.uid of its autopilot (0 or None: not reported)
    conflicting_uid: int | None = None  # a second uid heard for this system id

    @property
    def autopilot(self) -> ComponentState | None:
        return (
            self.components.get(self.autopilot_component)
            if self.autopilot_component is not None
            else None
        )

    @property
    def mode(self) -> str:
        ap = self.autopilot
        return decode_mode(self.flavour, ap.base_mode, ap.custom_mode) if ap else "UNKNOWN"

    @property
    def armed(self) -> bool:
        ap = self.autopilot
        return bool(ap and ap.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class VehicleSnapshot:
    """Plain data for the planner: one vehicle at one instant."""

    system_id: int
    flavour: Flavour
    mode: str
    armed: bool
    alive: bool
    position_enu_m: tuple[float, float, float] | None
    position_age_s: float | None
    target_enu_m: tuple[float, float, float] | None
    target_age_s: float | None
    demand_mbps: float | None
    demand_age_s: float | None
    demand_stale: bool
    battery_pct: float | None = None
    battery_v: float | None = None
    gps_fix: int | None = None
    satellites: int | None = None
    sensors_healthy: bool | None = None
    landed: bool | None = None


RegistryEvent = Callable[[str, VehicleState], None]  # ("appeared" | "lost" | "returned", vehicle)
RegistryAlarm = Callable[[str, str], None]  # (kind, text): "flavour_change", "identity_conflict"


class _Waiter:
    """One :meth:`Registry.wait_for`: its predicate, the future it resolves, the system it
    watches."""

    __slots__ = ("predicate", "future", "system_id")

    def __init__(self, predicate: Callable[[], Any], future: asyncio.Future, system_id: int | None):
        self.predicate, self.future, self.system_id = predicate, future, system_id


def where(addr: Any) -> str:
    """A peer's address as logged: ``HOST:PORT`` (anything else as it is)."""
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def printable(text: str) -> str:
    """``text`` with every non-printable character escaped (``\\x1b``, ``\\n``): what a vehicle
    says goes into one log line, never a terminal escape or a forged second line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class Registry:
    """Per-vehicle state built from what the link hears."""

    MESSAGE_TYPES = (
        "HEARTBEAT",
        "GLOBAL_POSITION_INT",
        "POSITION_TARGET_GLOBAL_INT",
        "NAMED_VALUE_FLOAT",
        "SYS_STATUS",
        "BATTERY_STATUS",
        "GPS_RAW_INT",
        "EXTENDED_SYS_STATE",
        "STATUSTEXT",
        "AUTOPILOT_VERSION",
    )

    def __init__(
        self,
        origin: GeoPoint,
        *,
        heartbeat_timeout_s: float = 3.0,
        demand_stale_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        max_demand_mbps: float = math.inf,
    ):
        self.origin = origin
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.demand_stale_s = demand_stale_s
        self.max_demand_mbps = (
            max_demand_mbps  # above it a demand is implausible (channel capacity x a factor)
        )
        self.clock = clock
        self.systems: dict[int, VehicleState] = {}
        self.counters: Counter = Counter()
        self.invalid: Counter[tuple[str, str]] = Counter()  # (message, field) -> invalid values
        self._listeners: list[RegistryEvent] = []
        self.alarm_listeners: list[RegistryAlarm] = []
        self._flavour_warned: set[tuple[int, int]] = set()
        self._warn = RateLimitedLog(log, 10.0, clock=clock)
        self._event_log = RateLimitedLog(log, 1.0, clock=clock)
        self._waiters: list[_Waiter] = []
        self._notifying = False

    def attach(self, link: MavLink) -> Callable[[], None]:
        return link.subscribe(self.on_message, self.MESSAGE_TYPES)

    def on_event(self, listener: RegistryEvent) -> None:
        self._listeners.append(listener)

    def _emit(self, what: str, v: VehicleState) -> None:
        self._event_log.info((v.system_id, what), "system %d %s", v.system_id, what)
        notify(self._listeners, (what, v), self.counters, log, "registry listener failed")

    # --- waiting on state ---
    async def wait_for(
        self, predicate: Callable[[], T], timeout_s: float, *, system_id: int | None = None
    ) -> T:
        """Wait until ``predicate()`` is true and return its value; at the timeout (event-loop
        seconds), its last value. It is evaluated now, then after every message the registry
        applies (from ``system_id`` only, if given) and when a vehicle is lost: no polling. It must
        be quick and must not block; an exception in it is raised here."""
        value = predicate()
        if value:
            return value
        future: asyncio.Future = asyncio.get_running_loop().create_future()
        waiter = _Waiter(predicate, future, system_id)
        self._waiters.append(waiter)
        try:
            done, _ = await asyncio.wait((future,), timeout=timeout_s)
            if done:
                return future.result()
            return predicate()
        finally:
            self._waiters.remove(waiter)
            future.cancel()

    def _notify(self, system_id: int | None) -> None:
        """A state change of ``system_id`` (None: any): resolve the waiters whose predicate
        holds."""
        if (
            self._notifying
        ):  # a predicate that changed state itself (snapshot's timeouts): once is enough
            return
        self._notifying = True
        try:
            for w in tuple(self._waiters):
                if w.future.done():
                    continue
                if system_id is not None and w.system_id is not None and w.system_id != system_id:
                    continue
                try:
                    value = w.predicate()
                except Exception as e:
                    w.future.set_exception(e)
                    continue
                if value:
                    w.future.set_result(value)
        finally:
            self._notifying = False

    def _alarm(self, kind: str, text: str) -> None:
        self.counters[f"alarm_{kind}"] += 1
        log.warning("%s", text)
        notify(
            self.alarm_listeners, (kind, text), self.counters, log, "registry alarm listener failed"
        )

    def identity_conflict(self, system_id: int) -> str | None:
        """Why ``system_id`` must not be commanded (two AUTOPILOT_VERSION uids), else None."""
        v = self.systems.get(system_id)
        if v is None or v.conflicting_uid is None:
            return None
        return (
            f"system {system_id}: two vehicles claim this id (AUTOPILOT_VERSION uid {v.uid:#x} and "
            f"{v.conflicting_uid:#x}); not commanded until resolved"
        )

    def resolve_identity(self, system_id: int, uid: int) -> None:
        """An operator's decision: ``uid`` is the vehicle ``system_id`` stands for."""
        v = self._system(system_id)
        v.uid, v.conflicting_uid = uid, None
        log.warning("system %d: identity resolved to uid %#x", system_id, uid)
        if self._waiters:
            self._notify(system_id)

    @property
    def vehicles(self) -> dict[int, VehicleState]:
        """Systems with an autopilot heard (alive or lost)."""
        return {s: v for s, v in self.systems.items() if v.known}

    def vehicle(self, system_id: int) -> VehicleState | None:
        v = self.systems.get(system_id)
        return v if v is not None and v.known else None

    def _system(self, sysid: int) -> VehicleState:
        v = self.systems.get(sysid)
        if v is None:
            v = self.systems[sysid] = VehicleState(sysid)
        return v

    def _reject(
        self, what: str, sysid: int, reason: str, message: str, fld: str, addr: Address
    ) -> None:
        """Count a dropped value (by kind, and by message and field); log it naming the message
        and field, the system and its address, at most every 10 s per system, message and field
        (no log floods)."""
        self.counters[f"invalid_{what}"] += 1
        self.invalid[(message, fld)] += 1
        self._warn.warning(
            (sysid, message, fld),
            "%s.%s from system %d at %s: %s dropped: %s (%d so far)",
            message,
            fld,
            sysid,
            where(addr),
            what,
            reason,
            self.invalid[(message, fld)],
        )

    # --- message handlers ---
    def on_message(self, m: Any, addr: Address, now: float) -> None:
        t = m.get_type()
        sysid, compid = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT":
            self._heartbeat(m, sysid, compid, now)
        elif t == "GLOBAL_POSITION_INT":
            self._position(m, sysid, now, addr)
        elif t == "POSITION_TARGET_GLOBAL_INT":
            self._target(m, sysid, now, addr)
        elif t == "NAMED_VALUE_FLOAT":
            self._named_value(m, sysid, compid, now, addr)
        elif t == "AUTOPILOT_VERSION":
            self._autopilot_version(m, sysid, compid)
        else:
            self._health(t, m, sysid, compid, now, addr)
        if self._waiters:
            self._notify(sysid)

    def _health(self, t: str, m: Any, sysid: int, compid: int, now: float, addr: Address) -> None:
        """Battery, GPS, sensors, landed state (the autopilot's) and status texts (any
        component's)."""
        v = self._system(sysid)
        if t != "STATUSTEXT" and compid != (v.autopilot_component or 1):
            return
        if t == "SYS_STATUS":
            v.sensors_present, v.sensors_enabled = (
                m.onboard_control_sensors_present,
                m.onboard_control_sensors_enabled,
            )
            v.sensors_health = m.onboard_control_sensors_health
            if (
                0 <= m.battery_remaining <= 100
            ):  # -1 / UINT16_MAX: not known here (BATTERY_STATUS may know)
                v.battery_pct = float(m.battery_remaining)
            if m.voltage_battery != 0xFFFF:
                v.battery_v = m.voltage_battery / 1000.0
        elif t == "BATTERY_STATUS":
            if m.id == 0:
                if 0 <= m.battery_remaining <= 100:
                    v.battery_pct = float(m.battery_remaining)
                cells = [c for c in m.voltages if c != 0xFFFF]
                if cells:
                    v.battery_v = sum(cells) / 1000.0
        elif t == "GPS_RAW_INT":
            if not 0 <= m.fix_type < mavlink2.GPS_FIX_TYPE_ENUM_END:
                self._reject(
                    "gps_fix",
                    sysid,
                    f"fix_type {m.fix_type} is no GPS_FIX_TYPE (the last fix is kept)",
                    t,
                    "fix_type",
                    addr,
                )
                return
            v.gps_fix = int(m.fix_type)
            v.satellites = int(m.satellites_visible) if m.satellites_visible != 255 else None
        elif t == "EXTENDED_SYS_STATE":
            if not 0 <= m.landed_state < mavlink2.MAV_LANDED_STATE_ENUM_END:
                self._reject(
                    "landed_state",
                    sysid,
                    f"landed_state {m.landed_state} is no MAV_LANDED_STATE (the last one is kept)",
                    t,
                    "landed_state",
                    addr,
                )
                return
            v.landed_state = int(m.landed_state)
        elif t == "STATUSTEXT":
            text = m.text
            if isinstance(text, (bytes, bytearray)):
                text = text.decode("utf-8", "replace")
            text = text.rstrip("\x00")
            if not 0 <= m.severity < mavlink2.MAV_SEVERITY_ENUM_END:
                self.counters["invalid_statustext"] += 1
                self.invalid[(t, "severity")] += 1  # logged below, at the nearest level
            if "\ufffd" in text or not text.isprintable():
                self.counters["invalid_statustext"] += 1
                self.invalid[(t, "text")] += 1  # not UTF-8, or control characters: escaped below
            st = StatusText(int(m.severity), text, now)
            v.statustexts.append(st)
            start, n = v.statustext_log
            if now - start >= 10.0:
                start, n = now, 0
            if n < STATUSTEXT_LOG_BURST:
                log.log(
                    _SEVERITY_LEVEL[min(max(st.severity, 0), 7)],
                    "system %d at %s says (STATUSTEXT, severity %d): %s",
                    sysid,
                    where(addr),
                    st.severity,
                    printable(st.text),
                )
            else:
                self.counters["statustext_not_logged"] += 1
            v.statustext_log = (start, n + 1)

    def _autopilot_version(self, m: Any, sysid: int, compid: int) -> None:
        uid = int(m.uid)
        if not uid:
            return  # a vehicle without a hardware uid: nothing to compare
        v = self._system(sysid)
        if v.uid is None:
            v.uid = uid
        elif uid != v.uid and uid != v.conflicting_uid:
            first = v.conflicting_uid is None
            v.conflicting_uid = uid
            if first:
                self._alarm(
                    "identity_conflict",
                    f"system {sysid}: two AUTOPILOT_VERSION uids, {v.uid:#x} and "
                    f"{uid:#x} (two vehicles with one system id); neither is commanded "
                    "until resolved",
                )

    def _heartbeat(self, m: Any, sysid: int, compid: int, now: float) -> None:
        v = self._system(sysid)
        if (
            v.known
            and m.autopilot != MAV_AUTOPILOT_INVALID
            and compid == v.autopilot_component
            and flavour_of(m.autopilot) is not v.flavour
        ):
            # the flavour is fixed by the first autopilot heartbeat: another one is not this vehicle
            self.counters["flavour_change"] += 1
            if (sysid, m.autopilot) not in self._flavour_warned:
                self._flavour_warned.add((sysid, m.autopilot))
                self._alarm(
                    "flavour_change",
                    f"system {sysid}: a heartbeat claims autopilot {m.autopilot} "
                    f"({flavour_of(m.autopilot).value}) but the vehicle is "
                    f"{v.flavour.value}; not applied",
                )
            return
        c = v.components.get(compid)
        if c is None:
            c = v.components[compid] = ComponentState(
                compid, m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status, now, now
            )
        else:
            c.mav_type, c.autopilot, c.base_mode = m.type, m.autopilot, m.base_mode
            c.custom_mode, c.system_status, c.last_heartbeat_s = m.custom_mode, m.system_status, now
            c.alive = True
        if c.is_autopilot and (
            v.autopilot_component is None or v.autopilot_component == compid or not v.alive
        ):
            v.autopilot_component = compid
            v.flavour = flavour_of(m.autopilot)
            if not v.known:
                v.known = v.alive = True
                self._emit("appeared", v)
            elif not v.alive:
                v.alive = True
                self._emit("returned", v)

    def _geo(
        self, lat_e7: int, lon_e7: int, alt_amsl_m: float
    ) -> tuple[GeoPoint | None, tuple[str, str] | None]:
        """The point, or None and (the field at fault, why)."""
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        bad = implausible_geo_field(lat, lon, alt_amsl_m)
        return (None, bad) if bad else (GeoPoint(lat, lon, alt_amsl_m), None)

    def _position(self, m: Any, sysid: int, now: float, addr: Address) -> None:
        alt = m.alt * 1e-3
        geo, bad = self._geo(m.lat, m.lon, alt)
        if geo is None:
            fld, why = bad or ("lat", "")
            self._reject("position", sysid, why, "GLOBAL_POSITION_INT", fld, addr)
            return
        v = self._system(sysid)
        v.position = Timed(Position(geo, self.origin, (m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2)), now)
        home_amsl_m = alt - m.relative_alt * 1e-3
        if abs(home_amsl_m) > MAX_ABS_ALT_M:  # the setpoints' relative altitudes come from it
            self._reject(
                "home",
                sysid,
                f"relative_alt {m.relative_alt * 1e-3:.1f} m puts home at {home_amsl_m:.1f} m "
                f"AMSL, beyond +/-{MAX_ABS_ALT_M:.0f} m (the last home is kept)",
                "GLOBAL_POSITION_INT",
                "relative_alt",
                addr,
            )
            return
        v.home_amsl_m = home_amsl_m

    def _target(self, m: Any, sysid: int, now: float, addr: Address) -> None:
        if m.type_mask & POSITION_IGNORE_BITS:
            self.counters["target_not_position"] += 1
            return
        alt = float(m.alt)
        v = self._system(sysid)
        if m.coordinate_frame == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:  # above home
            if v.home_amsl_m is None or not math.isfinite(alt):
                self._reject(
                    "target",
                    sysid,
                    "relative altitude before any GLOBAL_POSITION_INT (no home)"
                    if v.home_amsl_m is None
                    else "alt is not finite",
                    "POSITION_TARGET_GLOBAL_INT",
                    "alt",
                    addr,
                )
                return
            alt += v.home_amsl_m
        elif m.coordinate_frame != mavlink2.MAV_FRAME_GLOBAL_INT:  # AMSL
            self._reject(
                "target",
                sysid,
                f"coordinate_frame {m.coordinate_frame} not supported",
                "POSITION_TARGET_GLOBAL_INT",
                "coordinate_frame",
                addr,
            )
            return
        geo, bad = self._geo(m.lat_int, m.lon_int, alt)
        if geo is None:
            fld, why = bad or ("lat", "")
            fld = {"lat": "lat_int", "lon": "lon_int"}.get(fld, fld)
            self._reject("target", sysid, why, "POSITION_TARGET_GLOBAL_INT", fld, addr)
            return
        v.target = Timed(Position(geo, self.origin), now)

    def _named_value(self, m: Any, sysid: int, compid: int, now: float, addr: Address) -> None:
        name = m.name
        if isinstance(name, (bytes, bytearray)):
            name = name.decode("ascii", "replace")
        if name.rstrip("\x00") != DEMAND_NAME:
            return
        value = float(m.value)
        if not math.isfinite(value) or value < 0.0:
            self._reject(
                "demand",
                sysid,
                f"{DEMAND_NAME} = {value!r} (must be finite and >= 0)",
                "NAMED_VALUE_FLOAT",
                "value",
                addr,
            )
            return
        if value > self.max_demand_mbps:
            self._reject(
                "demand",
                sysid,
                f"{DEMAND_NAME} = {value!r} above max_demand_mbps "
                f"({self.max_demand_mbps:g}: the channel's capacity x the factor)",
                "NAMED_VALUE_FLOAT",
                "value",
                addr,
            )
            return
        v = self._system(sysid)
        v.demand_mbps = Timed(value, now)
        v.demand_component = compid

    # --- time ---
    def check_timeouts(self, now: float | None = None) -> None:
        """Mark components and vehicles lost whose heartbeats stopped (call periodically)."""
        now = self.clock() if now is None else now
        lost = False
        for v in self.systems.values():
            for c in v.components.values():
                if c.alive and now - c.last_heartbeat_s > self.heartbeat_timeout_s:
                    c.alive = False
            ap = v.autopilot
            if v.alive and ap is not None and not ap.alive:
                v.alive = False
                v.times_lost += 1
                lost = True
                self._emit("lost", v)
        if lost and self._waiters:
            self._notify(None)

    def snapshot(self, now: float | None = None) -> dict[int, VehicleSnapshot]:
        """Every known vehicle as plain data, ages relative to ``now``."""
        now = self.clock() if now is None else now
        self.check_timeouts(now)
        out = {}
        for s, v in self.vehicles.items():
            pos, tgt, dem = v.position, v.target, v.demand_mbps
            out[s] = VehicleSnapshot(
                system_id=s,
                flavour=v.flavour,
                mode=v.mode,
                armed=v.armed,
                alive=v.alive,
                position_enu_m=pos.value.enu.as_tuple() if pos else None,
                position_age_s=pos.age_s(now) if pos else None,
                target_enu_m=tgt.value.enu.as_tuple() if tgt else None,
                target_age_s=tgt.age_s(now) if tgt else None,
                demand_mbps=dem.value if dem else None,
                demand_age_s=dem.age_s(now) if dem else None,
                demand_stale=dem is None or dem.age_s(now) > self.demand_stale_s,
                battery_pct=v.battery_pct,
                battery_v=v.battery_v,
                gps_fix=v.gps_fix,
                satellites=v.satellites,
                sensors_healthy=v.sensors_healthy,
                landed=v.landed,
            )
        return out
