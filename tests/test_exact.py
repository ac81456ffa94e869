"""The exact solver against independent oracles: closed forms, cvxpy + Clarabel, sampling."""

import math
from contextlib import contextmanager

import numpy as np
import pytest
from helpers import VENUE_HI, VENUE_LO, make_scenario
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracles import cvx_min_power_dbm, sampled_min_power_dbm

from fgwp_mav import solve
from fgwp_mav.placement import exact as exact_module
from fgwp_mav.placement.exact import dual_lower_bound_s, weighted_center
from fgwp_mav.radio import k_db

K = k_db()
BOX = (np.array([-7.5, -7.5, -10.0]), np.array([7.5, 7.5, 10.0]))


def radii(snr):
    return 10 ** ((K - np.asarray(snr, dtype=float)) / 20)


def power(r):
    return 20 * math.log10(r.s)


def scenario(faps, lo=VENUE_LO, hi=VENUE_HI, sep=1.0, **radio):
    return make_scenario(
        [{"position": list(p), **req} for p, req in faps], lo, hi, radio=radio, sep=sep
    )


def independent_lower_bound_dbm(points, snr, lo, hi, weights):
    """The certificate's documented formula, written again from the docstring."""
    w = np.array(weights)
    xh = np.clip((w[:, None] * points).sum(0) / w.sum(), lo, hi)
    num = (w * ((points - xh) ** 2).sum(1)).sum()
    den = (w * 10 ** ((K - np.asarray(snr)) / 10)).sum()
    return 10 * math.log10(num / den) if num > 0 else -math.inf


def test_two_faps_equal_snr_midpoint():
    p = np.array([[-4.0, 1.0, 2.0], [3.0, -2.0, 5.0]])
    r = weighted_center(p, radii([20, 20]), *BOX, 1e-3)
    D = np.linalg.norm(p[1] - p[0])
    assert np.allclose(r.x, p.mean(0), atol=1e-9)
    assert power(r) == pytest.approx(20 * math.log10(D / 2) + 20 - K, abs=1e-9)


def test_two_faps_weighted_point():
    # w_i d_i equal along the segment: d_0 = D w_1 / (w_0 + w_1)
    p = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
    snr = np.array([26.0, 20.0])
    w = 10 ** (snr / 20)
    r = weighted_center(p, radii(snr), *BOX, 1e-3)
    d0 = 6.0 * w[1] / (w[0] + w[1])
    assert np.allclose(r.x, [d0, 0, 0], atol=1e-9)
    assert power(r) == pytest.approx(20 * math.log10(d0) + 26 - K, abs=1e-9)


def test_equal_snr_is_minimum_enclosing_ball_of_regular_tetrahedron():
    t = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float) * 2.0 + [
        0.5,
        -1.0,
        2.0,
    ]
    r = weighted_center(t, radii([25] * 4), *BOX, 1e-3)
    assert np.allclose(r.x, [0.5, -1.0, 2.0], atol=1e-9)
    assert power(r) == pytest.approx(20 * math.log10(2.0 * math.sqrt(3)) + 25 - K, abs=1e-9)
    assert len([a for a in r.active if a.kind == "coverage"]) == 4


def test_equal_snr_interior_point_not_active():
    # an obtuse triangle: the ball is the one on the longest side, the third point is inside
    p = np.array([[-3.0, 0, 0], [3.0, 0, 0], [0.0, 0.5, 0]])
    r = weighted_center(p, radii([20, 20, 20]), *BOX, 1e-3)
    assert np.allclose(r.x, [0, 0, 0], atol=1e-9)
    assert {a.index for a in r.active} == {0, 1}


