"""Several FGWs, each cell on its own channel: the fair share over the cell's own FAPs.

With ``channel_per_gateway`` a FAP with demand ``T_i`` in a cell of ``n_k`` FAPs needs the lowest
MCS whose rate ``R`` has ``T_i n_k <= R``, so its required SNR, and its radius
``a_i(n_k) = 10 ** ((K_dB - SNR_i(n_k)) / 20)``, depend on the size of the cell it ends in (a FAP
that gave its SNR keeps it). The cells are then chosen, not the Voronoi cells of the FGWs (each
FAP is told which FGW's channel to use), and the problem is::

    minimise over assignments and FGW positions   max_k max_{i in cell k} |x_k - p_i| / a_i(n_k)

with the venue and every separation as for one channel.

Method: a depth-first branch and bound over the assignments of all FAPs (hardest first, a new
cell opened only in order). A cell's level only rises as it gains a FAP (one more point, and a
larger cell never lowers a required SNR), so the exact 1-center of every partial cell, with the
radii of its current size, is a lower bound of everything below the node. Leaves are solved with
every separation (each FGW clear of every FAP). The first incumbent is the shared-channel
K-center's placement, its cells re-solved with their own channels. The search is exact when it
ends (``complete``); a time budget stops it with the best placement found and a proven lower
bound (the smallest bound of the subtrees left unexplored), so small networks are solved
exactly and large ones get a certificate with a gap.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..radio import required_snr_for_demand
from .multi import (
    _PRUNE_RTOL,
    DEFAULT_TIME_BUDGET_S,
    _members,
    _Search,
    _separation_violators,
    _Timeout,
    k_center,
)


def cell_requirements(
    problem, size: int
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """Required SNR (with the margin), MCS and over-capacity of every FAP if it were in a cell of
    ``size`` FAPs (a FAP that gave its SNR keeps it; beyond capacity: the top MCS, flagged)."""
    snr = problem.required_snr_db.copy()
    mcs = problem.required_mcs.copy()
    over = np.zeros(problem.n, dtype=bool)
    has = ~np.isnan(problem.demand_bps)
    if has.any():
        table = problem.table
        dsnr, dmcs = required_snr_for_demand(problem.demand_bps[has], size, table)
        over_d = dmcs < 0
        snr[has] = np.where(over_d, table.min_snr_db[-1], dsnr) + problem.snr_margin_db
        mcs[has] = np.where(over_d, table.mcs[-1], dmcs)
        over[has] = over_d
    return snr, mcs, over


@dataclasses.dataclass
class ChannelResult:
    positions_m: NDArray[np.float64]
    gateway: NDArray[np.int64]
    s: float
    s_lower: float
    cell_s: NDArray[np.float64]
    feasible: bool
    complete: bool
    nodes: int
    message: str


def k_center_per_channel(
    problem, gateways: int, time_budget_s: float = DEFAULT_TIME_BUDGET_S
) -> ChannelResult:
    """The exact placement of ``gateways`` FGWs, each cell on its own channel (module docstring)."""
    with np.errstate(all="ignore"):
        return _solve(problem, int(gateways), time_budget_s)


def _solve(problem, k: int, time_budget_s: float) -> ChannelResult:
    P = problem.positions_m
    n = problem.n
    lo, hi, d = problem.box_min_m, problem.box_max_m, problem.min_separation_m
    deadline = time.perf_counter() + time_budget_s
    radius: dict[int, _Search] = {}  # by cell size

    def search_for(size: int) -> _Search:
        sr = radius.get(size)
        if sr is None:
            snr, _, _ = cell_requirements(problem, size)
            sr = _Search(P, 10.0 ** ((problem.k_db - snr) / 20.0), lo, hi, d, k, deadline)
            radius[size] = sr
        return sr

    def bound(mask: int) -> float:  # the partial cell's 1-center with the radii of its size
        return search_for(mask.bit_count()).center(mask)[0]

    everyone = (1 << n) - 1

    def leaf(masks: list[int]) -> tuple[float, NDArray[np.float64] | None, list[float]]:
        """Every cell's exact 1-center with every separation; (inf, None) if FGWs collide."""
        X, vals = [], []
        for m in masks:
            if not m:
                continue
            v, x = search_for(m.bit_count()).center(m, tuple(_members(everyone & ~m).tolist()))
            X.append(x)
            vals.append(v)
        if not X:
            return math.inf, None, []
        Xa = np.array(X)
        bad, close = _separation_violators(P, Xa, d)
        if len(bad) or close or len(Xa) < k:
            return math.inf, None, vals
        return max(vals), Xa, vals

    # the incumbent: the shared-channel placement, its Voronoi cells on their own channels
    shared = k_center(
        P, problem.radius_per_s_m, lo, hi, d, k, time_budget_s=max(0.1, time_budget_s / 4)
    )
    start_masks = [
        sum(1 << i for i in np.nonzero(shared.gateway == c)[0].tolist()) for c in range(k)
    ]
    best: list[Any] = [math.inf, None, None]  # level, positions, masks
    v, X, _ = leaf(start_masks)
    if X is not None:
        best[:] = [v, X, start_masks]
    order = [
        int(i)
        for i in np.argsort(
            -np.sqrt(((P - P.mean(axis=0)) ** 2).sum(-1)) * 10.0 ** (problem.required_snr_db / 20.0)
        )
    ]
    masks = [0] * k
    nodes = [0]
    frontier = [math.inf]  # smallest bound of a subtree the time budget left unexplored
    unresolved = [math.inf]  # smallest relaxed value of a leaf whose FGWs collided

    def dfs(t: int, used: int, cur: float) -> None:
        nodes[0] += 1
        if nodes[0] & 31 == 0 and time.perf_counter() > deadline:
            frontier[0] = min(frontier[0], cur)
            raise _Timeout
        if t == n:
            v, X, vals = leaf(masks)
            if X is None:
                if vals:
                    unresolved[0] = min(unresolved[0], max(vals))
                return
            if v < best[0]:
                best[:] = [v, X, list(masks)]
            return
        bit = 1 << order[t]
        options = []
        for c in range(min(used + 1, k)):
            nb = max(cur, bound(masks[c] | bit))
            if nb < best[0] * (1.0 - _PRUNE_RTOL):
                options.append((nb, c))
        options.sort()
        for nb, c in options:
            if nb >= best[0] * (1.0 - _PRUNE_RTOL):
                break
            masks[c] |= bit
            try:
                dfs(t + 1, max(used, c + 1), nb)
            except _Timeout:
                frontier[0] = min(frontier[0], nb)
                raise
            finally:
                masks[c] &= ~bit

    complete = True
    try:
        dfs(0, 0, 0.0)
    except _Timeout:
        complete = False
    s_best: float
    X_best: NDArray[np.float64] | None
    m_best: list[int] | None
    s_best, X_best, m_best = best
    lower = min(s_best, frontier[0], unresolved[0])
    if not complete:
        # also a bound: no FAP's radius exceeds its radius alone in a cell, so the shared-channel
        # K-center with those radii is a relaxation
        alone = search_for(1).a
        relaxed = k_center(
            P, alone, lo, hi, d, k, time_budget_s=max(0.05, time_budget_s / 10)
        ).s_lower
        lower = min(s_best, max(lower, relaxed))
    if X_best is None:
        return ChannelResult(
            np.tile(np.clip(P.mean(axis=0), lo, hi), (k, 1)),
            np.zeros(n, dtype=np.int64),
            math.inf,
            lower,
            np.full(k, math.inf),
            False,
            complete,
            nodes[0],
            "no placement found that keeps every separation",
        )
    assert m_best is not None  # set together with X_best, never None with it
    gateway = np.zeros(n, dtype=np.int64)
    cells = [m for m in m_best if m]
    cell_s = np.zeros(len(X_best))
    for c, m in enumerate(cells):
        gateway[_members(m)] = c
        cell_s[c] = search_for(m.bit_count()).center(m, tuple(_members(everyone & ~m).tolist()))[0]
    msg = (
        f"optimal, each cell on its own channel ({nodes[0]} nodes)"
        if complete and lower >= s_best * (1 - 1e-9)
        else "stopped by the time budget"
        if not complete
        else "FGW separation left a gap"
    )
    return ChannelResult(
        X_best, gateway, float(s_best), float(lower), cell_s, True, complete, nodes[0], msg
    )


