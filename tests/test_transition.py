"""The transition power of several FGWs (placement.transition) against dense sampling."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fgwp_mav.placement.transition import phase_level, plan_transition, transition_power_dbm


def sampled_level(start, end, speed, points, a, samples=20001):
    """Independent oracle: the level max_i min_k |x_k(t) - p_i| / a_i on a dense time grid
    (plus the arrival instants), and the smallest FGW-FAP / FGW-FGW distances seen."""
    start, end, points = (np.asarray(v, dtype=float) for v in (start, end, points))
    speed = np.broadcast_to(np.asarray(speed, dtype=float), (len(start),))
    T = np.linalg.norm(end - start, axis=1) / speed
    t = np.unique(np.concatenate([np.linspace(0.0, max(T.max(), 1e-12), samples), T]))
    frac = np.clip(t[:, None] / np.where(T > 0, T, 1.0)[None, :], 0.0, 1.0) * (T > 0)[None, :]
    X = start[None] + frac[:, :, None] * (end - start)[None]  # (m, k, 3)
    dist = np.linalg.norm(X[:, None, :, :] - points[None, :, None, :], axis=-1)  # (m, n, k)
    lev = (dist.min(axis=2) / np.asarray(a)[None, :]).max()
    fgw = math.inf
    for i in range(len(start)):
        for j in range(i + 1, len(start)):
            fgw = min(fgw, float(np.linalg.norm(X[:, i] - X[:, j], axis=-1).min()))
    return float(lev), float(dist.min()), fgw, float(t[1] - t[0]) * float(speed.max())


def check_against_sampling(level_fn, start, end, speed, points, a):
    """The level must never be below what sampling sees and at most a sampling step above."""
    want, _, _, step_m = sampled_level(start, end, speed, points, a)
    got = level_fn(start, end, speed, points, a)
    assert got >= want * (1 - 1e-9), f"below a sampled instant: {got} < {want}"
    assert got <= want + step_m / np.min(a) + 1e-9, f"above every instant: {got} > {want}"


def exact(start, end, speed, points, a):
    return phase_level(start, end, speed, points, a).level_s


def endpoints_only(start, end, speed, points, a):
    """The mutant: the single-FGW convexity argument (check the old and new positions only)."""
    P, a = np.asarray(points, dtype=float), np.asarray(a, dtype=float)
    lev = [
        (
            np.linalg.norm(P[:, None] - np.asarray(X, dtype=float)[None], axis=-1).min(axis=1) / a
        ).max()
        for X in (start, end)
    ]
    return float(max(lev))


def test_fap_changing_fgw_mid_way_peaks_inside_the_flight():
    # FGW 0 leaves the FAP towards +x, FGW 1 comes from -x: halfway both are 5 m away
    start = [[1.0, 0, 0], [-9.0, 0, 0]]
    end = [[9.0, 0, 0], [-1.0, 0, 0]]
    points, a = [[0.0, 0, 0]], [1.0]
    r = phase_level(start, end, 2.0, points, a)
    assert r.level_s == pytest.approx(5.0, abs=1e-12)
    assert r.worst_time_s == pytest.approx(2.0, abs=1e-12)
    check_against_sampling(exact, start, end, 2.0, points, a)
    # the mutation check: an endpoint-only version misses the peak and must fail the oracle
    assert endpoints_only(start, end, 2.0, points, a) == pytest.approx(1.0)
    with pytest.raises(AssertionError, match="below a sampled instant"):
        check_against_sampling(endpoints_only, start, end, 2.0, points, a)
    assert transition_power_dbm(start, end, 2.0, points, a) == pytest.approx(20 * math.log10(5.0))


def test_one_fgw_is_its_end_points():
    rng = np.random.default_rng(1)
    points = rng.uniform(-5, 5, (12, 3))
    a = rng.uniform(0.5, 2.0, 12)
    start, end = rng.uniform(-5, 5, (1, 3)), rng.uniform(-5, 5, (1, 3))
    assert exact(start, end, 3.0, points, a) == pytest.approx(
        endpoints_only(start, end, 3.0, points, a), rel=1e-12
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 4), n=st.integers(1, 8))
@example(seed=199, k=2, n=5)  # two FGWs that do not move: a zero-length phase
def test_exact_against_dense_sampling(seed, k, n):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-8, 8, (n, 3))
    a = rng.uniform(0.3, 3.0, n)
    start, end = rng.uniform(-8, 8, (k, 3)), rng.uniform(-8, 8, (k, 3))
    hold = rng.random(k) < 0.2
    end[hold] = start[hold]  # some FGWs do not move
    speed = rng.uniform(1.0, 8.0, k)
    check_against_sampling(exact, start, end, speed, points, a)
    r = phase_level(start, end, speed, points, a)
    _, fap_m, fgw_m, step_m = sampled_level(start, end, speed, points, a)
    # the exact minimum is at most the sampled one, and within one sampling step below it (plus
    # rounding: with no movement the step is ~1e-16 m)
    assert r.min_fgw_fap_m <= fap_m + 1e-9 and r.min_fgw_fap_m >= fap_m - step_m - 1e-9
    if k > 1:
        assert r.min_fgw_fgw_m <= fgw_m + 1e-9 and r.min_fgw_fgw_m >= fgw_m - 2 * step_m - 1e-9


def test_one_after_the_other_when_cheaper():
    # together, both FGWs leave the FAP at the origin at once (level 5 halfway); one after the
    # other, FGW 1 arrives first and FGW 0 leaves with the FAP served by FGW 1 all the way
    start = [[1.0, 0, 0], [-9.0, 0, 0]]
    end = [[9.0, 0, 0], [-1.0, 0, 0]]
    plan = plan_transition(start, end, 2.0, [[0.0, 0, 0]], [1.0], 0.5)
    assert plan.phases == ((1,), (0,))
    assert plan.level_s == pytest.approx(1.0, abs=1e-12)
    assert plan.duration_s == pytest.approx(8.0)
    assert plan.separation_ok
    # with a FAP that needs the two FGWs to stay put in turn, "together" can be cheaper
    same = plan_transition(start, start, 2.0, [[0.0, 0, 0]], [1.0], 0.5)
    assert same.level_s == pytest.approx(1.0) and same.duration_s == 0.0


def test_separation_on_the_way():
    # FGW 0 would fly straight through a FAP: "together" and every order break the separation
    start = [[-5.0, 0, 0], [0.0, 8.0, 0]]
    end = [[5.0, 0, 0], [0.0, 9.0, 0]]
    plan = plan_transition(start, end, 1.0, [[0.0, 0.0, 0.0]], [1.0], 1.0)
    assert not plan.separation_ok
    assert plan.min_fgw_fap_m == pytest.approx(0.0, abs=1e-12)
    # two FGWs crossing each other: the together plan passes them at 0 m, in turn they never meet
    start = [[-5.0, 0, 0], [5.0, 0, 0]]
    end = [[5.0, 0.0, 0], [-5.0, 0.0, 0]]
    pts = [[0.0, 5.0, 0.0]]
    together = phase_level(start, end, 1.0, pts, [1.0])
    assert together.min_fgw_fgw_m == pytest.approx(0.0, abs=1e-12)
    plan = plan_transition(start, end, 1.0, pts, [1.0], 1.0)
    assert not plan.separation_ok  # in turn, the second FGW flies through the first's new spot
    start2 = [[-5.0, 0, 0], [5.0, 0, 3.0]]
    end2 = [[5.0, 0.0, 0], [-5.0, 0.0, 3.0]]
    plan2 = plan_transition(start2, end2, 1.0, pts, [1.0], 1.0)
    assert plan2.separation_ok and plan2.min_fgw_fgw_m == pytest.approx(3.0)


def test_bad_speed():
    with pytest.raises(ValueError, match="speed"):
        phase_level([[0, 0, 0]], [[1, 0, 0]], 0.0, [[0, 0, 1]], [1.0])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(2, 3))
def test_plan_is_never_worse_than_together_and_each_phase_is_exact(seed, k):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-8, 8, (6, 3))
    a = rng.uniform(0.5, 3.0, 6)
    start, end = rng.uniform(-8, 8, (k, 3)), rng.uniform(-8, 8, (k, 3))
    speed = rng.uniform(1.0, 5.0, k)
    plan = plan_transition(start, end, speed, points, a, 1e-3)
    together = phase_level(start, end, speed, points, a)
    assert plan.level_s <= together.level_s * (1 + 1e-12)
    # replay the chosen plan phase by phase against the sampling oracle
    cur = start.copy()
    worst, step = 0.0, 0.0
    for group in plan.phases:
        nxt = cur.copy()
        nxt[list(group)] = end[list(group)]
        want, _, _, step_m = sampled_level(cur, nxt, speed, points, a)
        worst, step = max(worst, want), max(step, step_m)
        cur = nxt
    assert plan.level_s >= worst * (1 - 1e-9)
    assert plan.level_s <= worst + step / np.min(a) + 1e-9
