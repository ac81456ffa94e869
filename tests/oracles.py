"""Independent oracles for the placement tests (never used by the package itself)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


def cvx_min_power_dbm(points, a, lo, hi) -> tuple[float, np.ndarray]:
    """Minimum of max_i |x - p_i| / a_i over the box, by cvxpy + Clarabel (SOCP), in dB."""
    import cvxpy as cp

    P = np.asarray(points, dtype=float)
    scale = float(max(np.ptp(P, axis=0).max(), (np.asarray(hi) - np.asarray(lo)).max(), 1.0))
    c = 0.5 * (np.asarray(lo) + np.asarray(hi))
    Pn = (P - c) / scale
    an = np.asarray(a) / np.max(a)
    x = cp.Variable(3)
    t = cp.Variable()
    cons = [cp.norm(x - Pn[i]) <= an[i] * t for i in range(len(P))]
    cons += [x >= (np.asarray(lo) - c) / scale, x <= (np.asarray(hi) - c) / scale]
    prob = cp.Problem(cp.Minimize(t), cons)
    prob.solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=500
    )
    s = float(t.value) * scale / np.max(a)
    p_db = 20 * np.log10(s) if s > 1e-12 else -np.inf  # a lone FAP inside the box: 0 m
    return p_db, np.asarray(x.value) * scale + c


def sampled_min_power_dbm(points, a, lo, hi, d, rng, samples=20000, polish=30) -> float:
    """An upper-bound oracle for the separated (non-convex) problem: dense random sampling of
    feasible points, then local Nelder-Mead polishing of the best with a penalty. Any value it
    finds below the exact solver's would prove the exact solver wrong."""
    P = np.asarray(points, dtype=float)
    a = np.asarray(a, dtype=float)

    def power(x):
        dist = np.sqrt(((P - x) ** 2).sum(-1))
        return 20 * np.log10((dist / a).max())

    X = rng.uniform(lo, hi, (samples, 3))
    # also sample on every FAP's separation sphere (where the optimum lies when it binds)
    u = rng.normal(size=(samples, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    S = P[rng.integers(0, len(P), samples)] + d * (1 + 1e-9) * u
    S = S[np.all((S >= lo) & (S <= hi), axis=1)]
    X = np.vstack([X, S])
    dist = np.sqrt(((X[:, None, :] - P[None]) ** 2).sum(-1))
    ok = (dist >= d).all(axis=1)
    X, dist = X[ok], dist[ok]
    vals = 20 * np.log10((dist / a).max(axis=1))
    best = float(vals.min()) if len(vals) else np.inf
    for i in np.argsort(vals)[:polish]:

        def pen(x):
            dd = np.sqrt(((P - x) ** 2).sum(-1))
            if (dd < d).any() or (x < lo).any() or (x > hi).any():
                return 1e9
            return 20 * np.log10((dd / a).max())

        r = minimize(
            pen,
            X[i],
            method="Nelder-Mead",
            options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 2000},
        )
        if r.fun < best:
            best = float(r.fun)
    return best
