"""Traffic-demand profiles of the simulated FAPs (Mbit/s against simulated seconds)."""

from __future__ import annotations

import bisect
import csv
import math
import random
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Constant:
    mbps: float

    def value_mbps(self, t_s: float) -> float:
        return self.mbps


@dataclass
class Piecewise:
    """Steps: ``points`` = [(t_s, mbps), ...] sorted by time; the value holds until the next
    step."""

    points: list[tuple[float, float]]

    def __post_init__(self) -> None:
        if not self.points:
            raise ValueError("a piecewise demand needs at least one (t_s, mbps) point")
        self.points = sorted((float(t), float(v)) for t, v in self.points)
        self._t = [t for t, _ in self.points]

    def value_mbps(self, t_s: float) -> float:
        i = bisect.bisect_right(self._t, t_s) - 1
        return self.points[max(i, 0)][1]


@dataclass
class RandomWalk:
    """A reflected Gaussian random walk, one step per ``step_s`` (deterministic given ``seed``)."""

    start_mbps: float
    sigma_mbps: float = 2.0
    min_mbps: float = 0.0
    max_mbps: float = 500.0
    step_s: float = 1.0
    seed: int = 0
    _values: list[float] = field(default_factory=list, repr=False)

    def value_mbps(self, t_s: float) -> float:
        k = max(0, int(t_s // self.step_s))
        if not self._values:
            self._values.append(self.start_mbps)
            self._rng = random.Random(self.seed)
        while len(self._values) <= k:
            v = self._values[-1] + self._rng.gauss(0.0, self.sigma_mbps)
            span = self.max_mbps - self.min_mbps
            if span > 0:  # reflect into [min, max]
                v = self.min_mbps + abs((v - self.min_mbps + span) % (2 * span) - span)
            self._values.append(v)
        return self._values[k]


@dataclass
class Trace(Piecewise):
    """A trace file: CSV rows ``t_s,mbps`` (a header line is allowed)."""

    @classmethod
    def from_file(cls, path: str | Path) -> Trace:
        pts: list[tuple[float, float]] = []
        with open(path, newline="") as f:
            for row in csv.reader(f):
                if not row or row[0].strip().startswith("#"):
                    continue
                try:
                    t, v = float(row[0]), float(row[1])
                except (ValueError, IndexError):
                    if pts:
                        raise ValueError(f"{path}: bad row {row!r} (expected t_s,mbps)") from None
                    continue  # a header
                if not (math.isfinite(t) and math.isfinite(v)) or v < 0:
                    raise ValueError(f"{path}: row {row!r} must be finite with mbps >= 0")
                pts.append((t, v))
        return cls(pts)
