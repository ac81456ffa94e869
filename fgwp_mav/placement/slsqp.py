"""The paper's F-GWP as published: scipy SLSQP on eq. 2-10.

Variables ``z = (x, y, z, P_T)``; objective: minimise ``P_T`` (eq. 2); ``p_min <= P_T <= p_max``
(eq. 3-4) and the venue box (eq. 5-6) as bounds; one squared sphere constraint per FAP (eq. 7):
``10 ** ((K + P_T - SNR_i) / 10) - |x - p_i|^2 >= 0``; numeric gradients; started at the FAP
centroid with ``P_T = 1 dBm``. The FGW-FAP separation is not part of the published formulation
(it only asks ``x != p_i``), so it is not added here. Whatever SLSQP reports is passed on: its
exit mode, message and point, not repaired.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from .problem import MethodResult, PlacementProblem

P_T_START_DBM = 1.0
# SLSQP exit mode 4: "Inequality constraints incompatible"
_INCOMPATIBLE = 4


def _sphere_constraint(i: int, p: np.ndarray, snr: float, k: float):
    px, py, pz = float(p[0]), float(p[1]), float(p[2])

    def g(z: np.ndarray) -> float:  # eq. 7, squared
        return 10.0 ** ((k + z[3] - snr) / 10.0) - (
            (z[0] - px) ** 2 + (z[1] - py) ** 2 + (z[2] - pz) ** 2
        )

    return {"type": "ineq", "fun": g}


def solve_slsqp(
    problem: PlacementProblem, *, maxiter: int = 100, ftol: float = 1e-6
) -> MethodResult:
    """Run the published SLSQP formulation (scipy's defaults for the stopping rule)."""
    cons = [
        _sphere_constraint(
            i, problem.positions_m[i], float(problem.required_snr_db[i]), problem.k_db
        )
        for i in range(problem.n)
    ]
    z0 = np.concatenate([problem.positions_m.mean(axis=0), [P_T_START_DBM]])
    bounds = [
        (float(lo), float(hi)) for lo, hi in zip(problem.box_min_m, problem.box_max_m, strict=True)
    ]
    bounds.append((problem.p_min_dbm, problem.p_max_dbm))
    res = minimize(
        lambda z: z[3],
        z0,
        method="SLSQP",
        bounds=bounds,
        constraints=cons,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    z = np.asarray(res.x, dtype=float)
    return MethodResult(
        position_m=z[:3],
        tx_power_dbm=float(z[3]),
        success=bool(res.success),
        message=f"SLSQP exit mode {res.status}: {res.message}",
        iterations=int(res.nit),
        function_evaluations=int(res.nfev),
        infeasible=int(res.status) == _INCOMPATIBLE,
    )
