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
from helpers import after_each_apply, after_each_step, fgw_fap_distances_m
from hypothesis import given, settings
from hypothesis import strategies as st
from test_service import daemon_and_sim, service_cfg

import fgwp_mav.service.dispatcher as dispatcher_mod
import fgwp_mav.service.path as path_mod
from fgwp_mav import Scenario, solve
from fgwp_mav.placement.legs import (
    leg_clearance_m,
    leg_from_clearance_m,
    legs_clearance_m,
    segment_clearance_m,
)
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


async def _fly_daemon(
    decision_log: str | None = None, track: list[np.ndarray] | None = None
) -> tuple[list[np.ndarray], list[Any], np.ndarray]:
    """The daemon against the sim from START: every physics step's distances from the FGW to
    each FAP, and every path the dispatcher computed (its start and waypoints), until the FGW is
    at its placement (and, with a ``decision_log``, the dispatch written to it and three plans
    more). ``track``: every physics step's FGW position is appended to it."""
    specs = [VehicleSpec(1, role="fgw", start_enu_m=START)]
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in FAPS]
    cfg = service_cfg(
        [s for s, _, _ in FAPS],
        venue=VENUE,
        planner={"min_separation_m": SEPARATION_M, "move_rule": "optimal"},
        log={"decision_log": decision_log},
    )
    target = _placement()
    gaps: list[np.ndarray] = []
    paths: list[Any] = []
    fap_ids = [s for s, _, _ in FAPS]
    async with daemon_and_sim(specs, cfg, speed=3.0) as (d, sim):

        def record(_t: float) -> None:  # every physics step of the sim
            if track is not None:
                track.append(sim.by_id[1].position_enu.copy())
            gaps.append(fgw_fap_distances_m(sim, [1], fap_ids)[0])

        after_each_step(sim, record)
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
            if decision_log is not None:  # the dispatch done and written, and three plans more
                assert await until(lambda: d.state.dispatches >= 1, 20.0), paths
                plans = d.state.plans
                assert await until(lambda: d.state.plans >= plans + 3, 20.0)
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
    # the leg from the waypoint keeps d from anywhere within the arrival tolerance (0.3 m) of it
    P = np.array([p for _, p, _ in FAPS], float)
    w, target = paths[0][1]
    assert leg_from_clearance_m(w, target, P, 0.3).min() >= SEPARATION_M * (1 - 1e-9), paths[0]


def _one_dispatch_flown(tmp_path: Any) -> tuple[list[dict], list[Any], list[np.ndarray]]:
    """The climb round the waypoint against the sim with a decision log: every decision, every
    path computed and the FGW's track."""
    from fgwp_mav.service.decision_log import read_decisions

    log, track = tmp_path / "decisions.jsonl", []
    _, paths, _ = run(_fly_daemon(str(log), track), 90)
    return list(read_decisions(log)), paths, track


def test_a_detour_that_climbs_is_one_dispatch_flown_as_planned(tmp_path):
    """While the FGW goes round the waypoint (every UAV at ``p_max``, the plan's power lower)
    the planner runs every period; the hysteresis compares each new plan with the transition's
    (its target, its final power), not with the powers held on the way: exactly one dispatch in
    the decision log, none cancelled, one path computed (from the start), and the FGW flies it
    (through the waypoint's arrival tolerance, then to the target)."""
    decisions, paths, track = _one_dispatch_flown(tmp_path)
    dispatched = [e for e in decisions if "why" in e]  # outcome_summary's entries
    cancelled = [e for e in decisions if e.get("action") == "cancelled by a newer plan"]
    assert len(dispatched) == 1 and not cancelled, [e.get("action") for e in decisions]
    assert dispatched[0]["action"].startswith("detour_") and dispatched[0]["arrived"], dispatched
    assert len(paths) == 1 and np.allclose(paths[0][0], START, atol=0.05), paths
    w, target = (np.asarray(x, float) for x in paths[0][1])
    T = np.array(track)
    turned = int(np.argmin(np.linalg.norm(T - w, axis=1)))
    assert float(np.linalg.norm(T[turned] - w)) <= 0.3 + 0.05, (T[turned], w)  # via the waypoint
    assert float(np.linalg.norm(T[-1] - target)) <= 0.05
    assert len([e for e in decisions if e.get("action") == "unchanged (hysteresis)"]) >= 3


