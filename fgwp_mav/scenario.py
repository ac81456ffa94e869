"""Scenario in, Placement out: the validated boundary of the placement core (pydantic v2).

Venue frame: ENU metres (x east, y north, z up). Everything is validated here; the solvers
trust their inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum
from typing import Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    field_serializer,
    field_validator,
    model_validator,
)

from .radio import (
    DEFAULT_FREQUENCY_HZ,
    DEFAULT_NOISE_DBM,
    DEFAULT_P_MAX_DBM,
    DEFAULT_P_MIN_DBM,
    DEFAULT_TX_POWER_STEP_DB,
    MCS_TABLES,
)
from .types import FiniteFloat, StrictModel, Vec3  # FiniteFloat, Vec3: also imported from here


class _Strict(StrictModel):
    model_config = ConfigDict(frozen=True)  # a scenario is a value


class Venue(_Strict):
    """The box the FGW may fly in, ENU metres."""

    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _min_below_max(self) -> Venue:
        for axis, lo, hi in zip("xyz", self.min, self.max, strict=True):
            if not lo < hi:
                raise ValueError(f"venue.min.{axis} ({lo}) must be below venue.max.{axis} ({hi})")
        return self


class Radio(_Strict):
    """The Wi-Fi link every FAP shares with the FGW."""

    frequency_hz: FiniteFloat = Field(DEFAULT_FREQUENCY_HZ, gt=0)
    noise_dbm: FiniteFloat = DEFAULT_NOISE_DBM
    p_min_dbm: FiniteFloat = DEFAULT_P_MIN_DBM
    p_max_dbm: FiniteFloat = DEFAULT_P_MAX_DBM
    tx_power_step_db: FiniteFloat = Field(DEFAULT_TX_POWER_STEP_DB, gt=0)
    mcs_table: str = "vht160"

    @field_validator("mcs_table")
    @classmethod
    def _known_table(cls, v: str) -> str:
        if v not in MCS_TABLES:
            raise ValueError(f"unknown MCS table {v!r}; known: {', '.join(sorted(MCS_TABLES))}")
        return v

    @model_validator(mode="after")
    def _power_range(self) -> Radio:
        if self.p_min_dbm > self.p_max_dbm:
            raise ValueError(
                f"p_min_dbm ({self.p_min_dbm}) must not exceed p_max_dbm ({self.p_max_dbm})"
            )
        return self


class Fap(_Strict):
    """One Flying Access Point: where it is and what its link needs (SNR or traffic demand)."""

    id: str = Field(min_length=1)
    position: Vec3
    snr_db: FiniteFloat | None = None
    demand_bps: FiniteFloat | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _exactly_one_requirement(self) -> Fap:
        if (self.snr_db is None) == (self.demand_bps is None):
            raise ValueError(f"FAP {self.id!r}: give exactly one of snr_db or demand_bps")
        return self


class Scenario(_Strict):
    """The input of a placement: venue, radio, separation and the FAPs."""

    venue: Venue
    radio: Radio = Field(default_factory=Radio)  # type: ignore[arg-type]
    min_separation_m: FiniteFloat = Field(1.0, gt=0)
    snr_margin_db: FiniteFloat = Field(0.0, ge=0)
    gateways: int = Field(1, ge=1, description="number of FGWs; each FAP is served by its nearest")
    channel_per_gateway: bool = Field(
        False,
        description="each FGW's cell on its own channel: the fair share over the cell's own FAPs",
    )
    faps: list[Fap] = Field(min_length=1)

    @field_validator("faps")
    @classmethod
    def _unique_ids(cls, faps: list[Fap]) -> list[Fap]:
        seen: set[str] = set()
        for f in faps:
            if f.id in seen:
                raise ValueError(f"duplicate FAP id {f.id!r}")
            seen.add(f.id)
        return faps

    @field_serializer("faps")
    def _faps_as_list(self, faps: Sequence[Fap]) -> list[Fap]:
        return list(faps)  # FAPs held as columns (fap_columns.FapColumns) dump as the list


class PlacementStatus(StrEnum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    DEMAND_EXCEEDS_CAPACITY = "demand_exceeds_capacity"
    SOLVER_FAILED = "solver_failed"  # a baseline that stopped without an answer (exact never does)


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="null")


class FapResult(_Out):
    """How one FAP's link fares with the FGW that serves it (``Placement.positions[gateway]``)."""

    id: str
    gateway: int = Field(0, description="index in Placement.positions of the FGW serving this FAP")
    demand_bps: float | None
    required_mcs: int | None = Field(
        description="MCS the demand needs (fair share); None if SNR given"
    )
    required_snr_db: float = Field(description="including the scenario's SNR margin")
    distance_m: float
    snr_db: float = Field(description="SNR at the position with tx_power_dbm")
    margin_db: float = Field(description="snr_db - required_snr_db")
    dispatch_snr_db: float = Field(description="SNR with dispatch_tx_power_dbm")
    dispatch_margin_db: float
    mcs: int = Field(description="highest MCS the dispatch SNR allows (-1: none)")
    served: bool = Field(description="dispatch SNR meets the requirement")
    shortfall_db: float = Field(description="dB missing at the dispatched power (0 when served)")


