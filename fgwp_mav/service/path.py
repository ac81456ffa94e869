"""The FGW's way to its new position, keeping the minimum separation from every FAP (pure).

**A leg is not flown straight when it climbs.** PX4, ArduPilot and the sim limit the horizontal
and the vertical motion apart, so a leg from A to B that climbs or descends is curved: its
horizontal progress (along the horizontal segment A_h-B_h) and its vertical progress (from A_z to
B_z) are each monotone but not in step. Wherever the FGW is on the way, it is in the rectangle
spanned by A, B and the two mixed corners (A's horizontal position at B's height, and the
reverse): the product of the horizontal segment and the vertical interval, two orthogonal
directions. The clearance of the leg from a FAP is the FAP's distance to that rectangle
(:func:`~fgwp_mav.placement.legs.leg_clearance_m`),
``d^2 = dist^2(P_h, [A_h, B_h]) + dist^2(P_z, [A_z, B_z])``; on a level or a vertical leg the
rectangle is the segment and the figure is the straight segment's (:func:`segment_clearance_m`),
to the bit.

The straight leg is used when its clearance keeps ``d`` from every FAP; otherwise one waypoint is
searched around the segment's midpoint (rings of radius d, 2d, 3d, 4d, eight directions each,
inside the venue) such that both legs keep the separation. The first leg starts where the FGW
really is; the leg from the waypoint starts wherever the FGW turned for the target, anywhere
within ``clearance_m`` of it (the dispatcher passes its arrival tolerance), so it is judged on
every way from there (:func:`~fgwp_mav.placement.legs.leg_from_clearance_m`: the margin is
``clearance_m`` at the waypoint and none at the target, where the FGW stops). FAPs already closer
than ``d`` to the start are not held against the first leg (the FGW can only move away from
them); the leg from the waypoint keeps every FAP clear.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..placement.legs import (
    leg_clearance_m,
    leg_from_clearance_m,
    legs_clearance_m,
    segment_clearance_m,
)

__all__ = [
    "leg_clearance_m",
    "leg_from_clearance_m",
    "legs_clearance_m",
    "safe_path",
    "segment_clearance_m",
]


def safe_path(
    start: ArrayLike,
    target: ArrayLike,
    faps: ArrayLike,
    d_m: float,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
    clearance_m: float = 0.0,
) -> list[tuple[float, float, float]] | None:
    """Waypoints from ``start`` to ``target`` (the last is the target), or None when neither the
    straight leg nor any one-waypoint detour keeps ``d_m`` from every FAP (each leg's clearance:
    :func:`leg_clearance_m`; the leg from the waypoint from anywhere within ``clearance_m`` of it,
    :func:`leg_from_clearance_m`; see the module docstring)."""
    a, b = np.asarray(start, float), np.asarray(target, float)
    every = np.asarray(faps, float).reshape(-1, 3)
    P = every[
        np.linalg.norm(every - a, axis=1) >= d_m * (1 - 1e-9)
    ]  # already too close: moving away is all we can do
    tgt = tuple(float(x) for x in b)
    tol = d_m * (1 - 1e-9)
    if not len(P) or leg_clearance_m(a, b, P).min() >= tol:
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
            if (
                leg_clearance_m(a, w, P).min() >= tol
                and leg_from_clearance_m(w, b, every, clearance_m).min() >= tol
            ):
                return [tuple(float(x) for x in w), tgt]  # type: ignore[list-item]
    return None
