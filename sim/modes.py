"""The mode rules of a simulated vehicle, by its flavour (:mod:`sim.flavours` holds the data):
mode changes (from a command, the pilot or the fence), arming, takeoff and landing, position
setpoints (PX4's OFFBOARD stream, ArduPilot's GUIDED targets), and the rules in time (PX4's
offboard loss, the end of a takeoff or a landing, a FAP's scripted moves).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet.frames import GeoPoint, geodetic_to_enu
from fleet.modes import Flavour

from .flavours import FlavourRules, px4_offboard_ready
from .params import ParamServer
from .state import VehicleState

log = logging.getLogger("sim.vehicle")

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink2.MAV_RESULT_DENIED
RETURN_MODES = ("AUTO.RTL", "RTL")
POSITION_IGNORED = (
    mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE
)


class ModeRules:
    """What one vehicle does when asked to change mode, arm, take off, land or go somewhere."""

    def __init__(
        self, rules: FlavourRules, state: VehicleState, params: ParamServer, origin: GeoPoint
    ):
        self.rules = rules
        self.state = state
        self.params = params
        self.origin = origin

    # --- geodesy and the autopilot's own geofence (the spec's box) ---
    def home_amsl_m(self) -> float:
        return self.origin.alt_amsl_m + float(self.state.home_enu[2])

    def target_from_global(
        self, frame: int, lat_int: int, lon_int: int, alt: float
    ) -> np.ndarray | None:
        """A global position target in venue ENU, or None (counted) when it is unusable or fenced
        off."""
        if frame == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            alt_amsl = alt + self.home_amsl_m()
        elif frame == mavlink2.MAV_FRAME_GLOBAL_INT:
            alt_amsl = alt
        else:
            self.state.count("target_frame_unsupported")
            return None
        if (
            not all(math.isfinite(v) for v in (alt_amsl,))
            or abs(lat_int) > 90e7
            or abs(lon_int) > 180e7
        ):
            self.state.count("target_invalid")
            return None
        e = geodetic_to_enu(GeoPoint(lat_int * 1e-7, lon_int * 1e-7, alt_amsl), self.origin)
        return self.fenced(np.array([e.east_m, e.north_m, e.up_m]))

    def fenced(self, enu: np.ndarray) -> np.ndarray | None:
        spec = self.state.spec
        lo, hi = spec.geofence_min_enu_m, spec.geofence_max_enu_m
        if (
            lo is not None
            and hi is not None
            and ((enu < np.array(lo)).any() or (enu > np.array(hi)).any())
        ):
            self.state.count("geofence_refused")
            return None
        return enu

    # --- modes ---
    def request_mode(self, mode: str) -> int:
        """Change to ``mode`` if the flavour's rules allow it now; a MAV_RESULT."""
        r, s = self.rules, self.state
        if mode == r.offboard_mode and r.flavour is Flavour.PX4:
            if not px4_offboard_ready(list(s.setpoint_times), s.now):
                s.count("offboard_rejected")
                return TEMPORARILY_REJECTED
            s.mode = mode
            s.set_target(s.offboard_target)
            return ACCEPTED
        if mode == r.offboard_mode:  # ArduPilot GUIDED: hold until a target comes
            s.mode = mode
            if s.guided_target is None:
                s.hold_here()
            return ACCEPTED
        if mode in (r.hold_mode, "BRAKE", "POSCTL", "POSHOLD", "ALT_HOLD"):
            s.mode = mode
            s.hold_here()
            return ACCEPTED
        if mode == r.land_mode:
            return self.land()
        if mode in RETURN_MODES:
            s.mode = mode
            s.set_target(np.array([s.home_enu[0], s.home_enu[1], max(s.position_enu[2], 10.0)]))
            return ACCEPTED
        if mode in ("STABILIZE", "MANUAL", "STABILIZED", "ACRO", "AUTO.READY"):
            if not s.landed:
                return DENIED  # no pilot here: not in the air
            s.mode = mode
            return ACCEPTED
        return DENIED

    def set_mode_command(self, p1: float, p2: float, p3: float) -> int:
        """MAV_CMD_DO_SET_MODE's answer."""
        mode = self.rules.mode_from_command(p1, p2, p3)
        if mode is None:
            return DENIED
        return self.request_mode(mode)

    def pilot_take_over(
        self, mode: str, waypoint_enu_m: tuple[float, float, float] | None = None
    ) -> int:
        """The pilot switches the mode (as from the RC: the flavour's rules still apply, e.g. PX4
        refuses OFFBOARD without a live setpoint stream), then flies to ``waypoint_enu_m``."""
        s = self.state
        s.count("pilot_mode_changes")
        result = self.request_mode(mode)
        log.info(
            "system %d: pilot switched to %s (%s)",
            s.spec.system_id,
            mode,
            "accepted" if result == ACCEPTED else f"refused {result}",
        )
        if (
            result == ACCEPTED
            and waypoint_enu_m is not None
            and s.mode == mode
            and mode not in (self.rules.land_mode, *RETURN_MODES)
        ):
            s.set_target(np.asarray(waypoint_enu_m, float))
        return result

    # --- arming, takeoff, landing, reposition ---
    def arm(self, arm: bool, force: bool) -> int:
        s = self.state
        if arm:
            if s.armed:
                return ACCEPTED
            if (
                self.rules.flavour is Flavour.PX4
                and s.mode == "OFFBOARD"
                and s.offboard_target is None
            ):
                return DENIED
            s.armed = True
            s.armed_at_s = s.now
            return ACCEPTED
        if not s.landed and not force:
            return DENIED  # no disarming in the air
        s.armed = False
        return ACCEPTED

    def takeoff(self, alt: float) -> int:
        s, r = self.state, self.rules
        if not s.armed:
            return DENIED
        if r.flavour is Flavour.ARDUPILOT and s.mode != "GUIDED":
            return DENIED
        if not math.isfinite(alt):
            alt_rel = self.params.value("MIS_TAKEOFF_ALT", 2.5)
        elif r.takeoff_alt_amsl:
            alt_rel = alt - self.home_amsl_m()
        else:
            alt_rel = alt
        if alt_rel <= 0.0:
            return DENIED
        p = s.position_enu
        s.landed = False
        s.mode = r.takeoff_mode
        s.takeoff_target = np.array([p[0], p[1], s.home_enu[2] + alt_rel])
        s.set_target(s.takeoff_target)
        return ACCEPTED

    def land(self) -> int:
        s = self.state
        if s.landed:
            return ACCEPTED
        p = s.position_enu
        s.mode = self.rules.land_mode
        s.set_target(np.array([p[0], p[1], s.home_enu[2]]))
        return ACCEPTED

    def reposition(self, target_enu: np.ndarray | None) -> int:
        """MAV_CMD_DO_REPOSITION to an already converted target (None: refused)."""
        s, r = self.state, self.rules
        if target_enu is None or s.landed:
            return DENIED
        s.guided_target = target_enu
        s.mode = r.offboard_mode if r.flavour is Flavour.ARDUPILOT else r.hold_mode
        s.set_target(target_enu)
        return ACCEPTED

    # --- setpoints ---
    def position_target(self, m: Any) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT or SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED frame, in
        the vehicle's own EKF frame); only position targets are followed."""
        if m.type_mask & POSITION_IGNORED:
            return  # not a position target
        if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT":
            self.setpoint(self.target_from_global(m.coordinate_frame, m.lat_int, m.lon_int, m.alt))
            return
        if m.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            return
        if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
            self.state.count("target_invalid")
            return
        enu = self.state.ekf_origin_enu + np.array([m.y, m.x, -m.z])
        self.setpoint(self.fenced(enu))

    def setpoint(self, enu: np.ndarray | None) -> None:
        """A position setpoint (SET_POSITION_TARGET_*), already converted and fence-checked."""
        if enu is None:
            return
        s = self.state
        now = s.now
        s.setpoint_times.append(now)
        s.last_setpoint_s = now
        if self.rules.flavour is Flavour.PX4:
            s.offboard_target = enu
            if s.mode == "OFFBOARD":
                s.set_target(enu)
        else:
            if s.mode == "GUIDED" and not s.landed:
                s.guided_target = enu
                s.set_target(enu)
            else:
                s.count("target_ignored")  # ArduPilot: GUIDED and airborne first

    # --- time ---
    def update(self, now: float) -> None:
        """Mode rules that depend on time (called by the fleet a few times per second)."""
        r, s = self.rules, self.state
        moves = s.spec.moves
        if s.spec.role == "fap" and moves:
            while moves and moves[0][0] <= now:
                _, tgt = moves.pop(0)
                s.own_target = np.asarray(tgt, float)
                s.set_target(s.own_target)
            if not moves:
                s.mode = s.mode  # re-evaluate the watch list
        if r.flavour is Flavour.PX4 and s.mode == "OFFBOARD" and s.own_target is None:
            loss_t = float(
                self.params.params[mavlink2.MAV_COMP_ID_AUTOPILOT1]["COM_OF_LOSS_T"].value
            )
            if now - s.last_setpoint_s > loss_t:
                s.mode = r.hold_mode  # COM_OBL_RC_ACT default: position / hold
                s.offboard_lost += 1
                s.hold_here()
        pos = s.position_enu
        if (
            s.mode == r.takeoff_mode
            and r.flavour is Flavour.PX4
            and s.takeoff_target is not None
            and abs(pos[2] - s.takeoff_target[2]) < 0.05
        ):
            s.mode = r.hold_mode
        if s.mode == r.land_mode and pos[2] <= s.home_enu[2] + 0.05:
            s.landed = True
            s.armed = False
            s.mode = r.ground_mode