def test_the_mutant_comparing_with_the_held_powers_re_plans_every_period(tmp_path, monkeypatch):
    """Mutant: no mid-transition guard (the plan compared with the powers held round the
    detour, ``p_max``): the transition is cancelled and re-dispatched from wherever the FGW is."""
    monkeypatch.setattr(
        dispatcher_mod.Dispatcher,
        "_reason_mid_flight",
        lambda self, flying, plan: self._reason_at_rest(plan),
    )
    decisions, paths, _ = _one_dispatch_flown(tmp_path)
    cancelled = [e for e in decisions if e.get("action") == "cancelled by a newer plan"]
    assert cancelled and len(paths) >= 2, [e.get("action") for e in decisions]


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


# --- several FGWs: the same climb, a second FGW holding over its own cluster -------------------

GWS = [1, 20]
MULTI_VENUE = {"min": [-15.0, -15.0, 5.0], "max": [45.0, 15.0, 25.0]}
EAST = [(33.0, 3.0, 10.0), (33.0, -3.0, 10.0), (27.0, 3.0, 10.0), (27.0, -3.0, 10.0)]
MULTI_FAPS = FAPS + [(i + 7, p, 60.0) for i, p in enumerate(EAST)]
FGW20_START = (30.0, 0.0, 10.0)  # already at its K-center position


def _multi_cfg() -> Any:
    return service_cfg(
        [s for s, _, _ in MULTI_FAPS],
        venue=MULTI_VENUE,
        fleet={"gateway": GWS},
        planner={"min_separation_m": SEPARATION_M, "move_rule": "optimal"},
    )


def _multi_targets() -> np.ndarray:
    sc = Scenario.model_validate(
        {
            "venue": MULTI_VENUE,
            "min_separation_m": SEPARATION_M,
            "gateways": 2,
            "faps": [
                {"id": f"fap{s}", "position": p, "demand_bps": m * 1e6} for s, p, m in MULTI_FAPS
            ],
        }
    )
    return np.array(solve(sc).positions, float)


def test_the_several_fgw_scenario_in_the_pure_core():
    """The K-center leaves FGW 20 where it is and sends FGW 1 up the same climb: the straight
    order is refused on the rectangle (1.5 m from FAP 2, the segment keeps 3.97 m), and the
    detour's first leg keeps d, its leg from the waypoint d from anywhere within the arrival
    tolerance of the waypoint."""
    from fgwp_mav.service.multi_fgw import radius_per_s_m, transition_for
    from fgwp_mav.service.multi_path import detour_transition

    targets = _multi_targets()
    assert {tuple(np.round(t, 6)) for t in targets} == {(0.0, 0.0, 20.0), FGW20_START}, targets
    cfg = _multi_cfg()
    X0 = np.array([START, FGW20_START])
    X1 = np.array([(0.0, 0.0, 20.0), FGW20_START])
    P = np.array([p for _, p, _ in MULTI_FAPS], float)
    a = radius_per_s_m(cfg, [20.0] * len(P))
    tr = transition_for(X0, X1, P, a, SEPARATION_M)
    assert not tr.separation_ok and tr.min_fgw_fap_m == pytest.approx(1.5), tr
    det = detour_transition(
        X0, X1, P, a, SEPARATION_M, MULTI_VENUE["min"], MULTI_VENUE["max"], clearance_m=0.3
    )
    assert det is not None and det.separation_ok and list(det.waypoints) == [0], det
    (w,) = det.waypoints[0]
    assert leg_clearance_m(START, w, P).min() >= SEPARATION_M
    assert leg_from_clearance_m(w, X1[0], P, 0.3).min() >= SEPARATION_M * (1 - 1e-7)


async def _fly_multi() -> tuple[np.ndarray, np.ndarray, list[Any]]:
    """The daemon with two FGWs against the sim: every physics step's distances from each FGW
    to each FAP and between the FGWs, and the transitions dispatched, until both are at their
    K-center targets."""
    specs = [
        VehicleSpec(1, role="fgw", start_enu_m=START),
        VehicleSpec(20, role="fgw", start_enu_m=FGW20_START),
    ]
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in MULTI_FAPS]
    targets = _multi_targets()
    fap_ids = [s for s, _, _ in MULTI_FAPS]
    to_fap: list[np.ndarray] = []
    between: list[float] = []
    outcomes: list[Any] = []
    async with daemon_and_sim(specs, _multi_cfg(), speed=3.0) as (d, sim):

        def record(_t: float) -> None:  # every physics step of the sim
            to_fap.append(fgw_fap_distances_m(sim, GWS, fap_ids))
            a, b = (sim.by_id[s].position_enu for s in GWS)
            between.append(float(np.linalg.norm(a - b)))

        after_each_step(sim, record)
        assert d.multi is not None
        after_each_apply(d.multi, lambda _p, out: outcomes.append(out))

        def there() -> bool:
            g = [sim.by_id[s].position_enu for s in GWS]
            return all(min(np.linalg.norm(x - t) for t in targets) <= 0.05 for x in g) and bool(
                outcomes
            )

        assert await until(there, 60.0), ([sim.by_id[s].position_enu for s in GWS], outcomes)
    return np.array(to_fap), np.array(between), outcomes


