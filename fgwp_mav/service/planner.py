"""The planner: a fleet snapshot in, a Scenario for the placement core, a Plan out. Pure (no I/O).

Which FAPs are planned for:

* the configured ``access_points`` (or, with ``"auto"``, every autopilot heard except the gateway
  that reports a demand);
* alive (heartbeat within the timeout), armed and not landed (EXTENDED_SYS_STATE), and with a
  position younger than ``position_stale_s``;
  the FAP's own target (POSITION_TARGET_GLOBAL_INT: where its placement algorithm is sending it)
  is used when it is as fresh, else its position;
* plausible: its position within ``max_distance_from_venue_m`` of the venue box, and no faster
  than ``max_speed_m_s`` from its previous accepted fix (:class:`Fix`, kept by the caller and
  passed in: the planner stays pure);
* with a demand: a fresh one, or, with ``stale_demand = "last"``, the last one heard for up to
  ``stale_demand_max_s`` (then the FAP is left out); with ``"exclude"`` a stale demand leaves it
  out at once. A zero demand keeps the FAP's link at the lowest MCS.

Everything left out is listed with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic
from fleet.registry import VehicleSnapshot

from ..fap_columns import scenario_from_columns
from ..placement import solve
from ..scenario import Placement, PlacementStatus, Scenario
from .config import ServiceConfig

ZERO_DEMAND_BPS = 1.0  # a FAP with no traffic still keeps its link, at MCS 0
JUMP_SLACK_M = 2.0  # GPS noise a jump may add beyond max_speed_m_s x the time between fixes


@dataclass(frozen=True)
class Fix:
    """A FAP position that passed the plausibility gates, and when it was received (the caller's
    clock, seconds): the reference of the next jump check."""

    position_enu_m: tuple[float, float, float]
    at_s: float


def distance_from_venue_m(cfg: ServiceConfig, position_enu_m: tuple[float, float, float]) -> float:
    """Euclidean distance from the venue box (0 inside it)."""
    (lx, ly, lz), (hx, hy, hz) = cfg.venue.min, cfg.venue.max
    x, y, z = position_enu_m
    dx = lx - x if x < lx else x - hx if x > hx else 0.0  # unrolled: once per FAP per plan
    dy = ly - y if y < ly else y - hy if y > hy else 0.0
    dz = lz - z if z < lz else z - hz if z > hz else 0.0
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def implausible_position(
    cfg: ServiceConfig,
    position_enu_m: tuple[float, float, float],
    at_s: float | None,
    previous: Fix | None,
) -> str | None:
    """Why a FAP's position cannot be believed (None: plausible): farther than
    ``max_distance_from_venue_m`` from the venue, or a jump from ``previous`` faster than
    ``max_speed_m_s`` (plus :data:`JUMP_SLACK_M`)."""
    p = cfg.planner
    far = distance_from_venue_m(cfg, position_enu_m)
    if far > p.max_distance_from_venue_m:
        return (
            f"implausible position: {far:.0f} m from the venue "
            f"(max_distance_from_venue_m {p.max_distance_from_venue_m:g})"
        )
    if previous is not None and at_s is not None:
        jump = math.dist(position_enu_m, previous.position_enu_m)
        dt = max(at_s - previous.at_s, 0.0)
        if jump > p.max_speed_m_s * dt + JUMP_SLACK_M:
            return (
                f"implausible jump: {jump:.1f} m in {dt:.2f} s from the last accepted fix "
                f"(max_speed_m_s {p.max_speed_m_s:g})"
            )
    return None


def next_fixes(
    fixes: dict[int, Fix], p: Plan, snapshot: dict[int, VehicleSnapshot], now_s: float
) -> dict[int, Fix]:
    """The fixes after plan ``p``: each planned FAP's reported position becomes its reference."""
    out = dict(fixes)
    for f in p.faps:
        v = snapshot.get(f.system_id)
        if v is not None and v.position_enu_m is not None and v.position_age_s is not None:
            out[f.system_id] = Fix(tuple(v.position_enu_m), now_s - v.position_age_s)  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class PlannedFap:
    system_id: int
    position_enu_m: tuple[float, float, float]
    from_target: bool
    demand_mbps: float
    demand_age_s: float | None
    stale_demand: bool
    mcs_demand_mbps: float | None = (
        None  # the demand the MCS choice uses (calm.hold_mcs); None: demand_mbps
    )


