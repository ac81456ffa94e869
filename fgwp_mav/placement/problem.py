"""The numeric form of a Scenario that every solver takes, and the Placement built from a result.

``PlacementProblem`` is plain numpy data (no pydantic in the solvers' hot path). Each method
returns a ``MethodResult``; :func:`build_placement` turns it into the public ``Placement`` with
per-FAP links, the dispatch power and the status, the same way for every method.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Literal, TypeVar, cast, overload

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel

from ..fap_columns import FapColumns
from ..radio import MCS_TABLES, McsTable, dispatch_power_dbm, k_db, required_snr_for_demand
from ..scenario import (
    ActiveConstraint,
    Certificate,
    Diagnostics,
    FapResult,
    Placement,
    PlacementStatus,
    Scenario,
)
from . import fast

POWER_TOL_DB = 1e-9
_k_db = lru_cache(maxsize=64)(k_db)  # a pure function of the radio's two floats
M = TypeVar("M", bound=BaseModel)

_object_setattr = object.__setattr__
_PLAIN: dict[type, bool] = {}


def _is_plain(cls: type[BaseModel]) -> bool:
    """No alias, private attribute, post-init hook or extra: a model whose ``model_construct``
    with every field given only sets the four attributes that :func:`trusted` sets."""
    return (
        not cls.__pydantic_root_model__
        and not cls.__pydantic_post_init__
        and not cls.__private_attributes__
        and cls.model_config.get("extra") != "allow"
        and all(
            f.alias is None and f.validation_alias is None for f in cls.__pydantic_fields__.values()
        )
    )


def trusted(cls: type[M], values: dict[str, Any]) -> M:
    """``cls.model_construct(**values)`` for values the solver made itself, every field given.

    What ``model_construct`` does for such a model (pydantic 2: the instance's ``__dict__``, its
    fields set, no extra, no private values), without its per-field loop over aliases and
    defaults: that loop is most of what building a Placement costs at the paper's sizes. Any
    other model, or values that are not exactly its fields, go through ``model_construct``.
    ``tests/test_fast.py`` checks the result against ``model_construct`` and ``model_validate``.
    """
    plain = _PLAIN.get(cls)
    if plain is None:
        plain = _PLAIN[cls] = _is_plain(cls)
    fields_set = set(values)
    if not plain or fields_set != cls.__pydantic_fields__.keys():
        return cls.model_construct(**values)
    m = cls.__new__(cls)
    _object_setattr(m, "__dict__", values)
    _object_setattr(m, "__pydantic_fields_set__", fields_set)
    _object_setattr(m, "__pydantic_extra__", None)
    _object_setattr(m, "__pydantic_private__", None)
    return m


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
        if not isinstance(faps, list) and isinstance(faps, FapColumns):  # (an ABC: checked last)
            ids, positions = faps.ids, faps.positions_m.copy()  # by demand, checked as columns
            snr = np.full(n, np.nan)
            demand = faps.demand_bps.copy()
            any_demand = bool((~np.isnan(demand)).any())
        else:  # one pass over the validated FAPs (None becomes nan in a float array)
            ids, xyz, snrs, demands = zip(
                *[(f.id, f.position, f.snr_db, f.demand_bps) for f in faps], strict=True
            )
            positions = np.array(xyz, dtype=float).reshape(n, 3)
            snr = np.array(snrs, dtype=float)
            demand = np.array(demands, dtype=float)
            any_demand = demands.count(None) < n
        mcs = np.empty(n, dtype=np.int64)
        mcs.fill(-1)
        over = np.zeros(n, dtype=bool)
        if any_demand:
            has_demand = ~np.isnan(demand)
            dsnr, dmcs = required_snr_for_demand(demand[has_demand], n, table)
            over_d = dmcs < 0
            # beyond capacity: plan for the table's top MCS (best effort) and report the FAP
            dsnr = np.where(over_d, table.min_snr_db[-1], dsnr)
            snr[has_demand] = dsnr
            mcs[has_demand] = np.where(over_d, table.mcs[-1], dmcs)
            over[has_demand] = over_d
        return cls(
            ids=ids,
            positions_m=positions,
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
            k_db=_k_db(scenario.radio.frequency_hz, scenario.radio.noise_dbm),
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
    # (FAP index, weight) of the positive dual weights by index, when the solver knew them
    dual_weights_on: tuple[tuple[int, float], ...] | None = None

    def to_model(self, ids: tuple[str, ...]) -> Certificate:
        """The public model. Every value is the solver's own (a kind from ``exact.Active``, a
        FAP id of the problem, Python floats), so it is built without re-validation."""
        axes: tuple[Literal["x"], Literal["y"], Literal["z"]] = ("x", "y", "z")
        if self.dual_weights_on is not None:
            dual_weights = {ids[i]: w for i, w in self.dual_weights_on}
        else:
            on = (self.dual_weights > 0).nonzero()[0]
            dual_weights = dict(
                zip([ids[i] for i in on.tolist()], self.dual_weights[on].tolist(), strict=True)
            )
        return trusted(
            Certificate,
            {
                "kind": "separation" if self.separation else "convex_dual",
                "active": [
                    trusted(
                        ActiveConstraint,
                        {
                            "kind": c.kind,
                            "fap_id": ids[c.index]
                            if c.kind in ("coverage", "separation")
                            else None,
                            "axis": axes[c.index] if c.kind.startswith("venue") else None,
                            "multiplier": float(c.multiplier),
                        },
                    )
                    for c in self.active
                ],
                "dual_weights": dual_weights,
                "lower_bound_dbm": float(self.lower_bound_dbm),
                "gap_db": float(self.gap_db),
                "kkt_residual": float(self.kkt_residual),
                "nodes": None,
                "complete": True,
            },
        )


@dataclass(frozen=True)
class MultiCertificateData:
    """The K-center search's certificate as plain data (see ``placement.multi``)."""

    lower_bound_dbm: float
    gap_db: float
    complete: bool
    repaired: bool
    nodes: int
    relaxation_size: int

    def to_model(self) -> Certificate:
        return Certificate(
            kind="k_center",
            active=[],
            dual_weights={},
            lower_bound_dbm=self.lower_bound_dbm,
            gap_db=self.gap_db,
            kkt_residual=0.0,
            nodes=self.nodes,
            complete=self.complete,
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
    # several FGWs: (K, 3) positions, the FGW serving each FAP, each FGW's own power need
    positions_m: NDArray[np.float64] | None = None
    gateway: NDArray[np.int64] | None = None
    gateway_power_dbm: NDArray[np.float64] | None = None
    multi_certificate: MultiCertificateData | None = None


class FapResults(Sequence[FapResult]):
    """The per-FAP results as numpy columns, with a ``FapResult`` built only when one is read.

    The solver made every value itself, so the views are built with ``model_construct`` (no
    re-validation); a view is cached once built. Behaves as a read-only list of FapResult.
    ``demand_bps`` is nan and ``required_mcs`` negative where the FAP gave its SNR (None in
    the view).
    """

    __slots__ = ("_ids", "_cols", "_n", "_cache", "_more")

    def __init__(
        self,
        ids: tuple[str, ...],
        cols: dict[str, NDArray],
        more: Callable[[], dict[str, NDArray]] | None = None,
    ):
        self._ids = ids
        self._cols = cols
        self._n = len(ids)
        self._cache: dict[int, FapResult] = {}
        self._more = more  # the columns no verdict needs, computed when a FAP is first read

    def _columns(self) -> dict[str, NDArray]:
        if self._more is not None:
            self._cols = {**self._cols, **self._more()}
            self._more = None
        return self._cols

    def __len__(self) -> int:
        return self._n

    @overload
    def __getitem__(self, i: int) -> FapResult: ...
    @overload
    def __getitem__(self, i: slice) -> list[FapResult]: ...
    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        i = int(i)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"FAP result index {i} out of range ({self._n} FAPs)")
        hit = self._cache.get(i)
        if hit is None:
            vals = {k: v[i].item() for k, v in self._columns().items()}
            if math.isnan(vals["demand_bps"]):
                vals["demand_bps"] = None
            if vals["required_mcs"] < 0:
                vals["required_mcs"] = None
            hit = FapResult.model_construct(id=self._ids[i], **vals)
            self._cache[i] = hit
        return hit

    def __iter__(self):
        for i in range(self._n):
            yield self[i]

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (FapResults, list, tuple)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))
        return NotImplemented

    def __repr__(self) -> str:
        return f"FapResults({list(self)!r})"


