"""Golden link-budget values (docs/radio.md, "Golden distances") and the fair-share rule."""

import math

import numpy as np
import pytest

from fgwp_mav.radio import (
    MCS_TABLES,
    VHT_160MHZ_800NS_1SS,
    McsTable,
    dispatch_power_dbm,
    free_space_path_loss_db,
    k_db,
    max_distance_m,
    required_snr_for_demand,
    required_tx_power_dbm,
    snr_db,
)


def test_k_golden_values():
    assert k_db() == pytest.approx(38.149, abs=5e-4)
    assert k_db(speed_of_light_m_s=3e8) == pytest.approx(38.155, abs=5e-4)


# docs/radio.md golden distances (K = 38.155 dB, c = 3e8), rounded to 0.1 m
GOLDEN = {
    0: {11: 22.8, 20: 8.1, 27: 3.6, 34: 1.6, 40: 0.8},
    10: {11: 72.1, 20: 25.6, 27: 11.4, 34: 5.1, 40: 2.6},
    20: {11: 227.9, 20: 80.9, 27: 36.1, 34: 16.1, 40: 8.1},
}


@pytest.mark.parametrize("p_t", sorted(GOLDEN))
def test_golden_distances(p_t):
    k = k_db(speed_of_light_m_s=3e8)
    for snr, d in GOLDEN[p_t].items():
        assert float(max_distance_m(p_t, snr, k)) == pytest.approx(d, abs=0.05), (p_t, snr)


def test_link_budget_is_consistent():
    k = k_db()
    d = np.array([0.5, 1.0, 10.0, 123.4])
    # SNR from the path loss (eq. 1) equals the closed form with K, and inverts max_distance_m
    pl = free_space_path_loss_db(d)
    assert np.allclose(10.0 - pl - (-85.0), snr_db(10.0, d, k))
    assert np.allclose(max_distance_m(10.0, snr_db(10.0, d, k), k), d)
    assert np.allclose(required_tx_power_dbm(d, snr_db(7.0, d, k), k), 7.0)
    # free-space loss at 1 m and 5.25 GHz: 20 log10(4 pi f / c)
    assert float(free_space_path_loss_db(1.0)) == pytest.approx(
        20 * math.log10(4 * math.pi * 5.25e9 / 299792458.0)
    )


def test_vht160_table_matches_reference():
    t = VHT_160MHZ_800NS_1SS
    assert t.min_snr_db == (11, 14, 18, 20, 24, 27, 29, 34, 38, 40)
    assert [r / 1e6 for r in t.phy_rate_bps] == [
        58.5,
        117,
        175.5,
        234,
        351,
        468,
        526.5,
        585,
        702,
        780,
    ]
    assert "scan.c" in t.source
    # the narrower tables: 3 dB lower per halving; MCS 9 missing at 20 MHz
    assert MCS_TABLES["vht80"].min_snr_db[0] == 8 and MCS_TABLES["vht80"].min_snr_db[-1] == 37
    assert MCS_TABLES["vht40"].min_snr_db[-1] == 34
    assert len(MCS_TABLES["vht20"].mcs) == 9 and MCS_TABLES["vht20"].min_snr_db[-1] == 29


def test_fair_share_rule():
    # N = 2: 50 Mbit/s needs 100 <= rate -> MCS 1 (117); 29.25 -> exactly 58.5 -> MCS 0
    snr, mcs = required_snr_for_demand([50e6, 29.25e6, 390e6, 390.1e6], 2)
    assert list(mcs) == [1, 0, 9, -1]
    assert list(snr[:3]) == [14.0, 11.0, 40.0] and math.isnan(snr[3])
    # N = 10: 7 Mbit/s -> 70 <= 117 -> MCS 1
    assert list(required_snr_for_demand([7e6], 10)[1]) == [1]


def test_mcs_for_snr():
    t = VHT_160MHZ_800NS_1SS
    assert list(t.mcs_for_snr([10.9, 11.0, 26.9, 27.0, 45.0])) == [-1, 0, 4, 5, 9]


def test_tables_are_data():
    t = McsTable("toy", (0, 1), (3.0, 9.0), (1e6, 4e6), source="test")
    assert list(required_snr_for_demand([1e6, 1.5e6, 3e6], 2, t)[1]) == [1, 1, -1]
    with pytest.raises(ValueError):
        McsTable("bad", (0, 1), (3.0, 9.0), (4e6, 1e6))


@pytest.mark.parametrize(
    "p, step, expect",
    [
        (7.2316, 1.0, 8.0),
        (7.0, 1.0, 7.0),
        (7.0 + 1e-12, 1.0, 7.0),
        (-3.0, 1.0, 0.0),
        (19.5, 1.0, 20.0),
        (20.2, 1.0, 20.0),
        (7.1, 0.5, 7.5),
        (7.1, 0.25, 7.25),
    ],
)
def test_dispatch_power_rounds_up_to_step(p, step, expect):
    assert dispatch_power_dbm(p, step, 0.0, 20.0) == pytest.approx(expect)
