"""The simulator's view of every FAP <-> FGW link, with the placement core's own path-loss model.

For FAP i at distance d from the FGW, each direction's SNR is ``P_tx + K - 20 log10(d)`` (paper
eq. 1-8) with the sending end's TX power; the link's SNR is the weaker direction. FAP i is
*served* when that SNR reaches what its demand needs under the fair-share rule (the lowest MCS
with ``T_i * N <= rate``, N = the number of FAPs reporting a demand). :class:`LinkMonitor` keeps the
lowest margin each FAP ever had, so a test can assert that a network was never unserved during a
transition.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgwp_mav.radio import MCS_TABLES, k_db, required_snr_for_demand


@dataclass(frozen=True)
class LinkState:
    fap_id: int
    distance_m: float
    snr_db: float
    required_snr_db: float  # nan: the demand exceeds the channel's capacity
    mcs: int  # the MCS the SNR allows (-1: none)
    served: bool

    @property
    def margin_db(self) -> float:
        return self.snr_db - self.required_snr_db


def link_arrays(
    fgw_pos_m: np.ndarray,
    fgw_tx_dbm: float | np.ndarray,
    fap_pos_m: np.ndarray,
    fap_tx_dbm: np.ndarray,
    demand_bps: np.ndarray,
    *,
    frequency_hz: float = 5.25e9,
    noise_dbm: float = -85.0,
    mcs_table: str = "vht160",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised links: distance, SNR, required SNR, MCS and served, one entry per FAP (the FGW
    position and power may be one per FAP: its serving FGW)."""
    table = MCS_TABLES[mcs_table]
    k = k_db(frequency_hz, noise_dbm)
    d = np.linalg.norm(np.asarray(fap_pos_m, float) - np.asarray(fgw_pos_m, float), axis=1)
    d = np.maximum(d, 1e-3)  # a collision, not a radio question
    path = k - 20.0 * np.log10(d)
    snr = np.minimum(np.asarray(fap_tx_dbm, float), fgw_tx_dbm) + path
    n = int(np.count_nonzero(np.asarray(demand_bps) > 0)) or 1
    req, _ = required_snr_for_demand(demand_bps, n, table)
    mcs = table.mcs_for_snr(snr)
    served = np.where(np.isnan(req), False, snr >= req - 1e-9)
    return d, snr, req, mcs, served


def link_states(
    fgw_pos_m: np.ndarray,
    fgw_tx_dbm: float | np.ndarray,
    fap_ids: list[int],
    fap_pos_m: np.ndarray,
    fap_tx_dbm: np.ndarray,
    demand_bps: np.ndarray,
    **kw: Any,  # link_arrays' keywords
) -> list[LinkState]:
    """Every FAP's link to the FGW (positions in venue metres, powers in dBm, demands in bit/s)."""
    d, snr, req, mcs, served = link_arrays(
        fgw_pos_m, fgw_tx_dbm, fap_pos_m, fap_tx_dbm, demand_bps, **kw
    )
    return [
        LinkState(int(i), float(di), float(s), float(r), int(m), bool(ok))
        for i, di, s, r, m, ok in zip(fap_ids, d, snr, req, mcs, served, strict=True)
    ]


@dataclass
class LinkMonitor:
    """The lowest margin each FAP's link has had since ``reset`` (sampled every sim step)."""

    min_margin_db: dict[int, float] = field(default_factory=dict)
    unserved_samples: dict[int, int] = field(default_factory=dict)
    samples: int = 0
    enabled: bool = True

    def observe_arrays(
        self, ids: np.ndarray, snr: np.ndarray, req: np.ndarray, served: np.ndarray
    ) -> None:
        if not self.enabled or not len(ids):
            return
        self.samples += 1
        margin = np.where(np.isfinite(req), snr - req, -np.inf)
        for i in np.nonzero(margin < self._worst_seen(ids))[0]:
            self.min_margin_db[int(ids[i])] = float(margin[i])
        for i in np.nonzero(~served)[0]:
            k = int(ids[i])
            self.unserved_samples[k] = self.unserved_samples.get(k, 0) + 1

    def _worst_seen(self, ids: np.ndarray) -> np.ndarray:
        get = self.min_margin_db.get
        return np.array([get(int(i), np.inf) for i in ids])

    def reset(self) -> None:
        self.min_margin_db.clear()
        self.unserved_samples.clear()
        self.samples = 0

    @property
    def ever_unserved(self) -> bool:
        return any(self.unserved_samples.values())
