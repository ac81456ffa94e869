"""The fence side of the MAVLink mission protocol on a simulated vehicle, and the fence itself.

Only ``mission_type = MAV_MISSION_TYPE_FENCE`` is served (other mission types are left alone, as
before). The vehicle is the protocol's passive side:

* **upload**: MISSION_COUNT -> MISSION_REQUEST_INT(0) ... each MISSION_ITEM_INT answered by the
  request for the next one -> MISSION_ACK (ACCEPTED, or the error: unsupported command, bad
  polygon). A duplicate of an item already stored (our request was lost) is answered by the
  request again; a duplicate of the last item by the ACK again. Retransmission is the client's
  job (it resends COUNT or its last item on a timeout), so the sim keeps no timers.
* **download**: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or the old
  MISSION_REQUEST) -> MISSION_ITEM_INT; the client's MISSION_ACK ends it.
* **clear**: MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED.

**Enforcement** (:meth:`SimFence.check`, at the status rate, like ArduPilot's 1 Hz fence check):
a polygon inclusion fence, the circle and the altitude limits by the flavour's parameters. PX4:
enabled when ``GF_ACTION`` != 0 (none), altitude limit ``GF_MAX_VER_DIST`` above home (0: off);
action 1 warning, 2 hold, 3 return, 4 terminate (played as land), 5 land. ArduPilot: enabled by
``FENCE_ENABLE``, the fences by the ``FENCE_TYPE`` bits (1 altitude max, 2 circle, 4 polygon, 8
altitude min), ``FENCE_ACTION`` 0 report only, 1 and 3 RTL, 2 and 5 land, 4 brake. A breach is
reported once per entry by STATUSTEXT (critical) and in FENCE_STATUS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet.frames import GeoPoint, geodetic_to_enu
from fleet.modes import Flavour

from .context import SimContext
from .endpoint import Endpoint
from .modes import ModeRules
from .params import ParamServer
from .state import VehicleState
from .telemetry import Telemetry

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1
FENCE = mavlink2.MAV_MISSION_TYPE_FENCE
VERTEX_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
VERTEX_EXCLUSION = mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_EXCLUSION = mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
RETURN_POINT = mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT
FENCE_COMMANDS = {
    VERTEX_INCLUSION,
    VERTEX_EXCLUSION,
    CIRCLE_INCLUSION,
    CIRCLE_EXCLUSION,
    RETURN_POINT,
}
MAX_FENCE_ITEMS = 84  # ArduPilot's default FENCE_TOTAL limit is in this range; more is refused

ARDU_FENCE_ALT_MAX, ARDU_FENCE_CIRCLE, ARDU_FENCE_POLYGON, ARDU_FENCE_ALT_MIN = 1, 2, 4, 8


@dataclass(frozen=True)
class StoredItem:
    """One MISSION_ITEM_INT as the vehicle keeps it."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


def inclusion_polygons(items: list[StoredItem], origin: GeoPoint) -> list[np.ndarray]:
    """The inclusion polygons of a fence plan, each as an (N, 2) array of venue ENU metres;
    vertices are grouped by their param1 (the polygon's vertex count)."""
    out: list[np.ndarray] = []
    k = 0
    while k < len(items):
        it = items[k]
        if it.command != VERTEX_INCLUSION:
            k += 1
            continue
        n = max(int(it.params[0]), 1)
        poly = []
        for v in items[k : k + n]:
            e = geodetic_to_enu(GeoPoint(v.x * 1e-7, v.y * 1e-7, origin.alt_amsl_m), origin)
            poly.append((e.east_m, e.north_m))
        out.append(np.array(poly))
        k += n
    return out


def inside_polygon(x: float, y: float, poly: np.ndarray) -> bool:
    """Even-odd rule (ray casting); a point on an edge counts as inside."""
    n = len(poly)
    if n < 3:
        return False
    inside = False
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if abs(xc - x) < 1e-9:
                return True
            if xc > x:
                inside = not inside
    return inside


def polygon_errors(items: list[StoredItem]) -> str | None:
    """Why a fence plan is refused (None: fine): unknown commands, polygons cut short or too
    small."""
    k = 0
    while k < len(items):
        it = items[k]
        if it.command not in FENCE_COMMANDS:
            return f"item {it.seq}: command {it.command} is not a fence item"
        if it.command in (VERTEX_INCLUSION, VERTEX_EXCLUSION):
            n = int(it.params[0])
            if n < 3:
                return f"item {it.seq}: a polygon needs >= 3 vertices (param1 = {it.params[0]})"
            group = items[k : k + n]
            if len(group) < n or any(
                g.command != it.command or int(g.params[0]) != n for g in group
            ):
                return f"item {it.seq}: polygon of {n} vertices cut short"
            k += n
            continue
        k += 1
    return None


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list[StoredItem] = field(default_factory=list)
    done: bool = False
    result: int = mavlink2.MAV_MISSION_ACCEPTED


