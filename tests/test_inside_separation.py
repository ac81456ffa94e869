"""An FGW that starts closer than the separation to a FAP (the FAP came to it, or a pilot left it
there) cannot keep ``d`` on its first leg, but the leg must never bring it closer to that FAP than
it is at the start (its clearance, on the leg's rectangle, at least the FAP's distance at the
start, less a micrometre): moving away or sideways is fine, straight through the FAP is not. One
FGW (``path.safe_path``: the FAP used to be dropped from the check, so a leg could fly through
it) and several (``multi_fgw.transition_for`` and ``multi_path``: the first leg was held to ``d``,
so such an FGW could never move). Also: with several FGWs the leg from a waypoint is judged on
``leg_from_clearance_m`` (the arrival tolerance at the waypoint, none at the target), so a detour
into a target parked exactly ``d`` from a FAP is flown. Pure, hypothesis and against the sim,
every physics step recorded."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from aio import run, until
from helpers import after_each_apply, after_each_step, fgw_fap_distances_m
from hypothesis import given, settings
from hypothesis import strategies as st
from test_service import daemon_and_sim, service_cfg

import fgwp_mav.service.dispatcher as dispatcher_mod
import fgwp_mav.service.multi_fgw as multi_fgw_mod
import fgwp_mav.service.multi_path as multi_path_mod
from fgwp_mav.placement.legs import leg_clearance_m, leg_from_clearance_m
from fgwp_mav.service.multi_fgw import transition_for
from fgwp_mav.service.multi_path import detour_transition
from fgwp_mav.service.path import NEAR_TOLERANCE_M, safe_path
from sim.demand import Constant
from sim.vehicle import VehicleSpec

LO, HI = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)
D_M = 1.0


def _dropping_near_faps(start: Any, target: Any, faps: Any, d_m: float, *a: Any) -> Any:
    """The mutant: the old rule, a FAP already within d of the start left out of the check."""
    every = np.asarray(faps, float).reshape(-1, 3)
    far = every[np.linalg.norm(every - np.asarray(start, float), axis=1) >= d_m * (1 - 1e-9)]
    return _real_safe_path(start, target, far, d_m, *a)


_real_safe_path = safe_path


def _never_closer(start: Any, way: list, faps: Any, d_m: float, tol_m: float = 0.0) -> None:
    """The rule, checked: the first leg keeps d from every FAP outside d of the start and never
    comes closer to one inside it; the leg from a waypoint keeps d from everything."""
    P = np.asarray(faps, float).reshape(-1, 3)
    now = np.linalg.norm(P - np.asarray(start, float), axis=1)
    need = np.where(now >= d_m * (1 - 1e-9), d_m * (1 - 1e-9), now - NEAR_TOLERANCE_M)
    first = leg_clearance_m(start, way[0], P)
    assert np.all(first >= need), (first, need, way)
    if len(way) > 1:
        assert leg_from_clearance_m(way[0], way[1], P, tol_m).min() >= d_m * (1 - 1e-9), way


# --- one FGW, pure ------------------------------------------------------------------------------


def test_a_fap_in_the_way_within_the_separation_is_left_sideways_not_flown_through():
    """FAP 0.5 m ahead of the start on the way: the straight leg passes through it (clearance
    0); the path goes sideways round a waypoint off the start, never closer than 0.5 m. The
    mutant dropping the FAP flies straight through it."""
    start, target, fap = (0.0, 0.0, 10.0), (5.0, 0.0, 10.0), [(0.5, 0.0, 10.0)]
    path = safe_path(start, target, fap, D_M, LO, HI, 0.3)
    assert path is not None and len(path) == 2 and path[-1] == target, path
    _never_closer(start, path, fap, D_M, 0.3)
    mutant = _dropping_near_faps(start, target, fap, D_M, LO, HI, 0.3)
    assert mutant == [target] and leg_clearance_m(start, target, fap)[0] == 0.0
    # straight away from it (or sideways) is fine as it is
    assert safe_path(start, target, [(-0.5, 0.0, 10.0)], D_M, LO, HI) == [target]
    assert safe_path(start, target, [(0.0, 0.5, 10.0)], D_M, LO, HI) == [target]


def test_a_leg_that_would_graze_closer_is_refused_even_when_the_fap_is_not_ahead():
    """FAP 0.6 m off the start, 45 degrees ahead: the straight leg's closest approach is 0.42 m,
    closer than it is: refused (round a waypoint instead)."""
    start, target = np.array([0.0, 0.0, 10.0]), (5.0, 0.0, 10.0)
    fap = [tuple(start + 0.6 * np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0]))]
    assert leg_clearance_m(start, target, fap)[0] == pytest.approx(0.6 * np.sqrt(0.5))
    path = safe_path(start, target, fap, D_M, LO, HI, 0.3)
    assert path is not None and len(path) == 2, path
    _never_closer(start, path, fap, D_M, 0.3)


coord = st.floats(-7.0, 7.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, st.floats(6.0, 24.0))


@settings(max_examples=300, deadline=None)
@given(
    start=point,
    target=point,
    near=st.lists(
        st.tuples(st.floats(0.05, 0.95), st.floats(0, 2 * np.pi), st.floats(-1.5, 1.5)),
        min_size=1,
        max_size=2,
    ),
    far=st.lists(point, max_size=4),
    tol=st.sampled_from([0.0, 0.3]),
)
def test_every_path_found_keeps_the_rule(start, target, near, far, tol):
    """Random starts with one or two FAPs inside the separation and others anywhere: every path
    ``safe_path`` returns keeps the rule (:func:`_never_closer`)."""
    s = np.array(start)
    faps = [
        tuple(s + r * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]))
        for r, az, el in near
    ]
    faps += [f for f in far if np.linalg.norm(np.array(f) - np.array(target)) >= D_M]
    if any(np.linalg.norm(np.array(f) - np.array(target)) < D_M for f in faps):
        return  # a target inside the separation is not the placement's
    path = safe_path(start, target, faps, D_M, LO, HI, tol)
    if path is not None:
        _never_closer(start, path, faps, D_M, tol)


# --- several FGWs, pure -------------------------------------------------------------------------


def _a(n: int) -> np.ndarray:
    return np.ones(n)


def test_several_fgws_one_starting_inside_the_separation_can_move_away():
    """FGW 0 starts 0.5 m from FAP 0, which is in its way; FGW 1 holds far away. Straight: refused
    (through the FAP); round a waypoint: its first leg never closer than 0.5 m, the leg from the
    waypoint d from every way within the tolerance. Straight away from the FAP: flown straight.
    Before, every such flight was refused (the first leg held to d: it could never move)."""
    P = np.array([[0.5, 0.0, 10.0], [6.0, 6.0, 10.0]])
    X0 = np.array([[0.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    X1 = np.array([[5.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    assert not transition_for(X0, X1, P, _a(2), D_M).separation_ok  # through FAP 0
    det = detour_transition(X0, X1, P, _a(2), D_M, LO, (7.5, 30.0, 25.0), clearance_m=0.3)
    assert det is not None and det.separation_ok and list(det.waypoints) == [0], det
    _never_closer(X0[0], [np.array(det.waypoints[0][0]), X1[0]], P, D_M, 0.3)
    away = X1.copy()
    away[0] = (-5.0, 0.0, 10.0)
    tr = transition_for(X0, away, P, _a(2), D_M)
    assert tr.separation_ok and tr.min_fgw_fap_m == pytest.approx(0.5), tr  # the true minimum


def test_several_fgws_the_mutant_holding_the_first_leg_to_d_never_moves(monkeypatch):
    """Mutant: the first leg held to d from every FAP (the old rule): FGW 0 can never leave, not
    even straight away from the FAP."""
    monkeypatch.setattr(
        multi_fgw_mod, "first_leg_tolerance_m", lambda s, P, d, rel=1e-9: np.full(len(P), d)
    )
    monkeypatch.setattr(
        multi_path_mod, "first_leg_tolerance_m", lambda s, P, d, rel=1e-9: np.full(len(P), d)
    )
    P = np.array([[0.5, 0.0, 10.0]])
    X0 = np.array([[0.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    X1 = np.array([[-5.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    assert not transition_for(X0, X1, P, _a(1), D_M).separation_ok
    assert detour_transition(X0, X1, P, _a(1), D_M, LO, (7.5, 30.0, 25.0), clearance_m=0.3) is None


def test_several_fgws_a_detour_into_a_target_parked_exactly_d_from_a_fap():
    """FGW 0's target is exactly d (2 m) from FAP 1 (the K-center parks its targets there), FAP 0
    is on the straight way. Every leg into the target ends d from FAP 1, so the leg from the
    waypoint, held to d + the arrival tolerance up to its end (the old rule), is refused; judged
    on ``leg_from_clearance_m`` (the tolerance at the waypoint, none at the target) it is flown."""
    d, tol = 2.0, 0.3
    P = np.array([[0.0, 0.0, 10.0], [12.0, 0.0, 10.0]])
    X0 = np.array([[-10.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    X1 = np.array([[10.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    hi = (15.0, 30.0, 25.0)
    lo = (-15.0, -15.0, 5.0)
    assert not transition_for(X0, X1, P, _a(2), d).separation_ok
    det = detour_transition(X0, X1, P, _a(2), d, lo, hi, clearance_m=tol)
    assert det is not None and det.separation_ok and list(det.waypoints) == [0], det
    (w,) = det.waypoints[0]
    assert leg_from_clearance_m(w, X1[0], np.vstack([P, X0[1:]]), tol).min() >= d * (1 - 1e-7)
    assert leg_clearance_m(w, X1[0], P).min() < d + tol  # the old rule would refuse it

    def old_rule(start, way, P_, others, d_m, clearance_m):  # d + tolerance up to the end
        ok = real_legs_ok(start, way[:1], P_, others, d_m, 0.0)
        obstacles = np.vstack([P_, others]) if len(others) else P_
        return ok and all(
            leg_clearance_m(a, b, obstacles).min() >= (d_m + clearance_m) * (1 - 1e-7)
            for a, b in zip(way[:-1], way[1:], strict=True)
        )

    real_legs_ok = multi_path_mod._legs_ok
    try:
        multi_path_mod._legs_ok = old_rule  # type: ignore[assignment]
        assert detour_transition(X0, X1, P, _a(2), d, lo, hi, clearance_m=tol) is None
    finally:
        multi_path_mod._legs_ok = real_legs_ok


# --- against the sim ----------------------------------------------------------------------------

# FAPs 3 and 4 pull the placement east; FAP 2 is 0.5 m east of the FGW's start, on its way
ONE_FAPS = [
    (2, (0.0, 0.0, 10.0), 20.0),
    (3, (7.0, 0.0, 10.0), 150.0),
    (4, (7.0, 1.5, 11.0), 150.0),
]
ONE_START = (-0.5, 0.0, 10.0)


async def _fly_one(start: tuple, faps: list) -> tuple[np.ndarray, list[Any]]:
    """The daemon with one FGW against the sim: every physics step's distance from the FGW to
    each FAP, and every path computed, until the FGW has arrived (the dispatch done)."""
    specs = [VehicleSpec(1, role="fgw", start_enu_m=start)]
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in faps]
    cfg = service_cfg([s for s, _, _ in faps], planner={"move_rule": "optimal"})
    gaps: list[np.ndarray] = []
    paths: list[Any] = []
    async with daemon_and_sim(specs, cfg, speed=3.0) as (d, sim):
        fap_ids = [s for s, _, _ in faps]
        after_each_step(sim, lambda _t: gaps.append(fgw_fap_distances_m(sim, [1], fap_ids)[0]))
        real = dispatcher_mod.safe_path

        def recorded(start: Any, *a: Any) -> Any:
            way = real(start, *a)
            paths.append((tuple(start), way))
            return way

        dispatcher_mod.safe_path = recorded  # type: ignore[assignment]
        try:
            out = lambda: d.state.last_outcome  # noqa: E731
            assert await until(lambda: out() is not None and bool(out().arrived), 40.0), paths
        finally:
            dispatcher_mod.safe_path = real
    return np.array(gaps), paths


def test_one_fgw_inside_the_separation_leaves_without_coming_closer():
    """Against the sim: the FGW starts 0.5 m from FAP 2 (separation 1 m), its placement east
    beyond it. It goes round a waypoint sideways: at every physics step it is at least 0.5 m from
    FAP 2 (less 2 cm of the motion's slack), and it arrives."""
    gaps, paths = run(_fly_one(ONE_START, ONE_FAPS), 90)
    assert len(gaps) > 50 and len(paths[0][1]) == 2, paths
    assert float(gaps[0, 0]) == pytest.approx(0.5, abs=0.01)
    assert float(gaps[:, 0].min()) >= 0.5 - 0.02, float(gaps[:, 0].min())
    assert float(gaps[-1].min()) >= D_M - 0.05  # out of the separation at the end


def test_one_fgw_the_mutant_dropping_the_near_fap_flies_through_it(monkeypatch):
    """Mutant: FAP 2 dropped from the check (the old rule): the FGW flies straight past it, to
    0.36 m (its placement is a little north of and above the line through FAP 2), closer than the
    0.5 m it started at."""
    monkeypatch.setattr(dispatcher_mod, "safe_path", _dropping_near_faps)
    gaps, paths = run(_fly_one(ONE_START, ONE_FAPS), 90)
    assert len(paths[0][1]) == 1, paths
    assert float(gaps[:, 0].min()) < 0.5 - 0.1, float(gaps[:, 0].min())


MULTI_VENUE = {"min": [-15.0, -15.0, 5.0], "max": [45.0, 15.0, 25.0]}
HEAVY = [(3.0, 3.0, 20.0), (3.0, -3.0, 20.0), (-3.0, 3.0, 20.0), (-3.0, -3.0, 20.0)]
EAST = [(33.0, 3.0, 10.0), (33.0, -3.0, 10.0), (27.0, 3.0, 10.0), (27.0, -3.0, 10.0)]
# the K-center: FGW 1 to (0, 0, 20) over the heavy FAPs, FGW 20 stays at (30, 0, 10); FAP 2 is
# 0.5 m east of FGW 1's start, on its way
MULTI_FAPS = (
    [(2, (-5.5, 0.0, 20.0), 1.0)]
    + [(i + 3, p, 60.0) for i, p in enumerate(HEAVY)]
    + [(i + 7, p, 60.0) for i, p in enumerate(EAST)]
)
MULTI_START = (-6.0, 0.0, 20.0)
GWS = [1, 20]


async def _fly_multi(outcomes_enough: int = 0) -> tuple[np.ndarray, list[Any]]:
    """The daemon with two FGWs against the sim, FGW 1 starting 0.5 m from FAP 2: every physics
    step's distance from each FGW to each FAP, and the outcomes, until a transition has every
    FGW arrived (or, ``outcomes_enough``, that many transitions are done)."""
    specs = [
        VehicleSpec(1, role="fgw", start_enu_m=MULTI_START),
        VehicleSpec(20, role="fgw", start_enu_m=(30.0, 0.0, 10.0)),
    ]
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in MULTI_FAPS]
    cfg = service_cfg(
        [s for s, _, _ in MULTI_FAPS],
        venue=MULTI_VENUE,
        fleet={"gateway": GWS},
        planner={"move_rule": "optimal"},
    )
    fap_ids = [s for s, _, _ in MULTI_FAPS]
    to_fap: list[np.ndarray] = []
    outcomes: list[Any] = []
    async with daemon_and_sim(specs, cfg, speed=3.0) as (d, sim):
        after_each_step(sim, lambda _t: to_fap.append(fgw_fap_distances_m(sim, GWS, fap_ids)))
        assert d.multi is not None
        after_each_apply(d.multi, lambda _p, out: outcomes.append(out))

        def done() -> bool:
            if outcomes_enough:
                return len(outcomes) >= outcomes_enough
            return any(o.arrived for o in outcomes)

        await until(done, 40.0)
    return np.array(to_fap), outcomes