def test_several_fgws_a_climbing_leg_keeps_the_separation_at_every_sim_step():
    """FGW 1 goes round a waypoint (its straight climb's rectangle comes within 1.5 m of FAP 2)
    and at every physics step each FGW is at least the separation from every FAP and from the
    other FGW."""
    to_fap, between, outcomes = run(_fly_multi(), 120)
    assert len(to_fap) > 100
    assert float(to_fap.min()) >= SEPARATION_M, float(to_fap.min())
    assert float(between.min()) >= SEPARATION_M
    tr = outcomes[0].transition
    assert list(tr.get("waypoints_enu_m", {})) == ["1"], outcomes[0]


def test_several_fgws_the_mutant_judging_the_straight_segment_breaks_the_separation(
    monkeypatch,
):
    """Mutant: the legs' clearance the straight segment's again (the detours, the straight
    orders' own legs and the phases' minima): FGW 1 flies straight and the sim's way comes
    within the separation of FAP 2."""
    import fgwp_mav.placement.transition as transition_mod
    import fgwp_mav.service.multi_fgw as multi_fgw_mod
    import fgwp_mav.service.multi_path as multi_path_mod

    monkeypatch.setattr(transition_mod, "leg_clearance_m", segment_clearance_m)
    monkeypatch.setattr(multi_fgw_mod, "leg_clearance_m", segment_clearance_m)
    monkeypatch.setattr(multi_path_mod, "leg_clearance_m", segment_clearance_m)
    to_fap, _, outcomes = run(_fly_multi(), 120)
    assert "waypoints_enu_m" not in outcomes[0].transition, outcomes[0]
    assert float(to_fap[:, 0, 0].min()) < SEPARATION_M - 0.3, float(to_fap[:, 0, 0].min())


def _monotone_way(A: np.ndarray, B: np.ndarray, rng: np.random.Generator, n: int = 60):
    """A random monotone way from A to B: horizontal and vertical progress apart, each sorted."""
    s, r = np.sort(rng.uniform(0, 1, n)), np.sort(rng.uniform(0, 1, n))
    w = np.empty((n + 2, 3))
    w[1:-1, :2] = A[:2] + s[:, None] * (B - A)[:2]
    w[1:-1, 2] = A[2] + r * (B - A)[2]
    w[0], w[-1] = A, B
    return w


def test_phase_level_holds_climbing_legs_to_their_rectangles():
    """``placement.transition.phase_level``'s minimum distances against sampled monotone ways:
    one FGW moving (the others points) and several moving together, each on its own random
    monotone way at any speed; never closer than the figures. At least one leg climbs."""
    from fgwp_mav.placement.transition import phase_level

    rng = np.random.default_rng(11)
    for _ in range(150):
        k, n = int(rng.integers(2, 4)), int(rng.integers(1, 6))
        X0, X1 = rng.uniform(-20, 20, (k, 3)), rng.uniform(-20, 20, (k, 3))
        P = rng.uniform(-20, 20, (n, 3))
        if rng.uniform() < 0.5:  # one FGW moving, the others hold
            mover = int(rng.integers(k))
            X1 = X0.copy()
            X1[mover] = rng.uniform(-20, 20, 3)
        ph = phase_level(X0, X1, np.ones(k), P, np.ones(n), curved_legs=True)
        ways = [_monotone_way(X0[i], X1[i], rng) for i in range(k)]
        fap = min(float(np.linalg.norm(P[:, None] - w[None], axis=2).min()) for w in ways)
        assert ph.min_fgw_fap_m <= fap * (1 + 1e-9) + 1e-9, (ph, fap)
        for i in range(k):
            for j in range(i + 1, k):
                # any instant of one against any instant of the other (any speeds)
                d = float(np.linalg.norm(ways[i][:, None] - ways[j][None], axis=2).min())
                assert ph.min_fgw_fgw_m <= d * (1 + 1e-9) + 1e-9, (ph, d)