class SimFence:
    """A vehicle's fence plan, its upload/download sessions and its enforcement (the mission
    server's fence part; kept across reboots, as the autopilots keep it in storage)."""

    def __init__(
        self,
        ctx: SimContext,
        state: VehicleState,
        params: ParamServer,
        endpoint: Endpoint,
        telemetry: Telemetry,
        modes: ModeRules,
    ):
        self.ctx = ctx
        self.state = state
        self.params = params
        self.endpoint = endpoint
        self.telemetry = telemetry
        self.modes = modes
        self.items: list[StoredItem] = []
        self._polys: list[np.ndarray] | None = None
        self._upload: _Upload | None = None
        self.breached = False
        self.breach_count = 0
        self.breach_type = 0  # FENCE_BREACH
        self.breach_time_ms = 0
        self.above_alt_min = False
        self.counters: dict[str, int] = {}

    def _count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    # --- protocol ---
    def handle(self, m: Any) -> bool:
        """Serve one mission-protocol message if it is for the fence; True when handled."""
        if getattr(m, "mission_type", 0) != FENCE:
            return False
        t = m.get_type()
        src = (m.get_srcSystem(), m.get_srcComponent())
        if t == "MISSION_COUNT":
            self._upload = _Upload(src, int(m.count))
            self._count("upload_started")
            if m.count == 0:
                self._commit([])
                self._upload.done = True
                self._ack(src, mavlink2.MAV_MISSION_ACCEPTED)
                return True
            if m.count > MAX_FENCE_ITEMS:
                self._upload.done, self._upload.result = True, mavlink2.MAV_MISSION_NO_SPACE
                self._ack(src, self._upload.result)
                return True
            self._request(src, 0)
        elif t == "MISSION_ITEM_INT":
            self._item(src, m)
        elif t == "MISSION_REQUEST_LIST":
            self._send(
                src, lambda c: c.mission_count_encode(src[0], src[1], len(self.items), FENCE)
            )
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(m.seq)
            if 0 <= seq < len(self.items):
                it = self.items[seq]
                self._send(
                    src,
                    lambda c: c.mission_item_int_encode(
                        src[0],
                        src[1],
                        it.seq,
                        it.frame,
                        it.command,
                        0,
                        1,
                        *it.params,
                        it.x,
                        it.y,
                        it.z,
                        FENCE,
                    ),
                )
            else:
                self._ack(src, mavlink2.MAV_MISSION_INVALID_SEQUENCE)
        elif t == "MISSION_CLEAR_ALL":
            self._upload = None
            self._commit([])
            self._ack(src, mavlink2.MAV_MISSION_ACCEPTED)
        elif t == "MISSION_ACK":
            self._count("download_acked")
        else:
            return False
        return True

    def _send(self, dst: tuple[int, int], build: Any) -> None:
        self.endpoint.emit(AUTOPILOT, build(self.endpoint.codecs[AUTOPILOT]))

    def _ack(self, dst: tuple[int, int], result: int) -> None:
        self._send(dst, lambda c: c.mission_ack_encode(dst[0], dst[1], result, FENCE))

    def _request(self, dst: tuple[int, int], seq: int) -> None:
        self._send(dst, lambda c: c.mission_request_int_encode(dst[0], dst[1], seq, FENCE))

    def _item(self, src: tuple[int, int], m: Any) -> None:
        up = self._upload
        if up is None or src != up.partner:
            self._count("item_unexpected")
            return
        seq = int(m.seq)
        if up.done:
            if seq == up.count - 1:
                self._ack(src, up.result)  # our ACK was lost
            return
        expected = len(up.items)
        if seq < expected:  # a duplicate: our request for the next one was lost
            self._request(src, expected)
            return
        if seq > expected:
            self._request(src, expected)
            return
        up.items.append(
            StoredItem(
                seq,
                int(m.frame),
                int(m.command),
                (float(m.param1), float(m.param2), float(m.param3), float(m.param4)),
                int(m.x),
                int(m.y),
                float(m.z),
            )
        )
        if len(up.items) < up.count:
            self._request(src, len(up.items))
            return
        up.done = True
        why = polygon_errors(up.items)
        if why is not None:
            up.result = mavlink2.MAV_MISSION_INVALID_PARAM1
            self._count("upload_refused")
            self.telemetry.statustext(
                mavlink2.MAV_SEVERITY_WARNING, f"Fence upload refused: {why}"[:50]
            )
        else:
            self._commit(up.items)
            self._count("upload_accepted")
        self._ack(src, up.result)

    def _commit(self, items: list[StoredItem]) -> None:
        self.items = list(items)
        self._polys = None
        self.breached = False

    # --- enforcement ---
    def polygons(self) -> list[np.ndarray]:
        if self._polys is None:
            self._polys = inclusion_polygons(self.items, self.ctx.origin)
        return self._polys

    def _param(self, name: str, default: float) -> float:
        return self.params.value(name, default)

    def breach(self, enu: np.ndarray) -> str | None:
        """What ``enu`` breaches (None: nothing, or the fence is off)."""
        home = self.state.home_enu
        rel_alt = float(enu[2] - home[2])
        if self.state.rules.flavour is Flavour.PX4:
            if int(self._param("GF_ACTION", 0)) == 0:
                return None
            top = self._param("GF_MAX_VER_DIST", 0.0)
            if top > 0 and rel_alt > top:
                return f"altitude {rel_alt:.1f} m above GF_MAX_VER_DIST {top:g} m"
            radius = self._param("GF_MAX_HOR_DIST", 0.0)
            if radius > 0 and math.hypot(enu[0] - home[0], enu[1] - home[1]) > radius:
                return f"more than GF_MAX_HOR_DIST {radius:g} m from home"
            polys = self.polygons()
        else:
            if int(self._param("FENCE_ENABLE", 0)) == 0:
                return None
            types = int(self._param("FENCE_TYPE", 7))
            if types & ARDU_FENCE_ALT_MAX and rel_alt > self._param("FENCE_ALT_MAX", 100.0):
                return (
                    f"altitude {rel_alt:.1f} m above FENCE_ALT_MAX "
                    f"{self._param('FENCE_ALT_MAX', 100.0):g} m"
                )
            if (
                types & ARDU_FENCE_ALT_MIN
            ):  # armed only once the vehicle has climbed above it (as ArduPilot)
                lo = self._param("FENCE_ALT_MIN", -10.0)
                if rel_alt >= lo:
                    self.above_alt_min = True
                elif self.above_alt_min:
                    return f"altitude {rel_alt:.1f} m below FENCE_ALT_MIN {lo:g} m"
            radius = self._param("FENCE_RADIUS", 300.0)
            if (
                types & ARDU_FENCE_CIRCLE
                and math.hypot(enu[0] - home[0], enu[1] - home[1]) > radius
            ):
                return f"more than FENCE_RADIUS {radius:g} m from home"
            polys = self.polygons() if types & ARDU_FENCE_POLYGON else []
        if polys and not any(inside_polygon(float(enu[0]), float(enu[1]), p) for p in polys):
            return "outside the inclusion polygon"
        return None

    def check(self) -> None:
        """Act on a new breach by the flavour's action; report it (STATUSTEXT, FENCE_STATUS)."""
        s = self.state
        if s.landed or not s.armed:
            self.above_alt_min = False
            return
        why = self.breach(s.position_enu)
        if why is None:
            self.breached = False
            return
        if not self.breached:
            self.breached = True
            self.breach_count += 1
            self.breach_time_ms = self.ctx.clock.boot_ms(s.boot_s)
            self.breach_type = (
                mavlink2.FENCE_BREACH_MINALT
                if "below" in why
                else mavlink2.FENCE_BREACH_MAXALT
                if "above" in why
                else mavlink2.FENCE_BREACH_BOUNDARY
            )
            action = self._act()
            self.telemetry.statustext(
                mavlink2.MAV_SEVERITY_CRITICAL, f"Geofence breach: {why}"[:50]
            )
            self.telemetry.statustext(
                mavlink2.MAV_SEVERITY_WARNING, f"Geofence action: {action}"[:50]
            )
            self._count("breach")

    def _act(self) -> str:
        r = self.state.rules
        if r.flavour is Flavour.PX4:
            a = int(self._param("GF_ACTION", 0))
            mode = {2: r.hold_mode, 3: "AUTO.RTL", 4: r.land_mode, 5: r.land_mode}.get(a)
        else:
            a = int(self._param("FENCE_ACTION", 0))
            mode = {1: "RTL", 2: r.land_mode, 3: "RTL", 4: "BRAKE", 5: r.land_mode}.get(a)
        if mode is None:
            return "report only"
        self.modes.request_mode(mode)
        return mode

    def send_status(self) -> None:
        """FENCE_STATUS while a fence is enabled."""
        on = (
            int(self._param("GF_ACTION", 0)) != 0
            if self.state.rules.flavour is Flavour.PX4
            else int(self._param("FENCE_ENABLE", 0)) != 0
        )
        if on:
            self.endpoint.emit(
                AUTOPILOT,
                self.endpoint.codecs[AUTOPILOT].fence_status_encode(
                    int(self.breached), self.breach_count, self.breach_type, self.breach_time_ms
                ),
            )
