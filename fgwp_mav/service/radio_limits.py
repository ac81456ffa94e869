"""What the configured channel can carry at most, for the plausibility gate on demand reports."""

from __future__ import annotations

from ..radio import MCS_TABLES
from .config import ServiceConfig


def max_demand_mbps(cfg: ServiceConfig) -> float:
    """``max_demand_factor`` x the MCS table's top PHY rate, in Mbit/s: a demand report above it
    cannot be true on this channel and is dropped (and counted) by the registry."""
    return cfg.planner.max_demand_factor * MCS_TABLES[cfg.radio.mcs_table].capacity_bps / 1e6