def test_level_and_vertical_legs_keep_the_exact_straight_figures(monkeypatch):
    """On level and vertical legs ``phase_level`` does not consult the rectangles at all (the
    figures are the exact ones of the straight flights, as before), and its FGW-FAP figure is
    the segments' clearance."""
    import fgwp_mav.placement.transition as transition_mod

    def never(*a: Any, **k: Any) -> Any:
        raise AssertionError("a rectangle on a straight leg")

    monkeypatch.setattr(transition_mod, "leg_clearance_m", never)
    monkeypatch.setattr(transition_mod, "legs_clearance_m", never)
    rng = np.random.default_rng(12)
    for _ in range(100):
        k, n = int(rng.integers(2, 4)), int(rng.integers(1, 6))
        X0, P = rng.uniform(-20, 20, (k, 3)), rng.uniform(-20, 20, (n, 3))
        X1 = rng.uniform(-20, 20, (k, 3))
        vertical = rng.uniform(size=k) < 0.5
        X1[vertical, :2] = X0[vertical, :2]
        X1[~vertical, 2] = X0[~vertical, 2]
        ph = transition_mod.phase_level(X0, X1, np.ones(k), P, np.ones(n), curved_legs=True)
        seg = min(float(segment_clearance_m(X0[i], X1[i], P).min()) for i in range(k))
        assert ph.min_fgw_fap_m == pytest.approx(seg, rel=1e-9, abs=1e-9)


def test_plan_transition_judges_a_climbing_leg_on_its_rectangle():
    """``plan_transition(curved_legs=True)``: the one-FGW climb past FAP 2 breaks the separation
    (1.5 m), though its straight flight (the model without ``curved_legs``) keeps 3.97 m."""
    from fgwp_mav.placement.transition import plan_transition

    P = np.array([p for _, p, _ in FAPS], float)
    X0, X1 = np.array([START]), np.array([(0.0, 0.0, 20.0)])
    straight = plan_transition(X0, X1, 1.0, P, np.ones(len(P)), SEPARATION_M)
    curved = plan_transition(X0, X1, 1.0, P, np.ones(len(P)), SEPARATION_M, curved_legs=True)
    assert straight.separation_ok and straight.min_fgw_fap_m == pytest.approx(3.972986, abs=1e-6)
    assert not curved.separation_ok and curved.min_fgw_fap_m == pytest.approx(1.5)


@settings(max_examples=300, deadline=None)
@given(
    a=point,
    b=point,
    p=st.lists(point, min_size=1, max_size=5),
    tol=st.floats(0.0, 3.0),
    seed=st.integers(0, 2**31),
)
def test_a_leg_from_anywhere_near_its_start_keeps_at_least_its_from_clearance(a, b, p, tol, seed):
    """``leg_from_clearance_m`` against random monotone ways to b from random starts within
    ``tol`` of a: never closer; at most the planned leg's clearance, equal with ``tol`` 0."""
    A, B, P = np.array(a), np.array(b), np.array(p)
    bound = leg_from_clearance_m(A, B, P, tol)
    assert np.all(bound <= leg_clearance_m(A, B, P) + 1e-9)
    assert np.allclose(leg_from_clearance_m(A, B, P, 0.0), leg_clearance_m(A, B, P), atol=1e-9)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        e = rng.normal(size=3)
        e *= tol * rng.uniform() ** (1 / 3) / max(float(np.linalg.norm(e)), 1e-12)
        way = _monotone_way(A + e, B, rng)
        closest = np.linalg.norm(P[:, None, :] - way[None], axis=2).min(axis=1)
        assert np.all(bound <= closest + 1e-9), (bound, closest, e)


# --- the way down (or up) first: more waypoints ------------------------------------------------

# From high in a corner of the venue to the placement among three FAPs stacked at different
# heights: the straight leg and every ring waypoint (round the midpoint and the start, in the plane
# across the segment) pass a FAP's separation on some leg's rectangle; straight down first, then
# level to the target, keeps it. With the ring waypoints only (the old candidates) the FGW could
# not move at all; over random venues 11 of 819 moves had no path so, 1 with the new candidates
# (the corners and the rings at the start's and the target's heights).
DOWN_START = (1.58, 7.36, 24.0)
DOWN_FAPS = [
    (2, (-3.05, 2.04, 5.68), 31.6),
    (3, (-1.44, 1.17, 10.07), 108.9),
    (4, (-2.28, 1.64, 16.8), 21.2),
]
VENUE_LO, VENUE_HI = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)
N_RINGS = 2 * len(path_mod.RINGS) * path_mod.DIRECTIONS  # round the midpoint, round the start


