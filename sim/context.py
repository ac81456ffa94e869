"""What every simulated vehicle shares with its fleet, and nothing more: the clock, the venue's
origin, the signing key, where telemetry goes, the seed of the vehicles' random numbers and the
fleet's counters. Vehicles receive this (:class:`SimContext`) and the fleet state
(:class:`sim.state.FleetState`), never the :class:`sim.fleet.SimFleet` itself.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from fleet.frames import GeoPoint

from .clock import SimClock


@dataclass
class FleetStats:
    steps: int = 0
    late_steps: int = 0
    messages_sent: int = 0


@dataclass
class SimContext:
    clock: SimClock
    origin: GeoPoint
    signing_key: bytes | None = None
    seed: int = 0
    gcs_addresses: list[tuple[str, int]] = field(
        default_factory=list
    )  # telemetry's destinations (own sockets)
    shared_link: bool = False  # True: every vehicle on one link, telemetry to its far ends instead
    stats: FleetStats = field(default_factory=FleetStats)

    def rng_for(self, system_id: int) -> random.Random:
        """One vehicle's random numbers (link faults, EKF origin, GPS glitches), reproducible by
        seed."""
        return random.Random(self.seed * 1000 + system_id)