@dataclass(frozen=True)
class Plan:
    """What to dispatch, and why."""

    faps: list[PlannedFap]
    excluded: dict[int, str]  # system id -> reason
    placement: Placement | None  # None: nothing to plan for
    fgw_target_enu_m: tuple[float, float, float] | None
    fgw_target_geo: GeoPoint | None
    tx_power_dbm: float | None  # what to dispatch (rounded up to the radio's step)
    solve_time_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    # one target per FGW, in ``cfg.fleet.gateways`` order (the first is ``fgw_target_enu_m``)
    fgw_targets_enu_m: list[tuple[float, float, float]] = field(default_factory=list)
    fgw_targets_geo: list[GeoPoint] = field(default_factory=list)

    @property
    def status(self) -> str:
        return self.placement.status.value if self.placement else "no_faps"


def fap_ids(cfg: ServiceConfig, snapshot: dict[int, VehicleSnapshot]) -> list[int]:
    ap = cfg.fleet.access_points
    if ap == "auto":
        gws = cfg.fleet.gateways
        return sorted(s for s, v in snapshot.items() if s not in gws and v.demand_mbps is not None)
    return list(ap)


def select_faps(
    cfg: ServiceConfig,
    snapshot: dict[int, VehicleSnapshot],
    fixes: dict[int, Fix] | None = None,
    now_s: float | None = None,
) -> tuple[list[PlannedFap], dict[int, str]]:
    """The FAPs to plan for, and every one left out with the reason. ``fixes`` and ``now_s``
    (the clock the fixes are on) enable the jump gate; without them only the distance gate applies.
    The rules are :func:`select_fap`'s, checked over the snapshot's columns at once
    (:func:`fgwp_mav.service.fap_select.select_faps_columns`: the same result)."""
    from .fap_select import select_faps_columns

    return select_faps_columns(cfg, snapshot, fixes, now_s)


def select_fap(
    cfg: ServiceConfig,
    sid: int,
    v: VehicleSnapshot | None,
    fix: Fix | None,
    now_s: float | None,
) -> PlannedFap | str:
    """FAP ``sid`` (``v``: its snapshot, ``fix``: its last accepted fix) through every selection
    rule of :func:`select_faps`, in order: planned, or the reason it is left out."""
    f, p = cfg.fleet, cfg.planner
    if v is None:
        return "never heard"
    if not v.alive:
        return "lost (no heartbeat)"
    if not v.armed or v.landed:  # on the ground: nothing to serve from there
        return "disarmed" if not v.armed else "landed"
    if (
        v.position_enu_m is None
        or v.position_age_s is None
        or v.position_age_s > f.position_stale_s
    ):
        return "no fresh position"
    use_target = (
        v.target_enu_m is not None
        and v.target_age_s is not None
        and v.target_age_s <= f.position_stale_s
    )
    pos = v.target_enu_m if use_target else v.position_enu_m
    at_s = None if now_s is None else now_s - v.position_age_s
    why = implausible_position(cfg, tuple(v.position_enu_m), at_s, fix)  # type: ignore[arg-type]
    if why is None and use_target:
        why = implausible_position(cfg, tuple(pos), None, None)  # type: ignore[arg-type]
        why = why and "target: " + why
    if why is not None:
        return why
    if v.demand_mbps is None:
        return "no demand report"
    stale = v.demand_stale
    if stale and (
        p.stale_demand == "exclude" or (v.demand_age_s or math.inf) > p.stale_demand_max_s
    ):
        return f"demand stale ({v.demand_age_s:.1f} s old)"
    return PlannedFap(sid, tuple(pos), use_target, float(v.demand_mbps), v.demand_age_s, stale)  # type: ignore[arg-type]


def reason_class(why: str) -> str:
    """A reason a FAP is left out, without its numbers (a metric's label): ``"implausible
    position: 4975 m from the venue (...)"`` -> ``"implausible position"``, ``"demand stale (6.2 s
    old)"`` -> ``"demand stale"``, ``"target: implausible jump: ..."`` -> ``"target: implausible
    jump"``."""
    out = []
    for part in why.split(": "):
        part = part.split(" (")[0].strip()
        if not part or part[0].isdigit() or part[0] == "-":
            break
        out.append(part)
    return ": ".join(out) or why


