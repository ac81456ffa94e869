"""The clearance of a leg the way PX4, ArduPilot and the sim fly it (pure, vectorised).

They limit the horizontal and the vertical motion apart, so a leg from A to B that climbs or
descends is curved: its horizontal progress along the segment A_h-B_h and its vertical progress
from A_z to B_z are each monotone but not in step. Wherever the FGW is on the way, it is in the
rectangle spanned by A, B and the two mixed corners (A's horizontal position at B's height, and
the reverse): the product of the horizontal segment and the vertical interval, two orthogonal
directions. A point's distance to it is therefore
``sqrt(dist^2(P_h, [A_h, B_h]) + dist^2(P_z, [A_z, B_z]))`` (:func:`leg_clearance_m`): the
clearance of the leg, at most the straight segment's (:func:`segment_clearance_m`), the same to
the bit on a level or a vertical leg (the rectangle is then the segment). Two legs flown at the
same time: the distance between their rectangles (:func:`legs_clearance_m`), whatever the speeds.
A leg that starts anywhere within a tolerance of its planned start (the FGW turned for it there):
:func:`leg_from_clearance_m`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_HORIZONTAL = np.array([1.0, 1.0, 0.0])
_VERTICAL = np.array([0.0, 0.0, 1.0])


def segment_clearance_m(a: ArrayLike, b: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Distance from each point to the straight segment a-b."""
    a, b, P = np.asarray(a, float), np.asarray(b, float), np.asarray(points, float).reshape(-1, 3)
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(len(P)) if L2 == 0 else np.clip((P - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(P - (a + t[:, None] * ab), axis=1)


def _progress(
    a: NDArray[np.float64], ab: NDArray[np.float64], P: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The progress in [0, 1] along ``ab`` of each point's closest approach (0 for ab = 0)."""
    L2 = float(ab @ ab)
    return np.zeros(len(P)) if L2 == 0 else np.clip((P - a) @ ab / L2, 0.0, 1.0)


def leg_clearance_m(a: ArrayLike, b: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Distance from each point to the rectangle of every monotone way from a to b (the module
    docstring): the closest point is ``a + (s, s, r) * (b - a)`` with ``s`` the point's
    progress along the horizontal segment and ``r`` along the vertical interval, each clipped to
    [0, 1]. At most :func:`segment_clearance_m` (the segment is in the rectangle), and equal to
    it, bit for bit, on a level or a vertical leg."""
    a, b, P = np.asarray(a, float), np.asarray(b, float), np.asarray(points, float).reshape(-1, 3)
    ab = b - a
    ab_h, ab_v = ab * _HORIZONTAL, ab * _VERTICAL
    s, r = _progress(a, ab_h, P), _progress(a, ab_v, P)
    return np.linalg.norm(P - (a + s[:, None] * ab_h + r[:, None] * ab_v), axis=1)


def _segments_2d_m(
    a1: NDArray[np.float64],
    b1: NDArray[np.float64],
    a2: NDArray[np.float64],
    b2: NDArray[np.float64],
) -> float:
    """The distance between two horizontal segments (0 when they cross)."""

    def cross(o: NDArray[np.float64], p: NDArray[np.float64], q: NDArray[np.float64]) -> float:
        return float((p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]))

    d1, d2 = cross(a2, b2, a1), cross(a2, b2, b1)
    d3, d4 = cross(a1, b1, a2), cross(a1, b1, b2)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return 0.0  # they cross (touching and collinear cases: an end on the other, below)

    def to_seg(p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
        ab = b - a
        t = _progress(a, ab, p[None])[0]
        return float(np.linalg.norm(p - (a + t * ab)))

    return min(to_seg(a1, a2, b2), to_seg(b1, a2, b2), to_seg(a2, a1, b1), to_seg(b2, a1, b1))


def legs_clearance_m(a1: ArrayLike, b1: ArrayLike, a2: ArrayLike, b2: ArrayLike) -> float:
    """The distance between the rectangles of two legs (a1-b1 and a2-b2, see
    :func:`leg_clearance_m`): a lower bound of the distance between two FGWs flying them at the
    same time, whatever their speeds and their curves. Both rectangles are products of a
    horizontal segment and a vertical interval, so the distance is
    ``sqrt(dist^2(horizontal segments) + gap^2(vertical intervals))``."""
    a1, b1 = np.asarray(a1, float), np.asarray(b1, float)
    a2, b2 = np.asarray(a2, float), np.asarray(b2, float)
    dh = _segments_2d_m(a1[:2], b1[:2], a2[:2], b2[:2])
    lo1, hi1 = sorted((float(a1[2]), float(b1[2])))
    lo2, hi2 = sorted((float(a2[2]), float(b2[2])))
    dz = max(0.0, lo2 - hi1, lo1 - hi2)
    return float(np.hypot(dh, dz))


def leg_from_clearance_m(
    a: ArrayLike, b: ArrayLike, points: ArrayLike, tol_m: float
) -> NDArray[np.float64]:
    """Distance from each point to every monotone way to ``b`` from anywhere within ``tol_m`` of
    ``a`` (a leg that starts where the FGW turned, anywhere that close to its waypoint), at most
    :func:`leg_clearance_m` and equal to it with ``tol_m`` 0. From ``a + e`` the way's point at
    horizontal progress ``s`` and vertical progress ``r`` is the planned one moved by
    ``((1 - s) e_h, (1 - r) e_z)``: horizontally in the convex hull of the disk of radius
    ``tol_m`` round ``a_h`` and ``b_h`` (the union of the disks of radius ``(1 - s) tol_m`` along
    the segment), vertically in the hull of ``[a_z - tol_m, a_z + tol_m]`` and ``b_z``; the
    distance to the product of the two (a superset: each deviation up to ``tol_m``) is returned.
    So the margin shrinks to nothing at ``b``, where the FGW stops on the target."""
    a, b, P = np.asarray(a, float), np.asarray(b, float), np.asarray(points, float).reshape(-1, 3)
    t = float(tol_m)
    u = P[:, :2] - a[:2]
    v = b[:2] - a[:2]
    L = float(np.hypot(v[0], v[1]))
    if L <= t:  # the hull is the disk
        dh = np.maximum(np.hypot(u[:, 0], u[:, 1]) - t, 0.0)
    else:
        # min over lam in [0, 1] of |u - lam v| - (1 - lam) t (convex): the stationary point
        # where the way's direction makes the angle acos(t / L) with v, clipped
        along = u @ v / L
        across = np.abs(u[:, 0] * v[1] - u[:, 1] * v[0]) / L
        c = t / L
        lam = np.clip((along - c * across / np.sqrt(1.0 - c * c)) / L, 0.0, 1.0)
        off = u - lam[:, None] * v
        dh = np.maximum(np.hypot(off[:, 0], off[:, 1]) - (1.0 - lam) * t, 0.0)
    lo, hi = min(float(a[2]) - t, float(b[2])), max(float(a[2]) + t, float(b[2]))
    dz = np.maximum(np.maximum(lo - P[:, 2], P[:, 2] - hi), 0.0)
    return np.hypot(dh, dz)