class ActiveConstraint(_Out):
    kind: Literal["coverage", "separation", "venue_min", "venue_max"]
    fap_id: str | None = None
    axis: Literal["x", "y", "z"] | None = None
    multiplier: float


class Certificate(_Out):
    """What lets a caller check the exact solver's answer without trusting it.

    ``dual_weights`` (one per FAP, >= 0) give a lower bound on the minimum power of the problem
    without separation, by weak duality: with ``x^ = clip(sum(w p) / sum(w), venue)``,
    ``P_lb = 10 log10( sum_i w_i |x^ - p_i|^2 / sum_i w_i 10^((K - SNR_i)/10) )``.
    ``gap_db = required_tx_power_dbm - lower_bound_dbm`` is ~0 when separation is not binding.
    When separation is binding (``kind = "separation"``), the answer is the best of every
    stationary point of the active set found by the solver (see docs), and the gap is the
    price of the separation.

    With several FGWs (``kind = "k_center"``, see ``placement.multi``) ``lower_bound_dbm`` is the
    proven optimum of the relaxation the branch and bound ended on (a subset of the FAPs) and
    ``gap_db`` is 0 (up to ~1e-9 dB) when the search ended; ``nodes`` counts its nodes.
    """

    kind: Literal["convex_dual", "separation", "k_center"]
    active: list[ActiveConstraint]
    dual_weights: dict[str, float]
    lower_bound_dbm: float
    gap_db: float
    kkt_residual: float
    nodes: int | None = None
    complete: bool = Field(True, description="False when a time budget stopped the search")


class Diagnostics(_Out):
    solver: str
    success: bool
    message: str
    iterations: int
    solve_time_s: float
    function_evaluations: int | None = None
    certificate: Certificate | None = None


class Placement(_Out):
    """Where the FGW must fly and the common TX power, with per-FAP links and diagnostics.

    With several FGWs, ``positions`` holds one point per FGW (``position`` is the first) and
    ``gateway_tx_power_dbm`` the power each FGW's own cell needs; the TX power stays common.
    ``faps`` is a sequence of ``FapResult`` (built lazily from the solver's arrays).
    """

    status: PlacementStatus
    method: str
    position: tuple[float, float, float]
    positions: list[tuple[float, float, float]] = Field(default_factory=list)
    gateway_tx_power_dbm: list[float] = Field(default_factory=list)
    tx_power_dbm: float = Field(description="the minimum common P_T, clamped to [p_min, p_max]")
    required_tx_power_dbm: float = Field(description="unclamped power the position needs")
    dispatch_tx_power_dbm: float = Field(description="tx_power_dbm rounded up to the radio's step")
    faps: Sequence[FapResult]
    underserved: list[str] = Field(description="FAPs not served at the dispatched power")
    over_capacity: list[str] = Field(
        description="FAPs whose demand exceeds the MCS table's capacity"
    )
    warnings: list[str]
    diagnostics: Diagnostics

    @model_validator(mode="before")
    @classmethod
    def _one_gateway_by_default(cls, data: object) -> object:
        """A Placement given without ``positions`` (one FGW) gets ``[position]``."""
        if isinstance(data, dict) and "position" in data:
            data = dict(data)
            data.setdefault("positions", [data["position"]])
            if "required_tx_power_dbm" in data:
                data.setdefault("gateway_tx_power_dbm", [data["required_tx_power_dbm"]])
        return data

    @field_serializer("faps")
    def _faps_as_list(self, faps: Sequence[FapResult]) -> list[FapResult]:
        return list(faps)
