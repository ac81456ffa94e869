"""Detours with several FGWs: when every order of the straight one-after-the-other flights breaks
the separation, each moving FGW may go round one waypoint (pure, no I/O).

The generalisation of :func:`~fgwp_mav.service.path.safe_path`: the FGWs fly one after the other
(as :func:`~fgwp_mav.service.multi_fgw.transition_for`), and while FGW k flies the others hold
(those already flown at their targets, the others where they started), so they are obstacles
like the FAPs. FGW k flies straight when that keeps ``d`` from every FAP and every other FGW;
otherwise one waypoint is tried on rings of radius d, 2d, 3d, 4d around the midpoint of its
segment, then around its start (eight directions each, clipped to the venue:
:func:`~fgwp_mav.service.path.detour_waypoints`). Every leg is a phase of its own, so the
power held is the exact per-phase level of :func:`~fgwp_mav.placement.transition.phase_level`
on every leg. A leg's clearance is the moving FGW's distance to the rectangle of every monotone
way along it (:func:`~fgwp_mav.placement.legs.leg_clearance_m`: PX4, ArduPilot and the sim fly a
leg that climbs on a curved way), from every FAP and every holding FGW. The first leg, from the
FGW's actual position, keeps ``d`` (a FAP already closer than ``d`` to the start: never closer
than it is, :func:`~fgwp_mav.service.path.first_leg_tolerance_m`, so an FGW inside the
separation can move away); a leg that starts at a waypoint keeps ``d`` from every way from
anywhere within ``clearance_m`` of the waypoint
(:func:`~fgwp_mav.placement.legs.leg_from_clearance_m`; the dispatcher passes its arrival
tolerance: the FGW turns for the next leg anywhere that close), the margin ``clearance_m`` at
the waypoint and none at the target, where the FGW stops (a target parked exactly ``d`` from a
FAP can be flown into round a waypoint). Holding the first leg to the tolerance as well would
keep an FGW that starts between ``d`` and ``d + clearance_m`` from a FAP from ever going round.
Among the safe waypoints of a phase
the lowest power wins (the level rounded up to ``level_step_db``, the radio's step: the power
the UAVs are really raised to), then the largest clearance, then the shorter way round; among
the orders, the lowest level.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..placement.transition import phase_level
from .multi_fgw import _MAX_ORDER_MOVERS, MOVE_EPS_M, MultiTransition, served_level_s
from .path import (
    detour_waypoints,
    first_leg_tolerance_m,
    leg_clearance_m,
    leg_from_clearance_m,
)

Vec3 = tuple[float, float, float]


def _rounded_db(level_s: float, step_db: float) -> float:
    """The level's power, rounded up to ``step_db`` (exact with ``step_db`` 0)."""
    if level_s <= 0:
        return -math.inf
    db = 20.0 * math.log10(level_s)
    return math.ceil(db / step_db - 1e-9) * step_db if step_db > 0 else db


def _route(
    cur: NDArray[np.float64],
    k: int,
    end: NDArray[np.float64],
    via: list[NDArray[np.float64]],
    P: NDArray[np.float64],
    a: NDArray[np.float64],
    d_m: float,
    clearance_m: float,
) -> tuple[float, float, float] | None:
    """FGW k from ``cur[k]`` through ``via`` to ``end`` (the others hold): (level, min FGW-FAP,
    min FGW-FGW), exact per leg; None when a leg comes too close (:func:`_legs_ok`). Only the
    moving FGW's own legs are held to the separation: an FGW that holds (often parked by the
    K-center exactly at the separation from a FAP) is not the flight's to keep clear, and
    counting it would refuse every route of the others."""
    level, min_fap, min_fgw = -math.inf, math.inf, math.inf
    here = cur.copy()
    others = np.delete(cur, k, axis=0)
    if not _legs_ok(cur[k], [*via, end], P, others, d_m, clearance_m):
        return None
    for w in [*via, end]:
        nxt = here.copy()
        nxt[k] = w
        ph = phase_level(here, nxt, np.ones(len(cur)), P, a, curved_legs=True)
        own_fap = leg_clearance_m(here[k], w, P).min() if len(P) else math.inf
        own_fgw = leg_clearance_m(here[k], w, others).min() if len(others) else math.inf
        level = max(level, ph.level_s)
        min_fap, min_fgw = min(min_fap, own_fap), min(min_fgw, own_fgw)
        here = nxt
    return level, min_fap, min_fgw