def solve_multi_per_channel(problem, gateways: int, time_budget_s: float = DEFAULT_TIME_BUDGET_S):
    """``(MethodResult, problem as planned)``: the requirements of each FAP follow its cell's
    size."""
    from .problem import MethodResult, MultiCertificateData

    r = k_center_per_channel(problem, gateways, time_budget_s)
    sizes = np.bincount(r.gateway, minlength=len(r.positions_m))
    snr = problem.required_snr_db.copy()
    mcs = problem.required_mcs.copy()
    over = problem.over_capacity.copy()
    for c, size in enumerate(sizes.tolist()):
        if size:
            cs, cm, co = cell_requirements(problem, size)
            sel = r.gateway == c
            snr[sel], mcs[sel], over[sel] = cs[sel], cm[sel], co[sel]
    planned = dataclasses.replace(
        problem, required_snr_db=snr, required_mcs=mcs, over_capacity=over
    )
    power = (
        20.0 * math.log10(r.s)
        if 0 < r.s < math.inf
        else (math.inf if r.s == math.inf else -math.inf)
    )
    lb = 20.0 * math.log10(r.s_lower) if 0 < r.s_lower < math.inf else power
    cells = np.where(r.cell_s > 0, 20.0 * np.log10(np.maximum(r.cell_s, 1e-300)), -np.inf)
    cert = MultiCertificateData(
        lower_bound_dbm=float(lb),
        gap_db=float(power - lb) if math.isfinite(power) else math.inf,
        complete=r.complete,
        repaired=False,
        nodes=r.nodes,
        relaxation_size=problem.n,
    )
    return MethodResult(
        position_m=r.positions_m[0],
        positions_m=r.positions_m,
        gateway=r.gateway,
        gateway_power_dbm=cells,
        tx_power_dbm=float(power) if math.isfinite(power) else problem.p_max_dbm,
        success=True,
        message=r.message,
        iterations=1,
        function_evaluations=r.nodes,
        infeasible=not r.feasible,
        multi_certificate=cert,
        warnings=[] if r.feasible else [r.message],
    ), planned
