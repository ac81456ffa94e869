"""Several FGWs (placement.multi): against a brute force over every assignment, properties,
edges."""

import itertools
import json
import math
import warnings

import numpy as np
import pytest
from helpers import cli, make_scenario
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracles import cvx_min_power_dbm

from fgwp_mav import Scenario, solve
from fgwp_mav.placement.exact import weighted_center
from fgwp_mav.placement.multi import k_center
from fgwp_mav.radio import k_db
from fgwp_mav.scenario import Placement, PlacementStatus

K_DB = k_db()
LO = np.array([-7.5, -7.5, 0.0])
HI = np.array([7.5, 7.5, 20.0])


def radii(snr):
    return 10 ** ((K_DB - np.asarray(snr, dtype=float)) / 20)


def scenario(points, snr, sep=1.0, gateways=1, lo=LO, hi=HI, **radio):
    return make_scenario(
        [
            {"position": list(map(float, p)), "snr_db": float(s)}
            for p, s in zip(points, snr, strict=True)
        ],
        lo,
        hi,
        radio={"p_min_dbm": 0.0, "p_max_dbm": 30.0, **radio},
        sep=sep,
        gateways=gateways,
    )


def restricted_growth_strings(n, k):
    """Every partition of range(n) into at most k labelled-by-first-appearance blocks."""

    def rec(prefix, used):
        if len(prefix) == n:
            yield prefix
            return
        for c in range(min(used + 1, k)):
            yield from rec(prefix + [c], max(used, c + 1))

    yield from rec([], 0)


def brute_force_db(points, snr, ks):
    """min over every assignment of max over clusters of the cluster's 1-center (cvxpy oracle),
    for each K in ``ks``. Without separation (the tests use a tiny one); a lone FAP costs -inf."""
    n = len(points)
    a = radii(snr)
    table = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in range(1, n + 1):
            for sub in itertools.combinations(range(n), r):
                idx = list(sub)
                table[sub] = (
                    -math.inf if r == 1 else cvx_min_power_dbm(points[idx], a[idx], LO, HI)[0]
                )
    out = {}
    for k in ks:
        best = math.inf
        for labels in restricted_growth_strings(n, k):
            v = max(table[tuple(i for i in range(n) if labels[i] == c)] for c in set(labels))
            best = min(best, v)
        out[k] = best
    return out


@pytest.mark.parametrize("seed,n", [(11, 7), (12, 8)])
def test_k2_k3_match_brute_force_over_every_assignment(seed, n):
    rng = np.random.default_rng(seed)
    points = rng.uniform(LO, HI, (n, 3))
    snr = rng.uniform(11, 40, n)
    want = brute_force_db(points, snr, (2, 3))
    for k in (2, 3):
        p = solve(scenario(points, snr, sep=1e-3), gateways=k)
        assert p.status is PlacementStatus.OPTIMAL
        assert p.required_tx_power_dbm == pytest.approx(want[k], abs=1e-5), k
        cert = p.diagnostics.certificate
        assert cert.kind == "k_center" and cert.complete
        assert cert.gap_db <= 1e-6
        assert cert.lower_bound_dbm <= want[k] + 1e-5  # the bound is a bound


