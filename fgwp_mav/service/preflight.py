"""Fit to fly: the FGW's failsafe audit, the venue as its geofence, identity and health, and the
one gate that says whether the FGW may be flown now (:meth:`Preflight.gate`).

* **Failsafe audit** (:func:`judge`, pure): the FGW's failsafe parameters, read when it appears
  or comes back, judged by a table per flavour (:data:`PX4_AUDIT`, :data:`ARDUPILOT_AUDIT`:
  parameter, what is bad, why). Rows marked ``blocking`` (the setpoint-loss action is none, the
  GCS failsafe is off, ``SYSID_MYGCS`` is not our system id; also a loss action that drops the
  aircraft) keep the FGW on the ground with ``[safety] failsafe_policy = "require"``; with
  ``"warn"`` every finding is an alarm only. A parameter that could not be read counts as bad
  for a blocking row (when in doubt, hold). The FAPs are not audited: the service only sets
  their TX power, their flight is not its business.
* **Fence** (``[safety] fence``): ``"check"`` downloads the FGW's fence (mission protocol,
  ``MAV_MISSION_TYPE_FENCE``) and reports whether it contains the venue box; ``"upload"`` sends the
  venue box grown by ``fence_margin_m`` as a 4-vertex inclusion polygon plus the altitude limits
  (PX4 ``GF_MAX_VER_DIST``, and ``GF_ACTION`` = hold when it was none; ArduPilot
  ``FENCE_ALT_MAX``/``FENCE_ALT_MIN``, ``FENCE_TYPE`` polygon + altitudes, ``FENCE_ENABLE`` = 1),
  then reads it all back and compares; until that is confirmed the FGW gets no setpoint.
* **Identity**: another ground station heard with our system id (:data:`fleet.link.OWN_SYSTEM_ID`)
  is an alarm, once per address.
* **Health**: the FGW below ``fgw_battery_min_pct``, disarmed or landed is not sent anywhere new
  (no setpoint, no mode command, powers held); the service never commands RTL or a landing: the
  pilot decides.

Venue altitudes are taken as heights above the FGW's home (the venue origin's altitude is meant
to be the take-off ground), the frame both autopilots use for their altitude fences.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.fleet import Fleet
from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic, geodetic_to_enu
from fleet.link import OWN_SYSTEM_ID, Address
from fleet.mission import MissionItem, MissionResult
from fleet.modes import Flavour
from fleet.params import ParamResult, ParamType, same_value
from fleet.registry import VehicleSnapshot

from .config import ServiceConfig

log = logging.getLogger("fgwp_mav.preflight")

FENCE = mavlink2.MAV_MISSION_TYPE_FENCE
VERTEX_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
CIRCLE_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
ARDU_FENCE_ALT_MAX, ARDU_FENCE_CIRCLE, ARDU_FENCE_POLYGON, ARDU_FENCE_ALT_MIN = 1, 2, 4, 8
PX4_GF_ACTION_HOLD = 2
GPS_FIX_3D = 3


# --- the audit, as data ----------------------------------------------------------------------


@dataclass(frozen=True)
class AuditContext:
    """What the judgement needs besides the values."""

    our_system_id: int
    venue_top_m: float  # the venue's highest point above home


@dataclass(frozen=True)
class AuditRule:
    """One row of a flavour's audit table: ``bad(value, ctx)`` says whether the value is bad."""

    param: str
    ptype: ParamType
    bad: Callable[[float, AuditContext], bool]
    bad_text: str  # the bad values, in words
    why: str
    blocking: bool  # with failsafe_policy = "require" the FGW is not flown