@st.composite
def instances(draw):
    n = draw(st.integers(1, 25))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-10, 0, 3)
    hi = lo + rng.uniform(0.5, 20, 3)
    shape = draw(
        st.sampled_from(["box", "outside", "coincident", "collinear", "coplanar", "single"])
    )
    if shape == "outside":
        p = rng.uniform(lo - 15, hi + 15, (n, 3))
    elif shape == "coincident":
        p = rng.uniform(lo, hi, (n, 3))
        p[n // 2 :] = p[0]
    elif shape == "collinear":
        p = rng.uniform(lo, hi, 3) + np.outer(rng.uniform(-1, 1, n), rng.normal(size=3)) * 5
    elif shape == "coplanar":
        p = rng.uniform(lo, hi, (n, 3))
        p[:, 2] = lo[2] + 0.3
    elif shape == "single":
        p = rng.uniform(lo - 2, hi + 2, (1, 3))
    else:
        p = rng.uniform(lo, hi, (n, 3))
    snr = rng.uniform(11, 40, len(p))
    if draw(st.booleans()):
        snr[:] = snr[0]
    return p, snr, lo, hi, shape


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_exact_matches_convex_oracle_without_separation(inst):
    p, snr, lo, hi, _ = inst
    r = weighted_center(p, radii(snr), lo, hi, 1e-6)
    oracle, _ = cvx_min_power_dbm(p, radii(snr), lo, hi)
    if math.isfinite(oracle) and oracle > -200:
        assert power(r) == pytest.approx(oracle, abs=1e-6)
    assert np.all(r.x >= lo - 1e-9) and np.all(r.x <= hi + 1e-9)
    # the certificate: a dual lower bound the caller can recompute, and a zero gap
    lb = independent_lower_bound_dbm(p, snr, lo, hi, r.dual_weights)
    assert lb <= power(r) + 1e-9
    if not r.separation_active:  # (a lone FAP inside the box: the 1 um separation binds)
        assert power(r) - lb <= 1e-6
        assert 20 * math.log10(
            dual_lower_bound_s(p, radii(snr), lo, hi, r.dual_weights)
        ) == pytest.approx(lb, abs=1e-9)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances(), st.sampled_from([0.5, 1.0, 2.0]))
def test_exact_with_separation_beats_every_sampled_point(inst, sep):
    p, snr, lo, hi, _ = inst
    a = radii(snr)
    r = weighted_center(p, a, lo, hi, sep)
    if not r.feasible:
        return
    d = np.linalg.norm(p - r.x, axis=1)
    assert d.min() >= sep * (1 - 1e-7)
    assert np.all(r.x >= lo - 1e-9) and np.all(r.x <= hi + 1e-9)
    # never below the relaxation without separation, never above any feasible point found by
    # sampling
    assert power(r) >= cvx_min_power_dbm(p, a, lo, hi)[0] - 1e-6
    ub = sampled_min_power_dbm(p, a, lo, hi, sep, np.random.default_rng(0), samples=3000, polish=3)
    assert power(r) <= ub + 1e-6


def test_optimum_on_the_circle_of_two_separation_spheres():
    # found by hypothesis: both FAPs closer than 2 d; the optimum lies where both spheres meet,
    # with the higher-SNR FAP pinned (s = w0 d), which needs the coverage + separation subsets
    p = np.array([[0.04674285, 0.13296161, 0.21899778], [0.49651576, 0.55403559, 0.88352903]])
    snr = np.array([15.42541038, 13.65999539])
    lo, hi = (
        np.array([-0.02509815, -9.34175893, -0.88743913]),
        np.array([1.11789728, 1.39729413, 2.12733168]),
    )
    r = weighted_center(p, radii(snr), lo, hi, 0.5)
    assert np.allclose(np.linalg.norm(p - r.x, axis=1), [0.5, 0.5], atol=1e-9)
    assert power(r) == pytest.approx(20 * math.log10(0.5) + snr[0] - K, abs=1e-9)


def test_single_fap_sits_on_its_separation_sphere():
    s = scenario([((1.0, 2.0, 3.0), {"snr_db": 30.0})], sep=1.5)
    pl = solve(s)
    assert pl.faps[0].distance_m == pytest.approx(1.5, abs=1e-9)
    assert pl.required_tx_power_dbm == pytest.approx(20 * math.log10(1.5) + 30 - K, abs=1e-9)
    assert pl.position != (1.0, 2.0, 3.0)