def scenario_for(cfg: ServiceConfig, faps: list[PlannedFap]) -> Scenario:
    """The Scenario for these FAPs. Their values are checked as columns, not one pydantic model
    per FAP (:func:`fgwp_mav.fap_columns.scenario_from_columns`: the same Scenario, and the
    model's own ValidationError on bad data)."""
    r = cfg.radio
    head = {
        "venue": {"min": cfg.venue.min, "max": cfg.venue.max},
        "radio": {
            "frequency_hz": r.frequency_hz,
            "noise_dbm": r.noise_dbm,
            "p_min_dbm": r.p_min_dbm,
            "p_max_dbm": r.p_max_dbm,
            "tx_power_step_db": r.tx_power_step_db,
            "mcs_table": r.mcs_table,
        },
        "min_separation_m": cfg.planner.min_separation_m,
        "snr_margin_db": r.snr_margin_db,
        "gateways": len(cfg.fleet.gateways),
    }
    return scenario_from_columns(
        head,
        [f"fap{x.system_id}" for x in faps],
        [x.position_enu_m for x in faps],
        [max((x.mcs_demand_mbps or x.demand_mbps) * 1e6, ZERO_DEMAND_BPS) for x in faps],
    )


def origin_of(cfg: ServiceConfig) -> GeoPoint:
    o = cfg.venue.origin
    return GeoPoint(o.lat, o.lon, o.alt)


def plan(
    cfg: ServiceConfig,
    snapshot: dict[int, VehicleSnapshot],
    previous: Plan | None = None,
    method: str = "exact",
    fixes: dict[int, Fix] | None = None,
    now_s: float | None = None,
) -> Plan:
    """The F-GWP plan for this snapshot (exact solver; replay may ask for another ``method``).
    Infeasible: ``p_max`` and the position with the smallest shortfall, the under-served FAPs in
    ``placement.underserved``. ``previous``: the last plan, for the MCS hysteresis
    (:func:`calm.hold_mcs`). ``fixes`` and ``now_s``: see :func:`select_faps`."""
    from .calm import hold_mcs

    faps, excluded = select_faps(cfg, snapshot, fixes, now_s)
    if not faps:
        return Plan([], excluded, None, None, None, None, notes=["no FAP to plan for"])
    faps, held = hold_mcs(cfg, faps, previous)
    placement = solve(scenario_for(cfg, faps), method=method)  # type: ignore[arg-type]
    notes = list(placement.warnings) + held
    if placement.status is PlacementStatus.DEMAND_EXCEEDS_CAPACITY:
        notes.append("demand exceeds capacity: " + ", ".join(placement.over_capacity))
    if placement.status is PlacementStatus.INFEASIBLE:
        notes.append("infeasible even at p_max; under-served: " + ", ".join(placement.underserved))
    # the Placement's points are validated 3-tuples: tuple() keeps their three floats
    targets = [
        cast(tuple[float, float, float], tuple(float(x) for x in q))
        for q in (placement.positions or [placement.position])
    ]
    geos = [enu_to_geodetic(EnuPoint(*q), origin_of(cfg)) for q in targets]
    return Plan(
        faps,
        excluded,
        placement,
        targets[0],
        geos[0],
        float(placement.dispatch_tx_power_dbm),  # type: ignore[arg-type]
        placement.diagnostics.solve_time_s,
        notes,
        targets,
        geos,
    )


def significant_change(
    cfg: ServiceConfig,
    last: Plan | None,
    snapshot: dict[int, VehicleSnapshot],
    fixes: dict[int, Fix] | None = None,
    now_s: float | None = None,
) -> str | None:
    """A reason to plan at once (before the period): the set of FAPs changed, a demand moved by
    more than ``demand_change_ratio``, a FAP target moved by more than ``target_move_m``."""
    if last is None:
        return "first plan"
    faps, excluded = select_faps(cfg, snapshot, fixes, now_s)
    if {f.system_id for f in faps} != {f.system_id for f in last.faps}:
        return "FAP set changed"
    old = {f.system_id: f for f in last.faps}
    for f in faps:
        o = old[f.system_id]
        if abs(f.demand_mbps - o.demand_mbps) > cfg.planner.demand_change_ratio * max(
            o.demand_mbps, 1e-9
        ):
            return f"demand of {f.system_id} changed"
        if math.dist(f.position_enu_m, o.position_enu_m) > cfg.planner.target_move_m:
            return f"FAP {f.system_id} moved"
    return None
