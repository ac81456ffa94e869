"""FAP selection over the snapshot's columns: the planner's rules (:func:`planner.select_fap`) for
every FAP at once. Pure (no I/O).

At 1 000 FAPs, running the rules one FAP after the other took about 1.5 ms a plan, half of it
building the frozen :class:`PlannedFap` values. Here the numbers every rule reads (ages, positions,
the last accepted fixes) become numpy columns and the gates are checked on them together; a FAP
that passes every gate with room to spare is planned straight from the columns. Every other FAP
(left out, or on the edge of a gate, or with a value the columns cannot hold: None, NaN, a
missing vehicle) goes through :func:`planner.select_fap` itself, so the reasons and their
wording are the rule's own, and the result is exactly :func:`select_faps_one_by_one`'s (a
property test compares them on random snapshots).

The columns are built only for what can pass; a FAP is planned from them when:

* it is heard, alive, armed, not landed, with a position and a demand (read from the snapshot);
* its position is no older than ``position_stale_s`` and every coordinate is finite;
* its distance from the venue (the same floating-point operations as
  :func:`planner.distance_from_venue_m`) is at most ``max_distance_from_venue_m``, and its
  target's too when the target is used (a target as fresh as the position);
* its jump from the last accepted fix is below ``max_speed_m_s`` x the time between + the slack,
  by more than :data:`JUMP_EDGE_M` (``math.dist`` and numpy may differ in the last bit);
* its demand is fresh, or stale with ``stale_demand = "last"`` and an age in (0,
  ``stale_demand_max_s``].
"""

from __future__ import annotations

import math
from itertools import chain

import numpy as np

from fleet.registry import VehicleSnapshot

from .config import ServiceConfig
from .planner import JUMP_SLACK_M, Fix, PlannedFap, fap_ids, select_fap

JUMP_EDGE_M = 1e-6  # a jump this close to its limit is decided by the rule itself (math.dist)

# a PlannedFap is built field by field (object.__new__, then its __dict__), not through the frozen
# dataclass's __init__ (one object.__setattr__ per field, half the selection's time at 1 000 FAPs):
# the same value (eq, hash, repr), as long as the class has no __post_init__ and no __slots__
_DIRECT = not hasattr(PlannedFap, "__post_init__") and "__slots__" not in vars(PlannedFap)
_new = object.__new__


def venue_distance_m(cfg: ServiceConfig, xyz: np.ndarray) -> np.ndarray:
    """:func:`planner.distance_from_venue_m` of each row of ``xyz`` (n x 3), the same operations."""
    lo, hi = np.asarray(cfg.venue.min, float), np.asarray(cfg.venue.max, float)
    d = np.where(xyz < lo, lo - xyz, np.where(xyz > hi, xyz - hi, 0.0))
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return np.sqrt(x * x + y * y + z * z)


def _clear(
    cfg: ServiceConfig, cand: list[VehicleSnapshot], fixes: list[Fix | None], now_s: float | None
) -> np.ndarray:
    """Which of ``cand`` (heard, alive, armed, not landed, with a position and a demand) pass
    every gate with room to spare (see the module docstring)."""
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf: NaN, left to the rules
        return _clear_columns(cfg, cand, fixes, now_s)


def _clear_columns(
    cfg: ServiceConfig, cand: list[VehicleSnapshot], fixes: list[Fix | None], now_s: float | None
) -> np.ndarray:
    f, p = cfg.fleet, cfg.planner
    n = len(cand)
    nan = math.nan
    pos = np.fromiter(chain.from_iterable([v.position_enu_m for v in cand]), np.float64, 3 * n)  # type: ignore[misc]
    pos = pos.reshape(n, 3)
    age = np.fromiter((v.position_age_s for v in cand), np.float64, n)
    ok = (age <= f.position_stale_s) & np.isfinite(pos).all(axis=1)
    ok &= venue_distance_m(cfg, pos) <= p.max_distance_from_venue_m
    t_age = np.fromiter(
        (
            v.target_age_s if v.target_enu_m is not None and v.target_age_s is not None else nan
            for v in cand
        ),
        np.float64,
        n,
    )
    use_target = t_age <= f.position_stale_s
    if use_target.any():
        idx = np.flatnonzero(use_target).tolist()
        tgt = np.fromiter(
            chain.from_iterable([cand[i].target_enu_m for i in idx]),  # type: ignore[misc]
            np.float64,
            3 * len(idx),
        )
        tgt = tgt.reshape(-1, 3)
        ok[idx] &= np.isfinite(tgt).all(axis=1) & (
            venue_distance_m(cfg, tgt) <= p.max_distance_from_venue_m
        )
    if now_s is not None:
        has_fix = np.fromiter((x is not None for x in fixes), bool, n)
        if has_fix.any():
            idx = np.flatnonzero(has_fix).tolist()
            prev = np.fromiter(
                chain.from_iterable([fixes[i].position_enu_m for i in idx]),  # type: ignore[union-attr]
                np.float64,
                3 * len(idx),
            ).reshape(-1, 3)
            prev_at = np.fromiter((fixes[i].at_s for i in idx), np.float64, len(idx))  # type: ignore[union-attr]
            d = pos[idx] - prev
            jump = np.sqrt((d * d).sum(axis=1))
            dt = np.maximum((now_s - age[idx]) - prev_at, 0.0)
            limit = p.max_speed_m_s * dt + JUMP_SLACK_M
            ok[idx] &= jump < limit - JUMP_EDGE_M
    if any(v.demand_stale for v in cand):
        stale = np.fromiter((bool(v.demand_stale) for v in cand), bool, n)
        if p.stale_demand == "exclude":
            ok &= ~stale
        else:
            d_age = np.fromiter(
                (nan if v.demand_age_s is None else v.demand_age_s for v in cand), np.float64, n
            )
            ok &= ~stale | ((d_age != 0.0) & (d_age <= p.stale_demand_max_s))
    return ok