def test_two_far_pairs_closed_form():
    # two pairs 10 m apart, equal SNR: each FGW at its pair's midpoint, power from the wider pair
    points = np.array([[-6, 0, 5], [-4, 0, 5], [4, 0, 15], [7, 0, 15]], dtype=float)
    snr = [20.0] * 4
    p = solve(scenario(points, snr, sep=0.5), gateways=2)
    assert p.required_tx_power_dbm == pytest.approx(20 * math.log10(1.5) + 20 - K_DB, abs=1e-9)
    got = sorted(p.positions)
    assert np.allclose(got[0], [-5, 0, 5], atol=1e-9)
    assert np.allclose(got[1], [5.5, 0, 15], atol=1e-9)
    by_id = {f.id: f.gateway for f in p.faps}
    assert by_id["f0"] == by_id["f1"] != by_id["f2"] == by_id["f3"]
    # the per-FGW power need: the narrow pair needs 20 log10(1) + 20 - K
    assert sorted(p.gateway_tx_power_dbm) == pytest.approx(
        sorted([20 - K_DB, 20 * math.log10(1.5) + 20 - K_DB])
    )


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 14), sep=st.sampled_from([0.3, 1.0, 2.0]))
def test_properties_k1_today_monotone_venue_separation(seed, n, sep):
    rng = np.random.default_rng(seed)
    points = rng.uniform(LO, HI, (n, 3))
    snr = rng.uniform(11, 40, n)
    a = radii(snr)
    # K = 1 through the K-center search is today's 1-center
    one = weighted_center(points, a, LO, HI, sep)
    r1 = k_center(points, a, LO, HI, sep, 1)
    assert r1.feasible == one.feasible
    assert r1.s == pytest.approx(one.s, rel=1e-9)
    timeless = {"diagnostics": {"solve_time_s"}}
    assert solve(scenario(points, snr, sep), gateways=1).model_dump(exclude=timeless) == solve(
        scenario(points, snr, sep)
    ).model_dump(exclude=timeless)
    prev = math.inf
    for k in (1, 2, 3):
        p = solve(scenario(points, snr, sep), gateways=k)
        assert p.status is PlacementStatus.OPTIMAL
        power = p.required_tx_power_dbm
        assert power <= prev + 1e-9, f"a gateway more raised the power: K={k}"
        prev = power
        X = np.array(p.positions)
        assert X.shape == (k, 3)
        assert (X >= LO - 1e-9).all() and (X <= HI + 1e-9).all()
        dist = np.sqrt(((points[:, None] - X[None]) ** 2).sum(-1))
        assert dist.min() >= sep * (1 - 1e-6)
        if k > 1:
            dx = np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1))[np.triu_indices(k, 1)]
            assert dx.min() >= sep * (1 - 1e-6)
            cert = p.diagnostics.certificate
            assert cert.lower_bound_dbm <= power + 1e-9
            assert cert.gap_db <= 1e-6
        # every FAP is served by its nearest FGW and the power is what that nearest one needs
        g = np.array([f.gateway for f in p.faps])
        assert (g == dist.argmin(axis=1)).all()
        need = (20 * np.log10(dist.min(axis=1)) + snr - K_DB).max()
        assert power == pytest.approx(need, abs=1e-9)


def test_separation_between_fgws_and_every_fap_in_a_crowd():
    # a dense crowd with a large separation: the cells' FGWs must keep clear of the other
    # cells' FAPs and of each other, whatever the relaxation found
    rng = np.random.default_rng(5)
    points = rng.uniform(LO, HI, (30, 3))
    snr = rng.uniform(11, 40, 30)
    for k in (2, 3):
        p = solve(scenario(points, snr, sep=2.5), gateways=k)
        X = np.array(p.positions)
        assert np.sqrt(((points[:, None] - X[None]) ** 2).sum(-1)).min() >= 2.5 * (1 - 1e-6)
        assert np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1))[
            np.triu_indices(k, 1)
        ].min() >= 2.5 * (1 - 1e-6)
        assert p.diagnostics.certificate.lower_bound_dbm <= p.required_tx_power_dbm + 1e-9


def test_more_gateways_than_faps():
    points = np.array([[0, 0, 5], [3, 3, 10]], dtype=float)
    p = solve(scenario(points, [20, 30], sep=1.0), gateways=3)
    assert p.status is PlacementStatus.OPTIMAL
    # each FAP gets its own FGW at the separation: the power is the worse of d / a_i
    assert p.required_tx_power_dbm == pytest.approx(max(20, 30) - K_DB, abs=1e-6)
    assert len(p.positions) == 3


def test_infeasible_when_p_max_is_not_enough():
    rng = np.random.default_rng(3)
    points = rng.uniform(LO, HI, (12, 3))
    p = solve(scenario(points, [40.0] * 12, p_max_dbm=2.0), gateways=2)
    assert p.status is PlacementStatus.INFEASIBLE
    assert p.underserved and p.warnings
    assert p.required_tx_power_dbm > 2.0


def test_infeasible_when_no_point_keeps_the_separation():
    # a 2 m cube with a FAP at every corner and the centre, 1.5 m separation: no free point
    lo, hi = np.zeros(3), np.full(3, 2.0)
    points = np.array(list(itertools.product([0.0, 2.0], repeat=3)) + [[1.0, 1.0, 1.0]])
    p = solve(scenario(points, [20.0] * 9, sep=1.5, lo=lo, hi=hi), gateways=2)
    assert p.status is PlacementStatus.INFEASIBLE


def test_over_capacity_as_for_one_gateway():
    sc = Scenario.model_validate(
        {
            "venue": {"min": list(LO), "max": list(HI)},
            "gateways": 2,
            "faps": [
                {"id": "a", "position": [0, 0, 5], "demand_bps": 500e6},
                {"id": "b", "position": [3, 3, 10], "demand_bps": 1e6},
                {"id": "c", "position": [-4, 2, 12], "demand_bps": 1e6},
            ],
        }
    )
    p = solve(sc)
    assert p.status is PlacementStatus.DEMAND_EXCEEDS_CAPACITY
    assert p.over_capacity == ["a"]
    assert len(p.positions) == 2


