"""A simulated vehicle's telemetry: HEARTBEAT (autopilot and onboard computer), positions, the
position target, SYS_STATUS with the battery, GPS_RAW_INT, EXTENDED_SYS_STATE, the FAPs' demand
(NAMED_VALUE_FLOAT ``DEM_MBPS``), HOME_POSITION, AUTOPILOT_VERSION and STATUSTEXT. The fleet calls
these at their rates; the injected faults (GPS glitch or loss, a demand spike) show here.
"""

from __future__ import annotations

import logging
import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic
from fleet.params import Encoding

from .context import SimContext
from .endpoint import Endpoint
from .flavours import FlavourRules
from .state import VehicleState

log = logging.getLogger("sim.vehicle")

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1
ONBOARD = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
INT32_MAX = 2**31 - 1
UNKNOWN_U16 = 65535  # heading, eph/epv, velocity, course over ground: not known
SENSORS_PRESENT = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
POSITION_ONLY = (
    mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
BATTERY_WARNINGS = (
    (15.0, mavlink2.MAV_SEVERITY_CRITICAL, "Critical battery level!"),
    (30.0, mavlink2.MAV_SEVERITY_WARNING, "Low battery level!"),
)


class Telemetry:
    """What one vehicle says about itself, message by message."""

    def __init__(
        self, ctx: SimContext, rules: FlavourRules, state: VehicleState, endpoint: Endpoint
    ):
        self.ctx = ctx
        self.rules = rules
        self.state = state
        self.endpoint = endpoint
        self.codecs = endpoint.codecs
        self.emit = endpoint.emit
        self._battery_warned = 100.0
        self._status_s: float | None = None

    def geo(self, enu: np.ndarray) -> GeoPoint:
        return enu_to_geodetic(EnuPoint(*map(float, enu)), self.ctx.origin)

    def boot_ms(self) -> int:
        return self.ctx.clock.boot_ms(self.state.boot_s)

    def heartbeats(self) -> None:
        s = self.state
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0
        )
        state = mavlink2.MAV_STATE_STANDBY if s.landed else mavlink2.MAV_STATE_ACTIVE
        self.emit(
            AUTOPILOT,
            self.codecs[AUTOPILOT].heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR,
                self.rules.autopilot,
                base,
                self.rules.custom_mode(s.mode),
                state,
            ),
        )
        self.emit(
            ONBOARD,
            self.codecs[ONBOARD].heartbeat_encode(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink2.MAV_STATE_ACTIVE,
            ),
        )

    def position(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """GLOBAL_POSITION_INT and LOCAL_POSITION_NED; the fleet converts every vehicle's reported
        position to geodetic at once (vectorised) and passes this one's in."""
        s = self.state
        ap = self.codecs[AUTOPILOT]
        t_ms = self.boot_ms()
        vel = s.velocity_enu
        if s.now < s.gps_nan_until:
            self.emit(
                AUTOPILOT,
                ap.global_position_int_encode(
                    t_ms, INT32_MAX, INT32_MAX, 0, 0, 0, 0, 0, UNKNOWN_U16
                ),
            )
            nan = float("nan")
            self.emit(AUTOPILOT, ap.local_position_ned_encode(t_ms, nan, nan, nan, nan, nan, nan))
            return
        p = s.reported_enu()
        rel = float(p[2] - s.home_enu[2])
        vx, vy, vz = float(vel[0]), float(vel[1]), float(vel[2])
        hdg = (
            int(math.degrees(math.atan2(vx, vy)) % 360 * 100)
            if vx * vx + vy * vy > 0.01
            else UNKNOWN_U16
        )
        self.emit(
            AUTOPILOT,
            ap.global_position_int_encode(
                t_ms,
                int(round(lat_deg * 1e7)),
                int(round(lon_deg * 1e7)),
                int(round(alt_amsl_m * 1000)),
                int(round(rel * 1000)),
                int(vy * 100),
                int(vx * 100),
                int(-vz * 100),
                hdg,
            ),
        )
        loc = (
            p - s.ekf_origin_enu
        )  # the vehicle's own EKF frame (NED): not comparable across vehicles
        self.emit(
            AUTOPILOT,
            ap.local_position_ned_encode(
                t_ms, float(loc[1]), float(loc[0]), float(-loc[2]), vy, vx, -vz
            ),
        )

    def target(self) -> None:
        s = self.state
        tgt = s.current_target()
        if tgt is None:
            return
        g = self.geo(tgt)
        self.emit(
            AUTOPILOT,
            self.codecs[AUTOPILOT].position_target_global_int_encode(
                self.boot_ms(),
                mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                POSITION_ONLY,
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                float(tgt[2] - s.home_enu[2]),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            ),
        )

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the autopilot (logged by the sim too)."""
        log.info("system %d STATUSTEXT %d: %s", self.state.spec.system_id, severity, text)
        self.emit(AUTOPILOT, self.codecs[AUTOPILOT].statustext_encode(severity, text.encode()[:50]))

    def _drain_battery(self) -> None:
        s = self.state
        now = s.now
        if self._status_s is not None and s.armed and not s.landed:
            s.battery_pct = max(
                s.battery_pct - s.spec.battery_drain_pct_per_min * (now - self._status_s) / 60.0,
                0.0,
            )
        self._status_s = now
        for level, sev, text in BATTERY_WARNINGS:
            if s.battery_pct < level <= self._battery_warned:
                self._battery_warned = s.battery_pct
                self.statustext(sev, f"{text} {s.battery_pct:.0f}% remaining")
                break

    def status(self) -> None:
        """SYS_STATUS (sensors, battery), GPS_RAW_INT and EXTENDED_SYS_STATE; the battery drains
        while flying."""
        s = self.state
        ap = self.codecs[AUTOPILOT]
        self._drain_battery()
        gps_ok = s.now >= s.gps_nan_until
        sensors = (
            SENSORS_PRESENT if gps_ok else SENSORS_PRESENT & ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        )
        if s.battery_pct < 15.0:
            sensors &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        mv = int(4 * (3.5 + 0.7 * s.battery_pct / 100.0) * 1000)  # a 4S pack
        self.emit(
            AUTOPILOT,
            ap.sys_status_encode(
                SENSORS_PRESENT,
                SENSORS_PRESENT,
                sensors,
                250,
                mv,
                1200,
                int(round(s.battery_pct)),
                0,
                0,
                0,
                0,
                0,
                0,
            ),
        )
        if gps_ok:
            g = self.geo(s.reported_enu())
            self.emit(
                AUTOPILOT,
                ap.gps_raw_int_encode(
                    self.boot_ms() * 1000,
                    mavlink2.GPS_FIX_TYPE_3D_FIX,
                    int(round(g.lat_deg * 1e7)),
                    int(round(g.lon_deg * 1e7)),
                    int(round(g.alt_amsl_m * 1000)),
                    80,
                    120,
                    0,
                    UNKNOWN_U16,
                    14,
                ),
            )
        else:
            self.emit(
                AUTOPILOT,
                ap.gps_raw_int_encode(
                    self.boot_ms() * 1000,
                    mavlink2.GPS_FIX_TYPE_NO_FIX,
                    0,
                    0,
                    0,
                    UNKNOWN_U16,
                    UNKNOWN_U16,
                    UNKNOWN_U16,
                    UNKNOWN_U16,
                    3,
                ),
            )
        landed_state = (
            mavlink2.MAV_LANDED_STATE_ON_GROUND if s.landed else mavlink2.MAV_LANDED_STATE_IN_AIR
        )
        self.emit(
            AUTOPILOT, ap.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, landed_state)
        )

    def demand_mbps(self) -> float:
        s = self.state
        d = s.spec.demand
        if d is None:
            return 0.0
        v = d.value_mbps(s.now)
        return v * s.spike_factor if s.now < s.spike_until else v

    def demand(self) -> None:
        s = self.state
        d = s.spec.demand
        if d is None:
            return
        value = d.value_mbps(s.now)
        if s.now < s.spike_until:
            value *= s.spike_factor
        s.fleet.demand_mbps[s.idx] = value
        self.emit(
            ONBOARD,
            self.codecs[ONBOARD].named_value_float_encode(
                self.boot_ms(), b"DEM_MBPS", float(value)
            ),
        )

    def home(self) -> None:
        g = self.geo(self.state.home_enu)
        self.emit(
            AUTOPILOT,
            self.codecs[AUTOPILOT].home_position_encode(
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                int(round(g.alt_amsl_m * 1000)),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
            ),
        )

    def autopilot_version(self) -> None:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | (
                mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                if self.rules.encoding is Encoding.BYTEWISE
                else mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            )
        )
        uid = struct.unpack(
            "<Q", struct.pack("<Q", 0x5A1E000000000000 + self.state.spec.system_id)
        )[0]
        self.emit(
            AUTOPILOT,
            self.codecs[AUTOPILOT].autopilot_version_encode(
                caps, 0x010E0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid
            ),
        )
