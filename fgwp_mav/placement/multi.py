"""Several Flying Gateways: the exact weighted Euclidean K-center with a box and separations.

Problem (venue metres, ``a_i = 10 ** ((K_dB - SNR_i) / 20)``, K FGWs at ``x_1..x_K``)::

    minimise  s = max_i min_k |x_k - p_i| / a_i      (every FAP served by its nearest FGW)
    subject to  lo <= x_k <= hi,  |x_k - p_i| >= d,  |x_k - x_l| >= d

The weight of a FAP is the same whichever FGW serves it (one shared channel), so "nearest" is
plain Euclidean distance and the clusters are the Voronoi cells of the FGWs. For a fixed
assignment of FAPs to FGWs the problem splits into K exact 1-centers
(:func:`~fgwp_mav.placement.exact.weighted_center`); the K-center is the best assignment.

Method: iterative relaxation with branch and bound (after Chen & Chen's relaxation algorithm for
the continuous p-center). A small set ``S`` of FAPs is solved exactly: a depth-first branch and
bound over the assignments of ``S`` (FAP by FAP, a new cluster opened only in order, so no
permutation of the FGWs is enumerated twice), each node bounded by the exact 1-center of every
partial cluster (a cluster's 1-center never falls when it gains a FAP), with a pairwise bound
``|p_i - p_j| / (a_i + a_j)`` to prune before any 1-center is solved, and every cluster's
1-center memoised. The optimum of ``S`` is a lower bound of the whole problem (fewer FAPs, fewer
constraints). When its FGWs serve every FAP at that level and keep every separation, they are
optimal for the whole problem: the lower bound is attained. Otherwise the worst FAP joins ``S``
and the search repeats, seeded with the best whole-network placement found so far (the Voronoi
cells of the last FGWs, each re-centred exactly) as the incumbent. ``S`` usually stays at a few
FAPs per FGW, which is why this beats enumerating the plane-separable partitions.

The certificate is the pair (best placement, proven lower bound): ``gap_db`` is 0 up to the
pruning tolerance when the search ends, and positive only when the time budget stopped it or
when a separation between clusters (an FGW near another cluster's FAP, or two FGWs closer than
``d``) had to be repaired after the search (the relaxation keeps only each cluster's own
separations): then the answer is the repaired feasible placement and the gap says how far from
the proven bound it may be.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exact import weighted_center

# prune a node whose bound is within this relative distance of the incumbent: the answer is then
# optimal to ~1e-10 in s, ~1e-9 dB in power
_PRUNE_RTOL = 1e-10
_COVER_RTOL = 1e-9  # "served at the level" for the convergence test
_SEP_RTOL = 1e-7  # as the 1-center checks the separation
DEFAULT_TIME_BUDGET_S = 2.0


class _Timeout(Exception):
    pass


@dataclass(frozen=True)
class KCenterResult:
    """Result of :func:`k_center`.

    ``s`` is ``max_i min_k |x_k - p_i| / a_i`` at ``positions_m`` (the power is ``20 log10 s``);
    ``s_lower`` a proven lower bound of the optimum; ``gateway[i]`` the index of the FGW nearest
    to FAP i; ``cell_s[k]`` the level FGW k needs for its own cell. ``feasible`` is False only when
    no placement keeps every separation.
    """

    positions_m: NDArray[np.float64]
    gateway: NDArray[np.int64]
    s: float
    s_lower: float
    cell_s: NDArray[np.float64]
    feasible: bool
    complete: bool  # the search ended (not stopped by the time budget)
    repaired: bool  # a separation between clusters was repaired after the search
    nodes: int
    relaxation_size: int
    message: str = ""
    iterations: int = 0


@dataclass
class _Search:
    P: NDArray[np.float64]
    a: NDArray[np.float64]
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    d: float
    k: int
    deadline: float
    memo: dict[tuple[int, tuple[int, ...]], tuple[float, NDArray[np.float64]]] = field(
        default_factory=dict
    )
    nodes: int = 0
    diam: float = 0.0  # twice the diagonal of the venue and the FAPs: no distance in it is larger

    def __post_init__(self) -> None:
        span = np.vstack([self.P, self.lo, self.hi])
        self.diam = float(np.sqrt(((span.max(axis=0) - span.min(axis=0)) ** 2).sum())) * 2.0

    def center(self, mask: int, foreign: tuple[int, ...] = ()) -> tuple[float, NDArray[np.float64]]:
        """Exact 1-center of the FAPs in ``mask``, kept ``d`` from them and from the FAPs
        ``foreign`` (separation only), memoised; ``inf`` when no venue point keeps the separation.

        The cell's own 1-center is solved first; only when it comes within ``d`` of a foreign
        FAP is the cell solved again with those FAPs (a constraint the optimum already keeps
        does not move it). The foreign FAPs enter with a coverage radius too large to ever bind.
        """
        own = self._own(mask)
        if not foreign or not math.isfinite(own[0]):
            return own
        fidx = np.array(foreign, dtype=np.int64)
        close = fidx[((self.P[fidx] - own[1]) ** 2).sum(-1) < (self.d * (1.0 - _SEP_RTOL)) ** 2]
        if not len(close):
            return own
        key = (mask, foreign)
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        idx = _members(mask)
        # s >= d / a_i for every own FAP (the separation), so a radius diam / that floor covers
        # the whole venue at any level the cell can reach
        floor = float(self.d / self.a[idx].min())
        pts = np.vstack([self.P[idx], self.P[fidx]])
        rad = np.concatenate([self.a[idx], np.full(len(fidx), self.diam / floor)])
        r = weighted_center(pts, rad, self.lo, self.hi, self.d)
        out = (r.s if r.feasible else math.inf, r.x)
        self.memo[key] = out
        return out

    def _own(self, mask: int) -> tuple[float, NDArray[np.float64]]:
        key = (mask, ())
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        idx = _members(mask)
        out = self._single(int(idx[0])) if len(idx) == 1 else None
        if out is None:
            r = weighted_center(self.P[idx], self.a[idx], self.lo, self.hi, self.d)
            out = (r.s if r.feasible else math.inf, r.x)
        self.memo[key] = out
        return out

    def _single(self, i: int) -> tuple[float, NDArray[np.float64]] | None:
        """A lone FAP: any venue point at exactly ``d`` from it attains the bound ``d / a_i``
        (the separation allows no closer point). Tried towards the venue centre and along the
        axes; None when none of those is in the venue (the 1-center solver then decides)."""
        p = self.P[i]
        c = 0.5 * (self.lo + self.hi) - p
        dirs = [c / np.linalg.norm(c)] if np.linalg.norm(c) > 1e-12 else []
        for u in [*dirs, *np.vstack([np.eye(3), -np.eye(3)])]:
            x = p + self.d * u
            if (x >= self.lo).all() and (x <= self.hi).all():
                return float(self.d / self.a[i]), x
        return None

    def solve_subset(self, order: list[int], incumbent: float) -> tuple[float, list[int]] | None:
        """Best assignment of the FAPs ``order`` to at most k clusters, strictly below
        ``incumbent`` (relatively); None if there is none. Returns (level, cluster masks)."""
        k, P, a = self.k, self.P, self.a
        m = len(order)
        sub = P[order]
        pair = np.sqrt(((sub[:, None, :] - sub[None, :, :]) ** 2).sum(-1)) / (
            a[order][:, None] + a[order][None, :]
        )
        best: list[Any] = [incumbent, None]  # [level, cluster masks or None]
        masks = [0] * k
        pos_in: list[list[int]] = [
            [] for _ in range(k)
        ]  # positions (in order) of each cluster's members
        bits = [1 << i for i in order]
        in_s = 0
        for b in bits:
            in_s |= b

        def value(mask: int) -> float:
            # the cell's 1-center kept clear of every FAP of S: every FGW must keep clear of
            # every FAP, whichever cell they end in, so this is still a relaxation
            rest = in_s & ~mask
            return self.center(mask, tuple(_members(rest).tolist()) if rest else ())[0]

        def dfs(t: int, used: int, cur: float) -> None:
            self.nodes += 1
            if self.nodes & 63 == 0 and time.perf_counter() > self.deadline:
                raise _Timeout
            if t == m:
                best[0], best[1] = cur, list(masks)
                return
            limit = best[0] * (1.0 - _PRUNE_RTOL)
            row = pair[t]
            options = []
            for c in range(min(used + 1, k)):
                if pos_in[c] and max(cur, float(row[pos_in[c]].max())) >= limit:
                    continue
                v = value(masks[c] | bits[t])
                nb = max(cur, v)
                if nb < limit:
                    options.append((nb, c))
            options.sort()
            for nb, c in options:
                if nb >= best[0] * (1.0 - _PRUNE_RTOL):
                    break
                masks[c] |= bits[t]
                pos_in[c].append(t)
                dfs(t + 1, max(used, c + 1), nb)
                pos_in[c].pop()
                masks[c] &= ~bits[t]

        dfs(0, 0, 0.0)
        if best[1] is None:
            return None
        return best[0], best[1]


def _members(mask: int) -> NDArray[np.int64]:
    out = []
    i = 0
    while mask:
        if mask & 1:
            out.append(i)
        mask >>= 1
        i += 1
    return np.array(out, dtype=np.int64)


def _levels(
    P: NDArray[np.float64], a: NDArray[np.float64], X: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Per FAP: its level ``min_k |x_k - p_i| / a_i`` and the index of its nearest FGW."""
    dist = np.sqrt(((P[:, None, :] - X[None, :, :]) ** 2).sum(-1))
    g = dist.argmin(axis=1)
    return dist[np.arange(len(P)), g] / a, g