PX4_AUDIT: tuple[AuditRule, ...] = (
    AuditRule(
        "COM_OF_LOSS_T",
        ParamType.REAL32,
        lambda v, c: v > 5.0,
        "> 5 s",
        "after the service stops, PX4 flies on to the last setpoint this long before its "
        "offboard-loss action",
        False,
    ),
    AuditRule(
        "COM_OBL_RC_ACT",
        ParamType.INT32,
        lambda v, c: int(v) == -1,
        "-1 (disabled, older PX4)",
        "the setpoint-loss action is none: a FGW whose service dies keeps its last "
        "setpoint for ever",
        True,
    ),
    AuditRule(
        "COM_OBL_RC_ACT",
        ParamType.INT32,
        lambda v, c: int(v) in (6, 7),
        "6 (terminate) or 7 (disarm)",
        "a lost setpoint stream drops the FGW out of the sky",
        True,
    ),
    AuditRule(
        "NAV_DLL_ACT",
        ParamType.INT32,
        lambda v, c: int(v) == 0,
        "0 (disabled)",
        "the GCS-link-loss failsafe is off: a FGW that loses the service's link is not brought "
        "back",
        True,
    ),
    AuditRule(
        "NAV_DLL_ACT",
        ParamType.INT32,
        lambda v, c: int(v) in (5, 6),
        "5 (terminate) or 6 (disarm)",
        "a link loss drops the FGW out of the sky",
        False,
    ),
    AuditRule(
        "GF_ACTION",
        ParamType.INT32,
        lambda v, c: int(v) in (0, 1),
        "0 (none) or 1 (warning)",
        "the geofence is not enforced: a bad setpoint or a fly-away leaves the venue",
        False,
    ),
    AuditRule(
        "GF_ACTION",
        ParamType.INT32,
        lambda v, c: int(v) == 4,
        "4 (terminate)",
        "a fence breach cuts the motors over the venue's users",
        False,
    ),
    AuditRule(
        "COM_RC_OVERRIDE",
        ParamType.INT32,
        lambda v, c: not int(v) & 2,
        "bit 1 clear",
        "moving the sticks does not take the FGW out of offboard: the pilot must switch the mode",
        False,
    ),
)

ARDUPILOT_AUDIT: tuple[AuditRule, ...] = (
    AuditRule(
        "FS_GCS_ENABLE",
        ParamType.INT8,
        lambda v, c: int(v) == 0,
        "0 (disabled)",
        "the GCS failsafe is off: a FGW in GUIDED keeps its last target for ever when the service "
        "dies (GUIDED has no setpoint-loss action of its own)",
        True,
    ),
    AuditRule(
        "SYSID_MYGCS",
        ParamType.INT16,
        lambda v, c: int(v) != c.our_system_id,
        "not our [mavlink] system_id",
        "ArduPilot takes only this system's heartbeats for its GCS failsafe and RC override: "
        "ours are ignored",
        True,
    ),
    AuditRule(
        "FENCE_ENABLE",
        ParamType.INT8,
        lambda v, c: int(v) == 0,
        "0 (disabled)",
        "the geofence is not enforced: a bad setpoint or a fly-away leaves the venue",
        False,
    ),
    AuditRule(
        "FENCE_ACTION",
        ParamType.INT8,
        lambda v, c: int(v) == 0,
        "0 (report only)",
        "a fence breach is only reported",
        False,
    ),
    AuditRule(
        "FENCE_ALT_MAX",
        ParamType.REAL32,
        lambda v, c: v < c.venue_top_m,
        "below the venue's top",
        "setpoints inside the venue would breach the altitude fence",
        False,
    ),
)

AUDIT_TABLES: dict[Flavour, tuple[AuditRule, ...]] = {
    Flavour.PX4: PX4_AUDIT,
    Flavour.ARDUPILOT: ARDUPILOT_AUDIT,
}


@dataclass(frozen=True)
class Finding:
    param: str
    value: float | int | None  # None: not read
    bad_text: str
    why: str
    blocking: bool


@dataclass(frozen=True)
class FailsafeAudit:
    system_id: int
    flavour: Flavour
    values: dict[str, float | int | None]
    findings: tuple[Finding, ...]
    at_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.findings

    @property
    def blocking(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.blocking)

    def to_json(self) -> dict[str, Any]:
        return {
            "system_id": self.system_id,
            "flavour": self.flavour.value,
            "ok": self.ok,
            "values": self.values,
            "findings": [
                {
                    "param": f.param,
                    "value": f.value,
                    "bad": f.bad_text,
                    "why": f.why,
                    "blocking": f.blocking,
                }
                for f in self.findings
            ],
        }


