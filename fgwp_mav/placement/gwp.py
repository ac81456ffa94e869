"""The GWP baseline: raise the common power in 1 dB steps until the FAPs' spheres meet.

``P_T = p_min, p_min + 1, ...`` up to ``p_max``; at each step a numerical feasibility test, as
the original GWP did: SLSQP minimises the largest sphere violation ``t`` over the venue box
(``|x - p_i|^2 - r_i^2 <= t`` for every FAP, and ``|x - p_i|^2 >= d^2`` for the separation),
started at the FAP centroid, then at the previous step's point. The first power whose test ends
with ``t <= 0`` is the answer, with the point the test found; when none does up to ``p_max``, the
point with the smallest violation seen.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize

from ..radio import max_distance_m
from .problem import MethodResult, PlacementProblem

STEP_DB = 1.0


def _feasibility(problem: PlacementProblem, power_dbm: float, start: np.ndarray):
    r2 = max_distance_m(power_dbm, problem.required_snr_db, problem.k_db) ** 2
    d2 = problem.min_separation_m**2
    cons = []
    for i in range(problem.n):
        px, py, pz = (float(c) for c in problem.positions_m[i])
        ri2 = float(r2[i])
        cons.append(
            {
                "type": "ineq",
                "fun": lambda z, px=px, py=py, pz=pz, ri2=ri2: (
                    z[3] + ri2 - ((z[0] - px) ** 2 + (z[1] - py) ** 2 + (z[2] - pz) ** 2)
                ),
            }
        )
        cons.append(
            {
                "type": "ineq",
                "fun": lambda z, px=px, py=py, pz=pz: (
                    (z[0] - px) ** 2 + (z[1] - py) ** 2 + (z[2] - pz) ** 2 - d2
                ),
            }
        )
    x0 = np.asarray(start, dtype=float)
    t0 = float((((problem.positions_m - x0) ** 2).sum(-1) - r2).max())
    bounds: list[tuple[float | None, float | None]] = [
        (float(lo), float(hi)) for lo, hi in zip(problem.box_min_m, problem.box_max_m, strict=True)
    ]
    bounds.append((None, None))
    res = minimize(
        lambda z: z[3],
        np.concatenate([x0, [t0]]),
        method="SLSQP",
        bounds=bounds,
        constraints=cons,
        options={"maxiter": 100},
    )
    z = np.asarray(res.x, dtype=float)
    # judge the point itself, not SLSQP's t: the largest violation of the spheres and separation
    d2_all = ((problem.positions_m - z[:3]) ** 2).sum(-1)
    viol = max(float((d2_all - r2).max()), float((d2 - d2_all).max()))
    return z[:3], viol, res


def solve_gwp(problem: PlacementProblem) -> MethodResult:
    """Step the power up from p_min until the feasibility test passes."""
    x = np.clip(problem.positions_m.mean(axis=0), problem.box_min_m, problem.box_max_m)
    steps = int(math.floor((problem.p_max_dbm - problem.p_min_dbm) / STEP_DB + 1e-9)) + 1
    nfev = 0
    best_x, best_viol = x, math.inf
    for k in range(steps):
        power = problem.p_min_dbm + k * STEP_DB
        xk, viol, res = _feasibility(problem, power, x)
        nfev += int(res.nfev)
        x = xk
        best_x, best_viol = (xk, viol) if viol < best_viol else (best_x, best_viol)
        if viol <= 1e-9:
            return MethodResult(
                position_m=xk,
                tx_power_dbm=power,
                success=True,
                message=f"spheres meet at {power:g} dBm (step {k + 1})",
                iterations=k + 1,
                function_evaluations=nfev,
            )
    return MethodResult(
        position_m=best_x,
        tx_power_dbm=problem.p_max_dbm,
        success=True,
        message=f"spheres do not meet at p_max = {problem.p_max_dbm:g} dBm",
        iterations=steps,
        function_evaluations=nfev,
        infeasible=True,
    )
