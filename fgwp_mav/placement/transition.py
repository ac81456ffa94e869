"""The power that keeps every FAP served while several FGWs fly to their new positions.

Pure functions, no I/O. FGW k flies in a straight line from ``start_m[k]`` to ``end_m[k]`` at
``speed_m_s[k]`` and then holds; FAP i is served by its nearest FGW, so at instant ``t`` it
needs the level ``g_i(t) = min_k |x_k(t) - p_i| / a_i`` (power ``20 log10`` of it, with
``a_i = 10 ** ((K_dB - SNR_i) / 20)`` as everywhere in the placement core). The power to hold
during the transition is ``20 log10 max_t max_i g_i(t)``.

With one FGW, ``|x(t) - p_i|`` is convex along a straight path and the worst instant is an
end point. With several it is not: a FAP may change FGW mid-way, and the minimum of convex
functions can peak inside the flight (two FGWs leaving a FAP in opposite directions). The
computation is exact all the same: time is split at the instants where an FGW arrives (the
paths are straight between them, so every squared distance ``q_ik(t)`` is one quadratic per
piece) and, per FAP, at every instant where two FGWs are equally far (``q_ik(t) = q_il(t)``:
a quadratic equation, at most two roots per pair and piece). Between two such instants the
nearest FGW does not change, so ``g_i`` is one convex function there and its maximum is at an
end of the sub-piece: the maximum over the transition is the maximum over that finite set of
instants, evaluated exactly.

:func:`plan_transition` compares moving the FGWs together with moving them one after the other
(every order), keeps the plans whose paths keep the separation (FGW-FAP and FGW-FGW, exact
minima of the same piecewise quadratics) and returns the cheapest.

**Separation on a leg that climbs.** PX4, ArduPilot and the sim limit the horizontal and the
vertical motion apart, so a leg that climbs (or descends) while it moves horizontally is curved,
somewhere in the rectangle of its horizontal segment and its vertical interval
(:mod:`.legs`). Its FGW-FAP distance is then the distance to that rectangle
(:func:`~.legs.leg_clearance_m`), and its distance to another FGW, holding or moving in the same
phase, the distance between the two rectangles (:func:`~.legs.legs_clearance_m`: whatever the
speeds and the curves; with one FGW moving at a time, as the service flies, the other is a
point). Level and vertical legs are straight and keep the exact figures above. The rectangles
are used with ``curved_legs`` (:func:`phase_level`, :func:`plan_transition`), as the service
judges every flight; without it the figures are those of straight flights at the given speeds.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .legs import leg_clearance_m, legs_clearance_m

_MAX_ORDERS_K = 5  # beyond this many moving FGWs only "together" and the given order are tried


@dataclass(frozen=True)
class PhaseLevel:
    """One phase (a group of FGWs flying together while the others hold)."""

    level_s: float  # max over the phase of max_i min_k |x_k - p_i| / a_i
    worst_time_s: float  # an instant (from the phase's start) where it is reached
    worst_fap: int
    duration_s: float
    min_fgw_fap_m: float  # the closest FGW-FAP distance (curved_legs: a climbing leg's rectangle)
    min_fgw_fgw_m: float  # the closest FGW-FGW distance (curved_legs: the legs' rectangles)


@dataclass(frozen=True)
class TransitionPlan:
    """How to fly from the old FGW positions to the new ones, and the power to hold meanwhile.

    ``phases`` are groups of FGW indices flown together, one group after the other:
    ``((0, 1),)`` is "together", ``((1,), (0,))`` "FGW 1, then FGW 0". ``power_dbm`` is the
    common power that keeps every FAP served at every instant of the plan (hold it until the
    last FGW has arrived); ``duration_s`` the time the plan takes.
    """

    phases: tuple[tuple[int, ...], ...]
    level_s: float
    power_dbm: float
    duration_s: float
    worst_phase: int
    worst_time_s: float
    worst_fap: int
    min_fgw_fap_m: float
    min_fgw_fgw_m: float
    separation_ok: bool

    @property
    def together(self) -> bool:
        return len(self.phases) <= 1


def _roots_in(
    A: NDArray[np.float64], B: NDArray[np.float64], C: NDArray[np.float64], ta: float, tb: float
) -> NDArray[np.float64]:
    """Real roots of ``A t^2 + B t + C`` in ``(ta, tb)``, shape (..., 2), nan elsewhere."""
    with np.errstate(all="ignore"):
        scale = np.maximum(
            np.maximum(np.abs(A) * max(tb, 1.0) ** 2, np.abs(B) * max(tb, 1.0)), np.abs(C)
        )
        quad = np.abs(A) * max(tb, 1.0) ** 2 > 1e-13 * np.maximum(scale, 1e-300)
        disc = B * B - 4.0 * A * C
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        qq = -0.5 * (B + np.copysign(sq, B))
        r1 = np.where(quad, qq / A, np.where(np.abs(B) > 0, -C / B, np.nan))
        r2 = np.where(quad, C / qq, np.nan)
        r = np.stack([r1, r2], axis=-1)
    return np.where((r > ta) & (r < tb), r, np.nan)


def phase_level(
    start_m: NDArray[np.float64],
    end_m: NDArray[np.float64],
    speed_m_s: NDArray[np.float64],
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
    *,
    curved_legs: bool = False,
) -> PhaseLevel:
    """The exact worst level while every FGW flies from ``start_m[k]`` to ``end_m[k]`` at
    ``speed_m_s[k]`` (all leaving at once; an FGW with ``start == end`` holds), with the exact
    minimum FGW-FAP and FGW-FGW distances on the way (see the module docstring). With
    ``curved_legs`` (how the service judges a flight: PX4, ArduPilot and the sim do not fly a
    climbing leg straight) a leg that climbs while it moves horizontally is held to its
    rectangle instead, its figures lower bounds of every monotone way's (the module docstring);
    level and vertical legs keep the exact figures."""
    X0 = np.asarray(start_m, dtype=float).reshape(-1, 3)
    X1 = np.asarray(end_m, dtype=float).reshape(-1, 3)
    v = np.broadcast_to(np.asarray(speed_m_s, dtype=float), (len(X0),))
    P = np.asarray(points_m, dtype=float).reshape(-1, 3)
    a = np.asarray(radius_per_s_m, dtype=float)
    if (v <= 0).any():
        raise ValueError("every FGW speed must be positive (m/s)")
    k = len(X0)
    length = np.sqrt(((X1 - X0) ** 2).sum(-1))
    T = length / v
    u = np.where(
        length[:, None] > 0,
        (X1 - X0) / np.where(length > 0, length, 1.0)[:, None] * v[:, None],
        0.0,
    )
    breaks = np.unique(np.concatenate([[0.0], T]))
    duration = float(T.max()) if k else 0.0
    pairs = list(itertools.combinations(range(k), 2))
    best_s, best_t, best_i = -math.inf, 0.0, -1
    min_fap = math.inf
    min_fgw = math.inf
    pieces = [(float(ta), float(tb)) for ta, tb in itertools.pairwise(breaks)] or [(0.0, 0.0)]
    for ta, tb in pieces:
        moving = T >= tb - 1e-15 * max(tb, 1.0) if tb > 0 else np.zeros(k, dtype=bool)
        moving &= T > 0
        # on this piece x_k(t) = base_k + vel_k t
        base = np.where(moving[:, None], X0, np.where((T <= ta)[:, None], X1, X0))
        vel = np.where(moving[:, None], u, 0.0)
        E = base[None, :, :] - P[:, None, :]  # (n, k, 3)
        c2 = (vel * vel).sum(-1)  # (k,)
        c1 = 2.0 * (E * vel[None]).sum(-1)  # (n, k)
        c0 = (E * E).sum(-1)
        cand = [np.full((len(P), 1), ta), np.full((len(P), 1), tb)]
        for kk, ll in pairs:
            cand.append(
                _roots_in(
                    np.full(len(P), c2[kk] - c2[ll]),
                    c1[:, kk] - c1[:, ll],
                    c0[:, kk] - c0[:, ll],
                    ta,
                    tb,
                )
            )
        tc = np.concatenate(cand, axis=1)  # (n, m) candidate instants per FAP
        q = (
            c2[None, None, :] * tc[:, :, None] ** 2
            + c1[:, None, :] * tc[:, :, None]
            + c0[:, None, :]
        )
        g = np.sqrt(np.maximum(q.min(axis=2), 0.0)) / a[:, None]  # (n, m)
        g = np.where(np.isnan(tc), -np.inf, g)
        flat = int(np.argmax(g))
        i, j = divmod(flat, g.shape[1])
        if g[i, j] > best_s:
            best_s, best_t, best_i = float(g[i, j]), float(tc[i, j]), int(i)
        # separation: the squared distance is a convex quadratic on the piece
        with np.errstate(all="ignore"):
            tv = np.clip(np.where(c2[None, :] > 0, -c1 / (2.0 * c2[None, :]), ta), ta, tb)
        qmin = c2[None, :] * tv**2 + c1 * tv + c0
        min_fap = min(min_fap, float(np.sqrt(max(qmin.min(), 0.0)))) if qmin.size else min_fap
        for kk, ll in pairs:
            e = base[kk] - base[ll]
            w = vel[kk] - vel[ll]
            ww = float(w @ w)
            t_star = float(np.clip(-(e @ w) / ww, ta, tb)) if ww > 0 else ta
            r = e + w * t_star
            min_fgw = min(min_fgw, float(np.sqrt(r @ r)))
    # legs that climb while they move horizontally are curved: their rectangles
    climbs = ((X1 - X0)[:, :2] != 0).any(axis=1) & ((X1 - X0)[:, 2] != 0) & curved_legs
    for c in np.nonzero(climbs)[0].tolist() if len(P) else []:
        min_fap = min(min_fap, float(leg_clearance_m(X0[c], X1[c], P).min()))
    for kk, ll in pairs:
        if climbs[kk] or climbs[ll]:
            min_fgw = min(min_fgw, legs_clearance_m(X0[kk], X1[kk], X0[ll], X1[ll]))
    return PhaseLevel(best_s, best_t, best_i, duration, min_fap, min_fgw)


def transition_power_dbm(
    start_m: NDArray[np.float64],
    end_m: NDArray[np.float64],
    speed_m_s: NDArray[np.float64],
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
) -> float:
    """The power that keeps every FAP served while all FGWs fly together (see the module)."""
    s = phase_level(start_m, end_m, speed_m_s, points_m, radius_per_s_m).level_s
    return 20.0 * math.log10(s) if s > 0 else -math.inf


def _evaluate(phases, X0, X1, v, P, a, d, curved_legs=False) -> TransitionPlan:
    cur = X0.copy()
    level, worst_phase, worst_t, worst_i = -math.inf, 0, 0.0, -1
    elapsed = 0.0
    min_fap = min_fgw = math.inf
    for n_phase, group in enumerate(phases):
        nxt = cur.copy()
        nxt[list(group)] = X1[list(group)]
        ph = phase_level(cur, nxt, v, P, a, curved_legs=curved_legs)
        if ph.level_s > level:
            level, worst_phase, worst_t, worst_i = (
                ph.level_s,
                n_phase,
                elapsed + ph.worst_time_s,
                ph.worst_fap,
            )
        elapsed += ph.duration_s
        min_fap, min_fgw = min(min_fap, ph.min_fgw_fap_m), min(min_fgw, ph.min_fgw_fgw_m)
        cur = nxt
    tol = d * (1.0 - 1e-7)
    return TransitionPlan(
        phases=tuple(tuple(g) for g in phases),
        level_s=level,
        power_dbm=20.0 * math.log10(level) if level > 0 else -math.inf,
        duration_s=elapsed,
        worst_phase=worst_phase,
        worst_time_s=worst_t,
        worst_fap=worst_i,
        min_fgw_fap_m=min_fap,
        min_fgw_fgw_m=min_fgw,
        separation_ok=bool(min_fap >= tol and min_fgw >= tol),
    )


def plan_transition(
    start_m: NDArray[np.float64],
    end_m: NDArray[np.float64],
    speed_m_s: NDArray[np.float64] | float,
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
    min_separation_m: float,
    *,
    curved_legs: bool = False,
) -> TransitionPlan:
    """The cheapest way to fly the FGWs to ``end_m``: together, or one after the other.

    Every plan's power is exact (:func:`phase_level`). Plans whose paths break the separation
    (an FGW within ``min_separation_m`` of a FAP or of another FGW at some instant) are kept
    only when no plan keeps it (then ``separation_ok`` is False and the caller must not fly
    it). Among the rest the lowest power wins; on a tie (1e-9 dB) the shorter plan. With more
    than five moving FGWs only "together" and the index order are compared. ``curved_legs``:
    the separation of a climbing leg judged on its rectangle (:func:`phase_level`), as PX4,
    ArduPilot and the sim fly it.
    """
    X0 = np.asarray(start_m, dtype=float).reshape(-1, 3)
    X1 = np.asarray(end_m, dtype=float).reshape(-1, 3)
    if X0.shape != X1.shape:
        raise ValueError(f"start_m has {len(X0)} FGWs but end_m has {len(X1)}")
    v = np.broadcast_to(np.asarray(speed_m_s, dtype=float), (len(X0),)).copy()
    P = np.asarray(points_m, dtype=float).reshape(-1, 3)
    a = np.asarray(radius_per_s_m, dtype=float)
    movers = [k for k in range(len(X0)) if np.any(X0[k] != X1[k])]
    plans = [_evaluate([tuple(movers)], X0, X1, v, P, a, min_separation_m, curved_legs)]
    if len(movers) > 1:
        orders = itertools.permutations(movers) if len(movers) <= _MAX_ORDERS_K else [tuple(movers)]
        plans += [
            _evaluate([(k,) for k in order], X0, X1, v, P, a, min_separation_m, curved_legs)
            for order in orders
        ]
    ok = [p for p in plans if p.separation_ok] or plans
    return min(ok, key=lambda p: (round(p.power_dbm, 9), p.duration_s))