def select_faps_columns(
    cfg: ServiceConfig,
    snapshot: dict[int, VehicleSnapshot],
    fixes: dict[int, Fix] | None = None,
    now_s: float | None = None,
) -> tuple[list[PlannedFap], dict[int, str]]:
    """:func:`planner.select_faps`: the FAPs to plan for and every one left out with the reason,
    the gates checked over the columns (see the module docstring)."""
    stale_s = cfg.fleet.position_stale_s
    fixes = fixes or {}
    ids = fap_ids(cfg, snapshot)
    vs = [snapshot.get(s) for s in ids]
    basic = [
        v is not None
        and bool(v.alive and v.armed and not v.landed)
        and v.position_enu_m is not None
        and v.position_age_s is not None
        and v.demand_mbps is not None
        for v in vs
    ]
    at = [i for i, b in enumerate(basic) if b]
    cand: list[VehicleSnapshot] = [vs[i] for i in at]  # type: ignore[misc]
    ok: list[bool] = []
    if cand:
        try:
            ok = _clear(cfg, cand, [fixes.get(ids[i]) for i in at], now_s).tolist()
        except (TypeError, ValueError, OverflowError):  # a value no column holds: the rules decide
            ok = [False] * len(at)
    if len(at) == len(ids) and all(ok):  # the usual plan: every FAP planned from the columns
        return [_from_columns(sid, v, stale_s) for sid, v in zip(ids, cand, strict=True)], {}
    clear = [False] * len(ids)
    for i, c in zip(at, ok, strict=True):
        clear[i] = c
    faps: list[PlannedFap] = []
    excluded: dict[int, str] = {}
    for sid, v, c in zip(ids, vs, clear, strict=True):
        if c:
            faps.append(_from_columns(sid, v, stale_s))  # type: ignore[arg-type]
            continue
        r = select_fap(cfg, sid, v, fixes.get(sid), now_s)
        if isinstance(r, str):
            excluded[sid] = r
        else:
            faps.append(r)
    return faps, excluded


def _from_columns(sid: int, v: VehicleSnapshot, stale_s: float) -> PlannedFap:
    """The PlannedFap :func:`planner.select_fap` makes of a FAP that passed every gate."""
    tgt, t_age = v.target_enu_m, v.target_age_s
    use_target = tgt is not None and t_age is not None and t_age <= stale_s
    if not _DIRECT:
        return PlannedFap(
            sid,
            tuple(tgt if use_target else v.position_enu_m),  # type: ignore[arg-type]
            use_target,
            float(v.demand_mbps),  # type: ignore[arg-type]
            v.demand_age_s,
            v.demand_stale,
        )
    f = _new(PlannedFap)
    f.__dict__.update(
        system_id=sid,
        position_enu_m=tuple(tgt if use_target else v.position_enu_m),  # type: ignore[arg-type]
        from_target=use_target,
        demand_mbps=float(v.demand_mbps),  # type: ignore[arg-type]
        demand_age_s=v.demand_age_s,
        stale_demand=v.demand_stale,
        mcs_demand_mbps=None,
    )
    return f


def select_faps_one_by_one(
    cfg: ServiceConfig,
    snapshot: dict[int, VehicleSnapshot],
    fixes: dict[int, Fix] | None = None,
    now_s: float | None = None,
) -> tuple[list[PlannedFap], dict[int, str]]:
    """The rules one FAP after the other (:func:`planner.select_fap` for each): what
    :func:`select_faps_columns` must give, and ``bench-service``'s baseline."""
    fixes = fixes or {}
    faps: list[PlannedFap] = []
    excluded: dict[int, str] = {}
    for sid in fap_ids(cfg, snapshot):
        r = select_fap(cfg, sid, snapshot.get(sid), fixes.get(sid), now_s)
        if isinstance(r, str):
            excluded[sid] = r
        else:
            faps.append(r)
    return faps, excluded