def test_pinned_fap_keeps_the_others_best():
    # a 40 dB FAP next to an 11 dB one: the optimum without separation is 0.17 m from the first;
    # with 1 m the first fixes P and the FGW sits on its sphere towards the second
    s = scenario([((0.0, 0.0, 0.0), {"snr_db": 40.0}), ((5.0, 0.0, 0.0), {"snr_db": 11.0})])
    pl = solve(s)
    assert pl.required_tx_power_dbm == pytest.approx(40 - K, abs=1e-9)
    assert np.allclose(pl.position, (1.0, 0.0, 0.0), atol=1e-7)
    assert pl.diagnostics.certificate.kind == "separation"


def test_fap_outside_the_box_is_warned_and_fgw_stays_inside():
    s = scenario([((20.0, 0.0, 0.0), {"snr_db": 20.0}), ((-2.0, 1.0, 0.0), {"snr_db": 20.0})])
    pl = solve(s)
    assert any("outside the venue" in w for w in pl.warnings)
    assert pl.position[0] <= 7.5 + 1e-9
    assert any(a.kind == "venue_max" and a.axis == "x" for a in pl.diagnostics.certificate.active)


# found by hypothesis: the optimum is a venue corner where another FAP than the one of the subset
# that produced the point is the tight one; the certificate must use every tight constraint
CORNER_P = [
    [-21.863990751563836, -8.42411305159936, 2.6355767694875816],
    [-13.850272757166751, -11.199010248603981, -16.421463388007773],
    [11.342332118001657, -12.78816844722603, 9.744730511758192],
    [-14.092442323978688, 6.564022380288815, -2.2860493803043056],
    [1.6125736290405577, -1.8244302328680355, 2.635566043400548],
    [-10.647707249324206, 7.7979231834090115, 4.520544487181137],
    [-13.661954074267639, 9.208722062877595, -9.166270704493966],
    [9.497136377517414, 13.67594621880868, -14.152608414901923],
    [-13.172429623355361, 3.430282790735827, 2.8246327086403085],
    [-3.371466691330891, -1.4248087434649186, -15.280923409838744],
    [9.287645721229218, 14.5594501377911, 9.413940745225638],
    [-12.954384406323655, 3.506570254727098, 11.373258519682299],
    [2.9930973070816975, 0.13555681374758421, 0.8056654571798845],
    [-20.932566104612683, -9.412857018787612, -4.290955295298449],
    [13.985052813005275, 4.537924193188282, -2.7368660767005295],
    [-13.424707398998569, -18.06220283376433, 6.757334839088049],
    [-13.471418248053928, -2.227308560442026, -17.476518801846073],
    [-5.663606679182962, -8.953785640714807, -8.533838187096402],
    [-14.150622829121948, 12.646870371811634, 12.376116758005356],
    [-1.4745087599117888, 2.263811591958742, -8.040583344973534],
    [-22.0601206391031, -6.308217112047323, 6.33305341456186],
]
CORNER_A = [
    2.149542032843234,
    5.538322818532655,
    2.805032038921903,
    17.562943326277708,
    9.341185084427796,
    1.4097493802484447,
    2.3588034091814087,
    3.2527245528465762,
    1.2897826342682996,
    9.623276425072447,
    2.183460965293815,
    10.461723320475752,
    19.808657303989648,
    0.9783671889213235,
    10.330760775602037,
    6.381209749180874,
    2.6850521234689917,
    4.6742090372072855,
    1.8395721825914775,
    3.0911621773997875,
    1.0955673239317287,
]
CORNER_LO, CORNER_HI = (
    [-7.804219016610617, -4.633054938397098, -6.390955809299481],
    [0.19502864798743502, 2.1585181640008004, -2.3451295704378925],
)