def judge(
    system_id: int,
    flavour: Flavour,
    values: dict[str, float | int | None],
    ctx: AuditContext,
    at_s: float = 0.0,
) -> FailsafeAudit:
    """The audit of one vehicle's failsafe parameters (pure). A value missing from ``values`` or
    None (not read) is a finding of every row it has; a flavour without a table is one blocking
    finding (it cannot be judged)."""
    table = AUDIT_TABLES.get(flavour)
    if table is None:
        f = Finding(
            "(flavour)",
            None,
            f"{flavour.value}",
            "no audit table for this autopilot: its failsafes cannot be judged",
            True,
        )
        return FailsafeAudit(system_id, flavour, dict(values), (f,), at_s)
    found: list[Finding] = []
    unread: set[str] = set()
    for rule in table:
        v = values.get(rule.param)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            if rule.param not in unread:
                unread.add(rule.param)
                found.append(
                    Finding(
                        rule.param,
                        None,
                        "not read",
                        "the vehicle did not answer for this parameter",
                        any(r.blocking for r in table if r.param == rule.param),
                    )
                )
            continue
        if rule.bad(float(v), ctx):
            found.append(Finding(rule.param, v, rule.bad_text, rule.why, rule.blocking))
    return FailsafeAudit(system_id, flavour, dict(values), tuple(found), at_s)


def audit_params(flavour: Flavour) -> dict[str, ParamType]:
    """The parameters the audit reads for ``flavour`` (name -> type)."""
    return {r.param: r.ptype for r in AUDIT_TABLES.get(flavour, ())}


# --- the fence, pure parts -------------------------------------------------------------------


def _origin(cfg: ServiceConfig) -> GeoPoint:
    o = cfg.venue.origin
    return GeoPoint(o.lat, o.lon, o.alt)


def venue_fence_items(cfg: ServiceConfig) -> list[MissionItem]:
    """The venue box grown by ``fence_margin_m`` as a 4-vertex inclusion polygon (counter-clockwise
    from the south-west corner), MAV_FRAME_GLOBAL, param1 = the vertex count."""
    m = cfg.safety.fence_margin_m
    (x0, y0, _), (x1, y1, _) = cfg.venue.min, cfg.venue.max
    corners = [(x0 - m, y0 - m), (x1 + m, y0 - m), (x1 + m, y1 + m), (x0 - m, y1 + m)]
    out = []
    for seq, (x, y) in enumerate(corners):
        g = enu_to_geodetic(EnuPoint(x, y, 0.0), _origin(cfg))
        out.append(
            MissionItem(
                seq,
                mavlink2.MAV_FRAME_GLOBAL,
                VERTEX_INCLUSION,
                float(len(corners)),
                0.0,
                0.0,
                0.0,
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                0.0,
            )
        )
    return out


def _inside(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    """Even-odd rule; on an edge counts as inside."""
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if abs(xc - x) < 1e-6:
                return True
            if xc > x:
                inside = not inside
    return inside


def fence_contains_venue(
    items: list[MissionItem] | tuple[MissionItem, ...], cfg: ServiceConfig
) -> tuple[bool, str]:
    """Whether a fence plan's inclusion zones contain the venue box's footprint (pure): some
    inclusion polygon holds all four corners with none of its vertices strictly inside the box,
    or some inclusion circle holds all four corners."""
    origin = _origin(cfg)
    (x0, y0, _), (x1, y1, _) = cfg.venue.min, cfg.venue.max
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]

    def enu(it: MissionItem) -> tuple[float, float]:
        e = geodetic_to_enu(GeoPoint(it.x * 1e-7, it.y * 1e-7, origin.alt_amsl_m), origin)
        return e.east_m, e.north_m

    items = list(items)
    if not items:
        return False, "no fence on the vehicle"
    k, zones = 0, 0
    while k < len(items):
        it = items[k]
        if it.command == VERTEX_INCLUSION:
            n = max(int(it.param1), 1)
            poly = [enu(v) for v in items[k : k + n]]
            k += n
            zones += 1
            if (
                len(poly) >= 3
                and all(_inside(x, y, poly) for x, y in corners)
                and not any(x0 < px < x1 and y0 < py < y1 for px, py in poly)
            ):
                return True, f"inclusion polygon of {len(poly)} vertices contains the venue"
            continue
        if it.command == CIRCLE_INCLUSION:
            cx, cy = enu(it)
            zones += 1
            if all(math.hypot(x - cx, y - cy) <= it.param1 for x, y in corners):
                return True, f"inclusion circle of {it.param1:g} m contains the venue"
        k += 1
    return False, (
        f"none of {zones} inclusion zone(s) contains the venue"
        if zones
        else f"{len(items)} fence item(s), no inclusion zone"
    )


