"""One simulated UAV: a MAVLink 2 system on its own UDP socket, with an autopilot (component 1)
and an onboard computer (component 191), playing PX4 or ArduPilot.

It sends its telemetry to the GCS address (as SITL does) and to everyone who has addressed it,
and answers parameter, command and setpoint traffic by the rules of its flavour
(:mod:`sim.flavours`). Motion is integrated by the fleet (:mod:`sim.motion`, vectorised); the
vehicle decides where to go (its target row in the fleet's arrays).
"""

from __future__ import annotations

import logging
import math
import os
import random
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from fleet.codec import pack as fast_pack  # noqa: E402
from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic, geodetic_to_enu  # noqa: E402
from fleet.modes import MAV_COMP_ID_ONBOARD_COMPUTER, Flavour  # noqa: E402
from fleet.params import Encoding, ParamType, decode_value, encode_value  # noqa: E402

from .faults import FaultyPipe, LinkFaults  # noqa: E402
from .flavours import FlavourRules, px4_offboard_ready, rules_for  # noqa: E402
from .mission import SimFence  # noqa: E402

if TYPE_CHECKING:
    from .fleet import SimFleet

log = logging.getLogger("sim.vehicle")

MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 3, 4
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
MAV_TYPE_QUADROTOR, MAV_TYPE_ONBOARD_CONTROLLER = 2, 18
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED = 1, 128
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 1 << 13
MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT = 1 << 8
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 1 << 0
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST = 1 << 12
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 1 << 3
INT32_MAX = 2**31 - 1
SENSORS_PRESENT = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY)
TXPWR = "WIFI_TXPWR"

CMD_NAV_LAND, CMD_NAV_TAKEOFF, CMD_DO_SET_MODE, CMD_DO_REPOSITION = 21, 22, 176, 192
CMD_ARM_DISARM, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 400, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_ID_AUTOPILOT_VERSION, MSG_ID_HOME_POSITION = 148, 242


class _Sink:
    def write(self, b: bytes) -> None:
        pass


@dataclass
class SimParam:
    value: float | int
    ptype: ParamType
    default: float | int
    low: float | None = None
    high: float | None = None
    step: float | None = None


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
    moves: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)  # FAP's own targets
    link: LinkFaults = field(default_factory=LinkFaults)
    geofence_min_enu_m: tuple[float, float, float] | None = None
    geofence_max_enu_m: tuple[float, float, float] | None = None
    params: dict[str, float] = field(default_factory=dict)  # autopilot parameters other than the flavour's defaults
    battery_pct: float = 95.0  # at boot
    battery_drain_pct_per_min: float = 0.5  # while flying


