"""Placement: where the FGW flies and the common TX power. One ``solve`` for every method."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

from ..scenario import Placement, Scenario
from .exact import solve_exact, weighted_center
from .gwp import solve_gwp
from .multi import DEFAULT_TIME_BUDGET_S, solve_multi
from .multi_channel import solve_multi_per_channel
from .problem import MethodResult, PlacementProblem, build_placement
from .slsqp import solve_slsqp

Method = Literal["exact", "slsqp", "gwp"]
METHODS: dict[str, Callable[[PlacementProblem], MethodResult]] = {
    "exact": solve_exact,
    "slsqp": solve_slsqp,
    "gwp": solve_gwp,
}


def solve(
    scenario: Scenario,
    method: Method = "exact",
    *,
    gateways: int | None = None,
    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
) -> Placement:
    """Place the FGW(s) for ``scenario`` with ``method`` ("exact" (default), "slsqp" or "gwp").

    ``gateways`` overrides ``scenario.gateways``. With more than one FGW only "exact" applies
    (the K-center branch and bound of ``placement.multi``, or of ``placement.multi_channel`` when
    each cell has its own channel; stopped after ``time_budget_s`` with the best placement and
    a proven lower bound in the certificate).
    """
    try:
        run = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}") from None
    k = scenario.gateways if gateways is None else gateways
    if k < 1:
        raise ValueError(f"gateways must be at least 1, got {k}")
    if k > 1 and method != "exact":
        raise ValueError(f"method {method!r} places one FGW; use 'exact' for {k} gateways")
    problem = PlacementProblem.from_scenario(scenario)
    t0 = time.perf_counter()
    if k == 1:  # one cell: its own channel is the shared one
        result = run(problem)
    elif scenario.channel_per_gateway:
        result, problem = solve_multi_per_channel(problem, k, time_budget_s)
    else:
        result = solve_multi(problem, k, time_budget_s)
    elapsed = time.perf_counter() - t0
    return build_placement(problem, result, method, elapsed)


__all__ = ["METHODS", "Method", "MethodResult", "PlacementProblem", "solve", "weighted_center"]
