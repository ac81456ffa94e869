"""The FGW through MAVSDK (``[fleet] fgw_backend = "mavsdk"``), the FAPs through the fleet link.

MAVSDK streams the FGW's setpoints itself (about 20 Hz) and confirms its modes from the heartbeat;
the TX power of the FGW is set on its component ``tx_power_component`` through MAVSDK's Param
plugin; everything else (the FAPs, the registry, the alarms) stays on the pymavlink link.

Several FGWs (``gateway = [1, 8]``): one MAVSDK instance and ``System`` per FGW, each on its own URL
of ``fgw_mavsdk_url`` (a list in the order of ``gateway``) and taking only that system's autopilot
(:func:`connect_all`); any port sets every FGW's TX power through that FGW's own MAVSDK.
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
    """One FGW (``gw``, default the first) through its own MAVSDK instance and System."""

    def __init__(self, fleet: Fleet, cfg: ServiceConfig, fgw: MavsdkVehicle, gw: int | None = None):
        self.fleet, self.cfg, self.fgw = fleet, cfg, fgw
        self.gw = cfg.fleet.gateway_id if gw is None else gw
        # the FGWs whose TX power this port sets through MAVSDK (its own; with several FGWs
        # through MAVSDK, every one of them: connect_all)
        self.fgws: dict[int, MavsdkVehicle] = {self.gw: fgw}
        self._target_task: asyncio.Task | None = None

    @classmethod
    async def connect(
        cls, fleet: Fleet, cfg: ServiceConfig, timeout_s: float = 10.0, gw: int | None = None
    ) -> MavsdkPort:
        """FGW ``gw`` (default the first) on its URL of ``fgw_mavsdk_url`` (the one at its index
        in ``gateway``); only that system's autopilot is taken, whatever else the URL hears."""
        gws = cfg.fleet.gateways
        gw = gws[0] if gw is None else gw
        url = cfg.fleet.fgw_mavsdk_urls[gws.index(gw)]
        o = cfg.venue.origin
        fgw = await MavsdkVehicle.connect(
            url,
            GeoPoint(o.lat, o.lon, o.alt),
            timeout_s=timeout_s,
            mode_timeout_s=cfg.dispatch.mode_timeout_s,
            altitude_frame=AltitudeFrame(cfg.fleet.altitude_frame),
            gcs_system_id=cfg.mavlink.system_id,
            system_id=gw,
        )
        if fgw.system_id != gw:  # (connect takes only that system: a guard, not expected)
            await fgw.close()
            raise ConnectionError(f"{url}: system {fgw.system_id} answered, not the gateway {gw}")
        return cls(fleet, cfg, fgw, gw)

    async def close(self) -> None:
        if self._target_task is not None:
            self._target_task.cancel()
        await self.fgw.close()

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        """Every FGW through MAVSDK (its own, or another FGW's in :attr:`fgws`), the FAPs
        through the fleet link."""
        r = self.cfg.radio
        faps = [s for s in systems if s not in self.fgws]
        async with asyncio.TaskGroup() as tg:
            t_faps = tg.create_task(
                self.fleet.params.set_many(
                    [(s, r.tx_power_component) for s in faps],
                    r.tx_power_param,
                    power_dbm,
                    ParamType.REAL32,
                )
            )
            t_gws = {
                s: tg.create_task(
                    self.fgws[s].set_param(
                        r.tx_power_param, power_dbm, component_id=r.tx_power_component
                    )
                )
                for s in systems
                if s in self.fgws
            }
        out = {s: v for (s, _), v in t_faps.result().items()}
        out.update({s: t.result() for s, t in t_gws.items()})
        return out

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        r = self.cfg.radio
        async with asyncio.TaskGroup() as tg:
            tasks = {
                s: tg.create_task(
                    self.fgws[s].get_param(r.tx_power_param, component_id=r.tx_power_component)
                    if s in self.fgws
                    else self.fleet.params.get(s, r.tx_power_component, r.tx_power_param)
                )
                for s in systems
            }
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

    def fgw_speed_m_s(self) -> float | None:
        return self.fgw.speed_m_s()

    def fgw_alive(self) -> bool:
        v = self.fleet.registry.vehicle(self.gw)
        return bool(v and v.alive)


async def connect_all(
    fleet: Fleet, cfg: ServiceConfig, timeout_s: float = 10.0
) -> list[MavsdkPort]:
    """A :class:`MavsdkPort` for every FGW of ``gateway`` (one MAVSDK instance each), connected
    together; none is left open when one fails."""
    tasks = [
        asyncio.ensure_future(MavsdkPort.connect(fleet, cfg, timeout_s, gw))
        for gw in cfg.fleet.gateways
    ]
    results = await asyncio.gather(*tasks, return_exceptions=True)
    failed = [r for r in results if isinstance(r, BaseException)]
    if failed:
        for r in results:
            if isinstance(r, MavsdkPort):
                await r.close()
        raise failed[0]
    ports: list[MavsdkPort] = list(results)  # type: ignore[arg-type]
    for p in ports:  # any port sets every FGW's power through that FGW's own MAVSDK
        p.fgws = {q.gw: q.fgw for q in ports}
    return ports