def test_certificate_at_a_corner_uses_the_tight_fap():
    p, a = np.array(CORNER_P), np.array(CORNER_A)
    lo, hi = np.array(CORNER_LO), np.array(CORNER_HI)
    r = weighted_center(p, a, lo, hi, 1e-6)
    oracle, _ = cvx_min_power_dbm(p, a, lo, hi)
    assert power(r) == pytest.approx(oracle, abs=1e-6)
    lb = 20 * math.log10(dual_lower_bound_s(p, a, lo, hi, r.dual_weights))
    assert power(r) - lb <= 1e-6
    assert all(m.multiplier >= 0 for m in r.active)
    assert r.kkt_residual <= 1e-9


# --- the region method of the separation phase (dense networks) --------------------------------


@contextmanager
def separation_phase(method: str):
    """Force the separation phase's method: "region" (Delaunay, from the first step) or
    "incremental" (never the region method)."""
    saved = (exact_module._REGION_AFTER, exact_module._REGION_MIN_N)
    if method == "region":
        exact_module._REGION_AFTER, exact_module._REGION_MIN_N = 0, 0
    else:
        exact_module._REGION_AFTER, exact_module._REGION_MIN_N = 10**9, 10**9
    try:
        yield
    finally:
        exact_module._REGION_AFTER, exact_module._REGION_MIN_N = saved


@st.composite
def dense_instances(draw):
    """Networks where the separation spheres cover much of the venue (1 to 8 spheres over a
    point on average), some with repeated or coplanar FAPs (the region method falls back)."""
    n = draw(st.integers(6, 300))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    lo = rng.uniform(-10, 0, 3)
    hi = lo + rng.uniform(1.0, 15, 3)
    p = rng.uniform(lo, hi, (n, 3))
    shape = draw(st.sampled_from(["box", "box", "box", "coincident", "coplanar"]))
    if shape == "coincident":
        p[n - n // 4 :] = p[0]
    elif shape == "coplanar":
        p[:, 2] = lo[2] + 0.3
    cover = draw(st.sampled_from([1.0, 3.0, 8.0]))
    sep = float((cover * np.prod(hi - lo) / n / (4 / 3 * math.pi)) ** (1 / 3))
    snr = rng.uniform(11, 40, n)
    return p, snr, lo, hi, sep


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dense_instances())
def test_region_method_matches_the_incremental_one(inst):
    p, snr, lo, hi, sep = inst
    a = radii(snr)
    with separation_phase("incremental"):
        ref = weighted_center(p, a, lo, hi, sep)
    with separation_phase("region"):
        r = weighted_center(p, a, lo, hi, sep)
    assert r.feasible == ref.feasible
    if not ref.feasible:
        return
    assert power(r) == pytest.approx(power(ref), abs=1e-7)  # dB
    assert np.linalg.norm(p - r.x, axis=1).min() >= sep * (1 - 1e-7)
    assert np.all(r.x >= lo - 1e-9) and np.all(r.x <= hi + 1e-9)


def test_region_method_on_a_dense_network_beats_every_sampled_point():
    rng = np.random.default_rng(7)
    lo, hi = np.array([-4.0, -4.0, 0.0]), np.array([4.0, 4.0, 6.0])
    p = rng.uniform(lo, hi, (400, 3))
    a = radii(rng.uniform(11, 40, 400))
    with separation_phase("region"):
        r = weighted_center(p, a, lo, hi, 0.9)
    assert r.feasible and r.separation_active
    assert np.linalg.norm(p - r.x, axis=1).min() >= 0.9 * (1 - 1e-7)
    ub = sampled_min_power_dbm(p, a, lo, hi, 0.9, np.random.default_rng(1), samples=20000, polish=5)
    assert power(r) <= ub + 1e-6


def test_region_method_reports_a_venue_with_no_free_point():
    rng = np.random.default_rng(3)
    lo, hi = np.zeros(3), np.full(3, 2.0)
    p = rng.uniform(lo, hi, (40, 3))
    with separation_phase("region"):
        r = weighted_center(p, radii(rng.uniform(11, 40, 40)), lo, hi, 3.0)
    assert not r.feasible