def _legs_ok(
    start: NDArray[np.float64],
    way: list[NDArray[np.float64]],
    P: NDArray[np.float64],
    others: NDArray[np.float64],
    d_m: float,
    clearance_m: float,
) -> bool:
    """The separation of a moving FGW's legs from ``start`` through ``way``, every other FGW
    holding: the first leg (from where the FGW really is, its rectangle,
    :func:`leg_clearance_m`) keeps ``d_m`` from every FGW and from every FAP, except that a FAP
    already within ``d_m`` of the start is only never come closer to
    (:func:`path.first_leg_tolerance_m`); a leg from a waypoint (turned for anywhere within
    ``clearance_m`` of it) keeps ``d_m`` from every way from there
    (:func:`leg_from_clearance_m`: ``clearance_m`` more at the waypoint, none at its end)."""
    tol = d_m * (1.0 - 1e-7)
    here = start
    for n, w in enumerate(way):
        if n == 0:
            if len(P) and np.any(
                leg_clearance_m(here, w, P) < first_leg_tolerance_m(here, P, d_m, 1e-7)
            ):
                return False
            if len(others) and leg_clearance_m(here, w, others).min() < tol:
                return False
        else:
            obstacles = np.vstack([P, others]) if len(others) else P
            if len(obstacles) and leg_from_clearance_m(here, w, obstacles, clearance_m).min() < tol:
                return False
        here = w
    return True


def _phase(
    cur: NDArray[np.float64],
    k: int,
    end: NDArray[np.float64],
    P: NDArray[np.float64],
    a: NDArray[np.float64],
    d_m: float,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
    clearance_m: float = 0.0,
    level_step_db: float = 0.0,
) -> tuple[list[Vec3], float, float, float] | None:
    """FGW k's way while the others hold: straight when safe, else the cheapest safe waypoint."""
    straight = _route(cur, k, end, [], P, a, d_m, clearance_m)
    if straight is not None:
        return ([], *straight)
    best: tuple[tuple[float, float, float], list[Vec3], tuple[float, float, float]] | None = None
    for w in detour_waypoints(cur[k], end, d_m, box_lo, box_hi):
        r = _route(cur, k, end, [w], P, a, d_m, clearance_m)  # its legs' check first, then levels
        if r is None:
            continue
        way = float(np.linalg.norm(w - cur[k]) + np.linalg.norm(end - w))
        key = (_rounded_db(r[0], level_step_db), -min(r[1], r[2]), way)
        if best is None or key < best[0]:
            best = (key, [tuple(float(x) for x in w)], r)  # type: ignore[list-item]
    if best is None:
        return None
    return (best[1], *best[2])


def detour_transition(
    start_m: ArrayLike,
    end_m: ArrayLike,
    fap_m: ArrayLike,
    radius_per_s_m: ArrayLike,
    min_separation_m: float,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
    *,
    clearance_m: float = 0.0,
    level_step_db: float = 0.0,
) -> MultiTransition | None:
    """The cheapest one-after-the-other flight from ``start_m`` to ``end_m`` in which every
    moving FGW flies straight or round one waypoint, keeping ``min_separation_m`` from every FAP
    and every other FGW on every leg (a leg from a waypoint from anywhere within ``clearance_m``
    of it; a FAP already closer to the start: never closer); None when no
    order has one. ``level_step_db``: see the module docstring. The transition's ``waypoints``
    are those of each FGW index that goes round (before its target)."""
    X0 = np.asarray(start_m, float).reshape(-1, 3)
    X1 = np.asarray(end_m, float).reshape(-1, 3)
    P = np.asarray(fap_m, float).reshape(-1, 3)
    a = np.asarray(radius_per_s_m, float)
    movers = [k for k in range(len(X0)) if float(np.linalg.norm(X1[k] - X0[k])) > MOVE_EPS_M]
    orders = (
        list(itertools.permutations(movers))
        if len(movers) <= _MAX_ORDER_MOVERS
        else [tuple(movers)]
    )
    best: MultiTransition | None = None
    for order in orders:
        cur, level, min_fap, min_fgw = X0.copy(), served_level_s(X0, P, a), math.inf, math.inf
        ways: dict[int, list[Vec3]] = {}
        for k in order:
            ph = _phase(
                cur, k, X1[k], P, a, min_separation_m, box_lo, box_hi, clearance_m, level_step_db
            )
            if ph is None:
                break
            via, lev, mf, mg = ph
            if via:
                ways[k] = via
            level, min_fap, min_fgw = max(level, lev), min(min_fap, mf), min(min_fgw, mg)
            cur = cur.copy()
            cur[k] = X1[k]
        else:
            level = max(level, served_level_s(X1, P, a))
            if best is None or level < best.level_s - 1e-12:
                best = MultiTransition(
                    tuple((k,) for k in order), level, min_fap, min_fgw, True, ways
                )
    return best
