"""A FAP that exists only as frames from the tests: a real UDP socket and pymavlink's own encoder
(valid CRC), so whatever it sends goes through the daemon's whole receive path. It answers the
TX-power parameter (PARAM_SET / PARAM_REQUEST_READ to its component 191) with PARAM_VALUE, with
``param_value`` (a test sets it to NaN) in place of the value written when that is given."""

from __future__ import annotations

import asyncio
import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

TX_COMPONENT = 191  # the service's default [radio] tx_power_component
PX4_OFFBOARD_HOLD = (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER: armed and hovering
EARTH_RADIUS_M = 6_378_137.0


class InjectedFap(asyncio.DatagramProtocol):
    """System ``system_id``: its autopilot (component 1) and its Wi-Fi computer (component 191),
    sending to ``daemon`` from one socket."""

    def __init__(self, system_id: int, daemon: tuple[str, int]):
        self.system_id, self.daemon = system_id, daemon
        self.autopilot = mavlink2.MAVLink(None, system_id, 1)
        self.wifi = mavlink2.MAVLink(None, system_id, TX_COMPONENT)
        self.raw_rx = mavlink2.MAVLink(None)
        self.raw_rx.robust_parsing = True
        self.transport: asyncio.DatagramTransport | None = None
        self.power_dbm = 20.0
        self.param_value: float | None = None  # answer this instead (NaN: a broken vehicle)
        self.param_requests = 0
        self._task: asyncio.Task | None = None

    @classmethod
    async def open(cls, system_id: int, daemon: tuple[str, int]) -> InjectedFap:
        loop = asyncio.get_running_loop()
        fap = cls(system_id, daemon)
        await loop.create_datagram_endpoint(lambda: fap, local_addr=("127.0.0.1", 0))
        return fap

    @property
    def address(self) -> tuple[str, int]:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[:2]

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    # --- what it sends ---
    def send(self, msg: Any, component: int = 1) -> None:
        """``msg`` framed by pymavlink (valid CRC) from component 1 or 191."""
        mav = self.autopilot if component == 1 else self.wifi
        assert self.transport is not None
        self.transport.sendto(msg.pack(mav), self.daemon)

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data, self.daemon)

    def heartbeat(self) -> None:
        self.send(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR,
                mavlink2.MAV_AUTOPILOT_PX4,
                mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                PX4_OFFBOARD_HOLD,
                mavlink2.MAV_STATE_ACTIVE,
                3,
            )
        )
        self.send(  # its Wi-Fi computer: the route the TX-power parameter goes over
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink2.MAV_STATE_ACTIVE,
                3,
            ),
            TX_COMPONENT,
        )
        self.send(
            mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, mavlink2.MAV_LANDED_STATE_IN_AIR
            )
        )

    def position(self, origin: Any, enu_m: tuple[float, float, float]) -> None:
        """GLOBAL_POSITION_INT at ``enu_m`` around ``origin`` (small offsets: flat earth)."""
        e, n, u = enu_m
        lat = origin.lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = origin.lon_deg + math.degrees(
            e / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg)))
        )
        alt_m = origin.alt_amsl_m + u
        self.send(
            mavlink2.MAVLink_global_position_int_message(
                0,
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt_m * 1e3),
                round(u * 1e3),
                0,
                0,
                0,
                0,
            )
        )

    def demand(self, mbps: float) -> None:
        self.send(mavlink2.MAVLink_named_value_float_message(0, b"DEM_MBPS", mbps))

    async def keep_alive(self, origin: Any, enu_m: tuple[float, float, float], demand: float):
        """Heartbeat, position and demand at 5 Hz until cancelled (``self.demand_mbps`` may be
        changed meanwhile)."""
        self.enu_m, self.demand_mbps = enu_m, demand
        while True:
            self.heartbeat()
            self.position(origin, self.enu_m)
            if self.demand_mbps is not None:
                self.demand(self.demand_mbps)
            await asyncio.sleep(0.2)

    def start(self, origin: Any, enu_m: tuple[float, float, float], demand: float | None) -> None:
        self._task = asyncio.create_task(self.keep_alive(origin, enu_m, demand))  # type: ignore[arg-type]

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self.transport is not None:
            self.transport.close()

    # --- what it answers ---
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msgs = self.raw_rx.parse_buffer(data) or []
        except Exception:
            return
        for m in msgs:
            t = m.get_type()
            if t not in ("PARAM_SET", "PARAM_REQUEST_READ"):
                continue
            if m.target_system != self.system_id or m.target_component != TX_COMPONENT:
                continue
            self.param_requests += 1
            if t == "PARAM_SET":
                self.power_dbm = float(m.param_value)
            value = self.power_dbm if self.param_value is None else self.param_value
            self.send(
                mavlink2.MAVLink_param_value_message(
                    m.param_id.encode() if isinstance(m.param_id, str) else m.param_id,
                    value,
                    mavlink2.MAV_PARAM_TYPE_REAL32,
                    1,
                    0,
                ),
                TX_COMPONENT,
            )