def fence_params(
    flavour: Flavour, cfg: ServiceConfig, current: dict[str, float | int | None]
) -> dict[str, tuple[float | int, ParamType]]:
    """The altitude limits and the enable the upload sets (name -> (value, type)), pure."""
    m = cfg.safety.fence_margin_m
    top, bottom = cfg.venue.max[2] + m, cfg.venue.min[2] - m
    if flavour is Flavour.PX4:
        out: dict[str, tuple[float | int, ParamType]] = {
            "GF_MAX_VER_DIST": (float(top), ParamType.REAL32)
        }
        if current.get("GF_ACTION") in (None, 0):
            out["GF_ACTION"] = (PX4_GF_ACTION_HOLD, ParamType.INT32)
        return out
    if flavour is Flavour.ARDUPILOT:
        types = int(current.get("FENCE_TYPE") or 0)
        return {
            "FENCE_ALT_MAX": (float(top), ParamType.REAL32),
            "FENCE_ALT_MIN": (float(bottom), ParamType.REAL32),
            "FENCE_TYPE": (
                (types & ARDU_FENCE_CIRCLE)
                | ARDU_FENCE_ALT_MAX
                | ARDU_FENCE_POLYGON
                | ARDU_FENCE_ALT_MIN,
                ParamType.INT8,
            ),
            "FENCE_ENABLE": (1, ParamType.INT8),
        }
    return {}


def altitude_fence_ok(
    flavour: Flavour, values: dict[str, float | int | None], cfg: ServiceConfig
) -> tuple[bool, str]:
    """Whether the vehicle's altitude fence and enable leave the venue flyable and are on (pure)."""
    top, bottom = cfg.venue.max[2], cfg.venue.min[2]
    if flavour is Flavour.PX4:
        a, h = values.get("GF_ACTION"), values.get("GF_MAX_VER_DIST")
        if a is None or h is None:
            return False, "GF_ACTION / GF_MAX_VER_DIST not read"
        if int(a) == 0:
            return False, "GF_ACTION = 0: the fence is off"
        if 0 < float(h) < top:
            return False, f"GF_MAX_VER_DIST {h:g} m is below the venue's top {top:g} m"
        return True, "altitude limit " + ("off" if float(h) <= 0 else f"{h:g} m")
    if flavour is Flavour.ARDUPILOT:
        en, t, hi, lo = (
            values.get(k) for k in ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ALT_MAX", "FENCE_ALT_MIN")
        )
        if en is None or t is None or hi is None or lo is None:
            return False, "FENCE_ENABLE / FENCE_TYPE / FENCE_ALT_MAX / FENCE_ALT_MIN not read"
        if int(en) == 0:
            return False, "FENCE_ENABLE = 0: the fence is off"
        if not int(t) & ARDU_FENCE_POLYGON:
            return False, f"FENCE_TYPE {int(t)} has no polygon fence"
        if int(t) & ARDU_FENCE_ALT_MAX and float(hi) < top:
            return False, f"FENCE_ALT_MAX {hi:g} m is below the venue's top {top:g} m"
        if int(t) & ARDU_FENCE_ALT_MIN and float(lo) > bottom:
            return False, f"FENCE_ALT_MIN {lo:g} m is above the venue's bottom {bottom:g} m"
        return True, f"altitudes {lo:g} .. {hi:g} m"
    return False, f"no fence rules for {flavour.value}"


