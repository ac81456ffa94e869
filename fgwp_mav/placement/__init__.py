"""Placement: where the FGW flies and the common TX power. One ``solve`` for every method."""

from __future__ import annotations

import time
from typing import Callable, Literal

from ..scenario import Placement, Scenario
from .exact import solve_exact, weighted_center
from .gwp import solve_gwp
from .problem import MethodResult, PlacementProblem, build_placement
from .slsqp import solve_slsqp

Method = Literal["exact", "slsqp", "gwp"]
METHODS: dict[str, Callable[[PlacementProblem], MethodResult]] = {
    "exact": solve_exact,
    "slsqp": solve_slsqp,
    "gwp": solve_gwp,
}


def solve(scenario: Scenario, method: Method = "exact") -> Placement:
    """Place the FGW for ``scenario`` with ``method`` ("exact" (default), "slsqp" or "gwp")."""
    try:
        run = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}") from None
    problem = PlacementProblem.from_scenario(scenario)
    t0 = time.perf_counter()
    result = run(problem)
    elapsed = time.perf_counter() - t0
    return build_placement(problem, result, method, elapsed)


__all__ = ["METHODS", "Method", "MethodResult", "PlacementProblem", "solve", "weighted_center"]