def _separation_violators(
    P: NDArray[np.float64], X: NDArray[np.float64], d: float
) -> tuple[NDArray[np.int64], bool]:
    """FAPs closer than ``d`` to some FGW, and whether two FGWs are closer than ``d``."""
    dmin = d * (1.0 - _SEP_RTOL)
    dist = np.sqrt(((P[:, None, :] - X[None, :, :]) ** 2).sum(-1))
    bad = np.nonzero((dist < dmin).any(axis=1))[0]
    if len(X) > 1:
        dx = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1))
        dx[np.diag_indices(len(X))] = np.inf
        fgw_close = bool((dx < dmin).any())
    else:
        fgw_close = False
    return bad, fgw_close


def _free_position(
    P: NDArray[np.float64], others: NDArray[np.float64], lo, hi, d: float, near: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """A venue point at least ``d`` from every FAP and FGW (for an FGW that serves no FAP),
    as close to ``near`` as a small candidate grid allows; None if the grid has none."""
    g = [np.linspace(lo[ax], hi[ax], 9) for ax in range(3)]
    C = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    from scipy.spatial import cKDTree

    obst = np.vstack([P, others]) if len(others) else P
    dmin, _ = cKDTree(obst).query(C)
    ok = dmin >= d
    if not ok.any():
        return None
    C = C[ok]
    return C[np.argmin(((C - near) ** 2).sum(-1))]


def _recentre(sr: _Search, X: NDArray[np.float64]) -> NDArray[np.float64]:
    """The Voronoi cells of ``X`` over every FAP, each re-centred by its exact 1-center."""
    _, g = _levels(sr.P, sr.a, X)
    Y = X.copy()
    for c in range(len(X)):
        idx = np.nonzero(g == c)[0]
        if len(idx):
            mask = 0
            for i in idx.tolist():
                mask |= 1 << i
            v, x = sr.center(mask)
            if math.isfinite(v):
                Y[c] = x
    return Y


def _repair(sr: _Search, X: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Make ``X`` keep every separation: each FGW in turn is re-solved for its cell with the
    FAPs of other cells and the FGWs already placed that it comes too close to as separation-only
    points (a coverage radius too large to ever bind). None if that fails."""
    P, a, d = sr.P, sr.a, sr.d
    _, g = _levels(P, a, X)
    Y = X.copy()
    diam = sr.diam
    for c in range(len(Y)):
        own = np.nonzero(g == c)[0]
        others = np.delete(Y, c, axis=0)
        extra_pts = np.zeros((0, 3))
        for _ in range(len(P) + len(Y) + 1):
            obst = np.vstack([P, others])
            dist = np.sqrt(((obst - Y[c]) ** 2).sum(-1))
            bad = obst[dist < d * (1.0 - _SEP_RTOL)]
            if not len(bad):
                break
            extra_pts = np.vstack([extra_pts, bad])
            if len(own):
                s0, _ = sr.center(sum(1 << i for i in own.tolist()))
                s0 = max(s0, 1e-12)
                pts = np.vstack([P[own], extra_pts])
                rad = np.concatenate([a[own], np.full(len(extra_pts), diam / s0)])
                r = weighted_center(pts, rad, sr.lo, sr.hi, d)
                if not r.feasible:
                    return None
                Y[c] = r.x
            else:
                x = _free_position(P, others, sr.lo, sr.hi, d, Y[c])
                if x is None:
                    return None
                Y[c] = x
        else:
            return None
    bad, close = _separation_violators(P, Y, d)
    return None if len(bad) or close else Y


def k_center(
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
    box_min_m: NDArray[np.float64],
    box_max_m: NDArray[np.float64],
    min_separation_m: float,
    gateways: int,
    *,
    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
) -> KCenterResult:
    """Minimise ``max_i min_k |x_k - p_i| / a_i`` over K FGW positions (see the module docstring).

    Returns the best placement found with a proven lower bound; both agree (to ~1e-10
    relative) unless the time budget stopped the search or a separation between cells had to
    be repaired.
    """
    if gateways < 1:
        raise ValueError(f"gateways must be >= 1, got {gateways}")
    P = np.asarray(points_m, dtype=float)
    a = np.asarray(radius_per_s_m, dtype=float)
    lo = np.asarray(box_min_m, dtype=float)
    hi = np.asarray(box_max_m, dtype=float)
    n, k = len(P), int(gateways)
    sr = _Search(P, a, lo, hi, float(min_separation_m), k, time.perf_counter() + time_budget_s)
    with np.errstate(all="ignore"):
        return _k_center(sr, n, k)


def _k_center(sr: _Search, n: int, k: int) -> KCenterResult:
    P, a, d = sr.P, sr.a, sr.d
    # the hardest FAP first: the one farthest (in level) from the FAP centroid
    first = int(np.argmax(np.sqrt(((P - P.mean(axis=0)) ** 2).sum(-1)) / a))
    order = [first]
    ub, X_best = math.inf, None
    lb = 0.0
    complete = True
    iterations = 0
    message = ""
    try:
        while True:
            iterations += 1
            found = sr.solve_subset(order, ub)
            if found is None:  # nothing on S beats the incumbent: the incumbent is optimal
                lb = ub
                break
            lb, masks = found
            used = [m for m in masks if m]
            s_mask = sum(1 << i for i in order)
            X = np.array([sr.center(m, tuple(_members(s_mask & ~m).tolist()))[1] for m in used])
            # FGWs that serve no FAP of S: placed anywhere feasible, they never raise a level
            for _ in range(k - len(used)):
                x = _free_position(P, X, sr.lo, sr.hi, d, X.mean(axis=0))
                if x is None:
                    break
                X = np.vstack([X, x])
            lev, _ = _levels(P, a, X)
            bad, fgw_close = _separation_violators(P, X, d)
            worst = int(np.argmax(lev))
            covered = lev[worst] <= lb * (1.0 + _COVER_RTOL)
            if covered and not len(bad) and not fgw_close and len(X) == k:
                ub, X_best = float(lev.max()), X
                break
            # the whole network with the cells of these FGWs, re-centred: an incumbent
            Y = _recentre(sr, X)
            ybad, yclose = _separation_violators(P, Y, d)
            if len(ybad) or yclose:
                R = _repair(sr, Y) if len(Y) == k else None
                Y = X if R is None else R
                ybad, yclose = _separation_violators(P, Y, d)
            yl, _ = _levels(P, a, Y)
            if not len(ybad) and not yclose and len(Y) == k and yl.max() < ub:
                ub, X_best = float(yl.max()), Y
                if ub <= lb * (1.0 + _COVER_RTOL):
                    break
            in_s = set(order)
            cand = [
                i
                for i in np.argsort(-lev).tolist()
                if i not in in_s and lev[i] > lb * (1.0 + _COVER_RTOL)
            ]
            cand += [int(i) for i in bad if int(i) not in in_s]
            if not cand:  # S cannot grow: only a separation between cells is left to repair
                message = "separation between cells repaired after the search"
                if X_best is None or lev.max() < ub:
                    X_best, ub = X, float(lev.max())
                break
            order.append(cand[0])
    except _Timeout:
        complete = False
        message = "stopped by the time budget"
    if X_best is None:
        X_best = (
            _recentre(sr, X)
            if "X" in locals()
            else np.tile(np.clip(P.mean(axis=0), sr.lo, sr.hi), (k, 1))
        )
    repaired = False
    bad, close = _separation_violators(P, X_best, d)
    if len(bad) or close or len(X_best) < k:
        while len(X_best) < k:
            x = _free_position(P, X_best, sr.lo, sr.hi, d, X_best.mean(axis=0))
            X_best = np.vstack([X_best, x if x is not None else X_best.mean(axis=0)])
        R = _repair(sr, X_best)
        repaired = True
        if R is None:
            lev, g = _levels(P, a, X_best)
            return KCenterResult(
                X_best,
                g,
                float(lev.max()),
                lb,
                _cell_levels(lev, g, k),
                False,
                complete,
                True,
                sr.nodes,
                len(order),
                "no placement found that keeps every separation",
                iterations,
            )
        X_best = R
        message = message or "separation between cells repaired after the search"
    lev, g = _levels(P, a, X_best)
    s = float(lev.max())
    if not message:
        message = f"optimal (relaxation of {len(order)} FAPs attained, {sr.nodes} nodes)"
    return KCenterResult(
        X_best,
        g,
        s,
        min(lb, s),
        _cell_levels(lev, g, k),
        True,
        complete,
        repaired,
        sr.nodes,
        len(order),
        message,
        iterations,
    )


def _cell_levels(lev: NDArray[np.float64], g: NDArray[np.int64], k: int) -> NDArray[np.float64]:
    out = np.zeros(k)
    np.maximum.at(out, g, lev)
    return out


def solve_multi(problem, gateways: int, time_budget_s: float = DEFAULT_TIME_BUDGET_S):
    """The exact placement of ``gateways`` FGWs for a ``PlacementProblem`` as a MethodResult."""
    from .problem import MethodResult, MultiCertificateData

    r = k_center(
        problem.positions_m,
        problem.radius_per_s_m,
        problem.box_min_m,
        problem.box_max_m,
        problem.min_separation_m,
        gateways,
        time_budget_s=time_budget_s,
    )
    with np.errstate(divide="ignore"):
        power = 20.0 * math.log10(r.s) if r.s > 0 else -math.inf
        lb = 20.0 * math.log10(r.s_lower) if r.s_lower > 0 else -math.inf
        cells = np.where(r.cell_s > 0, 20.0 * np.log10(np.maximum(r.cell_s, 1e-300)), -np.inf)
    gap = power - lb if math.isfinite(lb) else (0.0 if power == lb else math.inf)
    cert = MultiCertificateData(
        lower_bound_dbm=float(lb),
        gap_db=float(gap),
        complete=r.complete,
        repaired=r.repaired,
        nodes=r.nodes,
        relaxation_size=r.relaxation_size,
    )
    return MethodResult(
        position_m=r.positions_m[0],
        positions_m=r.positions_m,
        gateway=r.gateway,
        gateway_power_dbm=cells,
        tx_power_dbm=float(power),
        success=True,
        message=r.message,
        iterations=r.iterations,
        function_evaluations=r.nodes,
        infeasible=not r.feasible,
        multi_certificate=cert,
        warnings=[] if r.feasible else [r.message],
    )
