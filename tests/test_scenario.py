"""Bad input is rejected with an error that names the field."""

import copy

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fgwp_mav import Scenario

GOOD = {
    "venue": {"min": [-7.5, -7.5, -10.0], "max": [7.5, 7.5, 10.0]},
    "radio": {"frequency_hz": 5.25e9, "noise_dbm": -85.0, "p_min_dbm": 0.0, "p_max_dbm": 20.0},
    "min_separation_m": 1.0,
    "faps": [
        {"id": "fap1", "position": [1.0, 2.0, 3.0], "snr_db": 23.0},
        {"id": "fap2", "position": [-4.0, 0.5, 6.0], "demand_bps": 5.0e7},
    ],
}


def mutate(path, value=None, delete=False):
    d = copy.deepcopy(GOOD)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if delete:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


def locs(data):
    with pytest.raises(ValidationError) as e:
        Scenario.model_validate(data)
    return [".".join(str(p) for p in err["loc"]) for err in e.value.errors()], str(e.value)


def test_good_and_defaults():
    s = Scenario.model_validate(GOOD)
    assert s.radio.tx_power_step_db == 1.0 and s.snr_margin_db == 0.0
    minimal = {"venue": GOOD["venue"], "faps": GOOD["faps"]}
    assert Scenario.model_validate(minimal).min_separation_m == 1.0


@pytest.mark.parametrize(
    "data, field",
    [
        (mutate(["faps", 0, "position", 2], float("nan")), "faps.0.position.2"),
        (mutate(["faps", 1, "demand_bps"], float("inf")), "faps.1.demand_bps"),
        (mutate(["radio", "noise_dbm"], float("-inf")), "radio.noise_dbm"),
        (mutate(["venue", "min", 0], float("nan")), "venue.min.0"),
        (mutate(["min_separation_m"], float("nan")), "min_separation_m"),
        (mutate(["faps"], []), "faps"),
        (mutate(["faps", 1, "demand_bps"], -5.0), "faps.1.demand_bps"),
        (mutate(["faps", 1, "demand_bps"], 0.0), "faps.1.demand_bps"),
        (mutate(["faps", 1, "id"], "fap1"), "faps"),
        (mutate(["radio", "bogus"], 1), "radio.bogus"),
        (mutate(["faps", 0, "colour"], "red"), "faps.0.colour"),
        (mutate(["extra"], 1), "extra"),
        (mutate(["faps", 0, "demand_bps"], 1e6), "faps.0"),
        (mutate(["faps", 0, "snr_db"], delete=True), "faps.0"),
        (mutate(["radio", "mcs_table"], "vht320"), "radio.mcs_table"),
        (mutate(["radio", "tx_power_step_db"], 0.0), "radio.tx_power_step_db"),
        (mutate(["min_separation_m"], 0.0), "min_separation_m"),
        (mutate(["faps", 0, "position"], [1.0, 2.0]), "faps.0.position.2"),
    ],
)
def test_bad_input_names_the_field(data, field):
    found, _ = locs(data)
    assert field in found


def test_min_not_below_max_names_the_axis():
    found, text = locs(mutate(["venue", "max", 1], -7.5))
    assert "venue" in found and "venue.min.y" in text


def test_p_min_above_p_max():
    found, text = locs(mutate(["radio", "p_min_dbm"], 25.0))
    assert "radio" in found and "p_min_dbm" in text


def test_both_or_neither_requirement_names_the_fap():
    _, text = locs(mutate(["faps", 0, "demand_bps"], 1e6))
    assert "fap1" in text and "exactly one" in text


@settings(max_examples=200, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.text(max_size=5) | st.integers(),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
        max_leaves=20,
    )
)
def test_arbitrary_json_never_crashes_validation(data):
    try:
        Scenario.model_validate(data)
    except ValidationError:
        pass
