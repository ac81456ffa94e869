"""PX4 and ArduPilot as the simulated vehicles play them: heartbeat fields, mode numbers, default
parameters and the rules that decide a command's answer, as data plus a few small functions.

Rules followed (the autopilots' behaviour as documented in docs/fleet.md, "PX4 and ArduPilot"):

* PX4 accepts OFFBOARD only after more than 1 s of setpoints at more than 2 Hz (otherwise the mode
  change is TEMPORARILY_REJECTED, as PX4's commander answers a denied transition) and leaves it for
  AUTO.LOITER when setpoints stop for ``COM_OF_LOSS_T`` seconds. Integer parameters are sent
  byte-wise in the float field. NAV_TAKEOFF's altitude (param 7) is AMSL.
* ArduPilot Copter: GUIDED (4) position targets persist without a stream; a landed copter moves only
  after NAV_TAKEOFF (altitude above home) in GUIDED, armed. Integer parameters are cast.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise

from pymavlink.dialects.v20 import common as mavlink2

from fleet.modes import ARDUCOPTER_MODES, Flavour, px4_custom_mode
from fleet.params import Encoding, ParamType

PX4_MODES = {
    "MANUAL": px4_custom_mode(1),
    "ALTCTL": px4_custom_mode(2),
    "POSCTL": px4_custom_mode(3),
    "AUTO.READY": px4_custom_mode(4, 1),
    "AUTO.TAKEOFF": px4_custom_mode(4, 2),
    "AUTO.LOITER": px4_custom_mode(4, 3),
    "AUTO.MISSION": px4_custom_mode(4, 4),
    "AUTO.RTL": px4_custom_mode(4, 5),
    "AUTO.LAND": px4_custom_mode(4, 6),
    "OFFBOARD": px4_custom_mode(6),
    "STABILIZED": px4_custom_mode(7),
}
ARDU_MODES = {name: num for num, name in ARDUCOPTER_MODES.items()}


@dataclass(frozen=True)
class FlavourRules:
    flavour: Flavour
    autopilot: int
    encoding: Encoding
    modes: dict[str, int]
    offboard_mode: str
    hold_mode: str
    takeoff_mode: str  # the mode a NAV_TAKEOFF puts the vehicle in
    land_mode: str
    ground_mode: str  # the mode at boot
    needs_setpoint_stream: bool
    takeoff_alt_amsl: bool
    params: dict[str, tuple[float, ParamType]] = field(default_factory=dict)

    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def mode_from_command(self, param1: float, param2: float, param3: float) -> str | None:
        """The mode a MAV_CMD_DO_SET_MODE asks for, or None when it names none we know."""
        if not int(param1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if self.flavour is Flavour.PX4:
            want = px4_custom_mode(int(param2), int(param3) if int(param2) == 4 else 0)
        else:
            want = int(param2)
        for name, cm in self.modes.items():
            if cm == want:
                return name
        return None


PX4_RULES = FlavourRules(
    flavour=Flavour.PX4,
    autopilot=mavlink2.MAV_AUTOPILOT_PX4,
    encoding=Encoding.BYTEWISE,
    modes=PX4_MODES,
    offboard_mode="OFFBOARD",
    hold_mode="AUTO.LOITER",
    takeoff_mode="AUTO.TAKEOFF",
    land_mode="AUTO.LAND",
    ground_mode="AUTO.READY",
    needs_setpoint_stream=True,
    takeoff_alt_amsl=True,
    params={
        "COM_OF_LOSS_T": (1.0, ParamType.REAL32),
        "COM_OBL_RC_ACT": (0, ParamType.INT32),
        "MIS_TAKEOFF_ALT": (2.5, ParamType.REAL32),
        "MPC_XY_VEL_MAX": (12.0, ParamType.REAL32),
        "NAV_DLL_ACT": (0, ParamType.INT32),
        "SYS_AUTOSTART": (4001, ParamType.INT32),
        "GF_ACTION": (2, ParamType.INT32),  # hold
        "GF_MAX_HOR_DIST": (0.0, ParamType.REAL32),  # 0: off
        "GF_MAX_VER_DIST": (0.0, ParamType.REAL32),  # 0: off
        "COM_RC_OVERRIDE": (
            1,
            ParamType.INT32,
        ),  # bit 0 auto modes; bit 1 (offboard) off by default
    },
)

ARDUPILOT_RULES = FlavourRules(
    flavour=Flavour.ARDUPILOT,
    autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
    encoding=Encoding.CAST,
    modes=ARDU_MODES,
    offboard_mode="GUIDED",
    hold_mode="LOITER",
    takeoff_mode="GUIDED",
    land_mode="LAND",
    ground_mode="STABILIZE",
    needs_setpoint_stream=False,
    takeoff_alt_amsl=False,
    params={
        "GUID_TIMEOUT": (3.0, ParamType.REAL32),
        "WPNAV_SPEED": (1000.0, ParamType.REAL32),
        "SYSID_MYGCS": (255, ParamType.INT16),
        "FENCE_ENABLE": (0, ParamType.INT8),
        "FENCE_ACTION": (1, ParamType.INT8),  # RTL or land
        "FENCE_TYPE": (7, ParamType.INT8),  # altitude max | circle | polygon
        "FENCE_ALT_MAX": (100.0, ParamType.REAL32),
        "FENCE_ALT_MIN": (-10.0, ParamType.REAL32),
        "FENCE_RADIUS": (300.0, ParamType.REAL32),
        "FS_GCS_ENABLE": (0, ParamType.INT8),  # off
    },
)

RULES = {Flavour.PX4: PX4_RULES, Flavour.ARDUPILOT: ARDUPILOT_RULES}


def rules_for(flavour: str | Flavour) -> FlavourRules:
    return RULES[Flavour(flavour)]


def px4_offboard_ready(setpoint_times_s: list[float], now_s: float) -> bool:
    """More than 1 s of setpoints at more than 2 Hz: every gap in the last second under 0.5 s,
    the stream older than 1 s, and the last setpoint under 0.5 s old."""
    if (
        not setpoint_times_s
        or now_s - setpoint_times_s[0] <= 1.0
        or now_s - setpoint_times_s[-1] >= 0.5
    ):
        return False
    recent = [t for t in setpoint_times_s if t >= now_s - 1.0]
    if len(recent) < 3:
        return False
    older = [t for t in setpoint_times_s if t < now_s - 1.0]
    pts = ([older[-1]] if older else []) + recent
    return all(b - a < 0.5 for a, b in pairwise(pts))
