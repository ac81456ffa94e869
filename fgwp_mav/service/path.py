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
``clearance_m`` at the waypoint and none at the target, where the FGW stops).

**A FAP already closer than ``d`` to the start** (it came to the FGW, or the FGW was flown there
by hand) cannot be kept ``d`` away by the first leg, but the first leg must never bring the FGW
closer to it than it is now: its clearance (on the rectangle) is at least the FAP's distance at
the start, less :data:`NEAR_TOLERANCE_M` (moving away or sideways is fine, straight through it is
not). Besides the rings round the midpoint, waypoints are therefore also tried on rings round the
start (the same directions, perpendicular to the segment: the way out sideways). The leg from the
waypoint keeps ``d`` from every FAP.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..placement.legs import (
    leg_clearance_m,
    leg_from_clearance_m,
    legs_clearance_m,
    segment_clearance_m,
)

__all__ = [
    "NEAR_TOLERANCE_M",
    "detour_waypoints",
    "first_leg_tolerance_m",
    "leg_clearance_m",
    "leg_from_clearance_m",
    "legs_clearance_m",
    "safe_path",
    "segment_clearance_m",
]


NEAR_TOLERANCE_M = 1e-6  # a FAP already within d: how much closer the first leg may come (rounding)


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
    :func:`leg_from_clearance_m`; a FAP already within ``d_m`` of the start: the first leg never
    closer to it than it is, :func:`first_leg_tolerance_m`; see the module docstring)."""
    a, b = np.asarray(start, float), np.asarray(target, float)
    every = np.asarray(faps, float).reshape(-1, 3)
    tol = d_m * (1 - 1e-9)
    first_tol = first_leg_tolerance_m(a, every, d_m)  # per FAP: d, or its distance already
    tgt = tuple(float(x) for x in b)

    def first_leg_ok(w: NDArray[np.float64]) -> bool:
        return not len(every) or bool(np.all(leg_clearance_m(a, w, every) >= first_tol))

    if first_leg_ok(b):
        return [tgt]  # type: ignore[list-item]
    for w in detour_waypoints(a, b, d_m, box_lo, box_hi):
        if first_leg_ok(w) and leg_from_clearance_m(w, b, every, clearance_m).min() >= tol:
            return [tuple(float(x) for x in w), tgt]  # type: ignore[list-item]
    return None


def first_leg_tolerance_m(
    start: ArrayLike, faps: ArrayLike, d_m: float, rel: float = 1e-9
) -> NDArray[np.float64]:
    """The clearance the leg from ``start`` must keep from each FAP: ``d_m`` (less ``rel`` of
    it), or, for a FAP already closer than that, its distance at the start less
    :data:`NEAR_TOLERANCE_M` (the leg may move away or sideways, never closer)."""
    P = np.asarray(faps, float).reshape(-1, 3)
    now = np.linalg.norm(P - np.asarray(start, float), axis=1)
    d = d_m * (1 - rel)
    return np.where(now >= d, d, now - NEAR_TOLERANCE_M)


RINGS = (1.0, 2.0, 3.0, 4.0)  # waypoint ring radii, in units of the separation
DIRECTIONS = 8  # waypoints per ring


def detour_waypoints(
    start_m: ArrayLike, end_m: ArrayLike, d_m: float, box_lo: ArrayLike, box_hi: ArrayLike
) -> list[NDArray[np.float64]]:
    """The candidate waypoints, in order: rings of radius d, 2d, 3d, 4d (:data:`RINGS`) round the
    midpoint of the segment, then round the start (the way out of a FAP's separation sideways),
    :data:`DIRECTIONS` directions each, perpendicular to the segment; then the two mixed corners
    (straight up or down first, then level; or level first) and every ring point at the end's and
    at the start's height; all clipped to the venue.

    The rings lie in the plane across the segment, so on a move that climbs or descends each of
    their legs does too, and is judged on its rectangle: from high in a corner down among FAPs
    stacked at different heights, no ring waypoint served and the FGW could not move at all
    (11 of 819 random moves in the paper's venue had no path; with these candidates, 1)."""
    a, b = np.asarray(start_m, float), np.asarray(end_m, float)
    u = b - a
    n = float(np.linalg.norm(u))
    u = u / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    helper = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v1 = np.cross(u, helper)
    v1 /= np.linalg.norm(v1)
    v2 = np.cross(u, v1)
    lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
    rings = [
        np.clip(centre + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2), lo, hi)
        for centre in (0.5 * (a + b), a)
        for r in RINGS
        for ang in np.linspace(0.0, 2 * np.pi, DIRECTIONS, endpoint=False)
    ]
    extra = [np.array([a[0], a[1], b[2]]), np.array([b[0], b[1], a[2]])]
    extra += [np.array([w[0], w[1], b[2]]) for w in rings]
    extra += [np.array([w[0], w[1], a[2]]) for w in rings]
    return rings + [np.clip(w, lo, hi) for w in extra]
