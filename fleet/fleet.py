"""The whole fleet link in one object: endpoint, registry and micro-service clients (params,
commands, mission/fence, offboard), with their
background tasks under one ``asyncio.TaskGroup``.

    async with Fleet.open(FleetConfig(link=LinkConfig(listen=parse_endpoint("udpin:0.0.0.0:14550")),
                                      origin=GeoPoint(41.1687, -8.6790, 100.0))) as fleet:
        await fleet.wait_for_vehicles({1, 2, 3}, timeout_s=10)
        result = await fleet.params.set(2, 191, "WIFI_TXPWR", 12.0)

Background tasks: our GCS HEARTBEAT (1 Hz), the registry's heartbeat-timeout watchdog, the
setpoint ticker, and (with signing) the timestamp persister. Leaving the block cancels them all
and closes the socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from .commands import CommandClient
from .frames import GeoPoint
from .link import Alarm, LinkConfig, MavLink
from .mission import MissionClient
from .modes import MAV_AUTOPILOT_INVALID, MAV_TYPE_GCS, Flavour
from .offboard import AltitudeFrame, Offboard
from .params import ParamClient
from .registry import Registry
from .signing import Signer, SigningKey, TimestampStore
from .transport import Transport, TransportFactory

log = logging.getLogger("fleet")


@dataclass(frozen=True)
class FleetConfig:
    """Everything the fleet link needs (units in the names; timeouts explicit)."""

    link: LinkConfig = field(default_factory=LinkConfig)
    origin: GeoPoint = field(kw_only=True)  # the venue frame's origin: configuration, no default
    heartbeat_period_s: float = 1.0
    heartbeat_timeout_s: float = 3.0
    demand_stale_s: float = 5.0
    watchdog_period_s: float = 0.2
    param_timeout_s: float = 0.5
    param_retries: int = 3
    command_timeout_s: float = 0.5
    command_retries: int = 3
    setpoint_rate_hz: float = 10.0
    altitude_frame: AltitudeFrame = AltitudeFrame.RELATIVE
    min_offboard_stream_s: float = 1.0
    mode_timeout_s: float = 3.0
    signing_key_file: Path | None = None
    signing_timestamp_file: Path | None = None  # default: the key file's name + ".timestamp"
    signing_link_id: int = 0
    signing_persist_period_s: float = 60.0
    transport_factory: TransportFactory | None = (
        None  # None: the real transports (tests: in memory)
    )
    max_demand_mbps: float = float(
        "inf"
    )  # a demand report above it is implausible: dropped and counted


@dataclass(frozen=True)
class VehicleLinkStats:
    system_id: int
    components: list[int]
    packets: int
    lost: int
    loss_ratio: float
    out_of_order: int
    bad_crc: int
    rejected_signature: int
    last_seen_age_s: float | None
    address_conflict: bool


class Fleet:
    """Endpoint + registry + params + commands + offboard. Build with :meth:`open`."""

    def __init__(self, config: FleetConfig, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.clock = clock
        signer = None
        if config.signing_key_file is not None:
            key = SigningKey.from_file(config.signing_key_file)
            ts_file = config.signing_timestamp_file or Path(
                str(config.signing_key_file) + ".timestamp"
            )
            signer = Signer(key, TimestampStore(ts_file), link_id=config.signing_link_id)
        # an address on a link is replaced only once it has been silent for the heartbeat timeout
        link_cfg = dataclasses.replace(config.link, conflict_window_s=config.heartbeat_timeout_s)
        self.link = MavLink(
            link_cfg, signer=signer, clock=clock, transport_factory=config.transport_factory
        )
        self.registry = Registry(
            config.origin,
            heartbeat_timeout_s=config.heartbeat_timeout_s,
            demand_stale_s=config.demand_stale_s,
            clock=clock,
            max_demand_mbps=config.max_demand_mbps,
        )
        self.registry.attach(self.link)
        self.params = ParamClient(
            self.link,
            flavour_of=self._flavour,
            timeout_s=config.param_timeout_s,
            retries=config.param_retries,
            clock=clock,
            refuse=self.registry.identity_conflict,
        )
        self.mission = MissionClient(
            self.link,
            timeout_s=config.param_timeout_s,
            retries=max(config.param_retries, 5),
            clock=clock,
        )
        self.commands = CommandClient(
            self.link,
            timeout_s=config.command_timeout_s,
            retries=config.command_retries,
            clock=clock,
            refuse=self.registry.identity_conflict,
        )
        self.offboard = Offboard(
            self.link,
            self.registry,
            self.commands,
            rate_hz=config.setpoint_rate_hz,
            altitude_frame=config.altitude_frame,
            min_stream_s=config.min_offboard_stream_s,
            mode_timeout_s=config.mode_timeout_s,
            clock=clock,
        )

    def on_alarm(self, listener: Alarm) -> None:
        """Call ``listener(kind, text)`` for every alarm of the link (address conflicts, a vehicle
        that moved, a link down) and of the registry (flavour changes, identity conflicts)."""
        self.link.alarm_listeners.append(listener)
        self.registry.alarm_listeners.append(listener)

    def _flavour(self, system_id: int) -> Flavour:
        v = self.registry.systems.get(system_id)
        return v.flavour if v is not None else Flavour.OTHER

    @classmethod
    @contextlib.asynccontextmanager
    async def open(
        cls, config: FleetConfig, transport: Transport | None = None
    ) -> AsyncIterator[Fleet]:
        fleet = cls(config)
        await fleet.link.open(transport)
        tasks: list[asyncio.Task] = []
        body_error: BaseException | None = None
        try:
            async with asyncio.TaskGroup() as tg:
                tasks.append(tg.create_task(fleet._heartbeats(), name="fleet-heartbeat"))
                tasks.append(tg.create_task(fleet._watchdog(), name="fleet-watchdog"))
                tasks.append(tg.create_task(fleet.offboard.run(), name="fleet-setpoints"))
                if fleet.link.signer is not None:
                    tasks.append(tg.create_task(fleet._persist_signing(), name="fleet-signing"))
                try:
                    yield fleet
                except BaseException as e:
                    body_error = e
                    raise
                finally:
                    for t in tasks:
                        t.cancel()
        except BaseExceptionGroup as eg:
            # the caller's own exception comes out as itself, not wrapped by the TaskGroup
            if (
                body_error is not None
                and len(eg.exceptions) == 1
                and eg.exceptions[0] is body_error
            ):
                raise body_error from None
            raise
        finally:
            if fleet.link.signer is not None:
                try:
                    fleet.link.signer.persist()
                except OSError as e:
                    log.error("could not save the signing timestamp: %s", e)
            fleet.link.close()

    # --- background tasks ---
    def send_heartbeat(self) -> None:
        msg = self.link.codec.heartbeat_encode(
            MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
        )
        self.link.send(msg)

    async def _heartbeats(self) -> None:
        while True:
            self.send_heartbeat()
            await asyncio.sleep(self.config.heartbeat_period_s)

    async def _watchdog(self) -> None:
        while True:
            self.registry.check_timeouts()
            await asyncio.sleep(self.config.watchdog_period_s)

    async def _persist_signing(self) -> None:
        assert self.link.signer is not None
        while True:
            await asyncio.sleep(self.config.signing_persist_period_s)
            try:
                await asyncio.to_thread(self.link.signer.persist)
            except OSError as e:
                log.error("could not save the signing timestamp: %s", e)

    # --- helpers ---
    def vehicle_link_stats(self, system_id: int) -> VehicleLinkStats:
        """Link health of one system, summed over its components."""
        now = self.clock()
        comps = [c for (s, _), c in self.link.components.items() if s == system_id]
        packets = sum(c.packets for c in comps)
        lost = sum(c.lost for c in comps)
        return VehicleLinkStats(
            system_id=system_id,
            components=sorted(c.component_id for c in comps),
            packets=packets,
            lost=lost,
            loss_ratio=lost / (packets + lost) if packets + lost else 0.0,
            out_of_order=sum(c.out_of_order for c in comps),
            bad_crc=sum(c.bad_crc for c in comps),
            rejected_signature=sum(c.rejected_signature for c in comps),
            last_seen_age_s=min((c.age_s(now) for c in comps), default=None),
            address_conflict=any(c.conflict_address is not None for c in comps),
        )

    async def wait_for_vehicles(
        self, system_ids: Iterable[int], timeout_s: float, need_position: bool = False
    ) -> set[int]:
        """Wait until every system in ``system_ids`` is alive (and has a position, if asked).
        Returns the ones still missing at the timeout (empty: all there)."""
        want = set(system_ids)

        def missing() -> set[int]:
            out = set()
            for s in want:
                v = self.registry.vehicle(s)
                if v is None or not v.alive or (need_position and v.position is None):
                    out.add(s)
            return out

        await self.registry.wait_for(lambda: not missing(), timeout_s)
        return missing()
