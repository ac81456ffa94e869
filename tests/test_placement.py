"""solve(): statuses, clamping, rounding, per-FAP results and the two baselines."""

import math

import numpy as np
import pytest

from fgwp_mav import PlacementStatus, Scenario, solve
from fgwp_mav.benchmarks.placement import random_scenario
from fgwp_mav.radio import k_db

K = k_db()


def scen(faps, sep=1.0, lo=(-7.5, -7.5, -10.0), hi=(7.5, 7.5, 10.0), **radio):
    return Scenario.model_validate(
        {
            "venue": {"min": list(lo), "max": list(hi)},
            "radio": radio,
            "min_separation_m": sep,
            "faps": [
                {"id": f"f{i}", "position": list(p), **req} for i, (p, req) in enumerate(faps)
            ],
        }
    )


def test_issue_example_round_trip():
    s = Scenario.model_validate(
        {
            "venue": {"min": [-7.5, -7.5, -10.0], "max": [7.5, 7.5, 10.0]},
            "radio": {
                "frequency_hz": 5.25e9,
                "noise_dbm": -85.0,
                "p_min_dbm": 0.0,
                "p_max_dbm": 20.0,
            },
            "min_separation_m": 1.0,
            "faps": [
                {"id": "fap1", "position": [1.0, 2.0, 3.0], "snr_db": 23.0},
                {"id": "fap2", "position": [-4.0, 0.5, 6.0], "demand_bps": 5.0e7},
            ],
        }
    )
    pl = solve(s, method="exact")
    assert pl.status == "optimal" and isinstance(pl.status, str)
    fap2 = pl.faps[1]
    assert fap2.required_mcs == 1 and fap2.required_snr_db == 14.0  # 2 x 50 Mbit/s -> MCS 1
    # both FAPs have the same margin at the optimum (two active FAPs)
    assert pl.faps[0].margin_db == pytest.approx(fap2.margin_db, abs=1e-9)
    again = type(pl).model_validate_json(pl.model_dump_json())
    assert again == pl


def test_below_p_min_uses_p_min_and_max_margin_position():
    s = scen([((0, 0, 0), {"snr_db": 11.0}), ((2, 0, 0), {"snr_db": 11.0})], sep=0.5)
    pl = solve(s)
    assert pl.required_tx_power_dbm < 0.0
    assert pl.tx_power_dbm == 0.0 and pl.dispatch_tx_power_dbm == 0.0
    assert np.allclose(pl.position, (1, 0, 0), atol=1e-9)  # the max-margin point: the midpoint
    assert all(f.distance_m >= 0.5 for f in pl.faps)
    assert any("below p_min" in w for w in pl.warnings)


def test_infeasible_reports_p_max_and_shortfalls():
    s = scen([((-7, 0, 0), {"snr_db": 40.0}), ((7, 0, 0), {"snr_db": 40.0})], p_max_dbm=10.0)
    pl = solve(s)
    assert pl.status is PlacementStatus.INFEASIBLE
    assert pl.tx_power_dbm == 10.0
    assert np.allclose(pl.position, (0, 0, 0), atol=1e-9)  # smallest shortfall: the midpoint
    need = 20 * math.log10(7) + 40 - K
    assert pl.required_tx_power_dbm == pytest.approx(need, abs=1e-9)
    assert set(pl.underserved) == {"f0", "f1"}
    assert pl.faps[0].shortfall_db == pytest.approx(need - 10.0, abs=1e-9)


def test_demand_exceeds_capacity_names_the_faps():
    s = scen([((0, 0, 0), {"demand_bps": 400e6}), ((3, 0, 0), {"demand_bps": 10e6})])
    pl = solve(s)
    assert pl.status is PlacementStatus.DEMAND_EXCEEDS_CAPACITY
    assert pl.over_capacity == ["f0"]
    assert pl.faps[0].required_mcs == 9 and pl.faps[1].required_mcs == 0


def test_dispatch_power_is_rounded_up_and_every_fap_is_served():
    s = random_scenario(12, np.random.default_rng(3))
    pl = solve(s)
    assert pl.status is PlacementStatus.OPTIMAL
    assert pl.dispatch_tx_power_dbm == math.ceil(pl.tx_power_dbm - 1e-9)
    assert all(f.served and f.dispatch_margin_db >= -1e-9 for f in pl.faps)
    assert min(f.margin_db for f in pl.faps) == pytest.approx(0.0, abs=1e-7)


def test_snr_margin_is_added():
    base = [((0, 0, 0), {"snr_db": 20.0}), ((4, 0, 0), {"snr_db": 20.0})]
    a = solve(scen(base))
    b = solve(Scenario.model_validate({**scen(base).model_dump(), "snr_margin_db": 3.0}))
    assert b.required_tx_power_dbm == pytest.approx(a.required_tx_power_dbm + 3.0, abs=1e-9)
    assert b.faps[0].required_snr_db == 23.0


@pytest.mark.parametrize("seed", range(6))
def test_gwp_power_is_the_ceiling_of_exact(seed):
    s = random_scenario(6, np.random.default_rng(100 + seed))
    exact = solve(s, "exact")
    gwp = solve(s, "gwp")
    assert gwp.tx_power_dbm >= exact.tx_power_dbm - 1e-9
    if exact.diagnostics.certificate.kind == "convex_dual":
        assert gwp.tx_power_dbm == max(0.0, math.ceil(exact.required_tx_power_dbm))
    assert gwp.required_tx_power_dbm <= gwp.tx_power_dbm + 1e-6  # its point really works


def test_gwp_infeasible_at_p_max():
    s = scen([((-7, 0, 0), {"snr_db": 40.0}), ((7, 0, 0), {"snr_db": 40.0})], p_max_dbm=5.0)
    pl = solve(s, "gwp")
    assert pl.status is PlacementStatus.INFEASIBLE and pl.tx_power_dbm == 5.0


def test_slsqp_agrees_with_exact_on_an_easy_case():
    s = scen(
        [
            ((-4, 0, 0), {"snr_db": 20.0}),
            ((4, 1, 0), {"snr_db": 26.0}),
            ((0, 5, 3), {"snr_db": 15.0}),
        ],
        p_max_dbm=30.0,
    )
    e, q = solve(s, "exact"), solve(s, "slsqp")
    assert q.status is PlacementStatus.OPTIMAL
    assert q.tx_power_dbm == pytest.approx(e.tx_power_dbm, abs=1e-3)
    assert "SLSQP exit mode 0" in q.diagnostics.message


def test_slsqp_reports_its_own_failure_unrepaired():
    s = scen([((-7, 0, 0), {"snr_db": 40.0}), ((7, 0, 0), {"snr_db": 40.0})], p_max_dbm=10.0)
    pl = solve(s, "slsqp")
    assert pl.status in (PlacementStatus.INFEASIBLE, PlacementStatus.SOLVER_FAILED)
    assert not pl.diagnostics.success or pl.status is PlacementStatus.INFEASIBLE
    assert pl.diagnostics.message.startswith("SLSQP exit mode")
    assert pl.tx_power_dbm <= 10.0  # what SLSQP returned, within its bounds; not replaced


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown method"):
        solve(scen([((0, 0, 0), {"snr_db": 20.0})]), "cvx")  # type: ignore[arg-type]
