"""A Scenario's FAPs as numpy columns, for callers that hold many FAPs as arrays (the service).

``Scenario.model_validate`` on a list of per-FAP dicts builds and validates one pydantic ``Fap``
per FAP: at 1 000 FAPs that is most of a plan. :func:`scenario_from_columns` validates the
scenario-level fields (venue, radio, separation, margin) and the first FAP through the models as
usual, and every FAP's values in one vectorised pass with the same rules as ``Fap`` (an id that
is a non-empty string and unique, a finite position, a finite demand above zero). When any value
fails, it falls back to ``Scenario.model_validate`` on the whole input, so that the error is the
model's own ``ValidationError`` naming the field (``faps.3.position.0``): bad data never makes an
invalid Scenario silently.

The result's ``faps`` is a :class:`FapColumns`: a read-only sequence of ``Fap`` whose items are
built (and validated) only when read, and whose arrays ``PlacementProblem.from_scenario`` takes
directly. It compares equal to the list of ``Fap`` the validated path makes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, overload

import numpy as np
from numpy.typing import NDArray

from .scenario import Fap, Scenario


class FapColumns(Sequence[Fap]):
    """FAPs by demand as columns: ``ids``, ``positions_m`` (n, 3), ``demand_bps`` (n,).

    Behaves as a read-only list of ``Fap``; a ``Fap`` is validated by its model when first read,
    then cached. Built only by :func:`scenario_from_columns`, after its checks.
    """

    __slots__ = ("ids", "positions_m", "demand_bps", "_cache")

    def __init__(
        self,
        ids: tuple[str, ...],
        positions_m: NDArray[np.float64],
        demand_bps: NDArray[np.float64],
    ):
        self.ids = ids
        self.positions_m = positions_m
        self.demand_bps = demand_bps
        self._cache: dict[int, Fap] = {}
        for arr in (positions_m, demand_bps):
            arr.setflags(write=False)

    def __len__(self) -> int:
        return len(self.ids)

    @overload
    def __getitem__(self, i: int) -> Fap: ...
    @overload
    def __getitem__(self, i: slice) -> list[Fap]: ...
    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = int(i)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"FAP index {i} out of range ({n} FAPs)")
        hit = self._cache.get(i)
        if hit is None:
            p = self.positions_m[i]
            hit = Fap.model_validate(
                {
                    "id": self.ids[i],
                    "position": (float(p[0]), float(p[1]), float(p[2])),
                    "demand_bps": float(self.demand_bps[i]),
                }
            )
            self._cache[i] = hit
        return hit

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (FapColumns, list, tuple)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))
        return NotImplemented

    def __repr__(self) -> str:
        return f"FapColumns({list(self)!r})"


def _columns_ok(
    ids: Sequence[Any], positions_m: NDArray[np.float64], demand_bps: NDArray[np.float64]
) -> bool:
    """The rules of ``Fap`` (and of ``Scenario.faps``) over every FAP at once."""
    n = len(ids)
    if n == 0 or positions_m.shape != (n, 3) or demand_bps.shape != (n,):
        return False
    if not all(type(i) is str and i for i in ids) or len(set(ids)) != n:
        return False
    return bool(
        np.isfinite(positions_m).all() and np.isfinite(demand_bps).all() and (demand_bps > 0).all()
    )


def scenario_from_columns(
    head: dict[str, Any],
    ids: Sequence[str],
    positions_m: Sequence[Sequence[float]] | NDArray[np.float64],
    demand_bps: Sequence[float] | NDArray[np.float64],
) -> Scenario:
    """The Scenario ``Scenario.model_validate({**head, "faps": [...]})`` would make, FAP i being
    ``{"id": ids[i], "position": positions_m[i], "demand_bps": demand_bps[i]}``, without a pydantic
    model per FAP (see the module docstring). ``head`` holds the scenario-level fields (venue,
    radio, ...); it must not hold ``faps``. Raises the model's ``ValidationError`` on bad input.
    """
    ids_t = tuple(ids)
    pos: NDArray[np.float64] | None
    dem: NDArray[np.float64] | None
    try:
        pos = np.array(positions_m, dtype=float).reshape(len(ids_t), 3)
        dem = np.array(demand_bps, dtype=float).reshape(len(ids_t))
    except (TypeError, ValueError):
        pos = dem = None
    if pos is None or dem is None or not _columns_ok(ids_t, pos, dem):
        return Scenario.model_validate(
            {
                **head,
                "faps": [
                    {
                        "id": i,
                        "position": p.tolist() if isinstance(p, np.ndarray) else p,
                        "demand_bps": d,
                    }
                    for i, p, d in zip(ids, positions_m, demand_bps, strict=True)
                ],
            }
        )
    cols = FapColumns(ids_t, pos, dem)
    # the scenario-level fields and the first FAP through the models, as the validated path does
    first = Scenario.model_validate({**head, "faps": [cols[0]]})
    return first.model_copy(update={"faps": cols})
