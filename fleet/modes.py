"""Autopilot flavours and flight modes, as data: PX4 custom modes and ArduPilot Copter modes.

PX4 packs its mode in HEARTBEAT.custom_mode as ``main << 16 | sub << 24``; ArduPilot's custom_mode
is the Copter mode number. Both set MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in base_mode; armed is
MAV_MODE_FLAG_SAFETY_ARMED.

The MAVLink constants come from pymavlink's common dialect (the names below are those enums,
kept here for the modules that read modes); ArduCopter's mode numbers from its ardupilotmega
dialect (``COPTER_MODE``). PX4's custom modes are in no pymavlink dialect: they are data here
(PX4's ``px4_custom_mode.h``).
"""

from __future__ import annotations

from enum import StrEnum

from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

MAV_AUTOPILOT_GENERIC = mavlink2.MAV_AUTOPILOT_GENERIC
MAV_AUTOPILOT_ARDUPILOTMEGA = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID
MAV_AUTOPILOT_PX4 = mavlink2.MAV_AUTOPILOT_PX4

MAV_TYPE_GCS = mavlink2.MAV_TYPE_GCS
MAV_TYPE_ONBOARD_CONTROLLER = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED

MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


class Flavour(StrEnum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"


def flavour_of(autopilot: int) -> Flavour:
    if autopilot == MAV_AUTOPILOT_PX4:
        return Flavour.PX4
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Flavour.ARDUPILOT
    return Flavour.OTHER


PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER = 3

ARDUCOPTER_MODES = {
    num: e.name.removeprefix("COPTER_MODE_")
    for num, e in ardupilotmega.enums["COPTER_MODE"].items()
    if not e.name.endswith("_ENUM_END")
}  # 0: STABILIZE, 4: GUIDED, 5: LOITER, 17: BRAKE, ...
ARDU_GUIDED = ardupilotmega.COPTER_MODE_GUIDED
ARDU_LOITER = ardupilotmega.COPTER_MODE_LOITER
ARDU_BRAKE = ardupilotmega.COPTER_MODE_BRAKE


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def decode_mode(flavour: Flavour, base_mode: int, custom_mode: int) -> str:
    """A readable mode name: ``OFFBOARD``, ``AUTO.LOITER``, ``GUIDED``, or ``CUSTOM(n)``."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"BASE({base_mode})"
    if flavour is Flavour.PX4:
        main, sub = px4_main_sub(custom_mode)
        name = PX4_MAIN_MODES.get(main, f"MAIN{main}")
        if main == PX4_MAIN_AUTO:
            name += "." + PX4_AUTO_SUB_MODES.get(sub, f"SUB{sub}")
        return name
    if flavour is Flavour.ARDUPILOT:
        return ARDUCOPTER_MODES.get(custom_mode, f"MODE{custom_mode}")
    return f"CUSTOM({custom_mode})"


def is_offboard(flavour: Flavour, base_mode: int, custom_mode: int) -> bool:
    """Does the heartbeat say the vehicle follows external position setpoints?"""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return False
    if flavour is Flavour.PX4:
        return px4_main_sub(custom_mode)[0] == PX4_MAIN_OFFBOARD
    if flavour is Flavour.ARDUPILOT:
        return custom_mode == ARDU_GUIDED
    return False


def is_hold(flavour: Flavour, base_mode: int, custom_mode: int) -> bool:
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return False
    if flavour is Flavour.PX4:
        return px4_main_sub(custom_mode) == (PX4_MAIN_AUTO, PX4_SUB_LOITER)
    if flavour is Flavour.ARDUPILOT:
        return custom_mode in (ARDU_LOITER, ARDU_BRAKE)
    return False


def set_mode_params(flavour: Flavour, mode: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE params 1-3 for ``mode`` ("offboard" or "hold") of a flavour."""
    if flavour is Flavour.PX4:
        if mode == "offboard":
            return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0)
        if mode == "hold":
            return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO, PX4_SUB_LOITER)
    elif flavour is Flavour.ARDUPILOT:
        if mode == "offboard":
            return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDU_GUIDED, 0)
        if mode == "hold":
            return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDU_LOITER, 0)
    raise ValueError(f"no {mode!r} mode known for flavour {flavour}")