def test_several_fgws_one_inside_the_separation_leaves_without_coming_closer():
    """Against the sim with two FGWs: FGW 1 starts 0.5 m from FAP 2, its K-center target east
    beyond it. It leaves (round a waypoint), at every physics step at least 0.5 m from FAP 2
    (less 2 cm), every FGW at least the separation from every other FAP, and both arrive."""
    to_fap, outcomes = run(_fly_multi(), 120)
    assert outcomes and outcomes[-1].arrived, [(o.action, o.detail) for o in outcomes]
    assert float(to_fap[0, 0, 0]) == pytest.approx(0.5, abs=0.01)
    assert float(to_fap[:, 0, 0].min()) >= 0.5 - 0.02, float(to_fap[:, 0, 0].min())
    assert float(to_fap[:, :, 1:].min()) >= D_M - 0.05
    assert float(to_fap[-1].min()) >= D_M - 0.05  # out of the separation at the end


def test_several_fgws_the_mutant_holding_the_first_leg_to_d_stays_inside(monkeypatch):
    """Mutant: the first leg held to d from every FAP (the old rule): every transition is
    blocked and FGW 1 stays 0.5 m from FAP 2."""

    def d_from_every_fap(s: Any, P: Any, d: float, rel: float = 1e-9) -> np.ndarray:
        return np.full(len(P), d * (1 - rel))

    monkeypatch.setattr(multi_fgw_mod, "first_leg_tolerance_m", d_from_every_fap)
    monkeypatch.setattr(multi_path_mod, "first_leg_tolerance_m", d_from_every_fap)
    to_fap, outcomes = run(_fly_multi(outcomes_enough=2), 120)
    assert len(outcomes) >= 2 and all("blocked" in o.action for o in outcomes), outcomes
    assert float(to_fap[:, 0, 0].max()) < 0.5 + 0.05  # never left