FENCE_READ = {
    Flavour.PX4: {"GF_ACTION": ParamType.INT32, "GF_MAX_VER_DIST": ParamType.REAL32},
    Flavour.ARDUPILOT: {
        "FENCE_ENABLE": ParamType.INT8,
        "FENCE_TYPE": ParamType.INT8,
        "FENCE_ALT_MAX": ParamType.REAL32,
        "FENCE_ALT_MIN": ParamType.REAL32,
    },
}


@dataclass(frozen=True)
class FenceReport:
    mode: str  # check | upload
    ok: bool  # check: the fence holds the venue; upload: uploaded, read back equal, and holds it
    contains_venue: bool
    detail: str
    items: int = 0
    params: dict[str, float | int | None] = field(default_factory=dict)
    transfer: dict[str, Any] = field(default_factory=dict)  # upload / download results

    def to_json(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "ok": self.ok,
            "contains_venue": self.contains_venue,
            "detail": self.detail,
            "items": self.items,
            "params": self.params,
            "transfer": self.transfer,
        }


def _transfer(r: MissionResult) -> dict[str, Any]:
    return {
        "status": r.status.value,
        "items": len(r.items),
        "resent": r.resent,
        "elapsed_s": round(r.elapsed_s, 3),
        "detail": r.detail,
    }


# --- the orchestration -----------------------------------------------------------------------


