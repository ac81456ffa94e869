"""One simulated UAV: a MAVLink 2 system on a transport of its own (or a port of a shared link),
with an autopilot (component 1) and an onboard computer (component 191), playing PX4 or ArduPilot.

It sends its telemetry to the GCS address (as SITL does) and to everyone who has addressed it,
and answers parameter, command, setpoint and fence traffic by the rules of its flavour. Split by
MAVLink micro-service, as :mod:`fleet` is:

* :mod:`sim.endpoint`: codecs, signing, the transport, link faults, where telemetry goes;
* :mod:`sim.params`: the parameter server; :mod:`sim.commands`: the command server;
* :mod:`sim.modes`: the mode rules (by :mod:`sim.flavours`), setpoints and the rules in time;
* :mod:`sim.telemetry`: the streams; :mod:`sim.mission`: the fence server and its enforcement;
* :mod:`sim.state`: the fleet's arrays and this vehicle's row of them.

This class routes the messages to those servers and gives the tests and the fleet one handle per
vehicle. Motion is integrated by the fleet (:mod:`sim.motion`, vectorised); the vehicle decides
where to go (its target row in the fleet state). It receives a :class:`sim.context.SimContext`
and the :class:`sim.state.FleetState`, never the fleet.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet.frames import GeoPoint

from .commands import CommandServer
from .context import SimContext
from .endpoint import Endpoint
from .flavours import FlavourRules, rules_for
from .mission import SimFence
from .modes import ModeRules
from .params import TXPWR, ParamServer, SimParam
from .spec import VehicleSpec
from .state import FleetState, VehicleState
from .telemetry import Telemetry

log = logging.getLogger("sim.vehicle")

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1

__all__ = ["TXPWR", "SimParam", "SimVehicle", "VehicleSpec"]


def _state_attr(name: str) -> property:
    """An attribute of the vehicle's :class:`VehicleState`, read and written through the vehicle."""
    return property(
        lambda self: getattr(self.state, name),
        lambda self, v: setattr(self.state, name, v),
        doc=f"The vehicle state's ``{name}``.",
    )


