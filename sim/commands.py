"""The command server of a simulated vehicle: COMMAND_LONG and COMMAND_INT to the autopilot,
answered with a COMMAND_ACK by the mode rules (:mod:`sim.modes`); commands to the onboard
computer are UNSUPPORTED. AUTOPILOT_VERSION and HOME_POSITION are sent on request.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .endpoint import Endpoint
from .modes import ModeRules
from .state import VehicleState
from .telemetry import Telemetry

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1
ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force, as PX4 and ArduPilot read it


class CommandServer:
    """Commands to one vehicle's autopilot and their acknowledgements."""

    def __init__(
        self, state: VehicleState, endpoint: Endpoint, modes: ModeRules, telemetry: Telemetry
    ):
        self.state = state
        self.endpoint = endpoint
        self.modes = modes
        self.telemetry = telemetry

    def ack(self, comp: int, m: Any, result: int) -> None:
        self.endpoint.emit(
            comp,
            self.endpoint.codecs[comp].command_ack_encode(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            ),
        )

    def handle(self, comp: int, m: Any, is_int: bool) -> None:
        """A COMMAND_LONG (``is_int`` False) or COMMAND_INT for component ``comp``."""
        if comp != AUTOPILOT:
            self.ack(comp, m, mavlink2.MAV_RESULT_UNSUPPORTED)
            return
        c = m.command
        modes = self.modes
        if c == mavlink2.MAV_CMD_DO_SET_MODE:  # from any ground station (any socket, any system id)
            self.state.count(f"set_mode_from_{m.get_srcSystem()}")
            result = modes.set_mode_command(m.param1, m.param2, m.param3)
        elif c == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            # MAVSDK sends unused command params as NaN (its Action.arm() has param2 = NaN); PX4
            # reads that as "not forced" (lroundf(NaN) != 21196) instead of failing on it
            result = modes.arm(
                m.param1 >= 0.5, math.isfinite(m.param2) and int(m.param2) == ARM_FORCE_MAGIC
            )
        elif c == mavlink2.MAV_CMD_NAV_TAKEOFF:
            result = modes.takeoff(m.param7 if not is_int else m.z)
        elif c == mavlink2.MAV_CMD_NAV_LAND:
            result = modes.land()
        elif c == mavlink2.MAV_CMD_DO_REPOSITION and is_int:
            result = modes.reposition(modes.target_from_global(m.frame, m.x, m.y, m.z))
        elif c in (
            mavlink2.MAV_CMD_REQUEST_MESSAGE,
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            want = (
                int(m.param1)
                if c == mavlink2.MAV_CMD_REQUEST_MESSAGE
                else mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            if want == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.ack(AUTOPILOT, m, mavlink2.MAV_RESULT_ACCEPTED)
                self.telemetry.autopilot_version()
                return
            if want == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
                self.ack(AUTOPILOT, m, mavlink2.MAV_RESULT_ACCEPTED)
                self.telemetry.home()
                return
            result = (
                mavlink2.MAV_RESULT_UNSUPPORTED
                if c == mavlink2.MAV_CMD_REQUEST_MESSAGE and want not in (0,)
                else mavlink2.MAV_RESULT_ACCEPTED
            )
        elif c == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = mavlink2.MAV_RESULT_ACCEPTED
        else:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        self.ack(AUTOPILOT, m, result)