class SimVehicle:
    """A simulated UAV. Created and driven by :class:`sim.fleet.SimFleet`."""

    def __init__(self, spec: VehicleSpec, fleet: "SimFleet", index: int):
        self.spec = spec
        self.fleet = fleet
        self.idx = index
        self.sysid = spec.system_id
        self.rules: FlavourRules = rules_for(spec.flavour)
        self.rng = random.Random(fleet.seed * 1000 + spec.system_id)
        self.codecs = {c: mavlink2.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=c)
                       for c in (1, MAV_COMP_ID_ONBOARD_COMPUTER)}
        self.rx = mavlink2.MAVLink(_Sink())
        self.rx.robust_parsing = True
        if fleet.signing_key is not None:
            for c in self.codecs.values():
                c.signing.secret_key = fleet.signing_key
                c.signing.sign_outgoing = True
        self.transport: Any = None
        self.peers: dict[tuple[str, int], float] = {}
        self.pipe_out = FaultyPipe(spec.link, self.rng, lambda: fleet.clock.speed)
        self.pipe_in = FaultyPipe(spec.link, self.rng, lambda: fleet.clock.speed)
        self.counters: dict[str, int] = {}
        self._dests: list[tuple[str, int]] = []
        self._dests_until = -math.inf
        self.home_enu = np.array([spec.start_enu_m[0], spec.start_enu_m[1], 0.0])
        self.boot_s = fleet.clock.now()
        self.fence = SimFence(self)  # kept across reboots, as the autopilots keep it in storage
        self.battery_pct = float(spec.battery_pct)
        self._battery_warned = 100.0
        self._status_s: float | None = None
        self._reset_state()

    # --- state ---
    def _reset_state(self) -> None:
        now = self.fleet.clock.now()
        self.params = self._default_params()
        self.fleet.txpwr[self.idx] = self.tx_power_dbm
        self.ekf_origin_enu = np.array([self.rng.uniform(-50, 50), self.rng.uniform(-50, 50), self.rng.uniform(-2, 2)])
        airborne = self.spec.airborne if not hasattr(self, "_mode") else not self.landed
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
        self.boot_s = now

    def _default_params(self) -> dict[int, dict[str, SimParam]]:
        ap = {name: SimParam(v, t, v) for name, (v, t) in self.rules.params.items()}
        for name, value in self.spec.params.items():
            if name not in ap:
                raise ValueError(f"system {self.sysid}: parameter {name!r} is not one the simulated "
                                 f"{self.rules.flavour.value} vehicle has")
            ap[name].value = int(value) if ap[name].ptype is not ParamType.REAL32 else float(value)
        lo, hi = self.spec.tx_power_range_dbm
        cc = {TXPWR: SimParam(float(self.spec.tx_power_dbm), ParamType.REAL32, float(self.spec.tx_power_dbm),
                              lo, hi, self.spec.tx_power_step_db)}
        return {1: ap, MAV_COMP_ID_ONBOARD_COMPUTER: cc}

    # --- state the fleet keeps in arrays (vectorised physics, link model and rules) ---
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
        timed = (m == r.land_mode or (r.flavour is Flavour.PX4 and m in ("OFFBOARD", r.takeoff_mode))
                 or bool(self.spec.moves))
        if timed:
            self.fleet.watch.add(self.idx)
        else:
            self.fleet.watch.discard(self.idx)

    @property
    def now(self) -> float:
        return self.fleet.now_s  # the fleet's clock, read once per loop turn

    @property
    def position_enu(self) -> np.ndarray:
        return self.fleet.pos[self.idx]

    @property
    def tx_power_dbm(self) -> float:
        return float(self.params[MAV_COMP_ID_ONBOARD_COMPUTER][TXPWR].value)

    @property
    def alive(self) -> bool:
        return self.fleet.now_s >= self.fleet.crashed_until[self.idx]

    def set_target(self, enu: np.ndarray | None) -> None:
        """Where the motion model flies this vehicle (None: stay)."""
        self.fleet.target[self.idx] = self.position_enu if enu is None else enu

    def hold_here(self) -> None:
        self.set_target(self.position_enu.copy())

    def _count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    # --- link (a transport of fleet.transport's seam) ---
    async def attach(self, transport: Any) -> None:
        """Start speaking over ``transport`` (its own UDP socket, or a port on a shared link)."""
        await transport.start(self.datagram_received, self._link_state)
        self.transport = transport

    def detach(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def _link_state(self, what: str, peer: tuple[str, int]) -> None:
        self._dests_until = -math.inf  # a stream came or went: recompute where to send
        if what == "down":
            self.peers.pop(peer, None)

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.local_address

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.fleet.clock.now() < self.crashed_until:
            return
        self.pipe_in.send(data, lambda d, a=addr[:2]: self._receive(d, a))

    def _receive(self, data: bytes, addr: tuple[str, int]) -> None:
        self.fleet.now_s = self.fleet.clock.now()  # between loop turns: read the clock afresh
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            msgs = []
        self.rx.buf, self.rx.buf_index = bytearray(), 0
        for m in msgs:
            if m.get_type() in ("BAD_DATA",) or m.get_type().startswith("UNKNOWN"):
                self._count("bad_in")
                continue
            if addr not in self.peers:
                self._dests_until = -math.inf  # a new peer: send to it from now on
            self.peers[addr] = self.now
            try:
                self._handle(m)
            except Exception:  # a sim bug must not kill the fleet; it is logged loudly
                log.exception("vehicle %d failed on %s", self.sysid, m.get_type())

    def emit(self, compid: int, msg: Any) -> None:
        if self.fleet.now_s < self.fleet.crashed_until[self.idx] or self.transport is None:
            return
        c = self.codecs[compid]
        if self.fleet.signing_key is not None:
            from fleet.signing import timestamp_now
            c.signing.timestamp = max(c.signing.timestamp + 1, timestamp_now())
        buf = fast_pack(msg, c)  # advances c.seq
        self.fleet.stats.messages_sent += 1
        if self.fleet.now_s >= self._dests_until:
            horizon = self.fleet.now_s - 10.0
            shared = self.fleet.link_url is not None  # one link: its far ends, not the --gcs list
            dests = set(self.transport.default_peers()) if shared else set(self.fleet.gcs_addresses)
            dests.update(a for a, t in self.peers.items() if t >= horizon)
            self._dests = list(dests)
            self._dests_until = self.fleet.now_s + 1.0
        if self.pipe_out.faults.active:
            for a in self._dests:
                self.pipe_out.send(buf, lambda d, a=a: self._send_late(d, a))
        else:
            send = self.transport.send
            for a in self._dests:
                send(buf, a)

    def _send_late(self, data: bytes, addr: tuple[str, int]) -> None:
        """A delayed datagram (link faults): the socket may have closed meanwhile."""
        t = self.transport
        if t is not None:
            t.send(data, addr)

    # --- geodesy ---
    def geo(self, enu: np.ndarray) -> GeoPoint:
        return enu_to_geodetic(EnuPoint(*map(float, enu)), self.fleet.origin)

    def home_amsl_m(self) -> float:
        return self.fleet.origin.alt_amsl_m + float(self.home_enu[2])

    def _target_from_global(self, frame: int, lat_int: int, lon_int: int, alt: float) -> np.ndarray | None:
        if frame == 6:
            alt_amsl = alt + self.home_amsl_m()
        elif frame == 5:
            alt_amsl = alt
        else:
            self._count("target_frame_unsupported")
            return None
        if not all(math.isfinite(v) for v in (alt_amsl,)) or abs(lat_int) > 90e7 or abs(lon_int) > 180e7:
            self._count("target_invalid")
            return None
        e = geodetic_to_enu(GeoPoint(lat_int * 1e-7, lon_int * 1e-7, alt_amsl), self.fleet.origin)
        return self._fenced(np.array([e.east_m, e.north_m, e.up_m]))

    def _fenced(self, enu: np.ndarray) -> np.ndarray | None:
        lo, hi = self.spec.geofence_min_enu_m, self.spec.geofence_max_enu_m
        if lo is not None and hi is not None and ((enu < np.array(lo)).any() or (enu > np.array(hi)).any()):
            self._count("geofence_refused")
            return None
        return enu

    # --- messages in ---
    def _for_me(self, m: Any) -> int | None:
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.sysid):
            return None
        tc = getattr(m, "target_component", 0)
        if tc in (0, 1):
            return 1
        return tc if tc in self.codecs else None

    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "HEARTBEAT":
            return
        comp = self._for_me(m)
        if comp is None:
            return
        if t.startswith("MISSION_") and comp == 1 and self.fence.handle(m):
            return
        if t == "PARAM_SET":
            self._param_set(comp, m)
        elif t == "PARAM_REQUEST_READ":
            self._param_read(comp, m)
        elif t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params[comp]):
                self._param_value(comp, name, i)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            if comp == 1:
                self._command(m, t == "COMMAND_INT")
            else:
                self._ack(comp, m, MAV_RESULT_UNSUPPORTED)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT" and comp == 1:
            if m.type_mask & 0b111:
                return  # not a position target
            self._setpoint(self._target_from_global(m.coordinate_frame, m.lat_int, m.lon_int, m.alt))
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and comp == 1:
            if m.type_mask & 0b111 or m.coordinate_frame != 1:
                return
            if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
                self._count("target_invalid")
                return
            enu = self.ekf_origin_enu + np.array([m.y, m.x, -m.z])
            self._setpoint(self._fenced(enu))

    # --- parameters ---
    def _encoding(self, comp: int) -> Encoding:
        return self.rules.encoding if comp == 1 else Encoding.CAST

    def _param_value(self, comp: int, name: str, index: int | None = None) -> None:
        p = self.params[comp][name]
        names = list(self.params[comp])
        raw = encode_value(p.value, p.ptype, self._encoding(comp))
        self.emit(comp, self.codecs[comp].param_value_encode(name.encode(), raw, int(p.ptype), len(names),
                                                              names.index(name) if index is None else index))

    def _param_read(self, comp: int, m: Any) -> None:
        names = list(self.params[comp])
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._param_value(comp, names[m.param_index], m.param_index)
            return
        if name in self.params[comp]:
            self._param_value(comp, name)

    def _param_set(self, comp: int, m: Any) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        p = self.params[comp].get(name)
        if p is None:
            self._count("param_unknown")
            return  # PX4 and ArduPilot stay silent for an unknown name
        if int(m.param_type) != int(p.ptype):
            self._count("param_wrong_type")
            self._param_value(comp, name)  # the old value: the write failed
            return
        value = decode_value(float(m.param_value), p.ptype, self._encoding(comp))
        if isinstance(value, float) and not math.isfinite(value):
            self._count("param_rejected")
        elif (p.low is not None and value < p.low - 1e-9) or (p.high is not None and value > p.high + 1e-9):
            self._count("param_rejected")  # out of the radio's range: kept the old value
        else:
            if p.step:
                value = round(round(value / p.step) * p.step, 6)
            p.value = value
            if comp == MAV_COMP_ID_ONBOARD_COMPUTER and name == TXPWR:
                self.fleet.txpwr[self.idx] = value
            self._count("param_set")
        self._param_value(comp, name)

    def reset_params(self) -> None:
        self.params = self._default_params()
        self.fleet.txpwr[self.idx] = self.tx_power_dbm

    # --- commands ---
    def _ack(self, comp: int, m: Any, result: int) -> None:
        self.emit(comp, self.codecs[comp].command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(),
                                                             m.get_srcComponent()))

    def _command(self, m: Any, is_int: bool) -> None:
        c = m.command
        if c == CMD_DO_SET_MODE:  # from any ground station (any socket, any system id)
            self._count(f"set_mode_from_{m.get_srcSystem()}")
            result = self._set_mode_cmd(m.param1, m.param2, m.param3)
        elif c == CMD_ARM_DISARM:
            # MAVSDK sends unused command params as NaN (its Action.arm() has param2 = NaN); PX4
            # reads that as "not forced" (lroundf(NaN) != 21196) instead of failing on it
            result = self._arm(m.param1 >= 0.5, math.isfinite(m.param2) and int(m.param2) == 21196)
        elif c == CMD_NAV_TAKEOFF:
            result = self._takeoff(m.param7 if not is_int else m.z)
        elif c == CMD_NAV_LAND:
            result = self._land()
        elif c == CMD_DO_REPOSITION and is_int:
            tgt = self._target_from_global(m.frame, m.x, m.y, m.z)
            if tgt is None or self.landed:
                result = MAV_RESULT_DENIED
            else:
                self.guided_target = tgt
                self.mode = self.rules.offboard_mode if self.rules.flavour is Flavour.ARDUPILOT else self.rules.hold_mode
                self.set_target(tgt)
                result = MAV_RESULT_ACCEPTED
        elif c in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            want = int(m.param1) if c == CMD_REQUEST_MESSAGE else MSG_ID_AUTOPILOT_VERSION
            if want == MSG_ID_AUTOPILOT_VERSION:
                self._ack(1, m, MAV_RESULT_ACCEPTED)
                self._autopilot_version()
                return
            if want == MSG_ID_HOME_POSITION:
                self._ack(1, m, MAV_RESULT_ACCEPTED)
                self.send_home()
                return
            result = MAV_RESULT_UNSUPPORTED if c == CMD_REQUEST_MESSAGE and want not in (0,) else MAV_RESULT_ACCEPTED
        elif c == CMD_SET_MESSAGE_INTERVAL:
            result = MAV_RESULT_ACCEPTED
        else:
            result = MAV_RESULT_UNSUPPORTED
        self._ack(1, m, result)

    def _set_mode_cmd(self, p1: float, p2: float, p3: float) -> int:
        mode = self.rules.mode_from_command(p1, p2, p3)
        if mode is None:
            return MAV_RESULT_DENIED
        return self.request_mode(mode)

    def request_mode(self, mode: str) -> int:
        r = self.rules
        if mode == r.offboard_mode and r.flavour is Flavour.PX4:
            if not px4_offboard_ready(list(self.setpoint_times), self.now):
                self._count("offboard_rejected")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self.mode = mode
            self.set_target(self.offboard_target)
            return MAV_RESULT_ACCEPTED
        if mode == r.offboard_mode:  # ArduPilot GUIDED: hold until a target comes
            self.mode = mode
            if self.guided_target is None:
                self.hold_here()
            return MAV_RESULT_ACCEPTED
        if mode in (r.hold_mode, "BRAKE", "POSCTL", "POSHOLD", "ALT_HOLD"):
            self.mode = mode
            self.hold_here()
            return MAV_RESULT_ACCEPTED
        if mode == r.land_mode:
            return self._land()
        if mode in ("AUTO.RTL", "RTL"):
            self.mode = mode
            self.set_target(np.array([self.home_enu[0], self.home_enu[1], max(self.position_enu[2], 10.0)]))
            return MAV_RESULT_ACCEPTED
        if mode in ("STABILIZE", "MANUAL", "STABILIZED", "ACRO", "AUTO.READY"):
            if not self.landed:
                return MAV_RESULT_DENIED  # no pilot here: not in the air
            self.mode = mode
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_DENIED

    def pilot_take_over(self, mode: str, waypoint_enu_m: tuple[float, float, float] | None = None) -> int:
        """The pilot switches the mode (as from the RC: the flavour's rules still apply, e.g. PX4
        refuses OFFBOARD without a live setpoint stream), then flies to ``waypoint_enu_m``."""
        self._count("pilot_mode_changes")
        result = self.request_mode(mode)
        log.info("system %d: pilot switched to %s (%s)", self.sysid, mode,
                 "accepted" if result == MAV_RESULT_ACCEPTED else f"refused {result}")
        if result == MAV_RESULT_ACCEPTED and waypoint_enu_m is not None and self.mode == mode \
                and mode not in (self.rules.land_mode, "AUTO.RTL", "RTL"):
            self.set_target(np.asarray(waypoint_enu_m, float))
        return result

    def _arm(self, arm: bool, force: bool) -> int:
        if arm:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if self.rules.flavour is Flavour.PX4 and self.mode == "OFFBOARD" and self.offboard_target is None:
                return MAV_RESULT_DENIED
            self.armed = True
            self.armed_at_s = self.now
            return MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            return MAV_RESULT_DENIED  # no disarming in the air
        self.armed = False
        return MAV_RESULT_ACCEPTED

    def _takeoff(self, alt: float) -> int:
        if not self.armed:
            return MAV_RESULT_DENIED
        r = self.rules
        if r.flavour is Flavour.ARDUPILOT and self.mode != "GUIDED":
            return MAV_RESULT_DENIED
        if not math.isfinite(alt):
            alt_rel = float(self.params[1].get("MIS_TAKEOFF_ALT", SimParam(2.5, ParamType.REAL32, 2.5)).value)
        elif r.takeoff_alt_amsl:
            alt_rel = alt - self.home_amsl_m()
        else:
            alt_rel = alt
        if alt_rel <= 0.0:
            return MAV_RESULT_DENIED
        p = self.position_enu
        self.landed = False
        self.mode = r.takeoff_mode
        self.takeoff_target = np.array([p[0], p[1], self.home_enu[2] + alt_rel])
        self.set_target(self.takeoff_target)
        return MAV_RESULT_ACCEPTED

    def _land(self) -> int:
        if self.landed:
            return MAV_RESULT_ACCEPTED
        p = self.position_enu
        self.mode = self.rules.land_mode
        self.set_target(np.array([p[0], p[1], self.home_enu[2]]))
        return MAV_RESULT_ACCEPTED

    # --- setpoints ---
    def _setpoint(self, enu: np.ndarray | None) -> None:
        if enu is None:
            return
        now = self.now
        self.setpoint_times.append(now)
        self.last_setpoint_s = now
        if self.rules.flavour is Flavour.PX4:
            self.offboard_target = enu
            if self.mode == "OFFBOARD":
                self.set_target(enu)
        else:
            if self.mode == "GUIDED" and not self.landed:
                self.guided_target = enu
                self.set_target(enu)
            else:
                self._count("target_ignored")  # ArduPilot: GUIDED and airborne first

    # --- time ---
    def update(self, now: float) -> None:
        """Mode rules that depend on time (called by the fleet a few times per second)."""
        r = self.rules
        if self.spec.role == "fap" and self.spec.moves:
            while self.spec.moves and self.spec.moves[0][0] <= now:
                _, tgt = self.spec.moves.pop(0)
                self.own_target = np.asarray(tgt, float)
                self.set_target(self.own_target)
            if not self.spec.moves:
                self.mode = self.mode  # re-evaluate the watch list
        if r.flavour is Flavour.PX4 and self.mode == "OFFBOARD" and self.own_target is None:
            loss_t = float(self.params[1]["COM_OF_LOSS_T"].value)
            if now - self.last_setpoint_s > loss_t:
                self.mode = r.hold_mode  # COM_OBL_RC_ACT default: position / hold
                self.offboard_lost += 1
                self.hold_here()
        pos = self.position_enu
        if self.mode == r.takeoff_mode and r.flavour is Flavour.PX4 and hasattr(self, "takeoff_target"):
            if abs(pos[2] - self.takeoff_target[2]) < 0.05:
                self.mode = r.hold_mode
        if self.mode == r.land_mode and pos[2] <= self.home_enu[2] + 0.05:
            self.landed = True
            self.armed = False
            self.mode = r.ground_mode


    # --- telemetry ---
    def send_heartbeats(self) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        state = MAV_STATE_STANDBY if self.landed else MAV_STATE_ACTIVE
        ap = self.codecs[1]
        self.emit(1, ap.heartbeat_encode(MAV_TYPE_QUADROTOR, self.rules.autopilot, base,
                                         self.rules.custom_mode(self.mode), state))
        cc = self.codecs[MAV_COMP_ID_ONBOARD_COMPUTER]
        self.emit(MAV_COMP_ID_ONBOARD_COMPUTER, cc.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                                                    0, 0, MAV_STATE_ACTIVE))

    def _reported_enu(self) -> np.ndarray:
        p = self.position_enu
        return p + self.gps_jump if self.now < self.gps_jump_until else p

    def reported_enu(self) -> np.ndarray:
        """Where the GPS says the vehicle is (a glitch may move it)."""
        return self._reported_enu()

    def send_position(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """GLOBAL_POSITION_INT and LOCAL_POSITION_NED; the fleet converts every vehicle's reported
        position to geodetic at once (vectorised) and passes this one's in."""
        ap = self.codecs[1]
        t_ms = self.fleet.clock.boot_ms(self.boot_s)
        vel = self.fleet.vel[self.idx]
        if self.now < self.gps_nan_until:
            self.emit(1, ap.global_position_int_encode(t_ms, INT32_MAX, INT32_MAX, 0, 0, 0, 0, 0, 65535))
            nan = float("nan")
            self.emit(1, ap.local_position_ned_encode(t_ms, nan, nan, nan, nan, nan, nan))
            return
        p = self._reported_enu()
        rel = float(p[2] - self.home_enu[2])
        vx, vy, vz = float(vel[0]), float(vel[1]), float(vel[2])
        hdg = int(math.degrees(math.atan2(vx, vy)) % 360 * 100) if vx * vx + vy * vy > 0.01 else 65535
        self.emit(1, ap.global_position_int_encode(
            t_ms, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), int(round(alt_amsl_m * 1000)),
            int(round(rel * 1000)), int(vy * 100), int(vx * 100), int(-vz * 100), hdg))
        loc = p - self.ekf_origin_enu  # the vehicle's own EKF frame (NED): not comparable across vehicles
        self.emit(1, ap.local_position_ned_encode(t_ms, float(loc[1]), float(loc[0]), float(-loc[2]), vy, vx, -vz))

    def current_target(self) -> np.ndarray | None:
        if self.own_target is not None:
            return self.own_target
        if self.mode == "OFFBOARD":
            return self.offboard_target
        if self.mode == "GUIDED":
            return self.guided_target
        return None

    def send_target(self) -> None:
        tgt = self.current_target()
        if tgt is None:
            return
        g = self.geo(tgt)
        self.emit(1, self.codecs[1].position_target_global_int_encode(
            self.fleet.clock.boot_ms(self.boot_s), 6, 0x0DF8, int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
            float(tgt[2] - self.home_enu[2]), 0, 0, 0, 0, 0, 0, 0, 0))

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the autopilot (logged by the sim too)."""
        log.info("system %d STATUSTEXT %d: %s", self.sysid, severity, text)
        self.emit(1, self.codecs[1].statustext_encode(severity, text.encode()[:50]))

    def _drain_battery(self) -> None:
        now = self.now
        if self._status_s is not None and self.armed and not self.landed:
            self.battery_pct = max(self.battery_pct - self.spec.battery_drain_pct_per_min * (now - self._status_s) / 60.0, 0.0)
        self._status_s = now
        for level, sev, text in ((15.0, mavlink2.MAV_SEVERITY_CRITICAL, "Critical battery level!"),
                                 (30.0, mavlink2.MAV_SEVERITY_WARNING, "Low battery level!")):
            if self.battery_pct < level <= self._battery_warned:
                self._battery_warned = self.battery_pct
                self.statustext(sev, f"{text} {self.battery_pct:.0f}% remaining")
                break

    def send_status(self) -> None:
        """SYS_STATUS (sensors, battery), GPS_RAW_INT, EXTENDED_SYS_STATE, the fence check and
        FENCE_STATUS, at the status rate; the battery drains while flying."""
        ap = self.codecs[1]
        self._drain_battery()
        gps_ok = self.now >= self.gps_nan_until
        sensors = SENSORS_PRESENT if gps_ok else SENSORS_PRESENT & ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        if self.battery_pct < 15.0:
            sensors &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        mv = int(4 * (3.5 + 0.7 * self.battery_pct / 100.0) * 1000)  # a 4S pack
        self.emit(1, ap.sys_status_encode(SENSORS_PRESENT, SENSORS_PRESENT, sensors, 250, mv, 1200,
                                          int(round(self.battery_pct)), 0, 0, 0, 0, 0, 0))
        if gps_ok:
            g = self.geo(self._reported_enu())
            self.emit(1, ap.gps_raw_int_encode(self.fleet.clock.boot_ms(self.boot_s) * 1000, 3,
                                               int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
                                               int(round(g.alt_amsl_m * 1000)), 80, 120, 0, 65535, 14))
        else:
            self.emit(1, ap.gps_raw_int_encode(self.fleet.clock.boot_ms(self.boot_s) * 1000, 1, 0, 0, 0,
                                               65535, 65535, 65535, 65535, 3))
        self.emit(1, ap.extended_sys_state_encode(0, 1 if self.landed else 2))
        self.fence.check()
        self.fence.send_status()

    def send_demand(self) -> None:
        d = self.spec.demand
        if d is None:
            return
        value = d.value_mbps(self.now)
        if self.now < self.spike_until:
            value *= self.spike_factor
        self.fleet.demand_mbps[self.idx] = value
        cc = self.codecs[MAV_COMP_ID_ONBOARD_COMPUTER]
        self.emit(MAV_COMP_ID_ONBOARD_COMPUTER, cc.named_value_float_encode(self.fleet.clock.boot_ms(self.boot_s),
                                                                            b"DEM_MBPS", float(value)))

    def demand_mbps(self) -> float:
        d = self.spec.demand
        if d is None:
            return 0.0
        v = d.value_mbps(self.now)
        return v * self.spike_factor if self.now < self.spike_until else v

    def send_home(self) -> None:
        g = self.geo(self.home_enu)
        self.emit(1, self.codecs[1].home_position_encode(int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
                                                         int(round(g.alt_amsl_m * 1000)), 0.0, 0.0, 0.0,
                                                         [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))

    def _autopilot_version(self) -> None:
        caps = (MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.rules.encoding is Encoding.BYTEWISE
                   else MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST))
        uid = struct.unpack("<Q", struct.pack("<Q", 0x5A1E000000000000 + self.sysid))[0]
        self.emit(1, self.codecs[1].autopilot_version_encode(caps, 0x010E0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                             0, 0, uid))

    # --- faults ---
    def crash(self, until_s: float) -> None:
        self.crashed_until = until_s

    def reboot(self, down_s: float) -> None:
        """Silent for ``down_s``, then back with default parameters and a new EKF origin."""
        airborne = not self.landed
        self._reset_state()
        self.crashed_until = self.now + down_s  # after the reset, which clears it
        self.armed, self.landed = airborne, not airborne
        self.mode = self.rules.hold_mode if airborne else self.rules.ground_mode
        self.hold_here()
        self.boot_s = self.now + down_s
