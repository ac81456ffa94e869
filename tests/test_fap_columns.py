"""The service's Scenario built as columns is the validated Scenario, and bad data still fails."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fgwp_mav.fap_columns import FapColumns, scenario_from_columns
from fgwp_mav.placement import PlacementProblem, solve
from fgwp_mav.scenario import Scenario
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.planner import ZERO_DEMAND_BPS, PlannedFap, scenario_for

CFG = ServiceConfig.model_validate({"fleet": {"access_points": list(range(2, 40))}})
coord = st.floats(-30.0, 30.0, allow_nan=False)
demand = st.floats(0.0, 900.0, allow_nan=False)


def validated(cfg: ServiceConfig, faps: list[PlannedFap]) -> Scenario:
    """The reference: what scenario_for built before, one validated model per FAP."""
    r = cfg.radio
    return Scenario.model_validate(
        {
            "venue": {"min": cfg.venue.min, "max": cfg.venue.max},
            "radio": {
                "frequency_hz": r.frequency_hz,
                "noise_dbm": r.noise_dbm,
                "p_min_dbm": r.p_min_dbm,
                "p_max_dbm": r.p_max_dbm,
                "tx_power_step_db": r.tx_power_step_db,
                "mcs_table": r.mcs_table,
            },
            "min_separation_m": cfg.planner.min_separation_m,
            "snr_margin_db": r.snr_margin_db,
            "faps": [
                {
                    "id": f"fap{x.system_id}",
                    "position": list(x.position_enu_m),
                    "demand_bps": max((x.mcs_demand_mbps or x.demand_mbps) * 1e6, ZERO_DEMAND_BPS),
                }
                for x in faps
            ],
        }
    )


@st.composite
def planned(draw):
    ids = draw(st.lists(st.integers(2, 300), min_size=1, max_size=25, unique=True))
    out = []
    for sid in ids:
        pos = (draw(coord), draw(coord), draw(coord))
        held = draw(st.one_of(st.none(), demand))
        out.append(PlannedFap(sid, pos, draw(st.booleans()), draw(demand), 0.5, False, held))
    return out


@settings(max_examples=80, deadline=None)
@given(planned())
def test_fast_path_is_the_validated_scenario(faps):
    fast, ref = scenario_for(CFG, faps), validated(CFG, faps)
    assert isinstance(fast.faps, FapColumns)
    assert fast == ref and ref == fast
    assert fast.model_dump() == ref.model_dump()
    assert [f.model_dump() for f in fast.faps] == [f.model_dump() for f in ref.faps]
    a, b = PlacementProblem.from_scenario(fast), PlacementProblem.from_scenario(ref)
    assert a.ids == b.ids
    for name in ("positions_m", "required_snr_db", "required_mcs", "demand_bps", "over_capacity"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    pf, pr = solve(fast), solve(ref)
    assert pf.position == pr.position and pf.dispatch_tx_power_dbm == pr.dispatch_tx_power_dbm
    assert pf.status is pr.status


@pytest.mark.parametrize(
    "field, bad, where",
    [
        ("position", (1.0, math.nan, 3.0), "faps.1.position.1"),
        ("position", (1.0, 2.0, math.inf), "faps.1.position.2"),
        ("demand", math.nan, "faps.1.demand_bps"),
        ("demand", math.inf, "faps.1.demand_bps"),
    ],
)
def test_bad_service_data_raises_the_models_error(field, bad, where):
    good = PlannedFap(2, (0.0, 1.0, 10.0), False, 5.0, 0.1, False)
    wrong = PlannedFap(
        3,
        bad if field == "position" else (1.0, 2.0, 3.0),
        False,
        bad if field == "demand" else 5.0,
        0.1,
        False,
    )
    with pytest.raises(ValidationError) as e:
        scenario_for(CFG, [good, wrong])
    assert where in str(e.value)
    with pytest.raises(ValidationError):  # the same verdict as the validated path
        validated(CFG, [good, wrong])


HEAD = {"venue": {"min": [0.0, 0.0, 0.0], "max": [10.0, 10.0, 10.0]}}


@pytest.mark.parametrize(
    "ids, pos, dem, where",
    [
        (["a", "a"], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)], [1e6, 1e6], "duplicate FAP id 'a'"),
        (["a", ""], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)], [1e6, 1e6], "faps.1.id"),
        (["a", "b"], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)], [1e6, 0.0], "faps.1.demand_bps"),
        (["a", "b"], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)], [1e6, -3.0], "faps.1.demand_bps"),
        (["a", "b"], [(1.0, 1.0, 1.0), (2.0, 2.0)], [1e6, 1e6], "faps.1.position"),
        ([], [], [], "faps"),
    ],
)
def test_columns_that_break_a_rule_fall_back_to_the_models_error(ids, pos, dem, where):
    with pytest.raises(ValidationError) as e:
        scenario_from_columns(HEAD, ids, pos, dem)
    assert where in str(e.value)


def test_columns_of_different_lengths_are_refused_not_cut_to_the_shortest():
    # the fallback used to zip them, so a position missing made a valid Scenario of fewer FAPs
    with pytest.raises(ValueError, match="shorter"):
        scenario_from_columns(HEAD, ["a", "b"], [(1.0, 1.0, 1.0)], [1e6, 1e6])
    with pytest.raises(ValueError, match="shorter"):
        scenario_from_columns(HEAD, ["a", "b"], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)], [1e6])


def test_scenario_level_fields_are_still_validated():
    with pytest.raises(ValidationError) as e:
        scenario_from_columns(
            {"venue": {"min": [0.0, 0.0, 5.0], "max": [10.0, 10.0, 5.0]}},
            ["a"],
            [(1.0, 1.0, 1.0)],
            [1e6],
        )
    assert "venue.max.z" in str(e.value)
    with pytest.raises(ValidationError) as e:
        scenario_from_columns({**HEAD, "min_separation_m": -1.0}, ["a"], [(1.0, 1.0, 1.0)], [1e6])
    assert "min_separation_m" in str(e.value)


def test_columns_are_read_only_and_index_like_a_list():
    sc = scenario_from_columns(
        HEAD, ["a", "b", "c"], [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0), (3.0, 3.0, 3.0)], [1e6, 2e6, 3e6]
    )
    cols = sc.faps
    assert isinstance(cols, FapColumns)
    assert [f.id for f in cols] == ["a", "b", "c"] and cols[-1].demand_bps == 3e6
    assert [f.id for f in cols[1:]] == ["b", "c"]
    with pytest.raises(IndexError):
        cols[3]
    with pytest.raises(ValueError):
        cols.positions_m[0, 0] = 5.0


def test_bench_service_measures_plan_to_wire_at_scale():
    from fgwp_mav.benchmarks.service import ServiceBench, markdown, plan_at_scale, scale_snapshot

    cfg, snap = scale_snapshot(1000)
    assert len(snap) == 1000 and all(
        cfg.venue.min[a] <= v.position_enu_m[a] <= cfg.venue.max[a]
        for v in snap.values()
        for a in range(3)
    )
    res = ServiceBench()
    plan_at_scale(res, sizes=(20, 1000), repeats=3)
    assert [r.faps for r in res.scale] == [20, 1000] and not res.notes
    for r in res.scale:
        assert r.status == "optimal"
        assert 0 < r.core_ms < r.plan_ms < r.plan_to_wire_ms and r.framing_ms > 0
    assert "1000 FAPs" in markdown(res)
