"""The simulated fleet's state: one struct of arrays for the whole fleet (:class:`FleetState`:
what physics, the radio model and the time rules read vectorised) and each vehicle's row of it
plus the protocol state only that vehicle has (:class:`VehicleState`: mode, targets, setpoint
times, injected faults, battery).

Modes stay names of the flavour (``"AUTO.LOITER"``, ``"GUIDED"``): a pilot or a fence action may
put a vehicle in a mode its flavour has no number for (``"BRAKE"`` on PX4), as before.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from fleet.modes import Flavour

from .flavours import FlavourRules
from .spec import VehicleSpec


class FleetState:
    """Every vehicle's physical state, one row per vehicle (the fleet's index)."""

    def __init__(self, specs: Sequence[VehicleSpec], now_s: float):
        n = len(specs)
        self.now_s = now_s  # the fleet's clock, read once per loop turn
        self.pos = np.array([s.start_enu_m for s in specs], dtype=float).reshape(n, 3)
        self.vel = np.zeros((n, 3))
        self.target = self.pos.copy()
        self.active = np.zeros(n, dtype=bool)
        self.armed = np.zeros(n, dtype=bool)
        self.landed = np.zeros(n, dtype=bool)
        self.crashed_until = np.full(n, -np.inf)
        self.txpwr = np.zeros(n)
        self.demand_mbps = np.array(
            [s.demand.value_mbps(0.0) if s.demand is not None else 0.0 for s in specs], float
        )
        self.has_demand = np.array([s.demand is not None for s in specs], dtype=bool)
        self.is_fap = np.array([s.role == "fap" for s in specs], dtype=bool)
        self.watch: set[int] = set()  # vehicles whose rules depend on time


class VehicleState:
    """One vehicle's row of the :class:`FleetState` and its own protocol state."""

    def __init__(self, fleet: FleetState, index: int, spec: VehicleSpec, rules: FlavourRules):
        self.fleet = fleet
        self.idx = index
        self.spec = spec
        self.rules = rules
        self.counters: dict[str, int] = {}
        self.home_enu = np.array([spec.start_enu_m[0], spec.start_enu_m[1], 0.0])
        self.battery_pct = float(spec.battery_pct)
        self._mode = ""
        self.takeoff_target: np.ndarray | None = None
        self.armed_at_s = -math.inf

    def reset(self, airborne: bool, ekf_origin_enu: np.ndarray, boot_s: float) -> None:
        """The state at boot (first boot, or after a reboot): armed in hold when ``airborne``."""
        self.ekf_origin_enu = ekf_origin_enu
        self.armed = airborne
        self.landed = not airborne
        self.mode = self.rules.hold_mode if airborne else self.rules.ground_mode
        self.setpoint_times: deque[float] = deque(maxlen=64)
        self.last_setpoint_s = -math.inf
        self.offboard_target: np.ndarray | None = None
        self.guided_target: np.ndarray | None = None
        self.own_target: np.ndarray | None = None  # a FAP's own placement algorithm
        self.crashed_until = -math.inf
        self.gps_jump_until, self.gps_jump = -math.inf, np.zeros(3)
        self.gps_nan_until = -math.inf
        self.spike_until, self.spike_factor = -math.inf, 1.0
        self.offboard_lost = 0
        self.boot_s = boot_s

    def count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    # --- the row in the fleet's arrays ---
    @property
    def armed(self) -> bool:
        return bool(self.fleet.armed[self.idx])

    @armed.setter
    def armed(self, v: bool) -> None:
        self.fleet.armed[self.idx] = v

    @property
    def landed(self) -> bool:
        return bool(self.fleet.landed[self.idx])

    @landed.setter
    def landed(self, v: bool) -> None:
        self.fleet.landed[self.idx] = v

    @property
    def crashed_until(self) -> float:
        return float(self.fleet.crashed_until[self.idx])

    @crashed_until.setter
    def crashed_until(self, t: float) -> None:
        self.fleet.crashed_until[self.idx] = t

    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, m: str) -> None:
        """Modes with rules in time (offboard loss, takeoff and landing) put the vehicle on the
        fleet's watch list; others take it off (unless a FAP still has scripted moves)."""
        self._mode = m
        r = self.rules
        timed = (
            m == r.land_mode
            or (r.flavour is Flavour.PX4 and m in ("OFFBOARD", r.takeoff_mode))
            or bool(self.spec.moves)
        )
        if timed:
            self.fleet.watch.add(self.idx)
        else:
            self.fleet.watch.discard(self.idx)

    @property
    def now(self) -> float:
        return self.fleet.now_s

    @property
    def position_enu(self) -> np.ndarray:
        return self.fleet.pos[self.idx]

    @property
    def velocity_enu(self) -> np.ndarray:
        return self.fleet.vel[self.idx]

    @property
    def alive(self) -> bool:
        return self.fleet.now_s >= self.fleet.crashed_until[self.idx]

    def set_target(self, enu: np.ndarray | None) -> None:
        """Where the motion model flies this vehicle (None: stay)."""
        self.fleet.target[self.idx] = self.position_enu if enu is None else enu

    def hold_here(self) -> None:
        self.set_target(self.position_enu.copy())

    def reported_enu(self) -> np.ndarray:
        """Where the GPS says the vehicle is (a glitch may move it)."""
        p = self.position_enu
        return p + self.gps_jump if self.now < self.gps_jump_until else p

    def current_target(self) -> np.ndarray | None:
        if self.own_target is not None:
            return self.own_target
        if self.mode == "OFFBOARD":
            return self.offboard_target
        if self.mode == "GUIDED":
            return self.guided_target
        return None
