"""What a simulated UAV is at boot (:class:`VehicleSpec`), as the fleet and its config build it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fleet.modes import Flavour

from .faults import LinkFaults


@dataclass
class VehicleSpec:
    """What a simulated UAV is at boot (positions in venue ENU metres)."""

    system_id: int
    flavour: Flavour = Flavour.PX4
    role: str = "fap"  # "fgw" or "fap"
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    airborne: bool = True  # hovering at start_enu_m, armed, in hold
    tx_power_dbm: float = 20.0
    tx_power_range_dbm: tuple[float, float] = (0.0, 20.0)
    tx_power_step_db: float = 1.0
    demand: Any = None  # a DemandProfile (FAPs)
    moves: list[tuple[float, tuple[float, float, float]]] = field(
        default_factory=list
    )  # FAP's own targets
    link: LinkFaults = field(default_factory=LinkFaults)
    geofence_min_enu_m: tuple[float, float, float] | None = None
    geofence_max_enu_m: tuple[float, float, float] | None = None
    params: dict[str, float] = field(
        default_factory=dict
    )  # autopilot parameters other than the flavour's defaults
    battery_pct: float = 95.0  # at boot
    battery_drain_pct_per_min: float = 0.5  # while flying
