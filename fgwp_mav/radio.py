"""The radio model of F-GWP: free-space link budget, MCS tables and the fair-share rule.

Pure functions, no I/O. Every constant is a default that callers may override.

Sources
-------
* Link budget: Santos et al., "A Fast Gateway Placement Algorithm for Flying Networks"
  (INESC TEC), eq. 1 (free-space path loss) and eq. 7-8 (the sphere each FAP defines and ``K``).
* Minimum SNR per MCS for IEEE 802.11ac VHT, 1 spatial stream: as published on mcsindex.com and
  mirrored in hostap ``wpa_supplicant/scan.c`` (``vht160_table``; the narrower widths subtract 3 dB
  per halving of the channel). PHY rates are the standard VHT rates (IEEE 802.11-2016, 21.5).
* Fair share (the GWP paper, Coelho et al.): the medium is shared by the N FAPs, so FAP i with
  demand ``T_i`` needs the lowest MCS whose PHY rate ``R`` satisfies ``T_i * N <= R``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import ArrayLike, NDArray

SPEED_OF_LIGHT_M_S = 299_792_458.0
DEFAULT_FREQUENCY_HZ = 5.25e9  # 802.11ac channel 50, 160 MHz wide
DEFAULT_NOISE_DBM = -85.0
DEFAULT_P_MIN_DBM = 0.0
DEFAULT_P_MAX_DBM = 20.0
DEFAULT_TX_POWER_STEP_DB = 1.0


def k_db(
    frequency_hz: float = DEFAULT_FREQUENCY_HZ,
    noise_dbm: float = DEFAULT_NOISE_DBM,
    speed_of_light_m_s: float = SPEED_OF_LIGHT_M_S,
) -> float:
    """``K = -20 log10(f) - 20 log10(4 pi / c) - P_noise`` in dB (paper eq. 8).

    38.149 dB at 5.25 GHz and -85 dBm with the exact ``c``; 38.155 dB with ``c = 3e8``.
    """
    return (
        -20.0 * math.log10(frequency_hz)
        - 20.0 * math.log10(4.0 * math.pi / speed_of_light_m_s)
        - noise_dbm
    )


def free_space_path_loss_db(
    distance_m: ArrayLike,
    frequency_hz: float = DEFAULT_FREQUENCY_HZ,
    speed_of_light_m_s: float = SPEED_OF_LIGHT_M_S,
) -> NDArray[np.float64]:
    """Free-space path loss ``20 log10(d) + 20 log10(f) + 20 log10(4 pi / c)`` in dB (eq. 1)."""
    d = np.asarray(distance_m, dtype=float)
    with np.errstate(divide="ignore"):
        return (
            20.0 * np.log10(d)
            + 20.0 * math.log10(frequency_hz)
            + 20.0 * math.log10(4.0 * math.pi / speed_of_light_m_s)
        )


def snr_db(tx_power_dbm: float | ArrayLike, distance_m: ArrayLike, k: float) -> NDArray[np.float64]:
    """SNR at ``distance_m`` for TX power ``tx_power_dbm``: ``P_T + K - 20 log10(d)``.

    A zero distance gives ``+inf``.
    """
    d = np.asarray(distance_m, dtype=float)
    with np.errstate(divide="ignore"):
        return np.asarray(tx_power_dbm, dtype=float) + k - 20.0 * np.log10(d)


def max_distance_m(
    tx_power_dbm: float | ArrayLike, required_snr_db: ArrayLike, k: float
) -> NDArray[np.float64]:
    """Radius of FAP i's sphere: ``10 ** ((K + P_T - SNR_i) / 20)`` (paper eq. 7)."""
    return 10.0 ** (
        (k + np.asarray(tx_power_dbm, dtype=float) - np.asarray(required_snr_db, dtype=float))
        / 20.0
    )


def required_tx_power_dbm(
    distance_m: ArrayLike, required_snr_db: ArrayLike, k: float
) -> NDArray[np.float64]:
    """The TX power that gives exactly ``required_snr_db`` at ``distance_m``."""
    d = np.asarray(distance_m, dtype=float)
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(d) + np.asarray(required_snr_db, dtype=float) - k