def _rings_only(a: Any, b: Any, d_m: float, lo: Any, hi: Any) -> list:
    """The mutant: the old candidates, the rings round the midpoint and the start only."""
    return real_detour_waypoints(a, b, d_m, lo, hi)[:N_RINGS]


real_detour_waypoints = path_mod.detour_waypoints


def _down_target() -> tuple[np.ndarray, tuple]:
    faps = [{"id": f"f{s}", "position": list(p), "demand_bps": m * 1e6} for s, p, m in DOWN_FAPS]
    sc = Scenario.model_validate({"venue": {"min": VENUE_LO, "max": VENUE_HI}, "faps": faps})
    return np.array([p for _, p, _ in DOWN_FAPS]), solve(sc).position


def test_straight_down_first_then_level_when_no_ring_waypoint_serves(monkeypatch):
    P, target = _down_target()
    way = safe_path(DOWN_START, target, P, 1.0, VENUE_LO, VENUE_HI, 0.3)
    assert way is not None and len(way) == 2, way
    w = way[0]
    assert w == pytest.approx((DOWN_START[0], DOWN_START[1], target[2]))  # straight down first
    assert leg_clearance_m(DOWN_START, w, P).min() >= 1.0 * (1 - 1e-9)
    assert leg_from_clearance_m(w, target, P, 0.3).min() >= 1.0 * (1 - 1e-9)
    assert leg_clearance_m(DOWN_START, target, P).min() < 1.0  # the straight leg is refused
    monkeypatch.setattr(path_mod, "detour_waypoints", _rings_only)  # the mutant: no way at all
    assert safe_path(DOWN_START, target, P, 1.0, VENUE_LO, VENUE_HI, 0.3) is None


def test_random_venues_leave_almost_no_move_without_a_path():
    """The paper's venue, 3 to 8 FAPs 2 m apart or more, demands 10-150 Mbit/s, the exact
    placement, three random starts outside every separation: a path for all but a few moves
    (11 of 819 had none with the ring waypoints only, 1 with the new candidates)."""
    rng = np.random.default_rng(7)
    lo, hi = np.array(VENUE_LO), np.array(VENUE_HI)
    moves = blocked = rings_blocked = 0
    for _ in range(300):
        n = int(rng.integers(3, 9))
        P = rng.uniform(lo, hi, (n, 3))
        if min(np.linalg.norm(P[i] - P[j]) for i in range(n) for j in range(i)) < 2.0:
            continue
        faps = [
            {"id": f"f{i}", "position": P[i].tolist(), "demand_bps": float(rng.uniform(1e7, 1.5e8))}
            for i in range(n)
        ]
        sc = Scenario.model_validate({"venue": {"min": VENUE_LO, "max": VENUE_HI}, "faps": faps})
        target = solve(sc).position
        if target is None:
            continue
        for _ in range(3):
            s = rng.uniform(lo, hi)
            if np.linalg.norm(P - s, axis=1).min() < 1.0:
                continue
            moves += 1
            blocked += safe_path(s, target, P, 1.0, lo, hi, 0.3) is None
            with pytest.MonkeyPatch.context() as m:
                m.setattr(path_mod, "detour_waypoints", _rings_only)
                rings_blocked += safe_path(s, target, P, 1.0, lo, hi, 0.3) is None
    assert moves > 500
    assert blocked <= 0.005 * moves, (blocked, moves)
    assert rings_blocked >= 5 * max(blocked, 1), (rings_blocked, blocked)  # the mutant: 11


def test_straight_down_first_is_flown_keeping_the_separation():
    """Against the sim: the FGW goes down, then across, and arrives, at every physics step at
    least the separation from every FAP (less 5 cm of the motion's slack)."""
    from test_inside_separation import _fly_one

    gaps, paths = run(_fly_one(DOWN_START, DOWN_FAPS), 90)
    assert paths and paths[0][1] is not None and len(paths[0][1]) == 2, paths
    assert float(gaps.min()) >= 1.0 - 0.05, float(gaps.min())