def build_placement(
    problem: PlacementProblem, result: MethodResult, method: str, solve_time_s: float
) -> Placement:
    """Judge a method's result with the radio model and build the public Placement."""
    pos = np.asarray(result.position_m, dtype=float)
    X = pos[None, :] if result.positions_m is None else np.asarray(result.positions_m, dtype=float)
    warnings = list(result.warnings)
    tx = float(min(max(result.tx_power_dbm, problem.p_min_dbm), problem.p_max_dbm))
    if result.tx_power_dbm < problem.p_min_dbm - POWER_TOL_DB and method == "exact":
        warnings.append(
            f"the minimum power {result.tx_power_dbm:.3f} dBm is below p_min; using p_min "
            f"{problem.p_min_dbm:g} dBm at the max-margin position"
        )
    dispatch = dispatch_power_dbm(
        tx, problem.tx_power_step_db, problem.p_min_dbm, problem.p_max_dbm
    )
    judge = fast.judge() if len(X) == 1 else None
    flags = -1  # every check below: the numpy path
    per_fap_need: NDArray[np.float64] | None = None
    if judge is not None:  # one FGW, the compiled verdict (placement.fast._judge_one)
        cols = np.empty((5, problem.n))
        served = np.empty(problem.n, dtype=np.bool_)
        needed, flags = judge(
            np.ascontiguousarray(problem.positions_m, dtype=np.float64),
            np.ascontiguousarray(problem.required_snr_db, dtype=np.float64),
            np.ascontiguousarray(X[0]),
            float(problem.k_db),
            float(dispatch),
            np.ascontiguousarray(problem.box_min_m, dtype=np.float64),
            np.ascontiguousarray(problem.box_max_m, dtype=np.float64),
            float(problem.min_separation_m),
            cols,
            served,
        )
        d, path_db, snr_disp, dmargin, shortfall = cols
        gw = np.zeros(problem.n, dtype=np.int64)
    else:
        if len(X) == 1:
            diff = problem.positions_m - X[0]
            d = np.sqrt(np.add.reduce(diff * diff, axis=1))  # ufunc calls only: (diff**2).sum(-1)
            gw = np.zeros(problem.n, dtype=np.int64)
        else:  # the FGW the method assigned (the nearest one unless each cell has its own channel)
            dk = np.sqrt(((problem.positions_m[:, None, :] - X[None, :, :]) ** 2).sum(-1))
            gw = (
                dk.argmin(axis=1)
                if result.gateway is None
                else np.asarray(result.gateway, dtype=np.int64)
            )
            d = dk[np.arange(problem.n), gw]
        if np.minimum.reduce(d) > 0.0:
            path_db = 20.0 * np.log10(d)  # once: the need and the SNRs below are made from it
        else:  # the FGW on a FAP (no separation): -inf, said quietly
            with np.errstate(divide="ignore"):
                path_db = 20.0 * np.log10(d)
        if len(X) == 1:  # max(y - k) is max(y) - k exactly (rounding is monotonic)
            needed = float(np.maximum.reduce(path_db + problem.required_snr_db)) - problem.k_db
        else:
            per_fap_need = path_db + problem.required_snr_db - problem.k_db
            needed = float(per_fap_need.max())
        snr_disp = (dispatch + problem.k_db) - path_db  # radio.snr_db's operations, in its order
        dmargin = snr_disp - problem.required_snr_db
        served = dmargin >= -1e-6
        shortfall = np.where(served, 0.0, -dmargin)  # not served: dmargin < -1e-6, so -dmargin > 0

    def per_fap_only() -> dict[str, NDArray]:  # no verdict below reads these
        snr_at = (tx + problem.k_db) - path_db
        return {
            "snr_db": snr_at,
            "margin_db": snr_at - problem.required_snr_db,
            "mcs": np.asarray(problem.table.mcs_for_snr(snr_disp - problem.snr_margin_db)),
        }

    faps = FapResults(
        problem.ids,
        {
            "gateway": gw,
            "demand_bps": problem.demand_bps,
            "required_mcs": problem.required_mcs,
            "required_snr_db": problem.required_snr_db,
            "distance_m": d,
            "dispatch_snr_db": snr_disp,
            "dispatch_margin_db": dmargin,
            "served": served,
            "shortfall_db": shortfall,
        },
        per_fap_only,
    )
    outside = []
    if flags & fast.FAP_OUTSIDE:
        # cast: numpy's stubs type ``ndarray.any(axis=...)`` as a scalar np.bool
        out_mask = cast(
            NDArray[np.bool_],
            (
                (problem.positions_m < problem.box_min_m)
                | (problem.positions_m > problem.box_max_m)
            ).any(axis=1),
        )
        outside = [problem.ids[i] for i in out_mask.nonzero()[0].tolist()]
    if outside:
        warnings.append(f"FAPs outside the venue box (the FGW stays inside): {', '.join(outside)}")
    too_close = (
        [problem.ids[i] for i in (d < problem.min_separation_m - 1e-6).nonzero()[0].tolist()]
        if flags & fast.TOO_CLOSE
        else []
    )
    if too_close:
        warnings.append(
            f"FGW closer than min_separation_m={problem.min_separation_m:g} m to: "
            f"{', '.join(too_close)}"
        )
    if len(X) > 1:
        dx = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1))
        iu = np.triu_indices(len(X), 1)
        close = [
            (int(i), int(j))
            for i, j in zip(*iu, strict=True)
            if dx[i, j] < problem.min_separation_m - 1e-6
        ]
        if close:
            warnings.append(
                f"FGWs closer than min_separation_m={problem.min_separation_m:g} m: "
                + ", ".join(f"{i}-{j}" for i, j in close)
            )
    if (
        flags & fast.FGW_OUTSIDE
        and ((X < problem.box_min_m - 1e-6) | (X > problem.box_max_m + 1e-6)).any()
    ):
        warnings.append("FGW position is outside the venue box")
    if result.tx_power_dbm < needed - 1e-6 and method != "exact":
        warnings.append(
            f"{method} returned {result.tx_power_dbm:.4f} dBm but its position needs "
            f"{needed:.4f} dBm"
        )
    over = [problem.ids[i] for i in problem.over_capacity.nonzero()[0].tolist()]
    underserved = [problem.ids[i] for i in (~served).nonzero()[0].tolist()]

    if over:
        status = PlacementStatus.DEMAND_EXCEEDS_CAPACITY
        warnings.append(
            f"demand exceeds the {problem.table.name} capacity "
            f"({problem.table.capacity_bps / 1e6:g} Mbit/s shared by {problem.n} FAPs) for: "
            f"{', '.join(over)}; planned for the top MCS"
        )
    elif result.infeasible or needed > problem.p_max_dbm + 1e-6 and result.success:
        status = PlacementStatus.INFEASIBLE
    elif not result.success:
        status = PlacementStatus.SOLVER_FAILED
    else:
        status = PlacementStatus.OPTIMAL
    if status is PlacementStatus.INFEASIBLE and underserved:
        short = np.nonzero(~served)[0]
        if len(short) > _LISTED:  # the worst ones; every one is in ``underserved``
            short = short[np.argsort(-shortfall[short], kind="stable")[:_LISTED]]
        warnings.append(
            "p_max is not enough; under-served: "
            + ", ".join(f"{problem.ids[i]} ({shortfall[i]:.2f} dB short)" for i in short)
            + (f" and {len(underserved) - _LISTED} more" if len(underserved) > _LISTED else "")
        )
    if result.gateway_power_dbm is not None:
        gateway_power = [float(v) for v in result.gateway_power_dbm]
    elif len(X) == 1:
        gateway_power = [needed]
    else:
        assert per_fap_need is not None  # set on the numpy path whenever len(X) > 1
        cells = np.full(len(X), -np.inf)
        np.maximum.at(cells, gw, per_fap_need)
        gateway_power = cells.tolist()
    if result.multi_certificate is not None:
        certificate = result.multi_certificate.to_model()
    elif result.certificate is not None:
        certificate = result.certificate.to_model(problem.ids)
    else:
        certificate = None
    positions = [tuple(x) for x in X.tolist()]
    # every value below was made here from validated input: built without re-validation
    return trusted(
        Placement,
        {
            "status": status,
            "method": method,
            "position": positions[0],
            "positions": positions,
            "gateway_tx_power_dbm": gateway_power,
            "tx_power_dbm": tx,
            "required_tx_power_dbm": needed,
            "dispatch_tx_power_dbm": dispatch,
            "faps": faps,
            "underserved": underserved,
            "over_capacity": over,
            "warnings": warnings,
            "diagnostics": trusted(
                Diagnostics,
                {
                    "solver": method,
                    "success": result.success,
                    "message": result.message,
                    "iterations": result.iterations,
                    "solve_time_s": solve_time_s,
                    "function_evaluations": result.function_evaluations,
                    "certificate": certificate,
                },
            ),
        },
    )


_LISTED = 50  # under-served FAPs named in the warning (the worst first when there are more)
