"""Separation on a move that climbs: PX4, ArduPilot and the sim limit the horizontal and the
vertical motion apart, so the FGW does not fly the straight segment, and a FAP near one of the
way's mixed corners (the start's horizontal position at the target's height, or the reverse) can
be inside the separation on the way the FGW really flies while the straight segment keeps it.
The clearance of a leg is the FAP's distance to the rectangle of every monotone way
(``placement.legs.leg_clearance_m``); the straight segment's is the mutant.

The scenario: the FGW starts low in the west, its placement is 14 m higher and 8 m east; the sim
flies the 8 m horizontally in about 2.6 s and climbs 3 m/s, so it is over the target's horizontal
position still 7 m low, and a FAP 1.5 m east of that, below the target, is 1.55 m from the FGW
(the separation is 2 m) although the straight segment passes 3.97 m from every FAP. Flown
against the simulated fleet, every physics step recorded."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from aio import run, until
from hypothesis import given, settings
from hypothesis import strategies as st
from test_service import daemon_and_sim, service_cfg

import fgwp_mav.service.dispatcher as dispatcher_mod
import fgwp_mav.service.path as path_mod
from fgwp_mav import Scenario, solve
from fgwp_mav.placement.legs import leg_clearance_m, legs_clearance_m, segment_clearance_m
from fgwp_mav.service.path import safe_path
from sim.demand import Constant
from sim.motion import MotionLimits, step
from sim.vehicle import VehicleSpec

SEPARATION_M = 2.0
VENUE = {"min": [-15.0, -15.0, 5.0], "max": [15.0, 15.0, 25.0]}
START = (-8.0, 0.0, 6.0)
NEAR_CORNER = (1.5, 0.0, 12.0)  # FAP 2: east of the target's horizontal position, 8 m below it
HEAVY = [(3.0, 3.0, 20.0), (3.0, -3.0, 20.0), (-3.0, 3.0, 20.0), (-3.0, -3.0, 20.0)]
# (system id, position, demand in Mbit/s): the four heavy FAPs place the FGW at (0, 0, 20)
FAPS = [(2, NEAR_CORNER, 1.0)] + [(i + 3, p, 60.0) for i, p in enumerate(HEAVY)]


def _placement() -> np.ndarray:
    sc = Scenario.model_validate(
        {
            "venue": VENUE,
            "min_separation_m": SEPARATION_M,
            "faps": [{"id": f"fap{s}", "position": p, "demand_bps": m * 1e6} for s, p, m in FAPS],
        }
    )
    return np.array(solve(sc).position, float)


def _fly(way: list, dt_s: float = 0.05, tol_m: float = 0.3) -> list[np.ndarray]:
    """sim.motion.step from START through ``way`` (each waypoint left within ``tol_m``, as the
    dispatcher turns), every physics step's position."""
    pos, vel, out = np.array([START], float), np.zeros((1, 3)), []
    for n, w in enumerate(way):
        w = np.asarray(w, float)
        for _ in range(2000):
            pos, vel = step(pos, vel, w[None], np.array([True]), dt_s, MotionLimits())
            out.append(pos[0].copy())
            if np.array_equal(pos[0], w) or (
                n < len(way) - 1 and np.linalg.norm(pos[0] - w) <= tol_m
            ):
                break
    return out


def test_the_scenario_in_the_pure_core():
    """The figures the sim test relies on: the placement, the straight segment's clearance (well
    above the separation), the rectangle's (below it), and the sim's own way of the straight
    move (inside the separation) against the way round the waypoint the dispatcher now flies."""
    target = _placement()
    assert np.allclose(target, (0.0, 0.0, 20.0), atol=1e-6), target
    P = np.array([p for _, p, _ in FAPS], float)
    assert segment_clearance_m(START, target, P).min() >= SEPARATION_M + 1.9
    assert leg_clearance_m(START, target, P).min() == pytest.approx(1.5)
    straight = min(float(np.linalg.norm(P - x, axis=1).min()) for x in _fly([target]))
    assert straight < SEPARATION_M - 0.4, straight  # the sim's curve: 1.55 m from FAP 2
    path = safe_path(START, target, P, SEPARATION_M, VENUE["min"], VENUE["max"])
    assert path is not None and len(path) == 2, path  # round one waypoint
    round_way = min(float(np.linalg.norm(P - x, axis=1).min()) for x in _fly(path))
    assert round_way >= SEPARATION_M, round_way


async def _fly_daemon() -> tuple[list[np.ndarray], list[Any], np.ndarray]:
    """The daemon against the sim from START: every physics step's distances from the FGW to
    each FAP, and every path the dispatcher computed (its start and waypoints), until the FGW is
    at its placement. (A dispatch is re-planned from where the FGW is at the next planner period
    while the powers differ from the plan's.)"""
    specs = [VehicleSpec(1, role="fgw", start_enu_m=START)]
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in FAPS]
    cfg = service_cfg(
        [s for s, _, _ in FAPS],
        venue=VENUE,
        planner={"min_separation_m": SEPARATION_M, "move_rule": "optimal"},
    )
    target = _placement()
    gaps: list[np.ndarray] = []
    paths: list[Any] = []
    fap_ids = [s for s, _, _ in FAPS]
    async with daemon_and_sim(specs, cfg, speed=3.0) as (d, sim):
        tick = sim.tick

        def recorded_tick(now: float, dt: float) -> None:  # every physics step of the sim
            tick(now, dt)
            fgw = sim.by_id[1].position_enu
            gaps.append(
                np.array([np.linalg.norm(fgw - sim.by_id[s].position_enu) for s in fap_ids])
            )

        sim.tick = recorded_tick  # type: ignore[method-assign]
        real_safe_path = dispatcher_mod.safe_path

        def recorded_safe_path(start: Any, *a: Any) -> Any:
            way = real_safe_path(start, *a)
            paths.append((tuple(start), way))
            return way

        dispatcher_mod.safe_path = recorded_safe_path  # type: ignore[assignment]
        try:

            def there() -> bool:
                return bool(np.linalg.norm(sim.by_id[1].position_enu - target) <= 0.05)

            assert await until(there, 40.0), (sim.by_id[1].position_enu, paths)
        finally:
            dispatcher_mod.safe_path = real_safe_path
    return gaps, paths, target


