"""The numeric form of a Scenario that every solver takes, and the Placement built from a result.

``PlacementProblem`` is plain numpy data (no pydantic in the solvers' hot path). Each method
returns a ``MethodResult``; :func:`build_placement` turns it into the public ``Placement`` with
per-FAP links, the dispatch power and the status, the same way for every method.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from ..radio import MCS_TABLES, McsTable, dispatch_power_dbm, k_db, required_snr_for_demand, snr_db
from ..scenario import ActiveConstraint, Certificate, Diagnostics, FapResult, Placement, PlacementStatus, Scenario

POWER_TOL_DB = 1e-9


@dataclass(frozen=True)
class PlacementProblem:
    """A Scenario as arrays: FAP i at ``positions_m[i]`` needs ``required_snr_db[i]``."""

    ids: tuple[str, ...]
    positions_m: NDArray[np.float64]
    required_snr_db: NDArray[np.float64]
    required_mcs: NDArray[np.int64]  # -1 where the FAP gave its SNR directly
    demand_bps: NDArray[np.float64]  # nan where the FAP gave its SNR directly
    over_capacity: NDArray[np.bool_]
    box_min_m: NDArray[np.float64]
    box_max_m: NDArray[np.float64]
    p_min_dbm: float
    p_max_dbm: float
    tx_power_step_db: float
    min_separation_m: float
    k_db: float
    table: McsTable
    snr_margin_db: float = 0.0

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def radius_per_s_m(self) -> NDArray[np.float64]:
        """``a_i = 10 ** ((K - SNR_i) / 20)``: FAP i's sphere radius (m) at 0 dBm."""
        return 10.0 ** ((self.k_db - self.required_snr_db) / 20.0)

    def required_power_dbm(self, position_m: NDArray[np.float64]) -> float:
        """The power an FGW at ``position_m`` needs to serve every FAP."""
        d = np.sqrt(((self.positions_m - np.asarray(position_m)) ** 2).sum(-1))
        with np.errstate(divide="ignore"):
            return float((20.0 * np.log10(d) + self.required_snr_db).max() - self.k_db)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> PlacementProblem:
        faps = scenario.faps
        n = len(faps)
        table = MCS_TABLES[scenario.radio.mcs_table]
        snr = np.array([f.snr_db if f.snr_db is not None else np.nan for f in faps], dtype=float)
        demand = np.array([f.demand_bps if f.demand_bps is not None else np.nan for f in faps])
        has_demand = ~np.isnan(demand)
        mcs = np.full(n, -1, dtype=np.int64)
        over = np.zeros(n, dtype=bool)
        if has_demand.any():
            dsnr, dmcs = required_snr_for_demand(demand[has_demand], n, table)
            over_d = dmcs < 0
            # beyond capacity: plan for the table's top MCS (best effort) and report the FAP
            dsnr = np.where(over_d, table.min_snr_db[-1], dsnr)
            snr[has_demand] = dsnr
            mcs[has_demand] = np.where(over_d, table.mcs[-1], dmcs)
            over[has_demand] = over_d
        return cls(
            ids=tuple(f.id for f in faps),
            positions_m=np.array([f.position for f in faps], dtype=float),
            required_snr_db=snr + scenario.snr_margin_db,
            required_mcs=mcs,
            demand_bps=demand,
            over_capacity=over,
            box_min_m=np.array(scenario.venue.min, dtype=float),
            box_max_m=np.array(scenario.venue.max, dtype=float),
            p_min_dbm=scenario.radio.p_min_dbm,
            p_max_dbm=scenario.radio.p_max_dbm,
            tx_power_step_db=scenario.radio.tx_power_step_db,
            min_separation_m=scenario.min_separation_m,
            k_db=k_db(scenario.radio.frequency_hz, scenario.radio.noise_dbm),
            table=table,
            snr_margin_db=scenario.snr_margin_db,
        )


@dataclass(frozen=True)
class CertificateData:
    """The exact solver's certificate as plain data (see ``scenario.Certificate``)."""

    separation: bool
    active: tuple  # of exact.Active
    dual_weights: NDArray[np.float64]
    lower_bound_dbm: float
    gap_db: float
    kkt_residual: float

    def to_model(self, ids: tuple[str, ...]) -> Certificate:
        axes: tuple[Literal["x"], Literal["y"], Literal["z"]] = ("x", "y", "z")
        return Certificate(
            kind="separation" if self.separation else "convex_dual",
            active=[
                ActiveConstraint(
                    kind=c.kind,
                    fap_id=ids[c.index] if c.kind in ("coverage", "separation") else None,
                    axis=axes[c.index] if c.kind.startswith("venue") else None,
                    multiplier=c.multiplier,
                )
                for c in self.active
            ],
            dual_weights={ids[i]: float(w) for i, w in enumerate(self.dual_weights) if w > 0},
            lower_bound_dbm=self.lower_bound_dbm,
            gap_db=self.gap_db,
            kkt_residual=self.kkt_residual,
        )


