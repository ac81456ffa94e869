"""The weighted K-center with some FGWs fixed: where the free FGWs go when the others stay (pure).

Problem (as in :mod:`~fgwp_mav.placement.multi`): FAP i at ``p_i`` is already served at level
``c_i`` by the fixed FGWs (``c_i = min_f |f - p_i| / a_i``, or any per-FAP level the caller
gives); the ``m`` free FGWs minimise ``max_i min(c_i, min_k |x_k - p_i| / a_i)`` in the venue,
keeping ``d`` from every FAP, from every fixed FGW and from each other.

Exact by a threshold argument. Sort the FAPs by ``c`` in decreasing order. For any placement of
the free FGWs with level ``L``, the FAPs with ``c_i > L`` form a prefix of that order and the
free FGWs serve them at ``L``; so the optimum is ``min_j max(c_(j+1), F(j))`` where ``F(j)`` is
the exact m-center of the first ``j`` FAPs (every FAP and fixed FGW kept ``d`` away as
separation-only points). ``F`` never falls as ``j`` grows and ``c_(j+1)`` never rises, so a
binary search for their crossing needs ``O(log N)`` exact solves (the 1-center of
:func:`~fgwp_mav.placement.exact.weighted_center` for one free FGW, the K-center of
:func:`~fgwp_mav.placement.multi.k_center` for more).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exact import weighted_center
from .multi import DEFAULT_TIME_BUDGET_S, k_center


@dataclass(frozen=True)
class FixedResult:
    """``positions_m`` of the free FGWs (None: they serve no FAP better than the fixed ones, or
    no venue point keeps the separation); ``s`` the level of the whole network with them."""

    positions_m: NDArray[np.float64] | None
    s: float
    served_by_free: int  # how many FAPs the free FGWs serve at that level


def fixed_levels_s(
    points_m: ArrayLike, radius_per_s_m: ArrayLike, fixed_m: ArrayLike
) -> NDArray[np.float64]:
    """``c_i = min_f |f - p_i| / a_i``: each FAP's level from its nearest fixed FGW."""
    P = np.asarray(points_m, float).reshape(-1, 3)
    F = np.asarray(fixed_m, float).reshape(-1, 3)
    if not len(F):
        return np.full(len(P), math.inf)
    d = np.linalg.norm(P[:, None, :] - F[None, :, :], axis=2)
    return d.min(axis=1) / np.asarray(radius_per_s_m, float)


def k_center_fixed(
    points_m: ArrayLike,
    radius_per_s_m: ArrayLike,
    box_min_m: ArrayLike,
    box_max_m: ArrayLike,
    min_separation_m: float,
    fixed_m: ArrayLike,
    free: int,
    *,
    fixed_level_s: ArrayLike | None = None,
    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
) -> FixedResult:
    """Where ``free`` FGWs go, the FGWs at ``fixed_m`` staying, to minimise the network's level
    (see the module docstring). ``fixed_level_s``: each FAP's level from the fixed FGWs when it is
    not ``min_f |f - p_i| / a_i`` (e.g. with a stay margin); the fixed FGWs are still kept ``d``
    from the free ones."""
    if free < 1:
        raise ValueError(f"free must be >= 1, got {free}")
    P = np.asarray(points_m, float).reshape(-1, 3)
    a = np.asarray(radius_per_s_m, float)
    F = np.asarray(fixed_m, float).reshape(-1, 3)
    lo, hi = np.asarray(box_min_m, float), np.asarray(box_max_m, float)
    d = float(min_separation_m)
    c = (
        fixed_levels_s(P, a, F)
        if fixed_level_s is None
        else np.asarray(fixed_level_s, float).reshape(-1)
    )
    n = len(P)
    order = np.argsort(-c, kind="stable")
    c_sorted = np.append(c[order], 0.0)  # c_(j+1) for j = 0..n
    span = np.vstack([P, F, lo, hi]) if len(F) else np.vstack([P, lo, hi])
    diam = float(np.linalg.norm(span.max(axis=0) - span.min(axis=0))) * 2.0
    memo: dict[int, tuple[float, NDArray[np.float64] | None]] = {}

    def center(j: int) -> tuple[float, NDArray[np.float64] | None]:
        """F(j): the exact free-center of the first j FAPs, every FAP and fixed FGW kept d away."""
        if j in memo:
            return memo[j]
        own = order[:j]
        rest = order[j:]
        sep = np.vstack([P[rest], F]) if d > 0 else np.zeros((0, 3))
        floor = float(d / a[own].min()) if d > 0 else 1.0
        big = diam / max(floor, 1e-300)  # never binds: the level is at least d / a_i >= floor
        pts = np.vstack([P[own], sep])
        rad = np.concatenate([a[own], np.full(len(sep), big)])
        if free == 1:
            r = weighted_center(pts, rad, lo, hi, d)
            out: tuple[float, NDArray[np.float64] | None] = (
                float(r.s) if r.feasible else math.inf,
                np.asarray(r.x, float).reshape(1, 3),
            )
        else:
            kr = k_center(pts, rad, lo, hi, d, free, time_budget_s=time_budget_s)
            out = (float(kr.s) if kr.feasible else math.inf, np.asarray(kr.positions_m, float))
        if not math.isfinite(out[0]):
            out = (math.inf, None)
        memo[j] = out
        return out

    # the smallest j with F(j) >= c_(j+1) (j = n always qualifies: c_(n+1) = 0)
    lo_j, hi_j = 1, n
    while lo_j < hi_j:
        mid = (lo_j + hi_j) // 2
        if center(mid)[0] >= c_sorted[mid]:
            hi_j = mid
        else:
            lo_j = mid + 1
    j = lo_j if n else 0
    best: tuple[float, int] = (float(c_sorted[0]), 0)  # the free FGWs serve nobody better
    if j >= 1:
        s_j = center(j)[0]
        if s_j < best[0]:
            best = (s_j, j)
        if j >= 2:  # F(j-1) < c_j there: the level is c_j
            s_prev = max(center(j - 1)[0], float(c_sorted[j - 1]))
            if s_prev < best[0]:
                best = (s_prev, j - 1)
    s, jj = best
    if jj == 0:
        return FixedResult(None, s, 0)
    return FixedResult(center(jj)[1], s, jj)