@dataclass(frozen=True)
class McsTable:
    """One row per MCS: minimum SNR (dB) and PHY rate (bit/s), in increasing order.

    Tables are data: another channel width or standard is another instance, not new code.
    """

    name: str
    mcs: tuple[int, ...]
    min_snr_db: tuple[float, ...]
    phy_rate_bps: tuple[float, ...]
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.mcs)
        if n == 0 or len(self.min_snr_db) != n or len(self.phy_rate_bps) != n:
            raise ValueError(
                f"MCS table {self.name!r}: columns must be non-empty and of equal length"
            )
        if any(b <= a for a, b in pairwise(self.phy_rate_bps)):
            raise ValueError(f"MCS table {self.name!r}: PHY rates must increase")
        if any(b < a for a, b in pairwise(self.min_snr_db)):
            raise ValueError(f"MCS table {self.name!r}: minimum SNRs must not decrease")

    @property
    def capacity_bps(self) -> float:
        """The highest PHY rate of the table."""
        return self.phy_rate_bps[-1]

    def mcs_for_snr(self, snr: ArrayLike) -> NDArray[np.int64]:
        """Highest MCS index whose minimum SNR is met (``-1`` where even MCS 0 is not)."""
        table = np.asarray(self.min_snr_db)
        pos = np.searchsorted(table, np.asarray(snr, dtype=float), side="right") - 1
        return np.where(pos >= 0, np.asarray(self.mcs)[np.maximum(pos, 0)], -1)

    def phy_rate_for_snr_bps(self, snr: float) -> float:
        """PHY rate of the highest MCS whose minimum SNR is met (0 where even MCS 0 is not)."""
        pos = int(np.searchsorted(np.asarray(self.min_snr_db), float(snr), side="right")) - 1
        return self.phy_rate_bps[pos] if pos >= 0 else 0.0

    def required_row(self, demand_bps: ArrayLike, n_faps: int) -> NDArray[np.int64]:
        """Row of the lowest MCS with ``demand * N <= rate`` (fair share); ``-1`` beyond
        capacity."""
        need = np.asarray(demand_bps, dtype=float) * n_faps
        rates = np.asarray(self.phy_rate_bps)
        # a relative tolerance of 1e-12 so that a demand of exactly rate / N is served
        pos = np.searchsorted(rates, need * (1.0 - 1e-12), side="left")
        return np.where(pos < len(rates), pos, -1)


VHT_160MHZ_800NS_1SS = McsTable(
    name="vht160",
    mcs=tuple(range(10)),
    min_snr_db=(11.0, 14.0, 18.0, 20.0, 24.0, 27.0, 29.0, 34.0, 38.0, 40.0),
    phy_rate_bps=(58.5e6, 117e6, 175.5e6, 234e6, 351e6, 468e6, 526.5e6, 585e6, 702e6, 780e6),
    source="mcsindex.com / hostap wpa_supplicant/scan.c vht160_table; IEEE 802.11-2016 VHT rates",
)
# The VHT rates do not halve exactly with the width (234 / 484 / 996 / 1992 data subcarriers),
# so the narrower tables carry their own published rates rather than a scaled copy.
VHT_80MHZ_800NS_1SS = McsTable(
    name="vht80",
    mcs=tuple(range(10)),
    min_snr_db=(8.0, 11.0, 15.0, 17.0, 21.0, 24.0, 26.0, 31.0, 35.0, 37.0),
    phy_rate_bps=(29.3e6, 58.5e6, 87.8e6, 117e6, 175.5e6, 234e6, 263.3e6, 292.5e6, 351e6, 390e6),
    source="mcsindex.com (80 MHz, 800 ns GI, 1 SS); IEEE 802.11-2016 VHT rates",
)
VHT_40MHZ_800NS_1SS = McsTable(
    name="vht40",
    mcs=tuple(range(10)),
    min_snr_db=(5.0, 8.0, 12.0, 14.0, 18.0, 21.0, 23.0, 28.0, 32.0, 34.0),
    phy_rate_bps=(13.5e6, 27e6, 40.5e6, 54e6, 81e6, 108e6, 121.5e6, 135e6, 162e6, 180e6),
    source="mcsindex.com (40 MHz, 800 ns GI, 1 SS); IEEE 802.11-2016 VHT rates",
)
VHT_20MHZ_800NS_1SS = McsTable(
    name="vht20",
    mcs=tuple(range(9)),  # MCS 9 is not valid for 1 SS at 20 MHz
    min_snr_db=(2.0, 5.0, 9.0, 11.0, 15.0, 18.0, 20.0, 25.0, 29.0),
    phy_rate_bps=(6.5e6, 13e6, 19.5e6, 26e6, 39e6, 52e6, 58.5e6, 65e6, 78e6),
    source="mcsindex.com (20 MHz, 800 ns GI, 1 SS); IEEE 802.11-2016 VHT rates",
)

MCS_TABLES: dict[str, McsTable] = {
    t.name: t
    for t in (VHT_160MHZ_800NS_1SS, VHT_80MHZ_800NS_1SS, VHT_40MHZ_800NS_1SS, VHT_20MHZ_800NS_1SS)
}


def required_snr_for_demand(
    demand_bps: ArrayLike, n_faps: int, table: McsTable = VHT_160MHZ_800NS_1SS
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Fair-share rule: the SNR and MCS each demand needs; ``nan`` / ``-1`` beyond capacity."""
    row = table.required_row(demand_bps, n_faps)
    snr = np.where(row >= 0, np.asarray(table.min_snr_db)[np.maximum(row, 0)], np.nan)
    mcs = np.where(row >= 0, np.asarray(table.mcs)[np.maximum(row, 0)], -1)
    return snr, mcs


def dispatch_power_dbm(
    tx_power_dbm: float, step_db: float, p_min_dbm: float, p_max_dbm: float
) -> float:
    """The power to send to the radios: ``tx_power_dbm`` rounded up to the radio's step.

    The step grid is anchored at 0 dBm (radios take integer multiples of their step); the result
    is clamped to ``[p_min, p_max]``. A value within 1e-9 dB of a grid point is not rounded up.
    """
    stepped = math.ceil(tx_power_dbm / step_db - 1e-9) * step_db
    return float(min(max(stepped, p_min_dbm), p_max_dbm))
