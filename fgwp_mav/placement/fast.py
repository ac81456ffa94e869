"""The exact solver's convex phase and the one-FGW verdict as compiled kernels (optional: numba,
the ``fast`` extra).

At the paper's sizes (a few dozen FAPs) the numpy path of :mod:`.exact` costs what its calls
cost, not their arithmetic: some 2-5 µs each, a few hundred of them per solve. The first kernel,
:func:`_convex_center`, runs the same method in one call: the normalisation, the working set of
the six worst FAPs at the clipped centroid, every subset of it solved exactly (the adjugate of the
3x3 Gram matrix and one quadratic per subset, as ``exact._coverage_step``), the check against
every FAP and the box, the violators joining the working set, the certificate from the
barycentric weights and the dual lower bound. It covers the common case only: coverage
constraints alone, the box and the separation not binding at the optimum, every barycentric
weight non-negative. In every other case (a venue face enters the working set, the optimum is
closer than ``min_separation_m`` to a FAP, a weight is negative, the iteration limit) it returns
:data:`FALLBACK` having changed nothing, and the numpy path solves the problem from the start.
Both paths are tested against each other (``tests/test_fast.py``).

A second kernel, :func:`_judge_one`, is ``build_placement``'s per-FAP verdict for one FGW (the
distance, path loss, SNR and margin at the dispatched power, served or not, the shortfall, and
whether any FAP is outside the venue or too close) in one pass instead of a few dozen numpy calls.

numba has no wheel for 32-bit Raspberry Pi OS, so the core install does not need it: without
numba (or with ``FGWP_MAV_NO_NUMBA=1`` in the environment) :data:`ENABLED` is False and the numpy
path runs, and numba is never imported. With numba the kernels are used once :func:`warm_up`
has run in the process: it imports numba and compiles them, or loads them from numba's cache
(``cache=True``: about a second on this 2-core machine; 10-15 s the first time after an install
or an edit of this file). Nothing compiles behind a caller's back, so no solve waits for numba
and no event loop beside one stalls while it loads; the benchmarks call :func:`warm_up` before any
timing. A long-running caller calls it once at start, before its loops run (the daemon does with
``[planner] solver_kernel = "numba"``).
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

OK, FALLBACK = 0, 1
# the layout of the kernel's output buffer: x (3), s, basis size, basis (4), multipliers (4),
# KKT residual, iterations, candidates evaluated, dual lower bound on s, the basis' dual weights
# (4), then the n dual weights
OUT_X, OUT_S, OUT_NB, OUT_BASIS, OUT_MU = 0, 3, 4, 5, 9
OUT_RESID, OUT_ITERATIONS, OUT_EVALUATED, OUT_LB, OUT_W, HEAD = 13, 14, 15, 16, 17, 21
WORKING_SET = 6  # the worst FAPs at the clipped centroid that start the working set
_REL_TOL = 1e-11  # as exact._REL_TOL
_LEN_TOL = 1e-10  # as exact._LEN_TOL
_SEP_RTOL = 1e-7  # as exact._SEP_RTOL

#: False when numba is not installed or ``FGWP_MAV_NO_NUMBA`` is set: the numpy path runs.
ENABLED: bool = importlib.util.find_spec("numba") is not None and not os.environ.get(
    "FGWP_MAV_NO_NUMBA"
)


def _next_combination(c: NDArray[np.int64], r: int, w: int) -> bool:
    """Advance ``c[:r]`` to the next r-combination of range(w) in lexicographic order
    (itertools.combinations' order); False after the last one."""
    i = r - 1
    while i >= 0 and c[i] == w - r + i:
        i -= 1
    if i < 0:
        return False
    c[i] += 1
    for j in range(i + 1, r):
        c[j] = c[j - 1] + 1
    return True


def _values(P, inv_a, x, dist, v) -> None:
    """Distances from ``x`` to every FAP and their coverage values, into ``dist`` and ``v``."""
    for i in range(P.shape[0]):
        d0 = P[i, 0] - x[0]
        d1 = P[i, 1] - x[1]
        d2 = P[i, 2] - x[2]
        dist[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        v[i] = dist[i] * inv_a[i]


def _top(vals, k: int, out) -> int:
    """Indices of the ``k`` largest values, largest first, into ``out``; returns how many
    (``min(k, len(vals))``)."""
    m = 0
    for i in range(vals.shape[0]):
        vi = vals[i]
        if m < k:
            j = m
            m += 1
        elif vi > vals[out[m - 1]]:
            j = m - 1
        else:
            continue
        while j > 0 and vals[out[j - 1]] < vi:
            out[j] = out[j - 1]
            j -= 1
        out[j] = i
    return m


def _coverage_step(P, alpha, inv_a, codes, w, x_out, members, beta):
    """The exact optimum over the coverage constraints ``codes[:w]`` (``exact._coverage_step``):
    every subset of one to four of them, its stationary points, the one with the lowest f over
    the working set. Writes ``x_out``, the subset (``members``) and the barycentric weights
    (``beta``); returns ``(f, subset size, candidates evaluated)``."""
    c = np.empty(4, np.int64)
    D = np.zeros((3, 3))
    H = np.zeros((3, 3))
    cof = np.zeros((3, 3))
    b0 = np.zeros(3)
    dal = np.zeros(3)
    g0 = np.zeros(3)
    g1 = np.zeros(3)
    gam = np.zeros(3)
    X = np.zeros(3)
    best_f2 = np.inf
    best_r = 0
    evaluated = 0
    for r in range(1, min(4, w) + 1):
        for j in range(r):
            c[j] = j
        more = True
        while more:
            i0 = codes[c[0]]
            al0 = alpha[i0]
            for j in range(3):
                if j + 1 < r:
                    ij = codes[c[j + 1]]
                    for ax in range(3):
                        D[j, ax] = P[ij, ax] - P[i0, ax]
                    dal[j] = alpha[ij] - al0
                else:
                    D[j, 0] = D[j, 1] = D[j, 2] = 0.0
                    dal[j] = 0.0
            for j in range(3):
                for k in range(3):
                    H[j, k] = D[j, 0] * D[k, 0] + D[j, 1] * D[k, 1] + D[j, 2] * D[k, 2]
                if j + 1 >= r:
                    H[j, j] += 1.0
                b0[j] = 0.5 * (D[j, 0] * D[j, 0] + D[j, 1] * D[j, 1] + D[j, 2] * D[j, 2])
            # the adjugate by row cross products (exact._solve_gram)
            for j in range(3):
                j1 = (j + 1) % 3
                j2 = (j + 2) % 3
                for k in range(3):
                    k1 = (k + 1) % 3
                    k2 = (k + 2) % 3
                    cof[j, k] = H[j1, k1] * H[j2, k2] - H[j1, k2] * H[j2, k1]
            det = H[0, 0] * cof[0, 0] + H[0, 1] * cof[0, 1] + H[0, 2] * cof[0, 2]
            if abs(det) > 1e-10 * (H[0, 0] * H[1, 1] * H[2, 2]):
                for j in range(3):
                    g0[j] = (cof[j, 0] * b0[0] + cof[j, 1] * b0[1] + cof[j, 2] * b0[2]) / det
                    g1[j] = -0.5 * (
                        (cof[j, 0] * dal[0] + cof[j, 1] * dal[1] + cof[j, 2] * dal[2]) / det
                    )
                A = -0.5 * (g1[0] * dal[0] + g1[1] * dal[1] + g1[2] * dal[2])
                B = -(g0[0] * dal[0] + g0[1] * dal[1] + g0[2] * dal[2]) - al0
                C = g0[0] * b0[0] + g0[1] * b0[1] + g0[2] * b0[2]
                disc = B * B - 4.0 * A * C
                sq = math.sqrt(max(disc, 0.0)) if disc >= -1e-9 * B * B else np.nan
                qq = -0.5 * (B + math.copysign(sq, B))
                for root in range(2):
                    sig = qq / A if root == 0 else C / qq
                    if not (sig >= -1e-12 and sig < np.inf):
                        continue
                    sp = max(sig, 0.0)
                    for j in range(3):
                        gam[j] = g0[j] + sp * g1[j]
                    for ax in range(3):
                        X[ax] = P[i0, ax] + (
                            gam[0] * D[0, ax] + gam[1] * D[1, ax] + gam[2] * D[2, ax]
                        )
                    evaluated += 1
                    f2 = 0.0
                    for t in range(w):
                        q = codes[t]
                        e0 = X[0] - P[q, 0]
                        e1 = X[1] - P[q, 1]
                        e2 = X[2] - P[q, 2]
                        f2 = max(f2, (e0 * e0 + e1 * e1 + e2 * e2) * (inv_a[q] * inv_a[q]))
                    if f2 < best_f2:
                        best_f2 = f2
                        best_r = r
                        x_out[:] = X
                        for j in range(r):
                            members[j] = codes[c[j]]
                        beta[0] = 1.0 - (gam[0] + gam[1] + gam[2])
                        for j in range(1, r):
                            beta[j] = gam[j - 1]
            more = _next_combination(c, r, w)
    return math.sqrt(best_f2), best_r, evaluated


def _convex_center(P_raw, a_raw, lo_raw, hi_raw, d_m, max_it, out):
    """The convex phase and its certificate (see the module docstring), in venue units.

    Returns the status; with :data:`OK` the answer is in ``out`` (``HEAD + n`` floats, laid out
    as the ``OUT_*`` offsets say: one buffer, so that the call boxes no array on its way out).
    """
    n = P_raw.shape[0]
    centre = np.empty(3)
    lo = np.empty(3)
    hi = np.empty(3)
    ext = 1e-9
    box = 0.0
    for ax in range(3):
        centre[ax] = 0.5 * (lo_raw[ax] + hi_raw[ax])
        box = max(box, hi_raw[ax] - lo_raw[ax])
        ext = max(ext, P_raw[:, ax].max() - P_raw[:, ax].min())
    length = max(box, ext, 1e-9)
    a_ref = a_raw.max()
    P = np.empty((n, 3))
    for i in range(n):
        for ax in range(3):
            P[i, ax] = (P_raw[i, ax] - centre[ax]) / length
    a = a_raw / a_ref
    inv_a = 1.0 / a
    alpha = a * a
    for ax in range(3):
        lo[ax] = (lo_raw[ax] - centre[ax]) / length
        hi[ax] = (hi_raw[ax] - centre[ax]) / length
    d_min = d_m / length * (1.0 - _SEP_RTOL)

    x = np.empty(3)
    for ax in range(3):
        x[ax] = min(max(P[:, ax].sum() / n, lo[ax]), hi[ax])
    dist = np.empty(n)
    v = np.empty(n)
    viol = np.empty(n + 6)
    _values(P, inv_a, x, dist, v)
    codes = np.empty(n + 4, np.int64)
    w = _top(v, min(n, WORKING_SET), codes)
    basis = np.zeros(4, np.int64)
    beta = np.zeros(4)
    worst = np.empty(4, np.int64)
    it = 0
    evaluated = 0
    nb = 0
    fW = 0.0
    while True:
        it += 1
        if it > max_it:
            return FALLBACK
        fW, nb, ev = _coverage_step(P, alpha, inv_a, codes, w, x, basis, beta)
        evaluated += ev
        if nb == 0:
            return FALLBACK
        _values(P, inv_a, x, dist, v)
        for i in range(n):
            viol[i] = (v[i] - fW * (1.0 + _REL_TOL)) * a[i]
        m = n
        outside = -np.inf
        for ax in range(3):
            outside = max(outside, lo[ax] - x[ax] - _LEN_TOL, x[ax] - hi[ax] - _LEN_TOL)
        if outside > 0.0:
            for ax in range(3):
                viol[n + 2 * ax] = lo[ax] - x[ax] - _LEN_TOL
                viol[n + 2 * ax + 1] = x[ax] - hi[ax] - _LEN_TOL
            m = n + 6
        k = _top(viol[:m], 4, worst)
        if viol[worst[0]] <= 0.0:
            break
        w = nb
        for j in range(nb):
            codes[j] = basis[j]
        for j in range(k):
            h = worst[j]
            if viol[h] <= 0.0:
                break
            if h >= n:  # a venue face: the numpy path's general candidates
                return FALLBACK
            seen = False
            for t in range(nb):
                if basis[t] == h:
                    seen = True
            if not seen:
                codes[w] = h
                w += 1
    for i in range(n):
        if d_min - dist[i] > 0.0:  # the separation binds: the non-convex phase
            return FALLBACK
    for j in range(nb):
        if beta[j] < -1e-12:
            return FALLBACK
    s_norm = v.max()
    # the certificate from the barycentre (exact._certificate_from_barycentre)
    scale = 0.0
    for j in range(nb):
        scale += beta[j] * alpha[basis[j]]
    g = np.zeros(3)
    mu = np.zeros(4)
    for j in range(nb):
        mu[j] = beta[j] / scale
        for ax in range(3):
            g[ax] += mu[j] * (x[ax] - P[basis[j], ax])
    g *= 2.0
    resid = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
    weights = out[HEAD : HEAD + n]
    weights[:] = 0.0
    total = 0.0
    for j in range(nb):
        weights[basis[j]] = max(beta[j], 0.0)
    for j in range(nb):
        total += weights[basis[j]]
    for j in range(nb):
        weights[basis[j]] /= total
    for ax in range(3):
        out[OUT_X + ax] = x[ax] * length + centre[ax]
    for j in range(nb):
        mu[j] = mu[j] / a_ref**2
    # the dual lower bound on s (exact.dual_lower_bound_s) over the weighted FAPs, venue units
    wsum = 0.0
    xh = np.zeros(3)
    for j in range(nb):
        wj = weights[basis[j]]
        if wj > 0.0:
            wsum += wj
            for ax in range(3):
                xh[ax] += wj * P_raw[basis[j], ax]
    num = 0.0
    den = 0.0
    if wsum > 0.0:
        for ax in range(3):
            xh[ax] = min(max(xh[ax] / wsum, lo_raw[ax]), hi_raw[ax])
        for j in range(nb):
            wj = weights[basis[j]]
            if wj > 0.0:
                q = basis[j]
                e0 = P_raw[q, 0] - xh[0]
                e1 = P_raw[q, 1] - xh[1]
                e2 = P_raw[q, 2] - xh[2]
                num += wj * (e0 * e0 + e1 * e1 + e2 * e2)
                den += wj * a_raw[q] * a_raw[q]
    lb = math.sqrt(num / den) if den > 0.0 else 0.0
    s = s_norm * length / a_ref
    out[OUT_S] = s
    out[OUT_NB] = nb
    for j in range(4):
        out[OUT_BASIS + j] = basis[j]
        out[OUT_MU + j] = mu[j]
    out[OUT_RESID] = resid
    out[OUT_ITERATIONS] = it
    out[OUT_EVALUATED] = evaluated
    out[OUT_LB] = lb
    for j in range(4):
        out[OUT_W + j] = weights[basis[j]] if j < nb else 0.0
    return OK


# bits of what _judge_one found
FAP_OUTSIDE, TOO_CLOSE, FGW_OUTSIDE = 1, 2, 4


def _judge_one(P, required_snr_db, x, k_db, dispatch_dbm, lo, hi, min_separation_m, cols, served):
    """``build_placement``'s per-FAP verdict for one FGW at ``x``, in one pass: into the rows of
    ``cols`` the distance, the path loss ``20 log10 d``, the SNR and margin at the dispatched
    power and the shortfall, into ``served`` whether the margin holds. Returns the power the
    position needs and the ``FAP_OUTSIDE | TOO_CLOSE | FGW_OUTSIDE`` bits (the numpy path's
    operations, in its order)."""
    n = P.shape[0]
    needed = -np.inf
    flags = 0
    base = dispatch_dbm + k_db
    for i in range(n):
        e0 = P[i, 0] - x[0]
        e1 = P[i, 1] - x[1]
        e2 = P[i, 2] - x[2]
        d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        path = 20.0 * np.log10(d)
        need = path + required_snr_db[i]
        if need > needed or need != need:  # nan propagates, as np.maximum.reduce
            needed = need
        snr = base - path
        margin = snr - required_snr_db[i]
        ok = margin >= -1e-6
        cols[0, i] = d
        cols[1, i] = path
        cols[2, i] = snr
        cols[3, i] = margin
        cols[4, i] = 0.0 if ok else -margin
        served[i] = ok
        if d < min_separation_m - 1e-6:
            flags |= TOO_CLOSE
        for ax in range(3):
            if P[i, ax] < lo[ax] or P[i, ax] > hi[ax]:
                flags |= FAP_OUTSIDE
    for ax in range(3):
        if x[ax] < lo[ax] - 1e-6 or x[ax] > hi[ax] + 1e-6:
            flags |= FGW_OUTSIDE
    return needed - k_db, flags


_lock = threading.Lock()
_kernel: Callable[..., int] | None = None
_judge: Callable[..., tuple[float, int]] | None = None
_first_call_s: float | None = None
_log = logging.getLogger(__name__)


def _compile() -> None:
    """Import numba, compile the kernel (or load it from numba's cache) and call it once."""
    global _kernel, _judge, _first_call_s, ENABLED
    global _next_combination, _values, _top, _coverage_step
    with _lock:
        if _kernel is not None or not ENABLED:
            return
        t0 = time.perf_counter()
        try:
            import numba

            jit = numba.njit(cache=True, error_model="numpy", nogil=True)
            _next_combination = jit(_next_combination)
            _values = jit(_values)
            _top = jit(_top)
            _coverage_step = jit(_coverage_step)
            k = jit(_convex_center)
            P = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, 3.0, 2.0], [1.0, 1.0, 4.0]])
            lo, hi = np.full(3, -5.0), np.full(3, 5.0)
            k(P, np.ones(4), lo, hi, 0.1, 100, np.empty(HEAD + 4))
            j = jit(_judge_one)
            j(P, np.ones(4), P[0], 38.0, 10.0, lo, hi, 0.1, np.empty((5, 4)), np.empty(4, np.bool_))
        except Exception as e:  # a numba that cannot compile here: the numpy path, said once
            ENABLED = False
            _log.warning(
                "the compiled solver kernel is off (%s: %s); numpy path", type(e).__name__, e
            )
            return
        _first_call_s = time.perf_counter() - t0
        _judge = j
        _kernel = k


def judge() -> Callable[..., tuple[float, int]] | None:
    """The compiled :func:`_judge_one` once :func:`warm_up` has run, else None."""
    return _judge if ENABLED else None


def kernel() -> Callable[..., int] | None:
    """The compiled :func:`_convex_center` once :func:`warm_up` has run in this process, else
    None (the numpy path).

    Nothing compiles or imports numba behind a caller's back: importing numba and loading the
    kernels holds the interpreter for about a second (10-15 s when they compile), which would
    stall an event loop running beside a solve (the service's setpoint streams).
    """
    return _kernel if ENABLED else None


def warm_up() -> float:
    """Compile the kernel (or load it from numba's cache) now and wait for it.

    Returns the seconds that took (the first call's, whoever made it); 0.0 when the kernel is
    off (no numba, ``FGWP_MAV_NO_NUMBA``, or it failed to compile: see :data:`ENABLED`).
    """
    _compile()
    return _first_call_s if _kernel is not None and _first_call_s is not None else 0.0
