"""The vehicle registry: who is out there, in what mode, where, with what demand, and how fresh.

Fed by :class:`fleet.link.MavLink` (HEARTBEAT, GLOBAL_POSITION_INT, POSITION_TARGET_GLOBAL_INT,
NAMED_VALUE_FLOAT). A vehicle appears on its first autopilot heartbeat (``autopilot`` other than
MAV_AUTOPILOT_INVALID), is lost after ``heartbeat_timeout_s`` without one, and comes back when
heartbeats return. Components (autopilot 1, onboard computer 191, ...) are tracked apart.

Positions are kept in the venue frame (ENU metres around ``origin``) and as geodetic points. A
vehicle's target (POSITION_TARGET_GLOBAL_INT: where its own controller, e.g. the FAP placement
algorithm, is sending it) is converted the same way. LOCAL_POSITION_NED is ignored on purpose.

Implausible values (NaN, out-of-range lat/lon/alt, negative or non-finite demand, a demand above
``max_demand_mbps``) are dropped and counted in :attr:`Registry.counters`, and logged naming the
system (rate-limited, with a count of what was suppressed).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, TypeVar

from .frames import EnuPoint, GeoPoint, geodetic_to_enu, plausible_geo
from .link import Address, MavLink
from .modes import (MAV_AUTOPILOT_INVALID, MAV_MODE_FLAG_SAFETY_ARMED, Flavour, decode_mode,
                    flavour_of)
from .ratelimit import RateLimitedLog

log = logging.getLogger("fleet.registry")

T = TypeVar("T")

DEMAND_NAME = "DEM_MBPS"
MAV_FRAME_GLOBAL_INT = 5  # AMSL
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6  # above home
POSITION_IGNORE_BITS = 0b111  # type_mask bits X, Y, Z


@dataclass(frozen=True)
class Timed(Generic[T]):
    """A value and when it was received (the registry's clock, seconds)."""

    value: T
    at_s: float

    def age_s(self, now_s: float) -> float:
        return now_s - self.at_s


class Position:
    """A position in both frames; the venue (ENU) one is computed when first asked for, so the
    receive path only stores what arrived."""

    __slots__ = ("geo", "_origin", "_enu")

    def __init__(self, geo: GeoPoint, origin: GeoPoint):
        self.geo = geo
        self._origin = origin
        self._enu: EnuPoint | None = None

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

    @property
    def autopilot(self) -> ComponentState | None:
        return self.components.get(self.autopilot_component) if self.autopilot_component is not None else None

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


RegistryEvent = Callable[[str, VehicleState], None]  # ("appeared" | "lost" | "returned", vehicle)


class Registry:
    """Per-vehicle state built from what the link hears."""

    MESSAGE_TYPES = ("HEARTBEAT", "GLOBAL_POSITION_INT", "POSITION_TARGET_GLOBAL_INT", "NAMED_VALUE_FLOAT")

    def __init__(self, origin: GeoPoint, *, heartbeat_timeout_s: float = 3.0, demand_stale_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic, max_demand_mbps: float = math.inf):
        self.origin = origin
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.demand_stale_s = demand_stale_s
        self.max_demand_mbps = max_demand_mbps  # above it a demand is implausible (channel capacity x a factor)
        self.clock = clock
        self.systems: dict[int, VehicleState] = {}
        self.counters: Counter = Counter()
        self._listeners: list[RegistryEvent] = []
        self._warn = RateLimitedLog(log, 10.0, clock=clock)
        self._event_log = RateLimitedLog(log, 1.0, clock=clock)

    def attach(self, link: MavLink) -> Callable[[], None]:
        return link.subscribe(self.on_message, self.MESSAGE_TYPES)

    def on_event(self, listener: RegistryEvent) -> None:
        self._listeners.append(listener)

    def _emit(self, what: str, v: VehicleState) -> None:
        self._event_log.info((v.system_id, what), "system %d %s", v.system_id, what)
        for fn in self._listeners:
            try:
                fn(what, v)
            except Exception:
                self.counters["listener_error"] += 1
                log.exception("registry listener failed")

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

    def _reject(self, what: str, sysid: int, reason: str) -> None:
        """Count a dropped value; log it at most every 10 s per system and kind (no log floods)."""
        self.counters[f"invalid_{what}"] += 1
        self._warn.warning((sysid, what), "system %d: %s dropped: %s (%d so far)", sysid, what, reason,
                           self.counters[f"invalid_{what}"])

    # --- message handlers ---
    def on_message(self, m: Any, addr: Address, now: float) -> None:
        t = m.get_type()
        sysid, compid = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT":
            self._heartbeat(m, sysid, compid, now)
        elif t == "GLOBAL_POSITION_INT":
            self._position(m, sysid, now)
        elif t == "POSITION_TARGET_GLOBAL_INT":
            self._target(m, sysid, now)
        elif t == "NAMED_VALUE_FLOAT":
            self._named_value(m, sysid, compid, now)

    def _heartbeat(self, m: Any, sysid: int, compid: int, now: float) -> None:
        v = self._system(sysid)
        c = v.components.get(compid)
        if c is None:
            c = v.components[compid] = ComponentState(compid, m.type, m.autopilot, m.base_mode, m.custom_mode,
                                                      m.system_status, now, now)
        else:
            c.mav_type, c.autopilot, c.base_mode = m.type, m.autopilot, m.base_mode
            c.custom_mode, c.system_status, c.last_heartbeat_s = m.custom_mode, m.system_status, now
            c.alive = True
        if c.is_autopilot and (v.autopilot_component is None or v.autopilot_component == compid
                               or not v.alive):
            v.autopilot_component = compid
            v.flavour = flavour_of(m.autopilot)
            if not v.known:
                v.known = v.alive = True
                self._emit("appeared", v)
            elif not v.alive:
                v.alive = True
                self._emit("returned", v)

    def _geo(self, lat_e7: int, lon_e7: int, alt_amsl_m: float) -> tuple[GeoPoint | None, str | None]:
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        why = plausible_geo(lat, lon, alt_amsl_m)
        return (None, why) if why else (GeoPoint(lat, lon, alt_amsl_m), None)

    def _position(self, m: Any, sysid: int, now: float) -> None:
        alt = m.alt * 1e-3
        geo, why = self._geo(m.lat, m.lon, alt)
        if geo is None:
            self._reject("position", sysid, why or "")
            return
        v = self._system(sysid)
        v.position = Timed(Position(geo, self.origin), now)
        v.home_amsl_m = alt - m.relative_alt * 1e-3

    def _target(self, m: Any, sysid: int, now: float) -> None:
        if m.type_mask & POSITION_IGNORE_BITS:
            self.counters["target_not_position"] += 1
            return
        alt = float(m.alt)
        v = self._system(sysid)
        if m.coordinate_frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            if v.home_amsl_m is None or not math.isfinite(alt):
                self._reject("target", sysid, "relative altitude before any GLOBAL_POSITION_INT (no home)")
                return
            alt += v.home_amsl_m
        elif m.coordinate_frame != MAV_FRAME_GLOBAL_INT:
            self._reject("target", sysid, f"coordinate_frame {m.coordinate_frame} not supported")
            return
        geo, why = self._geo(m.lat_int, m.lon_int, alt)
        if geo is None:
            self._reject("target", sysid, why or "")
            return
        v.target = Timed(Position(geo, self.origin), now)

    def _named_value(self, m: Any, sysid: int, compid: int, now: float) -> None:
        name = m.name
        if isinstance(name, (bytes, bytearray)):
            name = name.decode("ascii", "replace")
        if name.rstrip("\x00") != DEMAND_NAME:
            return
        value = float(m.value)
        if not math.isfinite(value) or value < 0.0:
            self._reject("demand", sysid, f"{DEMAND_NAME} = {value!r} (must be finite and >= 0)")
            return
        if value > self.max_demand_mbps:
            self._reject("demand", sysid, f"{DEMAND_NAME} = {value!r} above max_demand_mbps "
                                          f"({self.max_demand_mbps:g}: the channel's capacity x the factor)")
            return
        v = self._system(sysid)
        v.demand_mbps = Timed(value, now)
        v.demand_component = compid

    # --- time ---
    def check_timeouts(self, now: float | None = None) -> None:
        """Mark components and vehicles lost whose heartbeats stopped (call periodically)."""
        now = self.clock() if now is None else now
        for v in self.systems.values():
            for c in v.components.values():
                if c.alive and now - c.last_heartbeat_s > self.heartbeat_timeout_s:
                    c.alive = False
            ap = v.autopilot
            if v.alive and ap is not None and not ap.alive:
                v.alive = False
                v.times_lost += 1
                self._emit("lost", v)

    def snapshot(self, now: float | None = None) -> dict[int, VehicleSnapshot]:
        """Every known vehicle as plain data, ages relative to ``now``."""
        now = self.clock() if now is None else now
        self.check_timeouts(now)
        out = {}
        for s, v in self.vehicles.items():
            pos, tgt, dem = v.position, v.target, v.demand_mbps
            out[s] = VehicleSnapshot(
                system_id=s, flavour=v.flavour, mode=v.mode, armed=v.armed, alive=v.alive,
                position_enu_m=pos.value.enu.as_tuple() if pos else None,
                position_age_s=pos.age_s(now) if pos else None,
                target_enu_m=tgt.value.enu.as_tuple() if tgt else None,
                target_age_s=tgt.age_s(now) if tgt else None,
                demand_mbps=dem.value if dem else None,
                demand_age_s=dem.age_s(now) if dem else None,
                demand_stale=dem is None or dem.age_s(now) > self.demand_stale_s,
            )
        return out