def test_a_climbing_move_keeps_the_separation_at_every_sim_step():
    """The daemon flies the FGW to its placement round a waypoint (the straight move's
    rectangle comes within 1.5 m of FAP 2), and at every physics step of the sim the FGW is at
    least the separation from every FAP."""
    gaps, paths, _ = run(_fly_daemon(), 90)
    assert len(gaps) > 100
    closest = float(np.min(gaps))
    assert closest >= SEPARATION_M, (closest, paths)
    assert np.allclose(paths[0][0], START, atol=0.05) and len(paths[0][1]) == 2, paths[0]


def test_the_mutant_judging_the_straight_segment_breaks_the_separation(monkeypatch):
    """Mutant: the leg's clearance is the straight segment's (the mixed corners forgotten). The
    dispatcher flies straight, and the sim's curved way comes within the separation of FAP 2."""
    monkeypatch.setattr(path_mod, "leg_clearance_m", segment_clearance_m)
    gaps, paths, _ = run(_fly_daemon(), 90)
    closest = float(np.min(np.array(gaps)[:, 0]))
    assert len(paths[0][1]) == 1, paths[0]  # straight from the start
    assert closest < SEPARATION_M - 0.3, closest


# --- the rectangle clearance, pure -----------------------------------------------------------

coord = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord)


@settings(max_examples=300, deadline=None)
@given(a=point, b=point, p=st.lists(point, min_size=1, max_size=5), seed=st.integers(0, 2**31))
def test_the_rectangle_clearance_bounds_every_monotone_way(a, b, p, seed):
    """At most the straight segment's clearance, at most the distance of any monotone way
    (horizontal and vertical progress sampled as random non-decreasing sequences), and equal to
    the segment's, bit for bit, when the leg is level or vertical."""
    A, B, P = np.array(a), np.array(b), np.array(p)
    rect = leg_clearance_m(A, B, P)
    assert np.all(rect <= segment_clearance_m(A, B, P) * (1 + 1e-12) + 1e-12)
    rng = np.random.default_rng(seed)
    s = np.sort(rng.uniform(0, 1, 60))
    r = np.sort(rng.uniform(0, 1, 60))
    way = np.empty((62, 3))
    way[1:-1, :2] = A[:2] + s[:, None] * (B - A)[:2]
    way[1:-1, 2] = A[2] + r * (B - A)[2]
    way[0], way[-1] = A, B
    closest = np.linalg.norm(P[:, None, :] - way[None], axis=2).min(axis=1)
    assert np.all(rect <= closest * (1 + 1e-12) + 1e-12)
    for level in (np.array([B[0], B[1], A[2]]), np.array([A[0], A[1], B[2]])):  # level, vertical
        assert np.array_equal(leg_clearance_m(A, level, P), segment_clearance_m(A, level, P))


def test_the_rectangle_clearance_is_reached_by_some_monotone_way():
    """The bound is tight: the closest point of the rectangle is on a monotone way (first the
    horizontal to its progress, then the climb, then the rest), so no smaller region would do."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        A, B, Q = rng.uniform(-20, 20, (3, 3))
        d = float(leg_clearance_m(A, B, Q)[0])
        ab = B - A
        hh = float(ab[:2] @ ab[:2])
        s = float(np.clip((Q - A)[:2] @ ab[:2] / hh, 0, 1)) if hh else 0.0
        r = float(np.clip((Q - A)[2] / ab[2], 0, 1)) if ab[2] else 0.0
        corner = np.array([A[0] + s * ab[0], A[1] + s * ab[1], A[2] + r * ab[2]])
        assert math.isclose(float(np.linalg.norm(Q - corner)), d, rel_tol=1e-12, abs_tol=1e-12)


@settings(max_examples=200, deadline=None)
@given(a1=point, b1=point, a2=point, b2=point, seed=st.integers(0, 2**31))
def test_two_legs_flown_together_keep_at_least_the_distance_of_their_rectangles(
    a1, b1, a2, b2, seed
):
    """``legs_clearance_m`` against two FGWs each on a random monotone way, sampled at random
    instants (any speeds): never closer than the bound; at most both legs' point clearances."""
    A1, B1, A2, B2 = (np.array(x) for x in (a1, b1, a2, b2))
    bound = legs_clearance_m(A1, B1, A2, B2)
    rng = np.random.default_rng(seed)

    def way(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        s, r = np.sort(rng.uniform(0, 1, 80)), np.sort(rng.uniform(0, 1, 80))
        w = np.empty((80, 3))
        w[:, :2] = A[:2] + s[:, None] * (B - A)[:2]
        w[:, 2] = A[2] + r * (B - A)[2]
        return w

    w1, w2 = way(A1, B1), way(A2, B2)
    d = np.linalg.norm(w1[:, None] - w2[None], axis=2)  # every pair of instants
    assert bound <= d.min() * (1 + 1e-9) + 1e-9
    for q in (A2, B2):
        assert bound <= leg_clearance_m(A1, B1, q)[0] + 1e-9