class Preflight:
    """The FGW's audit and fence, the identity watch and the fly/no-fly gate of one service."""

    def __init__(
        self,
        fleet: Fleet,
        cfg: ServiceConfig,
        alarm: Callable[..., None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        gw: int | None = None,
    ):
        self.fleet, self.cfg, self.clock = fleet, cfg, clock
        self.gw = cfg.fleet.gateway_id if gw is None else gw  # several FGWs: one Preflight each
        self.alarm = alarm or (lambda text, **_: log.warning("ALARM %s", text))
        self.audit: FailsafeAudit | None = None
        self.fence: FenceReport | None = None
        self.prepared = asyncio.Event()  # the FGW's audit (and fence) done since it last appeared
        self.gcs_id_conflicts: dict[Address, int] = {}  # address -> component id
        self.blocked: str | None = None  # the gate's last answer
        self._tasks: set[asyncio.Task] = set()
        self._undo: list[Callable[[], None]] = []

    # --- lifecycle ---
    def watch_identity(self) -> None:
        """Alarm (once per address) on frames of another ground station using our system id."""
        self._undo.append(self.fleet.link.subscribe(self._on_own_id, (OWN_SYSTEM_ID,)))

    def start(self, identity: bool = True) -> None:
        """The daemon's way: the identity watch (once per service: ``identity``), and the FGW
        prepared whenever it (re)appears."""
        if identity:
            self.watch_identity()
        self.fleet.registry.on_event(self._on_vehicle_event)
        if self.fleet.registry.vehicle(self.gw) is not None:
            self._schedule()

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for undo in self._undo:
            undo()
        self._undo.clear()

    def _on_vehicle_event(self, what: str, v: Any) -> None:
        if v.system_id == self.gw and what in ("appeared", "returned"):
            self._schedule()

    def _schedule(self) -> None:
        self.prepared.clear()
        task = asyncio.get_running_loop().create_task(self.prepare_fgw(), name="preflight")
        self._tasks.add(task)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("preflight failed: %r", task.exception())
            self.alarm(
                f"preflight of FGW {self.gw} failed: {task.exception()!r}",
                kind="failsafe_audit",
                system_id=self.gw,
            )

    def _on_own_id(self, m: Any, addr: Address, now: float) -> None:
        if addr in self.gcs_id_conflicts:
            return
        self.gcs_id_conflicts[addr] = m.get_srcComponent()
        self.alarm(
            f"another ground station uses our system id {self.fleet.link.config.system_id} "
            f"(component {m.get_srcComponent()}) from {addr[0]}:{addr[1]}: pick another [mavlink] "
            "system_id (and set SYSID_MYGCS on ArduPilot to it)",
            kind="duplicate_id",
        )

    # --- the work ---
    async def _read(self, names: dict[str, ParamType]) -> dict[str, float | int | None]:
        comp = self._component()
        async with asyncio.TaskGroup() as tg:
            tasks = {
                n: tg.create_task(self.fleet.params.get(self.gw, comp, n, t))
                for n, t in names.items()
            }
        out: dict[str, float | int | None] = {}
        for n, task in tasks.items():
            r: ParamResult = task.result()
            out[n] = r.value if r.ok else None
        return out

    def _component(self) -> int:
        v = self.fleet.registry.vehicle(self.gw)
        return (v.autopilot_component if v is not None else None) or 1

    def _flavour(self) -> Flavour:
        v = self.fleet.registry.vehicle(self.gw)
        return v.flavour if v is not None else Flavour.OTHER

    async def prepare_fgw(self) -> None:
        """Audit the FGW's failsafes and check or upload the fence (within
        ``preflight_timeout_s``)."""
        try:
            async with asyncio.timeout(self.cfg.safety.preflight_timeout_s):
                await self._prepare()
        except TimeoutError:
            if self.audit is None:
                self.audit = judge(self.gw, self._flavour(), {}, self._ctx(), self.clock())
            if self.cfg.safety.fence != "off" and self.fence is None:
                self.fence = FenceReport(
                    self.cfg.safety.fence,
                    False,
                    False,
                    f"no answer within {self.cfg.safety.preflight_timeout_s:g} s",
                )
            self.alarm(
                f"preflight of FGW {self.gw} not finished within "
                f"{self.cfg.safety.preflight_timeout_s:g} s",
                kind="failsafe_audit",
                system_id=self.gw,
            )
        self.prepared.set()

    def _ctx(self) -> AuditContext:
        return AuditContext(self.fleet.link.config.system_id, float(self.cfg.venue.max[2]))

    async def _prepare(self) -> None:
        flavour = self._flavour()
        self.audit = None
        self.fence = None
        mode = self.cfg.safety.fence
        if mode == "upload" and self.cfg.dispatch.dry_run:  # a dry run writes nothing: download
            log.info("FGW %d: dry run: the fence would be uploaded; checking it instead", self.gw)
            mode = "check"
        if mode == "upload":  # first, so that the audit judges the fence as it will fly
            await self._fence(flavour, mode)
        values = await self._read(audit_params(flavour))
        self.audit = a = judge(self.gw, flavour, values, self._ctx(), self.clock())
        if a.ok:
            log.info("FGW %d failsafe audit (%s): ok %s", self.gw, flavour.value, values)
        for f in a.findings:
            self.alarm(
                f"FGW {self.gw} failsafe {f.param} = {f.value}: {f.bad_text}: {f.why}"
                + (
                    " (not flown: failsafe_policy require)"
                    if f.blocking and self.cfg.safety.failsafe_policy == "require"
                    else ""
                ),
                kind="failsafe_audit",
                system_id=self.gw,
            )
        if mode == "check":
            await self._fence(flavour, mode)
            if self.cfg.safety.fence == "upload" and self.fence is not None:  # a dry run
                self.fence = replace(
                    self.fence, detail="dry run: not uploaded; on the FGW now: " + self.fence.detail
                )

    async def _fence(self, flavour: Flavour, mode: str) -> None:
        self.fence = await (
            self._upload_fence(flavour) if mode == "upload" else self._check_fence(flavour)
        )
        (log.info if self.fence.ok else self.alarm)(
            f"FGW {self.gw} fence {mode}: "
            + ("ok" if self.fence.ok else "NOT ok")
            + f": {self.fence.detail}"
        )

    async def _check_fence(
        self,
        flavour: Flavour,
        mode: str = "check",
        transfer: dict[str, Any] | None = None,
        detail_prefix: str = "",
        sent: list[MissionItem] | None = None,
    ) -> FenceReport:
        """Download the fence and read the altitude parameters; with ``sent``, the download must
        equal it item by item."""
        down = await self.fleet.mission.download(self.gw, self._component(), FENCE)
        params = await self._read(FENCE_READ.get(flavour, {}))
        tr = dict(transfer or {})
        tr["download"] = _transfer(down)
        if not down.ok:
            return FenceReport(
                mode,
                False,
                False,
                f"{detail_prefix}fence download {down.status}: {down.detail}",
                0,
                params,
                tr,
            )
        inside, why = fence_contains_venue(down.items, self.cfg)
        alt_ok, alt_why = altitude_fence_ok(flavour, params, self.cfg)
        same = sent is None or (
            len(down.items) == len(sent)
            and all(a.same(b) for a, b in zip(sent, down.items, strict=True))
        )
        if not same:
            why = (
                f"the fence read back ({len(down.items)} items) differs from the one sent "
                f"({len(sent or [])})"
            )
        return FenceReport(
            mode,
            inside and alt_ok and same,
            inside,
            f"{detail_prefix}{why}; {alt_why}",
            len(down.items),
            params,
            tr,
        )

    async def _upload_fence(self, flavour: Flavour) -> FenceReport:
        comp = self._component()
        items = venue_fence_items(self.cfg)
        up = await self.fleet.mission.upload(self.gw, comp, items, FENCE)
        tr = {"upload": _transfer(up)}
        if not up.ok:
            return FenceReport(
                "upload", False, False, f"fence upload {up.status}: {up.detail}", 0, {}, tr
            )
        current = await self._read(FENCE_READ.get(flavour, {}))
        want = fence_params(flavour, self.cfg, current)
        set_failed = []
        for name, (value, ptype) in want.items():  # in order: ArduPilot's enable comes last
            r = await self.fleet.params.set(self.gw, comp, name, value, ptype)
            if not r.ok:
                set_failed.append(f"{name} {r.status}")
        rep = await self._check_fence(flavour, "upload", tr, "uploaded and read back: ", items)
        mismatch = [
            n
            for n, (value, ptype) in want.items()
            if (got := rep.params.get(n)) is None or not same_value(got, value, ptype)
        ]
        if set_failed or mismatch:
            rep = FenceReport(
                "upload",
                False,
                rep.contains_venue,
                f"{rep.detail}; parameters not confirmed: {', '.join(set_failed + mismatch)}",
                rep.items,
                rep.params,
                rep.transfer,
            )
        return rep

    # --- the gate ---
    def gate(self, snapshot: dict[int, VehicleSnapshot]) -> str | None:
        """Why the FGW must not be sent anywhere new right now (None: it may be flown)."""
        why = self._gate(snapshot.get(self.gw))
        if why != self.blocked:
            if why is not None:
                self.alarm(
                    f"FGW {self.gw} not flown: {why}",
                    kind="battery" if why.startswith("battery") else "failsafe_audit",
                    system_id=self.gw,
                )
            elif self.blocked is not None:
                log.info("FGW %d may be flown again", self.gw)
        self.blocked = why
        return why

    def _gate(self, v: VehicleSnapshot | None) -> str | None:
        s = self.cfg.safety
        if v is not None:
            if not v.armed:
                return "disarmed"
            if v.landed:
                return "landed"
            if v.battery_pct is not None and v.battery_pct < s.fgw_battery_min_pct:
                return (
                    f"battery {v.battery_pct:.0f}% below fgw_battery_min_pct "
                    f"{s.fgw_battery_min_pct:g}%: sent nowhere new, powers held; the pilot decides"
                )
        need_audit = s.failsafe_policy == "require"
        # a dry run does not upload (it checks): the fence it would upload is not waited for
        need_fence = s.fence == "upload" and not self.cfg.dispatch.dry_run
        if (need_audit or need_fence) and not self.prepared.is_set():
            return "preflight not finished (failsafe audit / fence)"
        if need_audit and self.audit is not None and self.audit.blocking:
            return "failsafe audit: " + "; ".join(
                f"{f.param} = {f.value} ({f.bad_text})" for f in self.audit.blocking
            )
        if need_fence and (self.fence is None or not self.fence.ok):
            return "fence upload not confirmed: " + (
                self.fence.detail if self.fence else "not done"
            )
        return None

    # --- views ---
    def to_json(self) -> dict[str, Any]:
        return {
            "system_id": self.gw,
            "failsafe_policy": self.cfg.safety.failsafe_policy,
            "audit": self.audit.to_json() if self.audit else None,
            "fence": self.fence.to_json() if self.fence else None,
            "blocked": self.blocked,
            "gcs_id_conflicts": [f"{a[0]}:{a[1]}" for a in self.gcs_id_conflicts],
        }

    def summary(self) -> str:
        """One line for the status view."""
        parts = []
        if self.audit is None:
            parts.append("audit pending")
        else:
            parts.append(
                "audit ok"
                if self.audit.ok
                else "audit: " + ", ".join(f"{f.param}={f.value}" for f in self.audit.findings)
            )
        if self.fence is not None:
            parts.append(f"fence {self.fence.mode} " + ("ok" if self.fence.ok else "NOT ok"))
        if self.gcs_id_conflicts:
            parts.append(
                "OTHER GCS WITH OUR ID: "
                + ", ".join(f"{a[0]}:{a[1]}" for a in self.gcs_id_conflicts)
            )
        if self.blocked:
            parts.append(f"NOT FLOWN: {self.blocked}")
        texts = sorted(
            (
                (st, s)
                for s, v in self.fleet.registry.vehicles.items()
                for st in list(v.statustexts)[-2:]
            ),
            key=lambda x: x[0].t,
        )[-2:]
        if texts:
            parts.append("last texts: " + " | ".join(f"[{s}] {st.text}" for st, s in texts))
        return "preflight: " + "; ".join(parts)

    def metrics_lines(self) -> list[str]:
        gw = self.gw
        lines = ["# TYPE fgwp_failsafe_audit_ok gauge"]
        if self.audit is not None:
            lines.append(f'fgwp_failsafe_audit_ok{{system="{gw}"}} {int(self.audit.ok)}')
            lines.append("# TYPE fgwp_failsafe_finding gauge")
            for f in self.audit.findings:
                lines.append(
                    f'fgwp_failsafe_finding{{system="{gw}",param="{f.param}",'
                    f'blocking="{int(f.blocking)}"}} 1'
                )
        if self.fence is not None:
            lines += [
                "# TYPE fgwp_fence_ok gauge",
                f'fgwp_fence_ok{{system="{gw}",mode="{self.fence.mode}"}} {int(self.fence.ok)}',
                "# TYPE fgwp_fence_contains_venue gauge",
                f'fgwp_fence_contains_venue{{system="{gw}"}} {int(self.fence.contains_venue)}',
            ]
        lines += [
            "# TYPE fgwp_fgw_flight_blocked gauge",
            f'fgwp_fgw_flight_blocked{{system="{gw}"}} {int(bool(self.blocked))}',
            "# TYPE fgwp_gcs_id_conflicts gauge",
            f"fgwp_gcs_id_conflicts {len(self.gcs_id_conflicts)}",
        ]
        health = {
            "battery_pct": "fgwp_vehicle_battery_pct",
            "battery_v": "fgwp_vehicle_battery_volts",
            "gps_fix": "fgwp_vehicle_gps_fix",
            "satellites": "fgwp_vehicle_satellites",
        }
        vehicles = sorted(self.fleet.registry.vehicles.items())
        for attr, name in health.items():
            lines.append(f"# TYPE {name} gauge")
            lines += [
                f'{name}{{system="{s}"}} {getattr(v, attr)}'
                for s, v in vehicles
                if getattr(v, attr) is not None
            ]
        lines.append("# TYPE fgwp_vehicle_sensors_healthy gauge")
        lines += [
            f'fgwp_vehicle_sensors_healthy{{system="{s}"}} {int(bool(v.sensors_healthy))}'
            for s, v in vehicles
            if v.sensors_healthy is not None
        ]
        return lines


def health_text(v: VehicleSnapshot) -> str:
    """Battery, GPS and sensors in a few characters for the status view."""
    bat = "-" if v.battery_pct is None else f"{v.battery_pct:.0f}%"
    gps = (
        "-"
        if v.gps_fix is None
        else ("3D" if v.gps_fix >= GPS_FIX_3D else f"fix{v.gps_fix}")
        + (f"/{v.satellites}" if v.satellites is not None else "")
    )
    sen = "" if v.sensors_healthy is None or v.sensors_healthy else " SENSORS"
    return f"{bat} {gps}{sen}"