class SimVehicle:
    """A simulated UAV. Created and driven by :class:`sim.fleet.SimFleet`."""

    def __init__(self, spec: VehicleSpec, ctx: SimContext, fleet_state: FleetState, index: int):
        self.spec = spec
        self.ctx = ctx
        self.fleet_state = fleet_state
        self.idx = index
        self.sysid = spec.system_id
        self.rules: FlavourRules = rules_for(spec.flavour)
        self.rng = ctx.rng_for(spec.system_id)
        self.state = VehicleState(fleet_state, index, spec, self.rules)
        self.endpoint = Endpoint(ctx, self.state, self.sysid, self.rng, spec.link, self._handle)
        self.param_server = ParamServer(self.rules, self.state, self.endpoint)
        self.modes = ModeRules(self.rules, self.state, self.param_server, ctx.origin)
        self.telemetry = Telemetry(ctx, self.rules, self.state, self.endpoint)
        self.commands = CommandServer(self.state, self.endpoint, self.modes, self.telemetry)
        self.fence = SimFence(
            ctx, self.state, self.param_server, self.endpoint, self.telemetry, self.modes
        )
        self._boot(spec.airborne)

    def _boot(self, airborne: bool) -> None:
        """Default parameters, a new EKF origin, armed in hold when ``airborne``, no targets."""
        self.param_server.reset()
        r = self.rng
        ekf = np.array([r.uniform(-50, 50), r.uniform(-50, 50), r.uniform(-2, 2)])
        self.state.reset(airborne, ekf, self.ctx.clock.now())

    # --- the state, as the fleet, the runner and the tests read it ---
    armed = _state_attr("armed")
    landed = _state_attr("landed")
    mode = _state_attr("mode")
    crashed_until = _state_attr("crashed_until")
    counters = _state_attr("counters")
    home_enu = _state_attr("home_enu")
    boot_s = _state_attr("boot_s")
    battery_pct = _state_attr("battery_pct")
    ekf_origin_enu = _state_attr("ekf_origin_enu")
    setpoint_times = _state_attr("setpoint_times")
    last_setpoint_s = _state_attr("last_setpoint_s")
    offboard_target = _state_attr("offboard_target")
    guided_target = _state_attr("guided_target")
    own_target = _state_attr("own_target")
    gps_jump = _state_attr("gps_jump")
    gps_jump_until = _state_attr("gps_jump_until")
    gps_nan_until = _state_attr("gps_nan_until")
    spike_factor = _state_attr("spike_factor")
    spike_until = _state_attr("spike_until")
    offboard_lost = _state_attr("offboard_lost")

    @property
    def fleet(self) -> FleetState:
        """The fleet's state arrays (``v.fleet.vel[v.idx]``)."""
        return self.fleet_state

    @property
    def params(self) -> dict[int, dict[str, SimParam]]:
        return self.param_server.params

    @property
    def now(self) -> float:
        return self.fleet_state.now_s  # the fleet's clock, read once per loop turn

    @property
    def position_enu(self) -> np.ndarray:
        return self.fleet_state.pos[self.idx]

    @property
    def tx_power_dbm(self) -> float:
        return self.param_server.tx_power_dbm

    @property
    def alive(self) -> bool:
        fs = self.fleet_state
        return fs.now_s >= fs.crashed_until[self.idx]

    def set_target(self, enu: np.ndarray | None) -> None:
        """Where the motion model flies this vehicle (None: stay)."""
        self.state.set_target(enu)

    def hold_here(self) -> None:
        self.state.hold_here()

    def reported_enu(self) -> np.ndarray:
        """Where the GPS says the vehicle is (a glitch may move it)."""
        return self.state.reported_enu()

    def current_target(self) -> np.ndarray | None:
        return self.state.current_target()

    def geo(self, enu: np.ndarray) -> GeoPoint:
        return self.telemetry.geo(enu)

    def home_amsl_m(self) -> float:
        return self.modes.home_amsl_m()

    # --- the link ---
    async def attach(self, transport: Any) -> None:
        """Start speaking over ``transport`` (its own UDP socket, or a port on a shared link)."""
        await self.endpoint.attach(transport)

    def detach(self) -> None:
        self.endpoint.detach()

    @property
    def transport(self) -> Any:
        return self.endpoint.transport

    @property
    def address(self) -> tuple[str, int]:
        return self.endpoint.address

    @property
    def codecs(self) -> dict[int, Any]:
        return self.endpoint.codecs

    @property
    def peers(self) -> dict[tuple[str, int], float]:
        return self.endpoint.peers

    @property
    def pipe_in(self) -> Any:
        return self.endpoint.pipe_in

    @property
    def pipe_out(self) -> Any:
        return self.endpoint.pipe_out

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.endpoint.datagram_received(data, addr)

    def emit(self, compid: int, msg: Any) -> None:
        self.endpoint.emit(compid, msg)

    # --- messages in: routed to the micro-services ---
    def _for_me(self, m: Any) -> int | None:
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.sysid):
            return None
        tc = getattr(m, "target_component", 0)
        if tc in (0, AUTOPILOT):
            return AUTOPILOT
        return tc if tc in self.endpoint.codecs else None

    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "HEARTBEAT":
            return
        comp = self._for_me(m)
        if comp is None:
            return
        if t.startswith("MISSION_") and comp == AUTOPILOT and self.fence.handle(m):
            return
        if t.startswith("PARAM_") and self.param_server.handle(comp, m):
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.handle(comp, m, t == "COMMAND_INT")
        elif (
            t in ("SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED")
            and comp == AUTOPILOT
        ):
            self.modes.position_target(m)

    # --- mode rules ---
    def request_mode(self, mode: str) -> int:
        return self.modes.request_mode(mode)

    def pilot_take_over(
        self, mode: str, waypoint_enu_m: tuple[float, float, float] | None = None
    ) -> int:
        """The pilot switches the mode (as from the RC: the flavour's rules still apply, e.g. PX4
        refuses OFFBOARD without a live setpoint stream), then flies to ``waypoint_enu_m``."""
        return self.modes.pilot_take_over(mode, waypoint_enu_m)

    def update(self, now: float) -> None:
        """Mode rules that depend on time (called by the fleet a few times per second)."""
        self.modes.update(now)

    # --- telemetry (the fleet calls these at their rates) ---
    def send_heartbeats(self) -> None:
        self.telemetry.heartbeats()

    def send_position(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        self.telemetry.position(lat_deg, lon_deg, alt_amsl_m)

    def send_target(self) -> None:
        self.telemetry.target()

    def send_status(self) -> None:
        """SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE, then the fence check and FENCE_STATUS."""
        self.telemetry.status()
        self.fence.check()
        self.fence.send_status()

    def send_demand(self) -> None:
        self.telemetry.demand()

    def send_home(self) -> None:
        self.telemetry.home()

    def demand_mbps(self) -> float:
        return self.telemetry.demand_mbps()

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the autopilot (logged by the sim too)."""
        self.telemetry.statustext(severity, text)

    # --- faults ---
    def crash(self, until_s: float) -> None:
        self.state.crashed_until = until_s

    def reboot(self, down_s: float) -> None:
        """Silent for ``down_s``, then back with default parameters and a new EKF origin."""
        s = self.state
        airborne = not s.landed
        self._boot(airborne)
        s.crashed_until = s.now + down_s  # after the reset, which clears it
        s.armed, s.landed = airborne, not airborne
        s.mode = self.rules.hold_mode if airborne else self.rules.ground_mode
        s.hold_here()
        s.boot_s = s.now + down_s
