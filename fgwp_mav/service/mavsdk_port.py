"""The FGW through MAVSDK (``[fleet] fgw_backend = "mavsdk"``), the FAPs through the fleet link.

MAVSDK streams the FGW's setpoints itself (about 20 Hz) and confirms its modes from the heartbeat;
the TX power of the FGW is set on its component ``tx_power_component`` through MAVSDK's Param
plugin; everything else (the FAPs, the registry, the alarms) stays on the pymavlink link.
"""

from __future__ import annotations

import asyncio
import logging

from fleet.fleet import Fleet
from fleet.frames import GeoPoint
from fleet.mavsdk_backend import MavsdkVehicle
from fleet.offboard import AltitudeFrame, ModeResult, ModeStatus
from fleet.params import ParamResult, ParamType

from .config import ServiceConfig

log = logging.getLogger("fgwp_mav.mavsdk_port")


class MavsdkPort:
    def __init__(self, fleet: Fleet, cfg: ServiceConfig, fgw: MavsdkVehicle):
        self.fleet, self.cfg, self.fgw = fleet, cfg, fgw
        self.gw = cfg.fleet.gateway
        self._target_task: asyncio.Task | None = None

    @classmethod
    async def connect(cls, fleet: Fleet, cfg: ServiceConfig, timeout_s: float = 10.0) -> MavsdkPort:
        o = cfg.venue.origin
        fgw = await MavsdkVehicle.connect(
            cfg.fleet.fgw_mavsdk_url,
            GeoPoint(o.lat, o.lon, o.alt),
            timeout_s=timeout_s,
            mode_timeout_s=cfg.dispatch.mode_timeout_s,
            altitude_frame=AltitudeFrame(cfg.fleet.altitude_frame),
            gcs_system_id=cfg.mavlink.system_id,
        )
        if fgw.system_id != cfg.fleet.gateway:
            await fgw.close()
            raise ConnectionError(
                f"{cfg.fleet.fgw_mavsdk_url}: system {fgw.system_id} answered, "
                f"not the gateway {cfg.fleet.gateway}"
            )
        return cls(fleet, cfg, fgw)

    async def close(self) -> None:
        if self._target_task is not None:
            self._target_task.cancel()
        await self.fgw.close()

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        r = self.cfg.radio
        faps = [s for s in systems if s != self.gw]
        async with asyncio.TaskGroup() as tg:
            t_faps = tg.create_task(
                self.fleet.params.set_many(
                    [(s, r.tx_power_component) for s in faps],
                    r.tx_power_param,
                    power_dbm,
                    ParamType.REAL32,
                )
            )
            t_gw = (
                tg.create_task(
                    self.fgw.set_param(
                        r.tx_power_param, power_dbm, component_id=r.tx_power_component
                    )
                )
                if self.gw in systems
                else None
            )
        out = {s: v for (s, _), v in t_faps.result().items()}
        if t_gw is not None:
            out[self.gw] = t_gw.result()
        return out

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        r = self.cfg.radio
        async with asyncio.TaskGroup() as tg:
            tasks = {
                s: tg.create_task(self.fleet.params.get(s, r.tx_power_component, r.tx_power_param))
                for s in systems
                if s != self.gw
            }
            if self.gw in systems:
                tasks[self.gw] = tg.create_task(
                    self.fgw.get_param(r.tx_power_param, component_id=r.tx_power_component)
                )
        return {s: t.result() for s, t in tasks.items()}

    def set_fgw_target(self, target: GeoPoint) -> None:
        if self._target_task is not None and not self._target_task.done():
            self._target_task.cancel()
        self._target_task = asyncio.create_task(
            self.fgw.set_position_target(target), name="mavsdk-target"
        )
        self._target_task.add_done_callback(self._done)

    def _done(self, t: asyncio.Task) -> None:
        if not t.cancelled() and t.exception() is not None:
            log.error("MAVSDK set_position_target failed", exc_info=t.exception())

    async def start_offboard(self) -> ModeResult:
        if self._target_task is not None:
            await asyncio.gather(self._target_task, return_exceptions=True)
        return await self.fgw.start_offboard()

    async def hold_fgw(self) -> ModeResult:
        """Always sent; confirmed from a heartbeat the fleet link heard after the command."""
        t0 = self.fleet.offboard.clock()
        res = await self.fgw.hold(fresh=True)
        if res.ok and not await self.fleet.offboard.confirm_hold(self.gw, t0):
            return ModeResult(
                ModeStatus.NOT_CONFIRMED,
                self.gw,
                "hold",
                res.elapsed_s,
                detail="no fresh heartbeat showed the hold",
            )
        return res

    def fgw_offboard(self) -> bool:
        m = self.fgw.flight_mode
        return m is not None and m.name == "OFFBOARD"

    def fgw_position_enu(self) -> tuple[float, float, float] | None:
        p = self.fgw._position
        return p.value.enu.as_tuple() if p is not None else None

    def fgw_alive(self) -> bool:
        v = self.fleet.registry.vehicle(self.gw)
        return bool(v and v.alive)
