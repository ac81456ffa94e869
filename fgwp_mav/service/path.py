"""The FGW's way to its new position, keeping the minimum separation from every FAP (pure).

The straight segment is used when it keeps ``d`` from every FAP; otherwise one waypoint is
searched around the segment's midpoint (rings of radius d, 2d, 3d, 4d, eight directions each,
inside the venue) such that both legs keep the separation. FAPs already closer than ``d`` to the
start are not held against the path (the FGW can only move away from them).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def segment_clearance_m(a: ArrayLike, b: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Distance from each point to the segment a-b."""
    a, b, P = np.asarray(a, float), np.asarray(b, float), np.asarray(points, float).reshape(-1, 3)
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(len(P)) if L2 == 0 else np.clip((P - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(P - (a + t[:, None] * ab), axis=1)


def safe_path(
    start: ArrayLike,
    target: ArrayLike,
    faps: ArrayLike,
    d_m: float,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
) -> list[tuple[float, float, float]] | None:
    """Waypoints from ``start`` to ``target`` (the last is the target), or None when neither the
    straight path nor any one-waypoint detour keeps ``d_m`` from every FAP."""
    a, b = np.asarray(start, float), np.asarray(target, float)
    P = np.asarray(faps, float).reshape(-1, 3)
    P = P[
        np.linalg.norm(P - a, axis=1) >= d_m * (1 - 1e-9)
    ]  # already too close: moving away is all we can do
    tgt = tuple(float(x) for x in b)
    if not len(P) or segment_clearance_m(a, b, P).min() >= d_m * (1 - 1e-9):
        return [tgt]  # type: ignore[list-item]
    u = b - a
    n = np.linalg.norm(u)
    u = u / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    helper = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v1 = np.cross(u, helper)
    v1 /= np.linalg.norm(v1)
    v2 = np.cross(u, v1)
    mid = 0.5 * (a + b)
    lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
    for r in (1.0, 2.0, 3.0, 4.0):
        for ang in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            w = np.clip(mid + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2), lo, hi)
            if segment_clearance_m(a, w, P).min() >= d_m * (1 - 1e-9) and segment_clearance_m(
                w, b, P
            ).min() >= d_m * (1 - 1e-9):
                return [tuple(float(x) for x in w), tgt]  # type: ignore[list-item]
    return None
