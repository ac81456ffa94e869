"""The exact F-GWP solver: a weighted Euclidean 1-center with a box and a minimum separation.

Problem (venue metres, ``a_i = 10 ** ((K - SNR_i) / 20)``)::

    minimise  s   over x, s
    subject to  |x - p_i| <= a_i s      (coverage: FAP i gets SNR_i at power 20 log10 s)
                lo <= x <= hi           (venue box)
                |x - p_i| >= d          (minimum FGW-FAP separation; non-convex)

Algorithm: an active-set (LP-type, Elzinga-Hearn style) method. A small working set ``W`` of
constraints is solved *exactly* by enumerating its stationary points; the point that is best for
``W`` is checked against every constraint in one vectorised pass, and the worst violators join
``W``.

* Convex phase (coverage and box): ``W`` is the current basis (at most four constraints in 3-D)
  plus up to four violators, and every subset of ``W`` is solved at once. The restricted optimum
  rises strictly at each step, so the method ends, at the global optimum, usually in one or two
  steps. Its dual weights give a certificate (:func:`dual_lower_bound_s`).
* Separation phase (when the convex optimum is closer than ``d`` to a FAP): ``W`` only grows, one
  most-violated constraint at a time, and a pool keeps every stationary point of every subset of
  ``W`` found so far (only subsets holding the newcomer are new). The best pool point is the
  global optimum of the restricted problem (a relaxation of the whole), so the first one feasible
  for all constraints is the global optimum of the whole problem.

Stationary points of a subset ``T`` (FAP points ``p_t`` for coverage or separation, plus box faces
that fix some coordinates): with ``sigma = s^2``, every sphere ``|x - p_t|^2 = sigma a_t^2`` (or
``= d^2``) is linear in ``x``, ``|x|^2`` and ``sigma``, and stationarity puts ``x`` in the affine
hull of the points, ``x = p_0 + sum gamma_t (p_t - p_0)``. The differences of the sphere equations
give ``H gamma = b0 - sigma dalpha / 2`` (``H`` the 3x3 Gram matrix of the ``p_t - p_0``, inverted
by its adjugate), and the first sphere a quadratic in ``sigma``: one linear system and one
quadratic per subset, all subsets of a step in one batch of numpy operations. Affinely dependent
subsets (coplanar, collinear, a FAP both covering and pinned at its sphere), where separation
multipliers cancel coverage ones and ``x`` leaves the affine hull, are solved in the lifted space
instead (:func:`_lifted_points`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import fast
from .problem import CertificateData, MethodResult

if TYPE_CHECKING:
    from .problem import PlacementProblem

COVERAGE, SEPARATION, FACE = 0, 1, 2
_REL_TOL = 1e-11  # relative tolerance on s for "violated"
_LEN_TOL = 1e-10  # normalised length tolerance for the box
_SEP_RTOL = 1e-7  # relative tolerance on the separation (candidates carry ~1e-9 rounding)
# dense networks: after this many incremental steps (and with this many FAPs) the separation
# phase goes over to the region method (_Solver.region), whose first level is s_lb (1 + step)
_REGION_AFTER = 25
_REGION_MIN_N = 200
_REGION_STEP = 0.02
_REGION_GROWTH = 2.0  # the step grows by this factor while the level holds no feasible point
_REGION_MARGIN = 1.0  # FAPs triangulated beyond the core, in units of d (keeps the hull away)


@dataclass(frozen=True)
class Active:
    """One active constraint at the optimum: kind, FAP index (or face axis), multiplier.

    Multipliers belong to the lifted problem in venue units: minimise ``sigma = s^2`` subject to
    ``|x - p_i|^2 - sigma a_i^2 <= 0`` (coverage), ``d^2 - |x - p_j|^2 <= 0`` (separation) and
    the box faces; coverage multipliers satisfy ``sum mu_i a_i^2 = 1``.
    """

    kind: str  # "coverage" | "separation" | "venue_min" | "venue_max"
    index: int  # FAP index, or axis 0..2 for faces
    multiplier: float


@dataclass(frozen=True)
class CenterResult:
    """Result of :func:`weighted_center`.

    ``s`` is the minimum of ``max_i |x - p_i| / a_i`` (so the power is ``20 log10 s``);
    ``feasible`` is False only when no point of the venue keeps the separation from every FAP.
    """

    x: NDArray[np.float64]
    s: float
    feasible: bool
    separation_active: bool
    iterations: int
    active: tuple[Active, ...]
    dual_weights: NDArray[np.float64]
    kkt_residual: float
    message: str = ""
    candidates_evaluated: int = 0
    # the weak-duality bound of :func:`dual_lower_bound_s` on these weights, when already known
    dual_lower_bound_s: float | None = None
    # (FAP index, weight) of the positive dual weights by index, when already known
    dual_weights_on: tuple[tuple[int, float], ...] | None = None


_EMPTY3 = np.zeros((0, 3))
_ROLL1 = np.array([1, 2, 0])
_ROLL2 = np.array([2, 0, 1])
_EYE3 = np.eye(3)


class _Table:
    """Every constraint of one problem as rows of arrays (normalised units).

    Codes: coverage of FAP i = i, separation of FAP i = n + i, venue face f = 2n + f with
    f = 2 * axis + side (side 0: min, 1: max). The last row is a zero dummy for empty slots.
    """

    def __init__(
        self,
        P: NDArray[np.float64],
        alpha: NDArray[np.float64],
        d: float,
        faces_val: NDArray[np.float64],
    ):
        n = len(P)
        self.n = n
        m = 2 * n + 6
        self.pt = np.zeros((m + 1, 3))
        self.pt[:n] = P
        self.pt[n : 2 * n] = P
        self.alpha = np.zeros(m + 1)
        self.alpha[:n] = alpha
        self.e = np.zeros(m + 1)
        self.e[n : 2 * n] = -d * d
        self.fval = np.zeros(m + 1)
        self.fval[2 * n : 2 * n + 6] = faces_val
        self.kind = np.full(m + 1, -1)
        self.kind[:n] = COVERAGE
        self.kind[n : 2 * n] = SEPARATION
        self.kind[2 * n : 2 * n + 6] = FACE
        self.key = np.zeros(m + 1, dtype=np.int64)  # FAP index, or face axis
        self.key[:n] = np.arange(n)
        self.key[n : 2 * n] = np.arange(n)
        self.key[2 * n : 2 * n + 6] = np.arange(6) // 2


@lru_cache(maxsize=64)
def _combinations(m: int, r: int) -> NDArray[np.int64]:
    """All r-combinations of range(m) as an (count, r) array (cached, read-only)."""
    if r == 0:
        return _frozen(np.zeros((1, 0), dtype=np.int64))
    return _frozen(
        np.array(list(itertools.combinations(range(m), r)), dtype=np.int64).reshape(-1, r)
    )


def _frozen(*arrays):
    """Mark cached arrays read-only, so that no caller can change what later callers get."""
    for arr in arrays:
        arr.setflags(write=False)
    return arrays[0] if len(arrays) == 1 else arrays


class _SigTable:
    """A stand-in table for a working-set signature: kind and key per position (+ dummy)."""

    def __init__(self, sig: tuple[tuple[int, int], ...]):
        self.kind = np.array([k for k, _ in sig] + [-1], dtype=np.int64)
        self.key = np.array([k for _, k in sig] + [-1], dtype=np.int64)


@lru_cache(maxsize=4096)
def _subset_slots(
    sig: tuple[tuple[int, int], ...], must_last: bool
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Candidate subsets of a working set with signature ``sig`` as positions (see _slots)."""
    pos = _padded_subsets(len(sig), must_last)
    st = _SigTable(sig)
    # position -1 must read the dummy entry, which is the last one
    return _frozen(*_slots(np.where(pos < 0, len(sig), pos), st, dummy=len(sig)))