@dataclass
class MethodResult:
    """What a solver found, before it is judged and dressed as a Placement.

    ``tx_power_dbm`` is the method's own power (for exact: the unclamped minimum, which may lie
    outside ``[p_min, p_max]``; for the baselines: what they returned). ``infeasible`` is the
    method's own verdict that no power in range serves everyone.
    """

    position_m: NDArray[np.float64]
    tx_power_dbm: float
    success: bool
    message: str
    iterations: int
    function_evaluations: int | None = None
    infeasible: bool = False
    certificate: CertificateData | None = None
    warnings: list[str] = field(default_factory=list)


def build_placement(problem: PlacementProblem, result: MethodResult, method: str, solve_time_s: float) -> Placement:
    """Judge a method's result with the radio model and build the public Placement."""
    pos = np.asarray(result.position_m, dtype=float)
    needed = problem.required_power_dbm(pos)
    warnings = list(result.warnings)
    tx = float(min(max(result.tx_power_dbm, problem.p_min_dbm), problem.p_max_dbm))
    if result.tx_power_dbm < problem.p_min_dbm - POWER_TOL_DB and method == "exact":
        warnings.append(
            f"the minimum power {result.tx_power_dbm:.3f} dBm is below p_min; using p_min "
            f"{problem.p_min_dbm:g} dBm at the max-margin position"
        )
    dispatch = dispatch_power_dbm(tx, problem.tx_power_step_db, problem.p_min_dbm, problem.p_max_dbm)
    d = np.sqrt(((problem.positions_m - pos) ** 2).sum(-1))
    snr_at = snr_db(tx, d, problem.k_db)
    snr_disp = snr_db(dispatch, d, problem.k_db)
    margin = snr_at - problem.required_snr_db
    dmargin = snr_disp - problem.required_snr_db
    served = dmargin >= -1e-6
    achieved_mcs = problem.table.mcs_for_snr(snr_disp - problem.snr_margin_db)
    faps = [
        FapResult(
            id=problem.ids[i],
            demand_bps=None if np.isnan(problem.demand_bps[i]) else float(problem.demand_bps[i]),
            required_mcs=None if problem.required_mcs[i] < 0 else int(problem.required_mcs[i]),
            required_snr_db=float(problem.required_snr_db[i]),
            distance_m=float(d[i]),
            snr_db=float(snr_at[i]),
            margin_db=float(margin[i]),
            dispatch_snr_db=float(snr_disp[i]),
            dispatch_margin_db=float(dmargin[i]),
            mcs=int(achieved_mcs[i]),
            served=bool(served[i]),
            shortfall_db=float(max(0.0, -dmargin[i])) if not served[i] else 0.0,
        )
        for i in range(problem.n)
    ]
    out_mask = ((problem.positions_m < problem.box_min_m) | (problem.positions_m > problem.box_max_m)).any(axis=1)
    outside = [problem.ids[i] for i in np.nonzero(out_mask)[0]]
    if outside:
        warnings.append(f"FAPs outside the venue box (the FGW stays inside): {', '.join(outside)}")
    too_close = [problem.ids[i] for i in np.nonzero(d < problem.min_separation_m - 1e-6)[0]]
    if too_close:
        warnings.append(
            f"FGW closer than min_separation_m={problem.min_separation_m:g} m to: {', '.join(too_close)}"
        )
    if np.any(pos < problem.box_min_m - 1e-6) or np.any(pos > problem.box_max_m + 1e-6):
        warnings.append("FGW position is outside the venue box")
    if result.tx_power_dbm < needed - 1e-6 and method != "exact":
        warnings.append(
            f"{method} returned {result.tx_power_dbm:.4f} dBm but its position needs {needed:.4f} dBm"
        )
    over = [problem.ids[i] for i in np.nonzero(problem.over_capacity)[0]]
    underserved = [f.id for f in faps if not f.served]

    if over:
        status = PlacementStatus.DEMAND_EXCEEDS_CAPACITY
        warnings.append(
            f"demand exceeds the {problem.table.name} capacity "
            f"({problem.table.capacity_bps / 1e6:g} Mbit/s shared by {problem.n} FAPs) for: {', '.join(over)}"
            "; planned for the top MCS"
        )
    elif result.infeasible or needed > problem.p_max_dbm + 1e-6 and result.success:
        status = PlacementStatus.INFEASIBLE
    elif not result.success:
        status = PlacementStatus.SOLVER_FAILED
    else:
        status = PlacementStatus.OPTIMAL
    if status is PlacementStatus.INFEASIBLE and underserved:
        warnings.append(
            "p_max is not enough; under-served: "
            + ", ".join(f"{f.id} ({f.shortfall_db:.2f} dB short)" for f in faps if not f.served)
        )
    return Placement(
        status=status,
        method=method,
        position=(float(pos[0]), float(pos[1]), float(pos[2])),
        tx_power_dbm=tx,
        required_tx_power_dbm=float(needed),
        dispatch_tx_power_dbm=dispatch,
        faps=faps,
        underserved=underserved,
        over_capacity=over,
        warnings=warnings,
        diagnostics=Diagnostics(
            solver=method,
            success=result.success,
            message=result.message,
            iterations=result.iterations,
            solve_time_s=solve_time_s,
            function_evaluations=result.function_evaluations,
            certificate=None if result.certificate is None else result.certificate.to_model(problem.ids),
        ),
    )