def test_time_budget_gives_best_and_a_proven_bound():
    rng = np.random.default_rng(9)
    points = rng.uniform(LO, HI, (300, 3))
    snr = rng.uniform(11, 40, 300)
    a = radii(snr)
    r = k_center(points, a, LO, HI, 1.0, 4, time_budget_s=0.02)
    lev = (np.sqrt(((points[:, None] - r.positions_m[None]) ** 2).sum(-1)).min(axis=1) / a).max()
    assert r.s == pytest.approx(lev)
    assert r.s_lower <= r.s
    assert r.feasible


def test_gateways_validated_and_baselines_refuse_several():
    with pytest.raises(ValueError, match="gateways"):
        Scenario.model_validate(
            {
                "venue": {"min": [0, 0, 0], "max": [1, 1, 1]},
                "gateways": 0,
                "faps": [{"id": "a", "position": [0, 0, 0], "snr_db": 20}],
            }
        )
    sc = scenario(np.array([[0, 0, 5.0], [3, 3, 9.0]]), [20, 20])
    with pytest.raises(ValueError, match="one FGW"):
        solve(sc, "slsqp", gateways=2)


def test_placement_json_round_trip_with_lazy_fap_views():
    rng = np.random.default_rng(4)
    points = rng.uniform(LO, HI, (9, 3))
    p = solve(scenario(points, rng.uniform(11, 40, 9)), gateways=2)
    data = json.loads(p.model_dump_json())
    assert len(data["faps"]) == 9 and len(data["positions"]) == 2
    again = Placement.model_validate(data)
    assert [f.model_dump() for f in again.faps] == [f.model_dump() for f in p.faps]
    assert p.faps[-1].id == "f8" and p.faps[1:3][0].id == "f1"
    with pytest.raises(IndexError):
        p.faps[9]
    # a Placement given without positions (one FGW) gets [position]
    one = Placement.model_validate(
        {k: v for k, v in data.items() if k not in ("positions", "gateway_tx_power_dbm")}
    )
    assert one.positions == [tuple(data["position"])]


def test_cli_solve_shows_the_assignment(tmp_path):
    rng = np.random.default_rng(8)
    path = tmp_path / "s.json"
    path.write_text(scenario(rng.uniform(LO, HI, (6, 3)), rng.uniform(11, 40, 6)).model_dump_json())
    r = cli("solve", str(path), "--gateways", "2")
    assert r.returncode == 0, r.stderr
    assert "FGW 1 at" in r.stdout and "its cell needs" in r.stdout
    r = cli("solve", str(path), "--gateways", "2", "--json")
    data = json.loads(r.stdout)
    assert len(data["positions"]) == 2 and {f["gateway"] for f in data["faps"]} == {0, 1}
    r = cli("solve", str(path), "--gateways", "2", "--method", "gwp")
    assert r.returncode == 1 and "only --method exact" in r.stderr
    r = cli("solve", str(path), "--gateways", "0")
    assert r.returncode != 0 and "positive integer" in r.stderr


def test_two_gateway_example_config_saves_power():
    r = cli("solve", "configs/porto-city-park-two-gateways.json", "--json")
    assert r.returncode == 0, r.stderr
    two = json.loads(r.stdout)
    r = cli("solve", "configs/porto-city-park-two-gateways.json", "--json", "--gateways", "1")
    one = json.loads(r.stdout)
    assert len(two["positions"]) == 2 and len(one["positions"]) == 1
    assert two["required_tx_power_dbm"] < one["required_tx_power_dbm"] - 6.0


def demand_scenario(points, demand, sep=1e-3, gateways=2, channel_per_gateway=True):
    return Scenario.model_validate(
        {
            "venue": {"min": list(LO), "max": list(HI)},
            "radio": {"p_min_dbm": 0.0, "p_max_dbm": 30.0},
            "min_separation_m": sep,
            "gateways": gateways,
            "channel_per_gateway": channel_per_gateway,
            "faps": [
                {"id": f"f{i}", "position": list(map(float, p)), "demand_bps": float(t)}
                for i, (p, t) in enumerate(zip(points, demand, strict=True))
            ],
        }
    )