def _slots(
    combos: NDArray[np.int64], table, dummy: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Turn rows of indices (``dummy`` = empty) into (point_slots (n,4), face_slots (n,3)).

    Keeps rows with at least one coverage constraint and at most one face per axis; a FAP appears
    at most once per kind. Empty slots are -1.
    """
    kind = table.kind[combos]  # -1 for the dummy
    key = table.key[combos]
    is_face = kind == FACE
    is_pt = (kind == COVERAGE) | (kind == SEPARATION)
    ok = (kind == COVERAGE).any(axis=1)
    r = combos.shape[1]
    for a in range(r):
        for b in range(a + 1, r):
            # one face per axis; a FAP may appear twice only as coverage + separation (a FAP
            # pinned on its sphere: an affinely dependent subset, solved by _lifted_points)
            same = key[:, a] == key[:, b]
            ok &= ~(is_pt[:, a] & is_pt[:, b] & same & (kind[:, a] == kind[:, b]))
            ok &= ~(is_face[:, a] & is_face[:, b] & same)
    combos, is_face, is_pt, key = combos[ok], is_face[ok], is_pt[ok], key[ok]
    order = np.argsort(~is_pt, axis=1, kind="stable")
    ps = np.take_along_axis(np.where(is_pt, combos, -1), order, axis=1)
    pslots = np.full((len(combos), 4), -1, dtype=np.int64)
    pslots[:, : min(r, 4)] = ps[:, :4]
    fslots = np.full((len(combos), 3), -1, dtype=np.int64)
    for ax in range(3):
        mask = is_face & (key == ax)
        fslots[:, ax] = np.where(mask, combos, -1).max(axis=1)
    return pslots, fslots


def _solve_gram(H: NDArray[np.float64], b0: NDArray[np.float64], dal: NDArray[np.float64]):
    """Solve ``H g = [b0, dal]`` for a stack of symmetric 3x3 ``H`` by the adjugate (row cross
    products, all three at once: ``cof[:, i] = H[i+1] x H[i+2]``). ``ok`` flags the systems that
    are not (nearly) singular, by the Hadamard ratio; the others' ``g`` is garbage."""
    R1 = H[:, _ROLL1, :]
    R2 = H[:, _ROLL2, :]
    cof = R1[:, :, _ROLL1] * R2[:, :, _ROLL2] - R1[:, :, _ROLL2] * R2[:, :, _ROLL1]
    det = (H[:, 0, :] * cof[:, 0, :]).sum(-1)
    ok = np.abs(det) > 1e-10 * (H[:, 0, 0] * H[:, 1, 1] * H[:, 2, 2])
    g = (cof @ np.stack([b0, dal], axis=2)) / (det + ~ok)[:, None, None]
    return g, ok


def _stationary_points(
    table: _Table,
    pslots: NDArray[np.int64],
    fslots: NDArray[np.int64],
    degenerate_out: list | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Stationary points of every subset at once: ``(x (m, 3), subset row (m,))``.

    Relative to the subset's first FAP point ``p0`` with ``D_t = p_t - p0`` (free coordinates),
    the differences of the sphere equations give ``H gamma = b0 - sigma dalpha / 2`` with
    ``H = D D^T``; the first sphere then gives a quadratic in ``sigma``.
    """
    n = len(pslots)
    if n == 0:
        return _EMPTY3, np.zeros(0, dtype=np.int64)
    P = table.pt[pslots]  # (n, 4, 3); the -1 slots read the zero dummy row
    valid = pslots >= 0
    v1 = valid[:, 1:].astype(float)
    alpha = table.alpha[pslots]
    ce = table.e[pslots]
    has_faces = bool((fslots >= 0).any())
    if has_faces:
        fixed = (fslots >= 0).astype(float)  # (n, 3)
        free = 1.0 - fixed
        fval = table.fval[fslots] * fixed
        ce = ce + (((fval[:, None, :] - P) ** 2) * fixed[:, None, :]).sum(-1)
        ce *= valid
        P0 = P[:, :1, :] * free[:, None, :]
        D = (P[:, 1:, :] - P[:, :1, :]) * (free[:, None, :] * v1[:, :, None])
    else:
        P0 = P[:, :1, :]
        D = (P[:, 1:, :] - P0) * v1[:, :, None]
    H = D @ D.transpose(0, 2, 1)
    H += _EYE3 * (1.0 - v1)[:, :, None]
    b0 = 0.5 * ((D * D).sum(-1) + (ce[:, 1:] - ce[:, :1])) * v1
    dal = (alpha[:, 1:] - alpha[:, :1]) * v1
    g, ok = _solve_gram(H, b0, dal)
    if degenerate_out is not None:
        degenerate_out.append(~ok)
    g0, g1 = g[:, :, 0], -0.5 * g[:, :, 1]
    A = -0.5 * (g1 * dal).sum(-1)
    B = -(g0 * dal).sum(-1) - alpha[:, 0]
    C = (g0 * b0).sum(-1) + ce[:, 0]
    sig = _quadratic_roots(A, B, C)  # (n, 2)
    good = (ok[:, None] & (sig >= -1e-12) & (sig < np.inf)).ravel()  # nan compares False
    gam = g0[:, None, :] + np.maximum(sig, 0.0)[:, :, None] * g1[:, None, :]  # (n, 2, 3)
    x = P0 + gam @ D  # (n, 2, 3)
    if has_faces:
        x = x + fval[:, None, :]
    return x.reshape(-1, 3)[good], np.repeat(np.arange(n), 2)[good]


_CONIC_ANGLES = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)


def _lifted_points(
    table: _Table, pslots: NDArray[np.int64], fslots: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Points where every constraint of a subset is tight, without the affine-hull condition.

    Needed for stationary points with affinely dependent FAPs (coplanar four, collinear three, a
    FAP both covering and pinned at its separation), where the separation multipliers cancel
    the coverage ones and ``x`` leaves the affine hull. In ``u = (x, q = |x|^2, sigma)`` every
    sphere and face is linear: with a one-dimensional solution set ``q = |x|^2`` leaves at most
    two points (e.g. a mirror pair off a plane of FAPs); with a two-dimensional one the points
    form a conic (e.g. a circle around a line of FAPs), on which every point is equally good
    for the subset, and the conic is sampled.
    """
    n = len(pslots)
    if n == 0:
        return _EMPTY3, np.zeros(0, dtype=np.int64)
    P = table.pt[pslots]
    valid = (pslots >= 0).astype(float)
    A = np.zeros((n, 7, 5))
    b = np.zeros((n, 7))
    A[:, :4, :3] = -2.0 * P * valid[:, :, None]
    A[:, :4, 3] = valid
    A[:, :4, 4] = -table.alpha[pslots] * valid
    b[:, :4] = (-(P * P).sum(-1) - table.e[pslots]) * valid
    fixed = (fslots >= 0).astype(float)
    for ax in range(3):
        A[:, 4 + ax, ax] = fixed[:, ax]
        b[:, 4 + ax] = table.fval[fslots[:, ax]] * fixed[:, ax]
    U, S, Vh = np.linalg.svd(A)  # (n,7,7), (n,5), (n,5,5)
    tol = 1e-10 * np.maximum(S[:, :1], 1e-300)
    rank = (S > tol).sum(-1)
    Sinv = np.where(S > tol, 1.0 / np.where(S > tol, S, 1.0), 0.0)
    up = np.einsum("nji,nj,nkj,nk->ni", Vh, Sinv, U[:, :, :5], b)  # least-norm particular solution
    xs, rows = [], []
    # one-dimensional solution sets: a quadratic
    one = np.nonzero(rank == 4)[0]
    if len(one):
        nv = Vh[one, 4, :]
        xp, qp = up[one, :3], up[one, 3]
        nx, nq = nv[:, :3], nv[:, 3]
        roots = _quadratic_roots(
            (nx * nx).sum(-1), 2.0 * (xp * nx).sum(-1) - nq, (xp * xp).sum(-1) - qp
        )
        for r in range(2):
            t = roots[:, r]
            sig = up[one, 4] + t * nv[:, 4]
            good = np.isfinite(t) & (sig >= -1e-12)
            xs.append((xp + t[:, None] * nx)[good])
            rows.append(one[good])
    # two-dimensional solution sets: sample the conic |x|^2 = q
    two = np.nonzero(rank == 3)[0]
    if len(two):
        N = Vh[two, 3:5, :]  # (m, 2, 5)
        xp, qp = up[two, :3], up[two, 3]
        Nx, Nq = N[:, :, :3], N[:, :, 3]
        Q = Nx @ Nx.transpose(0, 2, 1)  # (m, 2, 2)
        lin = 2.0 * (Nx @ xp[:, :, None])[:, :, 0] - Nq  # (m, 2)
        c = (xp * xp).sum(-1) - qp
        det = Q[:, 0, 0] * Q[:, 1, 1] - Q[:, 0, 1] ** 2
        okq = det > 1e-14
        detq = np.where(okq, det, 1.0)
        Qi = (
            np.stack(
                [np.stack([Q[:, 1, 1], -Q[:, 0, 1]], -1), np.stack([-Q[:, 0, 1], Q[:, 0, 0]], -1)],
                -2,
            )
            / detq[:, None, None]
        )
        tc = -0.5 * (Qi @ lin[:, :, None])[:, :, 0]
        R = (tc * (Q @ tc[:, :, None])[:, :, 0]).sum(-1) - c
        okq &= R >= 0
        if okq.any():
            m_ok = np.nonzero(okq)[0]
            L = np.linalg.cholesky(Q[m_ok] + 1e-300 * np.eye(2))
            circ = np.stack([np.cos(_CONIC_ANGLES), np.sin(_CONIC_ANGLES)], -1)  # (12, 2)
            # t = tc + sqrt(R) L^-T e(theta)
            LiT = np.linalg.inv(L).transpose(0, 2, 1)
            T = tc[m_ok, None, :] + np.sqrt(R[m_ok])[:, None, None] * np.einsum(
                "mij,aj->mai", LiT, circ
            )
            u = up[two[m_ok], None, :] + np.einsum("mai,mik->mak", T, N[m_ok])
            good = u[:, :, 4] >= -1e-12
            xs.append(u[:, :, :3][good])
            rows.append(
                np.repeat(two[m_ok], len(_CONIC_ANGLES)).reshape(-1, len(_CONIC_ANGLES))[good]
            )
    if not xs:
        return _EMPTY3, np.zeros(0, dtype=np.int64)
    return np.vstack(xs), np.concatenate(rows)


def _quadratic_roots(
    A: NDArray[np.float64], B: NDArray[np.float64], C: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Roots of ``A s^2 + B s + C``, shape (n, 2), numerically stable; non-finite where none.

    With ``A = 0`` the second root is the linear one, ``-C / B``.
    """
    # Callers hold np.errstate(all="ignore"). A slightly negative discriminant (rounding) is
    # taken as zero; a clearly negative one has no real root (nan).
    disc = B * B - 4.0 * A * C
    qq = -0.5 * (
        B + np.copysign(np.sqrt(np.where(disc >= -1e-9 * B * B, np.maximum(disc, 0.0), np.nan)), B)
    )
    return np.stack([qq / A, C / qq], axis=1)


@lru_cache(maxsize=64)
def _padded_subsets(w: int, must_last: bool) -> NDArray[np.int64]:
    """Positions of the subsets of a working set of size ``w`` (size 1..4), padded with -1.

    With ``must_last`` only subsets holding the last position ``w - 1``.
    """
    rows = []
    if must_last:
        for r in range(0, min(3, w - 1) + 1):
            c = _combinations(w - 1, r)
            rows.append(np.hstack([c, np.full((len(c), 1), w - 1), np.full((len(c), 3 - r), -1)]))
    else:
        for r in range(1, min(4, w) + 1):
            c = _combinations(w, r)
            rows.append(np.hstack([c, np.full((len(c), 4 - r), -1)]))
    return _frozen(np.vstack(rows).astype(np.int64))


_ROW_PAIRS = np.repeat(np.arange(4096), 2)


@lru_cache(maxsize=64)
def _coverage_subsets(w: int):
    """Subsets (size 1..4) of ``w`` coverage constraints: positions (``w`` = empty slot),
    validity of slots 1..3, and the identity padding of H for empty slots."""
    pos = _padded_subsets(w, False)
    pos = np.where(pos < 0, w, pos)
    v1 = (pos[:, 1:] < w).astype(float)
    return _frozen(pos, v1, v1[:, :, None], np.eye(3) * (1.0 - v1)[:, :, None])


class _Solver:
    """State of one exact solve (normalised units)."""

    def __init__(self, P, a, lo, hi, d):
        self.P, self.a, self.lo, self.hi, self.d = P, a, lo, hi, d
        self.d_min = d * (1.0 - _SEP_RTOL)  # the separation as checked (candidates carry rounding)
        self.n = n = len(P)
        self.inv_a = 1.0 / a
        self.alpha = a * a
        self.P_ext = np.zeros((n + 1, 3))  # a zero row at index n for empty subset slots
        self.P_ext[:n] = P
        self.alpha_ext = np.zeros(n + 1)
        self.alpha_ext[:n] = self.alpha
        self.faces_val = np.array([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]])
        self._table: _Table | None = None
        self.x_final: NDArray[np.float64] = np.zeros(3)  # the answer, for the certificate
        self.dummy = 2 * n + 6
        self.evaluated = 0
        self._dist_cache: tuple[tuple[int, ...], NDArray[np.float64]] | None = None
        self.at_convex: tuple[
            NDArray[np.float64], ...
        ] = ()  # (x, distances, values) at the convex optimum

    @property
    def table(self) -> _Table:
        if self._table is None:
            self._table = _Table(self.P, self.alpha, self.d, self.faces_val)
        return self._table

    # --- candidates -------------------------------------------------------------------------
    def candidates(self, codes: list[int], must_last: bool, degenerate: bool = False):
        """Stationary points of the subsets of ``codes`` and the constraint codes of each.

        ``must_last``: only subsets holding the last code (the non-convex phase, where the
        subsets are built directly, see :meth:`_subsets_with_newcomer`). With ``degenerate``,
        subsets whose FAPs are affinely dependent also get the points of :func:`_lifted_points`.
        """
        t = self.table
        if must_last:
            pslots, fslots = _slots(self._subsets_with_newcomer(codes), t, self.dummy)
        else:
            sig = []
            label: dict[int, int] = {}
            for c in codes:
                kd = int(t.kind[c])
                key = int(t.key[c]) if kd == FACE else label.setdefault(int(t.key[c]), len(label))
                sig.append((kd, key))
            ppos, fpos = _subset_slots(tuple(sig), False)
            ext = np.array(codes, dtype=np.int64)
            pslots = np.where(ppos >= 0, ext[ppos], -1)
            fslots = np.where(fpos >= 0, ext[fpos], -1)
        deg: list | None = [] if degenerate else None
        X, rows = _stationary_points(t, pslots, fslots, deg)
        if deg is not None and deg[0].any():
            idx = np.nonzero(deg[0])[0]
            X2, r2 = _lifted_points(t, pslots[idx], fslots[idx])
            X = np.vstack([X, X2])
            rows = np.concatenate([rows, idx[r2]])
        members = np.hstack([pslots, fslots])[rows]
        return X, members

    def _subsets_with_newcomer(self, codes: list[int]) -> NDArray[np.int64]:
        """Subsets of at most four constraints that hold the newcomer ``codes[-1]``, as rows of
        codes padded with the dummy. Built from the few coverage/face constraints and the many
        separation ones apart, and only with separation spheres that meet each other (and the
        newcomer's): a stationary point lies on all of its spheres at once."""
        t, d = self.table, self.d
        h = codes[-1]
        others = np.array(codes[:-1], dtype=np.int64)
        kinds = t.kind[others]
        Q = others[kinds != SEPARATION]
        R = others[kinds == SEPARATION]
        h_sep = t.kind[h] == SEPARATION
        h_cov = t.kind[h] == COVERAGE
        if h_sep and len(R):
            R = R[((t.pt[R] - t.pt[h]) ** 2).sum(-1) <= (2 * d) ** 2 * (1 + 1e-9)]
        adj = np.zeros((len(R), len(R)), dtype=bool)
        if len(R) > 1:
            diff = t.pt[R][:, None, :] - t.pt[R][None, :, :]
            adj = (diff * diff).sum(-1) <= (2 * d) ** 2 * (1 + 1e-9)
        blocks = []
        # with a coverage newcomer, three spheres give the points they gave already (with another
        # coverage constraint, which only sets sigma): those are in the pool, updated for h
        max_s = 2 if h_cov else 3
        for r_s in range(0, min(max_s, len(R)) + 1):
            if r_s == 0:
                rs = np.zeros((1, 0), dtype=np.int64)
            elif r_s == 1:
                rs = R[:, None]
            else:
                pairs = np.argwhere(np.triu(adj, 1))
                if r_s == 2:
                    rs = R[pairs]
                else:
                    k = np.arange(len(R))
                    ok = (
                        (k[None, :] > pairs[:, 1:2])
                        & adj[pairs[:, 0]][:, k]
                        & adj[pairs[:, 1]][:, k]
                    )
                    pi, kk = np.nonzero(ok)
                    rs = np.column_stack([R[pairs[pi, 0]], R[pairs[pi, 1]], R[kk]])
            if not len(rs):
                continue
            for r_q in range(0, 3 - r_s + 1):
                if r_q > len(Q):
                    break
                if r_q == 0 and not h_cov:
                    continue  # no coverage constraint at all
                qs = Q[_combinations(len(Q), r_q)]
                if h_sep and r_s == 2 and r_q == 1:
                    # three spheres fix the point by themselves: one coverage constraint is enough
                    # (it only sets sigma, and every candidate is judged against all of W anyway)
                    qs = qs[t.kind[qs[:, 0]] == COVERAGE][:1]
                    if not len(qs):
                        continue
                rows = np.hstack(
                    [
                        np.full((len(qs) * len(rs), 1), h),
                        np.repeat(qs, len(rs), axis=0),
                        np.tile(rs, (len(qs), 1)),
                    ]
                )
                blocks.append(
                    np.hstack([rows, np.full((len(rows), 4 - rows.shape[1]), self.dummy)])
                )
        if not blocks:
            return np.zeros((0, 4), dtype=np.int64)
        return np.vstack(blocks)

    def screen(self, X, codes: list[int]):
        """f_W (max over W's coverage constraints) of many points, and their feasibility for W's
        separation and faces."""
        c = np.asarray(codes)
        cov = c[self.table.kind[c] == COVERAGE]
        f = (
            np.sqrt(((X[:, None, :] - self.P[cov][None]) ** 2).sum(-1)) * self.inv_a[cov][None]
        ).max(axis=1)
        self.evaluated += len(X)
        return f, self.feasible(X, codes)

    def feasible(self, X, codes: list[int]) -> NDArray[np.bool_]:
        c = np.asarray(codes)
        kinds = self.table.kind[c]
        feas = np.ones(len(X), dtype=bool)
        sep = c[kinds == SEPARATION] - self.n
        if len(sep) > 16 and len(X):  # only spheres that reach the points' bounding box
            Ps = self.P[sep]
            near = ((Ps >= X.min(axis=0) - self.d) & (Ps <= X.max(axis=0) + self.d)).all(axis=1)
            sep = sep[near]
        if len(sep) and len(X) * len(sep) > 200_000:  # big batches: a k-d tree of the spheres
            from scipy.spatial import cKDTree

            near, _ = cKDTree(self.P[sep]).query(X, k=1, distance_upper_bound=self.d_min)
            feas &= ~np.isfinite(near)
        elif len(sep):
            Ps = self.P[sep]
            xx = (X * X).sum(-1)[:, None]
            pp = (Ps * Ps).sum(-1)[None, :]
            d2 = xx - 2.0 * (X @ Ps.T) + pp  # one matrix product; rounding ~1e-16 (xx + pp)
            thr = self.d_min**2
            ok = d2 >= thr
            # too close to call (a candidate on its own spheres): exact distances for those pairs
            ui, uj = np.nonzero(np.abs(d2 - thr) <= 1e-12 * (xx + pp))
            if len(ui):
                ok[ui, uj] = ((X[ui] - Ps[uj]) ** 2).sum(-1) >= thr
            feas &= ok.all(axis=1)
        for fc in c[kinds == FACE] - 2 * self.n:
            ax, side = divmod(int(fc), 2)
            if side == 0:
                feas &= X[:, ax] >= self.faces_val[fc] - _LEN_TOL
            else:
                feas &= X[:, ax] <= self.faces_val[fc] + _LEN_TOL
        return feas

    def values(self, x):
        """Distances from ``x`` to every FAP and their coverage values ``|x - p_i| / a_i``."""
        diff = self.P - x
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        return dist, dist * self.inv_a

    # --- phases -----------------------------------------------------------------------------
    def convex(self, max_it: int):
        """Box + coverage only: W = current basis plus the worst violators.

        Returns ``x, s, basis, iterations, beta`` where ``beta`` are the barycentric weights of
        ``x`` over the basis FAPs when the basis has no venue face (else None).
        """
        n = self.n
        x = np.minimum(np.maximum(self.P.sum(axis=0) / n, self.lo), self.hi)
        _, v = self.values(x)
        k = min(n, 6)
        top = np.argsort(-v)[:k] if n <= 64 else np.argpartition(-v, k - 1)[:k]
        codes = [int(i) for i in top]
        it = 0
        while True:
            it += 1
            if it > max_it:
                raise RuntimeError("exact solver: iteration limit (please report this scenario)")
            beta = None
            if max(codes) < n:  # coverage only: the lean path
                x, fW, basis, beta = self._coverage_step(codes)
            else:
                X, members = self.candidates(codes, must_last=False)
                f, feas = self.screen(X, codes)
                if not feas.any():
                    raise RuntimeError("exact solver: no stationary point for the working set")
                best = int(np.argmin(np.where(feas, f, np.inf)))
                x, fW = X[best], float(f[best])
                basis = [int(c) for c in members[best] if c >= 0]
            dist, v = self.values(x)
            viol = (v - fW * (1 + _REL_TOL)) * self.a
            outside = np.stack([self.lo - x, x - self.hi], axis=1).ravel() - _LEN_TOL
            if outside.max() > 0:
                viol = np.concatenate([viol, outside])
            if viol.max() <= 0:  # the optimum over W is feasible for every constraint
                self.at_convex = (x, dist, v)
                return x, fW, basis, it, beta
            m = len(viol)
            order = np.argsort(-viol)[:4] if m <= 64 else np.argpartition(-viol, 3)[:4]
            worst = [int(i) for i in order if viol[i] > 0]
            if not worst:
                self.at_convex = (x, dist, v)
                return x, fW, basis, it, beta
            add = [i if i < n else 2 * n + (i - n) for i in worst]
            codes = basis + [c for c in add if c not in basis]

    def _coverage_step(self, codes: list[int]):
        """Exact optimum over a working set of coverage constraints only (no box, no separation)."""
        w = len(codes)
        pos, v1, v1e, pad = _coverage_subsets(w)
        idx = np.array(codes + [self.n])[pos]  # empty slots read the zero row at index n
        Pp = self.P_ext[idx]
        al = self.alpha_ext[idx]
        P0 = Pp[:, :1, :]
        D = (Pp[:, 1:, :] - P0) * v1e
        H = D @ D.transpose(0, 2, 1) + pad
        b0 = 0.5 * (D * D).sum(-1)
        dal = (al[:, 1:] - al[:, :1]) * v1
        g, ok = _solve_gram(H, b0, dal)
        g0, g1 = g[:, :, 0], -0.5 * g[:, :, 1]
        sig = _quadratic_roots(
            -0.5 * (g1 * dal).sum(-1), -(g0 * dal).sum(-1) - al[:, 0], (g0 * b0).sum(-1)
        )
        good = (ok[:, None] & (sig >= -1e-12) & (sig < np.inf)).ravel()
        gam = (g0[:, None, :] + np.maximum(sig, 0.0)[:, :, None] * g1[:, None, :]).reshape(-1, 3)[
            good
        ]
        rows = _ROW_PAIRS[: 2 * len(pos)][good]
        X = P0[rows, 0, :] + np.einsum("mi,mij->mj", gam, D[rows])
        # pick by f^2 over W from the exact differences (a few candidates times |W| <= 8 FAPs)
        diff = X[:, None, :] - self.P[codes][None]
        f2 = ((diff * diff).sum(-1) * (self.inv_a[codes] ** 2)).max(axis=1)
        best = int(np.argmin(f2))
        xb = X[best]
        fb = float(np.sqrt(f2[best]))
        self.evaluated += len(X)
        r = rows[best]
        beta = np.concatenate([[1.0 - gam[best].sum()], gam[best]])
        members = [codes[i] for i in pos[r] if i < w]
        return xb, fb, members, beta[: len(members)]

    def _admit(self, h, codes, n_basis, pool_X, pool_m, pool_f, x_prev):
        """Add constraint ``h`` to the working set: update the pool for it, add the stationary
        points of the subsets holding it (and sphere probes), keep those feasible for W."""
        n = self.n
        codes.append(h)
        first = len(codes) == n_basis + 1
        X, members = self.candidates(codes, must_last=not first, degenerate=True)
        if len(pool_X):  # the pool only needs the newcomer: it is feasible for the rest of W
            if h < n:  # coverage: f_W may rise
                dh = np.sqrt(((pool_X - self.P[h]) ** 2).sum(-1)) * self.inv_a[h]
                pool_f = np.maximum(pool_f, dh)
            else:  # separation or face: some points leave
                keep = self.feasible(pool_X, [h])
                pool_X, pool_m, pool_f = pool_X[keep], pool_m[keep], pool_f[keep]
            seps = [h] if n <= h < 2 * n else []
        else:
            seps = [c for c in codes if n <= c < 2 * n]
        probes = _sphere_probes(seps, n, self.P, self.d, x_prev)
        Xn = np.vstack([X, probes])
        mn = np.vstack([members, np.full((len(probes), 7), -1)])
        f, feas = self.screen(Xn, codes)
        return (
            np.vstack([pool_X, Xn[feas]]),
            np.vstack([pool_m, mn[feas]]),
            np.concatenate([pool_f, f[feas]]),
        )

    def _tie_break(self, X, codes: list[int]) -> int:
        """Among points of equal f_W: the one with the lowest value over the FAPs that are not
        pinned on their own separation sphere (the largest second-smallest margin)."""
        c = np.asarray(codes)
        kinds = self.table.kind[c]
        cov = c[kinds == COVERAGE]
        both = np.intersect1d(cov, c[kinds == SEPARATION] - self.n)
        vals = np.sqrt(((X[:, None, :] - self.P[cov][None]) ** 2).sum(-1)) * self.inv_a[cov][None]
        for j in both:
            on = np.abs(np.sqrt(((X - self.P[j]) ** 2).sum(-1)) - self.d) <= 2 * _SEP_RTOL * self.d
            vals[on, int(np.nonzero(cov == j)[0][0])] = -np.inf
        return int(np.argmin(vals.max(axis=1)))

    def nonconvex(self, basis: list[int], x: NDArray[np.float64], max_it: int):
        """Separation binding: W only grows; a pool keeps every stationary point found so far,
        so each restricted problem is solved globally and only subsets holding the newcomer are
        new. Returns x, s, basis, iterations, feasible."""
        n = self.n
        dist, _ = self.values(x)
        h = n + int(np.argmax(self.d - dist))
        codes = list(basis)
        pool_X = np.zeros((0, 3))
        pool_m = np.zeros((0, 7), dtype=np.int64)
        pool_f = np.zeros(0)
        x_prev = x
        it = 0
        s_lb = float(self.values(x)[1].max())
        try_region = n >= _REGION_MIN_N
        while True:
            it += 1
            if it > max_it:
                raise RuntimeError("exact solver: iteration limit (please report this scenario)")
            if try_region and it > _REGION_AFTER:
                if len(pool_f):
                    s_lb = max(s_lb, float(pool_f.min()))
                res = self.region([c for c in codes if c < n], s_lb, x_prev, max_it)
                if res is not None:
                    xr, fr, mem, it_r, ok = res
                    return xr, fr, mem, it + it_r, ok
                try_region = False  # degenerate: go on incrementally
            pool_X, pool_m, pool_f = self._admit(
                h, codes, len(basis), pool_X, pool_m, pool_f, x_prev
            )
            if not len(pool_f):
                return x_prev, float("nan"), codes, it, False
            best = int(np.argmin(pool_f))
            tie = np.nonzero(pool_f <= pool_f[best] * (1 + 1e-9) + 1e-15)[0]
            if len(tie) > 1:  # a FAP pinned on its sphere fixes s: break the tie for the others
                best = int(tie[self._tie_break(pool_X[tie], codes)])
            x, fW = pool_X[best], float(pool_f[best])
            x_prev = x
            dist, v = self.values(x)
            viol = np.concatenate(
                [
                    (v - fW * (1 + _REL_TOL)) * self.a,
                    self.d_min - dist,
                    np.stack([self.lo - x, x - self.hi], axis=1).ravel() - _LEN_TOL,
                ]
            )
            viol[codes] = -np.inf
            k = int(np.argmax(viol))
            if viol[k] <= 0:
                m = pool_m[best]
                mem = [int(c) for c in m if c >= 0] or list(codes)
                return x, fW, mem, it, True
            h = k  # one at a time: adding every sphere the point is inside at once grows W far more

    # --- separation phase for dense networks: the free space from a Delaunay triangulation ----
    def region(self, cov: list[int], s_lb: float, x_prev: NDArray[np.float64], max_it: int):
        """Separation phase by region: every constraint that can matter, at once.

        For a level ``s`` the candidates live in ``L(s) = {x in box : f_Q(x) <= s}`` (``Q`` the
        coverage constraints known to matter) and only the spheres that meet ``L(s)`` (the
        *core*) can exclude one. A feasible stationary point lies on spheres whose Voronoi
        cell, face or edge reaches distance ``d`` from its FAPs; the Delaunay triangulation of
        the core and a margin around it names those few singles, pairs and triples
        (:func:`_free_structures`), so the dense arrangement of spheres is never enumerated.
        Within ``L(s)`` the enumeration is complete, so its best feasible point is the optimum
        for ``Q``; a coverage violator joins ``Q`` and the step is redone. ``s`` starts just
        above ``s_lb`` (a lower bound on the optimum) and grows until ``L(s)`` holds a feasible
        point. Returns ``None`` when qhull cannot triangulate (degenerate input): the caller
        goes on with the incremental phase.
        """
        n = self.n
        cov = list(dict.fromkeys(int(c) for c in cov))
        s_lb = max(s_lb, 1e-9)  # (a lone FAP: s may start at zero)
        faces_all = [2 * n + f for f in range(6)]
        step = _REGION_STEP
        ub = np.inf  # f (all FAPs) at the best feasible point known
        tri: _FreeSpace | None = None
        it = 0
        while True:
            it += 1
            if it > max_it:
                raise RuntimeError("exact solver: iteration limit (please report this scenario)")
            ci = np.array(cov, dtype=np.int64)
            s_try = min(s_lb * (1.0 + step), ub)
            if tri is None or s_try > tri.s_big:
                tri = _free_structures(self, self._core(ci, s_try, _REGION_MARGIN * self.d), s_try)
                if tri is None:
                    return None
            core = self._core(ci, s_try, 0.0)
            ub = min(ub, self._vertex_bound(core, cov, ci, s_try, tri))
            if ub < s_try:  # a free vertex below the level: the level comes down to it
                s_try = ub
                core = self._core(ci, s_try, 0.0)
            X, members = self._region_candidates(core, cov, ci, s_try, tri, x_prev)
            codes = cov + [n + int(j) for j in core] + faces_all
            f, feas = self.screen(X, codes)
            ok = feas & (f <= s_try * (1.0 + 1e-12))
            if not ok.any():
                if self._f(self._corners(), ci).max() <= s_try:  # L(s) is the whole venue
                    return x_prev, float("nan"), codes, it, False
                s_lb, step = s_try, _REGION_GROWTH * step  # nothing feasible below s_try
                continue
            idx = np.nonzero(ok)[0]
            best = int(idx[np.argmin(f[idx])])
            tie = idx[f[idx] <= f[best] * (1 + 1e-9) + 1e-15]
            if len(tie) > 1:  # a FAP pinned on its sphere fixes s: break the tie for the others
                best = int(tie[self._tie_break(X[tie], codes)])
            x, fW = X[best], float(f[best])
            _, v = self.values(x)
            ub = min(ub, float(v.max()))
            k = int(np.argmax(v))
            if v[k] > fW * (1 + _REL_TOL) and k not in cov:
                cov.append(k)
                s_lb = max(s_lb, fW)  # f_Q' >= f_Q everywhere: its minimum is no lower
                continue
            mem = [int(c) for c in members[best] if c >= 0] or list(codes)
            return x, fW, mem, it, True

    def _vertex_bound(self, core, cov, ci, s, tri: _FreeSpace) -> float:
        """``f`` (every FAP) at the best free vertex of three spheres inside ``L(s)``, or inf:
        a cheap upper bound that usually lands right next to the optimum."""
        n, t = self.n, self.table
        in_core = np.zeros(n, dtype=bool)
        in_core[core] = True
        tris = tri.tris[in_core[tri.tris].all(axis=1)]
        if not len(tris):
            return np.inf
        rows = np.hstack([n + tris, np.full((len(tris), 1), cov[0])])
        pslots, fslots = _slots(rows, t, self.dummy)
        X, _ = _stationary_points(t, pslots, fslots)
        if not len(X):
            return np.inf
        f, feas = self.screen(X, cov + [n + int(j) for j in core] + [2 * n + k for k in range(6)])
        X = X[feas & (f <= s)]
        if not len(X):
            return np.inf
        diff = X[:, None, :] - self.P[None]
        return float(
            (np.sqrt(np.einsum("mjk,mjk->mj", diff, diff)) * self.inv_a[None]).max(axis=1).min()
        )

    def _core(self, ci: NDArray[np.int64], s: float, extra: float) -> NDArray[np.int64]:
        """FAPs whose sphere (radius ``d + extra``) can meet ``L(s)``: within reach of every
        coverage ball ``B(p_i, a_i s)`` of ``ci`` and of the venue."""
        key = tuple(ci.tolist())
        if self._dist_cache is None or self._dist_cache[0] != key:
            Pc = self.P[ci]
            diff = self.P[:, None, :] - Pc[None]
            self._dist_cache = (key, np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)))
        dist = self._dist_cache[1]
        r = self.d + extra
        ok = (dist <= self.a[ci][None, :] * s + r * (1 + 1e-9)).all(axis=1)
        ok &= ((self.P >= self.lo - r) & (self.P <= self.hi + r)).all(axis=1)
        return np.nonzero(ok)[0]

    def _f(self, X: NDArray[np.float64], ci: NDArray[np.int64]) -> NDArray[np.float64]:
        """``f_Q``: the largest coverage value over the FAPs ``ci``, for many points."""
        diff = X[:, None, :] - self.P[ci][None]
        return (np.sqrt(np.einsum("mjk,mjk->mj", diff, diff)) * self.inv_a[ci][None]).max(axis=1)

    def _corners(self) -> NDArray[np.float64]:
        return np.array(
            [[(self.lo, self.hi)[(k >> ax) & 1][ax] for ax in range(3)] for k in range(8)]
        )

    def _region_candidates(self, core, cov, ci, s, tri: _FreeSpace, x_prev):
        """Stationary points of every subset that can be optimal inside ``L(s)``: coverage
        and venue faces, with none, one free sphere, one free pair or one free triple."""
        n, t = self.n, self.table
        in_core = np.zeros(n, dtype=bool)
        in_core[core] = True
        verts = tri.verts[in_core[tri.verts]]
        edges = tri.edges[in_core[tri.edges].all(axis=1)]
        tris = tri.tris[in_core[tri.tris].all(axis=1)]
        faces = []
        for ax in range(3):
            for side, val in ((0, self.lo[ax]), (1, self.hi[ax])):
                if (np.abs(self.P[ci, ax] - val) <= self.a[ci] * s * (1 + 1e-9)).all():
                    faces.append(2 * n + 2 * ax + side)
        Qf = np.array(cov + faces, dtype=np.int64)
        blocks = []

        def cross(struct, r_max):
            for r in range(1, r_max + 1):
                if r > len(Qf):
                    break
                qs = Qf[_combinations(len(Qf), r)]
                qs = qs[(t.kind[qs] == COVERAGE).any(axis=1)]
                if not len(qs) or not len(struct):
                    continue
                rows = np.hstack(
                    [np.repeat(struct, len(qs), axis=0), np.tile(qs, (len(struct), 1))]
                )
                blocks.append(
                    np.hstack([rows, np.full((len(rows), 4 - rows.shape[1]), self.dummy)])
                )

        cross(np.zeros((1, 0), dtype=np.int64), 4)
        cross(n + verts[:, None], 3)
        cross(n + edges, 2)
        if len(tris):
            rows = np.hstack([n + tris, np.full((len(tris), 1), cov[0])])
            blocks.append(rows)
        combos = np.vstack(blocks)
        pslots, fslots = _slots(combos, t, self.dummy)
        deg: list = []
        X, rows = _stationary_points(t, pslots, fslots, deg)
        if deg[0].any():
            idx = np.nonzero(deg[0])[0]
            X2, r2 = _lifted_points(t, pslots[idx], fslots[idx])
            X = np.vstack([X, X2])
            rows = np.concatenate([rows, idx[r2]])
        members = np.hstack([pslots, fslots])[rows]
        pinned = [n + i for i in cov if in_core[i]]
        probes = _sphere_probes(pinned, n, self.P, self.d, x_prev)
        return np.vstack([X, probes]), np.vstack([members, np.full((len(probes), 7), -1)])


def weighted_center(
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
    box_min_m: NDArray[np.float64],
    box_max_m: NDArray[np.float64],
    min_separation_m: float,
    *,
    max_iterations: int | None = None,
) -> CenterResult:
    """Minimise ``s = max_i |x - p_i| / a_i`` over the box, keeping ``|x - p_i| >= d``.

    ``radius_per_s_m`` is ``a_i``: FAP i's coverage radius per unit of ``s``. Returns the global
    optimum (see the module docstring) with its active set, multipliers and dual weights.

    With numba (the ``fast`` extra) the common case (coverage only, neither the box nor the
    separation binding) runs as one compiled kernel (:mod:`.fast`); every other case, and every
    case without numba, runs the numpy path below.
    """
    kernel = fast.kernel()
    if kernel is not None and len(points_m):
        r = _compiled_center(
            kernel, points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_iterations
        )
        if r is not None:
            return r
    with np.errstate(all="ignore"):
        return _weighted_center(
            points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_iterations
        )


def _weighted_center(
    points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_iterations
) -> CenterResult:
    p_raw = np.asarray(points_m, dtype=float)
    n = len(p_raw)
    lo_raw = np.asarray(box_min_m, dtype=float)
    hi_raw = np.asarray(box_max_m, dtype=float)
    # normalise: venue centre at the origin, unit length scale, largest radius 1
    centre = 0.5 * (lo_raw + hi_raw)
    length = float(
        max((hi_raw - lo_raw).max(), (p_raw.max(axis=0) - p_raw.min(axis=0)).max(), 1e-9)
    )
    a_raw = np.asarray(radius_per_s_m, dtype=float)
    a_ref = float(a_raw.max())
    solver = _Solver(
        (p_raw - centre) / length,
        a_raw / a_ref,
        (lo_raw - centre) / length,
        (hi_raw - centre) / length,
        min_separation_m / length,
    )
    max_it = max_iterations or (4 * n + 60)
    x, fW, basis, iterations, beta = solver.convex(max_it)
    dist, v = solver.at_convex[1:]  # the distances convex() judged its answer by
    separation_active = bool((solver.d_min - dist).max() > 0)
    feasible = True
    message = _CONVEX_MESSAGE
    if separation_active:
        x, fW, basis, it2, feasible = solver.nonconvex(basis, x, max_it)
        _, v = solver.values(x)
        iterations += it2
        message = (
            "optimal; separation binding (global over every stationary point of the active set)"
            if feasible
            else "no point of the venue keeps the minimum separation from every FAP"
        )
    s_norm = float(v.max())
    solver.x_final = x
    if beta is not None and not separation_active and beta.min() >= -1e-12:
        active, weights, resid = _certificate_from_barycentre(basis, beta, solver)
    else:
        active, weights, resid = _certificate(solver, separation_active)
    # multipliers of the lifted problem in venue units (metres; sigma = s^2)
    active = tuple(
        Active(
            c.kind,
            c.index,
            c.multiplier / a_ref**2 * (length if c.kind.startswith("venue") else 1.0),
        )
        for c in active
    )
    return CenterResult(
        x=x * length + centre,
        s=s_norm * length / a_ref,
        feasible=feasible,
        separation_active=separation_active,
        iterations=iterations,
        active=active,
        dual_weights=weights,
        kkt_residual=resid,
        message=message,
        candidates_evaluated=solver.evaluated,
    )


_CONVEX_MESSAGE = "optimal; separation not binding (convex problem, dual certificate)"


def _run_kernel(kernel, points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_it):
    """Run the compiled convex phase (:mod:`.fast`): ``(out, head as floats, basis, multipliers,
    positive dual weights by FAP)``, or None when it leaves the case to the numpy path."""
    P = np.ascontiguousarray(points_m, dtype=np.float64)
    n = len(P)
    out = np.empty(fast.HEAD + n)
    status = kernel(
        P,
        np.ascontiguousarray(radius_per_s_m, dtype=np.float64),
        np.ascontiguousarray(box_min_m, dtype=np.float64),
        np.ascontiguousarray(box_max_m, dtype=np.float64),
        float(min_separation_m),
        int(max_it or (4 * n + 60)),
        out,
    )
    if status != fast.OK:
        return None
    head = out[: fast.HEAD].tolist()
    nb = int(head[fast.OUT_NB])
    basis = [int(i) for i in head[fast.OUT_BASIS : fast.OUT_BASIS + nb]]
    active = tuple(
        [Active("coverage", i, m) for i, m in zip(basis, head[fast.OUT_MU :], strict=False)]
    )
    weights_on = tuple(
        sorted([(i, w) for i, w in zip(basis, head[fast.OUT_W :], strict=False) if w > 0])
    )
    return out, head, active, weights_on


def _compiled_center(
    kernel, points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_iterations
) -> CenterResult | None:
    """:func:`weighted_center` by the compiled kernel of :mod:`.fast`; None when the kernel
    leaves the case to the numpy path (see :mod:`.fast`)."""
    got = _run_kernel(
        kernel, points_m, radius_per_s_m, box_min_m, box_max_m, min_separation_m, max_iterations
    )
    if got is None:
        return None
    out, head, active, weights_on = got
    return CenterResult(
        x=out[fast.OUT_X : fast.OUT_X + 3],
        s=head[fast.OUT_S],
        feasible=True,
        separation_active=False,
        iterations=int(head[fast.OUT_ITERATIONS]),
        active=active,
        dual_weights=out[fast.HEAD :],
        kkt_residual=head[fast.OUT_RESID],
        message=_CONVEX_MESSAGE,
        candidates_evaluated=int(head[fast.OUT_EVALUATED]),
        dual_lower_bound_s=head[fast.OUT_LB],
        dual_weights_on=weights_on,
    )


def _compiled_exact(kernel, problem: PlacementProblem) -> MethodResult | None:
    """:func:`solve_exact` by the compiled kernel, without the intermediate CenterResult; None
    when the kernel leaves the case to the numpy path."""
    got = _run_kernel(
        kernel,
        problem.positions_m,
        problem.radius_per_s_m,
        problem.box_min_m,
        problem.box_max_m,
        problem.min_separation_m,
        None,
    )
    if got is None:
        return None
    out, head, active, weights_on = got
    s, s_lb = head[fast.OUT_S], head[fast.OUT_LB]
    power = 20.0 * math.log10(s) if s > 0 else -math.inf
    lb = 20.0 * math.log10(s_lb) if s_lb > 0 else -math.inf
    return MethodResult(
        position_m=out[fast.OUT_X : fast.OUT_X + 3],
        tx_power_dbm=power,
        success=True,
        message=_CONVEX_MESSAGE,
        iterations=int(head[fast.OUT_ITERATIONS]),
        function_evaluations=int(head[fast.OUT_EVALUATED]),
        certificate=CertificateData(
            separation=False,
            active=active,
            dual_weights=out[fast.HEAD :],
            lower_bound_dbm=lb,
            gap_db=power - lb,
            kkt_residual=head[fast.OUT_RESID],
            dual_weights_on=weights_on,
        ),
        warnings=[],
    )


_PROBE_DIRS = np.array(
    [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float
)


def _sphere_probes(
    codes: list[int], n: int, P: NDArray[np.float64], d: float, x_prev: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Points on each separation sphere of the working set: towards the last point, the venue
    centre and the six axis directions. They cover the case where a FAP pinned on its sphere
    fixes ``s`` and the optimum is a whole region of the sphere (e.g. a single FAP)."""
    out = []
    for c in codes:
        if n <= c < 2 * n:
            pj = P[c - n]
            dirs = [x_prev - pj, -pj]
            ds = [u / np.linalg.norm(u) for u in dirs if np.linalg.norm(u) > 1e-12]
            out.append(pj + d * np.vstack(ds + [_PROBE_DIRS]) if ds else pj + d * _PROBE_DIRS)
    return np.vstack(out) if out else np.zeros((0, 3))


@dataclass(frozen=True)
class _FreeSpace:
    """What the Delaunay triangulation of some FAPs says about the free space (points at least
    ``d`` from every FAP) around them: the FAPs (``points``), and as FAP indices the single
    spheres, pairs and triples whose Voronoi cell, face or edge reaches distance ``d`` (only
    they can hold a feasible point on exactly those spheres). ``s_big`` is the level the FAPs
    were chosen for."""

    points: NDArray[np.int64]
    verts: NDArray[np.int64]
    edges: NDArray[np.int64]
    tris: NDArray[np.int64]
    s_big: float


_TET_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # face k is opposite vertex k
_TRI_EDGES = np.array([[0, 1], [0, 2], [1, 2]])


def _unique_rows(rows: NDArray[np.int64], m: int) -> NDArray[np.int64]:
    """The distinct rows of small non-negative integers (< m), each sorted, via one int64 key."""
    rows = np.sort(rows, axis=1)
    w = rows.shape[1]
    key = np.zeros(len(rows), dtype=np.int64)
    for k in range(w):
        key = key * m + rows[:, k]
    key = np.unique(key)
    out = np.empty((len(key), w), dtype=np.int64)
    for k in range(w - 1, -1, -1):
        key, out[:, k] = np.divmod(key, m)
    return out


def _free_structures(sv: _Solver, points: NDArray[np.int64], s_big: float) -> _FreeSpace | None:
    """Triangulate the FAPs ``points`` and keep what can hold a free point (see _FreeSpace).

    With fewer FAPs the Voronoi cells only grow, so a local triangulation over-approximates the
    free structures of the whole network, never misses one: a face of the whole network's
    triangulation among these FAPs is a face of theirs, and its Voronoi parts are larger. A
    cell, face or edge is free when one of its Voronoi vertices (a circumcentre) is at least
    ``d`` from its FAPs, or when it is unbounded (on the hull). ``None`` when qhull refuses
    (flat or repeated FAPs): the caller falls back to the incremental method.
    """
    from scipy.spatial import Delaunay, QhullError

    if len(points) < 5:
        return None
    pts = sv.P[points]
    try:
        dt = Delaunay(pts)
    except (QhullError, ValueError):
        return None
    if len(dt.coplanar):  # repeated or nearly repeated FAPs were left out
        return None
    S = dt.simplices
    A = pts[S[:, 0]]
    b, c, e = pts[S[:, 1]] - A, pts[S[:, 2]] - A, pts[S[:, 3]] - A
    cxe, exb, bxc = np.cross(c, e), np.cross(e, b), np.cross(b, c)
    det = (b * cxe).sum(-1)
    num = (
        (b * b).sum(-1)[:, None] * cxe
        + (c * c).sum(-1)[:, None] * exb
        + (e * e).sum(-1)[:, None] * bxc
    )
    off = num / (2.0 * det)[:, None]
    r2 = (off * off).sum(-1)
    free = ~(r2 < (sv.d_min * (1 - 1e-9)) ** 2)  # nan/inf (flat tetrahedra): free
    tris = [S[free][:, _TET_FACES].reshape(-1, 3)]
    hull_t, hull_k = np.nonzero(dt.neighbors < 0)
    if len(hull_t):
        tris.append(S[hull_t[:, None], _TET_FACES[hull_k]])
    tri_arr = _unique_rows(np.vstack(tris), len(pts))
    edges = _unique_rows(tri_arr[:, _TRI_EDGES].reshape(-1, 2), len(pts))
    verts = np.unique(tri_arr)
    d2 = (2.0 * sv.d) ** 2 * (1 + 1e-9)
    g = points  # local -> FAP index

    def meet(u, v):  # the two spheres intersect
        return ((pts[u] - pts[v]) ** 2).sum(-1) <= d2

    ge = g[edges[meet(edges[:, 0], edges[:, 1])]]
    tri_ok = (
        meet(tri_arr[:, 0], tri_arr[:, 1])
        & meet(tri_arr[:, 0], tri_arr[:, 2])
        & meet(tri_arr[:, 1], tri_arr[:, 2])
    )
    return _FreeSpace(points=points, verts=g[verts], edges=ge, tris=g[tri_arr[tri_ok]], s_big=s_big)


def _certificate(sv: _Solver, separation: bool):
    """KKT multipliers at the optimum and the dual weights.

    The active constraints are all those tight at ``x`` (not only the subset that produced it:
    at a corner, say, more FAPs can be tight than the subset had). Lifted problem:
    min sigma s.t. |x-p_i|^2 - sigma a_i^2 <= 0, d^2 - |x-p_j|^2 <= 0, box. Stationarity:
    sum mu_i 2(x-p_i) - sum nu_j 2(x-p_j) + sum lambda_f n_f = 0 and sum mu_i a_i^2 = 1, with every
    multiplier >= 0 (non-negative least squares); ``resid`` is what is left of that system.
    """
    from scipy.optimize import nnls

    t, n, x = sv.table, sv.n, sv.x_final
    dist, v = sv.values(x)
    f = v.max()
    cov = np.nonzero(v >= f * (1 - 1e-9))[0]
    sep = (
        np.nonzero(np.abs(dist - sv.d) <= 2 * _SEP_RTOL * sv.d)[0]
        if separation
        else np.zeros(0, np.int64)
    )
    faces = [
        2 * ax + side
        for ax in range(3)
        for side, bound in ((0, sv.lo[ax]), (1, sv.hi[ax]))
        if abs(x[ax] - bound) <= 1e-10
    ]
    codes = np.concatenate([cov, n + sep, 2 * n + np.array(faces, dtype=np.int64)]).astype(np.int64)
    kind = t.kind[codes]
    sign = np.where(kind == COVERAGE, 2.0, np.where(kind == SEPARATION, -2.0, 0.0))
    cols = np.zeros((len(codes), 4))
    cols[:, :3] = sign[:, None] * (x - t.pt[codes])
    face = kind == FACE
    fc = codes[face] - 2 * n
    cols[np.nonzero(face)[0], fc // 2] = np.where(fc % 2 == 0, -1.0, 1.0)
    cols[:, 3] = t.alpha[codes]
    A = cols.T
    b = np.array([0.0, 0.0, 0.0, 1.0])
    mult, resid = nnls(A, b)
    weights = np.zeros(n)
    covm = kind == COVERAGE
    weights[codes[covm]] = mult[covm]
    total = weights.sum()
    if total > 0:
        weights /= total
    names = {COVERAGE: "coverage", SEPARATION: "separation"}
    active = []
    for c, k, m in zip(codes.tolist(), kind.tolist(), mult.tolist(), strict=True):
        if k == FACE:
            ax, side = divmod(c - 2 * n, 2)
            active.append(Active("venue_min" if side == 0 else "venue_max", ax, m))
        else:
            active.append(Active(names[k], int(t.key[c]), m))
    return tuple(active), weights, float(resid)


def _certificate_from_barycentre(basis: list[int], beta: NDArray[np.float64], sv: _Solver):
    """The certificate when only coverage constraints are active: the stationary point is
    ``x = sum beta_t p_t`` with ``sum beta_t = 1``, so the multipliers are
    ``mu_t = beta_t / sum(beta a^2)`` (lifted problem, as in :func:`_certificate`)."""
    idx = np.array(basis, dtype=np.int64)
    scale = float((beta * sv.alpha[idx]).sum())
    mu = beta / scale
    g = 2.0 * (mu @ (sv.x_final - sv.P[idx]))
    resid = float(np.sqrt(g @ g))
    weights = np.zeros(sv.n)
    weights[idx] = np.maximum(beta, 0.0)
    weights /= weights.sum()
    active = tuple(Active("coverage", int(i), float(m)) for i, m in zip(basis, mu, strict=True))
    return active, weights, resid


def dual_lower_bound_s(
    points_m: NDArray[np.float64],
    radius_per_s_m: NDArray[np.float64],
    box_min_m: NDArray[np.float64],
    box_max_m: NDArray[np.float64],
    weights: NDArray[np.float64],
) -> float:
    """Weak-duality lower bound on ``min_x max_i |x - p_i| / a_i`` over the box (no separation).

    For any ``w >= 0`` (not all zero): with ``x^ = clip(sum w p / sum w)``, the bound is
    ``sqrt( sum w |x^ - p|^2 / sum w a^2 )``.
    """
    w = np.asarray(weights, dtype=float)
    on = np.nonzero(w > 0)[0]  # the weights live on the active FAPs only
    if not len(on):
        return 0.0
    w = w[on]
    p = np.asarray(points_m, dtype=float)[on]
    xh = np.minimum(np.maximum((w @ p) / w.sum(), box_min_m), box_max_m)
    num = float(w @ ((p - xh) ** 2).sum(-1))
    den = float(w @ np.asarray(radius_per_s_m, dtype=float)[on] ** 2)
    return float(np.sqrt(num / den))


def solve_exact(problem: PlacementProblem) -> MethodResult:
    """The exact F-GWP: global minimum common power and the position that attains it.

    The certificate stays plain data here (``CertificateData``); ``build_placement`` dresses it.
    """
    kernel = fast.kernel()
    if kernel is not None and problem.n:
        fast_result = _compiled_exact(kernel, problem)
        if fast_result is not None:
            return fast_result
    a = problem.radius_per_s_m
    try:
        r = weighted_center(
            problem.positions_m, a, problem.box_min_m, problem.box_max_m, problem.min_separation_m
        )
    except (RuntimeError, np.linalg.LinAlgError) as e:  # never seen; reported, not raised
        return MethodResult(
            position_m=np.clip(
                problem.positions_m.mean(axis=0), problem.box_min_m, problem.box_max_m
            ),
            tx_power_dbm=problem.p_max_dbm,
            success=False,
            message=str(e),
            iterations=0,
        )
    power = 20.0 * math.log10(r.s) if r.s > 0 else -np.inf
    s_lb = r.dual_lower_bound_s
    if s_lb is None:
        s_lb = dual_lower_bound_s(
            problem.positions_m, a, problem.box_min_m, problem.box_max_m, r.dual_weights
        )
    lb = 20.0 * math.log10(s_lb) if s_lb > 0 else -np.inf
    cert = CertificateData(
        separation=r.separation_active,
        active=r.active,
        dual_weights=r.dual_weights,
        lower_bound_dbm=float(lb),
        gap_db=float(power - lb),
        kkt_residual=r.kkt_residual,
        dual_weights_on=r.dual_weights_on,
    )
    return MethodResult(
        position_m=r.x,
        tx_power_dbm=float(power),
        success=True,
        message=r.message,
        iterations=r.iterations,
        function_evaluations=r.candidates_evaluated,
        infeasible=not r.feasible,
        certificate=cert,
        warnings=[] if r.feasible else [r.message],
    )
