"""What many test files share: the venue origin, and one scenario builder (the JSON-shaped dict
and the validated Scenario). Free ports and asyncio deadlines are in aio.py."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fgwp_mav.scenario import Scenario
from fgwp_mav.types import DEMO_ORIGIN
from fleet.frames import GeoPoint

ORIGIN = GeoPoint(DEMO_ORIGIN.lat, DEMO_ORIGIN.lon, DEMO_ORIGIN.alt)  # Porto City Park, 100 m AMSL

VENUE_LO = (-7.5, -7.5, -10.0)  # the solver tests' 15 x 15 x 20 m venue around the origin
VENUE_HI = (7.5, 7.5, 10.0)


def scenario_data(
    faps: Iterable[Mapping[str, Any]],
    lo: Sequence[float] = VENUE_LO,
    hi: Sequence[float] = VENUE_HI,
    *,
    radio: Mapping[str, Any] | None = None,
    sep: float | None = None,
    gateways: int | None = None,
) -> dict[str, Any]:
    """A scenario as its JSON: each FAP's fields as given (``id`` defaults to ``f0``, ``f1``, ...);
    ``min_separation_m`` and ``gateways`` only when given (else the model's defaults)."""
    data: dict[str, Any] = {"venue": {"min": list(lo), "max": list(hi)}, "radio": dict(radio or {})}
    if sep is not None:
        data["min_separation_m"] = sep
    if gateways is not None:
        data["gateways"] = gateways
    data["faps"] = [{"id": f"f{i}", **f} for i, f in enumerate(faps)]
    return data


def make_scenario(
    faps: Iterable[Mapping[str, Any]],
    lo: Sequence[float] = VENUE_LO,
    hi: Sequence[float] = VENUE_HI,
    **kw: Any,
) -> Scenario:
    """:func:`scenario_data`, validated."""
    return Scenario.model_validate(scenario_data(faps, lo, hi, **kw))