def test_channel_per_gateway_matches_brute_force_with_the_cell_fair_share():
    from fgwp_mav.radio import VHT_160MHZ_800NS_1SS, required_snr_for_demand

    rng = np.random.default_rng(21)
    n = 7
    points = rng.uniform(LO, HI, (n, 3))
    demand = rng.uniform(20e6, 110e6, n)
    table = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in range(1, n + 1):
            snr_r, mcs_r = required_snr_for_demand(
                demand, r, VHT_160MHZ_800NS_1SS
            )  # a cell of r FAPs
            assert (mcs_r >= 0).all()
            for sub in itertools.combinations(range(n), r):
                idx = list(sub)
                table[sub] = (
                    -math.inf
                    if r == 1
                    else cvx_min_power_dbm(points[idx], radii(snr_r[idx]), LO, HI)[0]
                )
    for k in (2, 3):
        want = min(
            max(table[tuple(i for i in range(n) if lab[i] == c)] for c in set(lab))
            for lab in restricted_growth_strings(n, k)
        )
        p = solve(demand_scenario(points, demand, gateways=k))
        assert p.status is PlacementStatus.OPTIMAL
        assert p.required_tx_power_dbm == pytest.approx(want, abs=1e-5), k
        cert = p.diagnostics.certificate
        assert cert.complete and cert.gap_db <= 1e-6
        # each FAP's MCS is the fair share over its own cell
        sizes = np.bincount([f.gateway for f in p.faps], minlength=k)
        for i, f in enumerate(p.faps):
            _, mcs = required_snr_for_demand(
                demand[i : i + 1], int(sizes[f.gateway]), VHT_160MHZ_800NS_1SS
            )
            assert f.required_mcs == int(mcs[0])
            assert f.served
        # a channel per cell never needs more power than one shared channel
        shared = solve(demand_scenario(points, demand, gateways=k, channel_per_gateway=False))
        assert p.required_tx_power_dbm <= shared.required_tx_power_dbm + 1e-9


def test_channel_per_gateway_time_budget_gives_a_proven_bound():
    rng = np.random.default_rng(22)
    points = rng.uniform(LO, HI, (40, 3))
    sc = demand_scenario(points, rng.uniform(5e6, 30e6, 40), sep=1.0, gateways=2)
    p = solve(sc, time_budget_s=0.05)
    cert = p.diagnostics.certificate
    assert not cert.complete and cert.lower_bound_dbm <= p.required_tx_power_dbm + 1e-9
    assert math.isfinite(cert.lower_bound_dbm)
    X = np.array(p.positions)
    assert np.sqrt(((points[:, None] - X[None]) ** 2).sum(-1)).min() >= 1.0 * (1 - 1e-6)


def test_bench_tables_for_gateways_and_end_to_end(tmp_path):
    from fgwp_mav.benchmarks.multi import run_end_to_end, run_multi_bench, write_multi

    rows = run_multi_bench((2, 3), (6,), networks=2, min_time_s=0.0)
    assert [(r.k, r.n) for r in rows] == [(2, 6), (3, 6)]
    for r in rows:
        assert (
            r.exact == 2
            and r.gap_max_db <= 1e-6
            and r.saved_min_db >= -1e-9
            and r.core_median_ms > 0
        )
    e2e = run_end_to_end(networks=2, rounds=2, big_networks=1, big_rounds=1, big_n=300)
    assert [r.n for r in e2e] == [20, 30, 300, 300]
    assert e2e[0].slsqp_median_ms > 0 and e2e[0].slsqp_over_solve > 1
    written = write_multi(rows, e2e, tmp_path)
    md = (tmp_path / "bench-multi.md").read_text()
    assert "| 3 | 6 |" in md and "paper venue, with SLSQP" in md and len(written) == 3
    assert ("compiled kernel" in md) == (e2e[0].kernel == "numba")


def test_repair_separates_fgws_that_came_too_close():
    # the repair path (after the search) on its own: two FGWs 0.2 m apart and one on a FAP
    from fgwp_mav.placement.multi import _repair, _Search, _separation_violators

    rng = np.random.default_rng(6)
    P = rng.uniform(LO, HI, (10, 3))
    a = radii(rng.uniform(11, 40, 10))
    sr = _Search(P, a, LO, HI, 1.5, 2, deadline=math.inf)
    X = np.array([[0.0, 0.0, 10.0], [0.2, 0.0, 10.0]])
    X[1] = P[3]
    X[0] = P[3] + [0.2, 0.0, 0.0]
    Y = _repair(sr, X)
    assert Y is not None
    bad, close = _separation_violators(P, Y, 1.5)
    assert not len(bad) and not close
    assert (Y >= LO - 1e-9).all() and (Y <= HI + 1e-9).all()
