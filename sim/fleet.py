"""A whole simulated fleet in one process: the FGW (system 1) and N FAPs (systems 2 ... N+1).

Physics is vectorised over all vehicles (:func:`sim.motion.step`) on the one fleet state
(:class:`sim.state.FleetState`, a struct of arrays); each vehicle keeps its own link (a UDP socket
each, or a port on one shared link: :mod:`sim.links`) and protocol state
(:class:`sim.vehicle.SimVehicle`), and receives the state and a small context
(:class:`sim.context.SimContext`), not the fleet. Telemetry streams go out at
their configured rates in simulated time, scripted faults fire at their simulated times, and
the radio model (:mod:`sim.radio`) watches every FAP <-> FGW link.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pymap3d

from fgwp_mav.scenario import Radio
from fleet.frames import GeoPoint
from fleet.transport import LinkUrl, TransportFactory, UdpTransport, open_transport

from .clock import SimClock
from .context import FleetStats, SimContext
from .faults import FaultEvent, LinkFaults
from .links import SharedLink
from .motion import MotionLimits, step
from .radio import LinkMonitor, LinkState, link_arrays, link_states
from .state import FleetState
from .vehicle import SimVehicle, VehicleSpec

log = logging.getLogger("sim.fleet")

# the defaults of SimFleet's motion limits and radio (evaluated once, as parameter defaults are)
DEFAULT_LIMITS = MotionLimits()
DEFAULT_RADIO = Radio()


@dataclass(frozen=True)
class TelemetryRates:
    """Messages per simulated second (0: off)."""

    heartbeat_hz: float = 1.0
    position_hz: float = 10.0  # GLOBAL_POSITION_INT + LOCAL_POSITION_NED
    target_hz: float = 4.0  # POSITION_TARGET_GLOBAL_INT
    status_hz: float = 1.0  # SYS_STATUS + EXTENDED_SYS_STATE
    demand_hz: float = 1.0  # NAMED_VALUE_FLOAT DEM_MBPS (FAPs)
    home_hz: float = 0.2  # HOME_POSITION

    @classmethod
    def reduced(cls) -> TelemetryRates:
        """For big fleets: 1 Hz positions, no targets or home."""
        return cls(
            heartbeat_hz=1.0,
            position_hz=1.0,
            target_hz=0.0,
            status_hz=0.2,
            demand_hz=1.0,
            home_hz=0.0,
        )


class SimFleet:
    def __init__(
        self,
        specs: list[VehicleSpec],
        *,
        gcs: list[tuple[str, int]],
        origin: GeoPoint,
        speed: float = 1.0,
        rates: TelemetryRates = TelemetryRates(),
        limits: MotionLimits = DEFAULT_LIMITS,
        radio: Radio = DEFAULT_RADIO,
        events: list[FaultEvent] | None = None,
        seed: int = 0,
        signing_key: bytes | None = None,
        bind_host: str = "127.0.0.1",
        base_port: int | None = None,
        physics_dt_s: float = 0.05,
        unique_ids: bool = True,
        link: LinkUrl | None = None,
        transport_factory: TransportFactory | None = None,
    ):
        if unique_ids and len({s.system_id for s in specs}) != len(specs):
            raise ValueError("two simulated vehicles share a system id")
        if any(not 1 <= s.system_id <= 255 for s in specs):
            raise ValueError("MAVLink system ids are 1..255")
        self.clock = SimClock(speed)
        self.state = FleetState(
            specs, self.clock.now()
        )  # now_s: read once per loop turn; vehicles use it
        self.origin = origin
        self.gcs_addresses = list(gcs)
        self.link_url = link  # None: a UDP socket per vehicle; else every vehicle on this one link
        self.transport_factory = transport_factory or open_transport
        self.shared_link: SharedLink | None = None
        self.rates = rates
        self.limits = limits
        self.radio = radio
        self.seed = seed
        self.signing_key = signing_key
        self.bind_host = bind_host
        self.base_port = base_port
        self.physics_dt_s = physics_dt_s
        self.stats = FleetStats()
        self.context = SimContext(
            self.clock,
            origin,
            signing_key,
            seed,
            self.gcs_addresses,
            shared_link=link is not None,
            stats=self.stats,
        )
        self.vehicles = [SimVehicle(s, self.context, self.state, i) for i, s in enumerate(specs)]
        for v in self.vehicles:
            if not v.spec.airborne:
                self.pos[v.idx, 2] = v.home_enu[2]
                self.target[v.idx] = self.pos[v.idx]
        self.by_id = {v.sysid: v for v in self.vehicles}
        self.sysids = np.array([v.sysid for v in self.vehicles])
        self._fgw = next((v for v in self.vehicles if v.spec.role == "fgw"), None)
        self.events = sorted(events or [], key=lambda e: e.at_s)
        self._undo: list[tuple[float, Callable[[], None]]] = []
        self.monitor = LinkMonitor()

    # --- the fleet state's arrays, by their old names ---
    @property
    def now_s(self) -> float:
        return self.state.now_s

    @now_s.setter
    def now_s(self, t: float) -> None:
        self.state.now_s = t

    @property
    def pos(self) -> np.ndarray:
        return self.state.pos

    @property
    def vel(self) -> np.ndarray:
        return self.state.vel

    @property
    def target(self) -> np.ndarray:
        return self.state.target

    @property
    def armed(self) -> np.ndarray:
        return self.state.armed

    @property
    def landed(self) -> np.ndarray:
        return self.state.landed

    @property
    def crashed_until(self) -> np.ndarray:
        return self.state.crashed_until

    @property
    def txpwr(self) -> np.ndarray:
        return self.state.txpwr

    @property
    def demand_mbps(self) -> np.ndarray:
        return self.state.demand_mbps

    @property
    def watch(self) -> set[int]:
        return self.state.watch

    # --- lifecycle ---
    async def start(self) -> SimFleet:
        if self.link_url is not None:
            self.shared_link = SharedLink(self.transport_factory(self.link_url))
            for v in self.vehicles:
                await v.attach(self.shared_link.port())
            await self.shared_link.start()
            return self
        for v in self.vehicles:
            port = 0 if self.base_port is None else self.base_port + v.sysid
            await v.attach(UdpTransport(None, bind=(self.bind_host, port)))
        return self

    @property
    def shared_link_address(self) -> tuple[str, int] | None:
        return self.shared_link.transport.local_address if self.shared_link is not None else None

    def close(self) -> None:
        for v in self.vehicles:
            v.detach()
        if self.shared_link is not None:
            self.shared_link.transport.close()

    # --- views ---
    @property
    def fgw(self) -> SimVehicle | None:
        return self._fgw

    @property
    def fgws(self) -> list[SimVehicle]:
        """Every FGW (role "fgw"); each FAP is served by the nearest (:meth:`links`)."""
        return [v for v in self.vehicles if v.spec.role == "fgw"]

    def _serving_fgw_idx(self, fap_idx: np.ndarray) -> np.ndarray:
        """The state index of the FGW nearest to each FAP of ``fap_idx`` (its serving FGW)."""
        g = np.array([v.idx for v in self.fgws])
        d = np.linalg.norm(
            self.state.pos[fap_idx][:, None, :] - self.state.pos[g][None, :, :], axis=2
        )
        return g[np.argmin(d, axis=1)]

    @property
    def faps(self) -> list[SimVehicle]:
        return [v for v in self.vehicles if v.spec.role == "fap"]

    def links(self) -> list[LinkState]:
        """Every FAP's link to the FGW right now (alive FAPs that report a demand)."""
        fgw = self.fgw
        if fgw is None:
            return []
        st = self.state
        idx = np.nonzero(st.is_fap & st.has_demand & (st.crashed_until <= st.now_s))[0]
        if not len(idx):
            return []
        g = self._serving_fgw_idx(idx)
        return link_states(
            st.pos[g],
            st.txpwr[g],
            [self.vehicles[i].sysid for i in idx],  # type: ignore[arg-type]
            st.pos[idx],
            st.txpwr[idx],
            st.demand_mbps[idx] * 1e6,
            frequency_hz=self.radio.frequency_hz,
            noise_dbm=self.radio.noise_dbm,
            mcs_table=self.radio.mcs_table,
        )

    def tx_powers_dbm(self) -> dict[int, float]:
        return {v.sysid: v.tx_power_dbm for v in self.vehicles}

    # --- faults ---
    def _apply(self, e: FaultEvent) -> None:
        v = self.by_id.get(e.vehicle)
        if v is None:
            log.warning("fault %s for unknown system %d ignored", e.kind, e.vehicle)
            return
        now = self.clock.now()
        until = now + e.duration_s if e.duration_s > 0 else math.inf
        log.info(
            "fault at %.1f s: system %d %s for %s s", now, e.vehicle, e.kind, e.duration_s or "ever"
        )
        if e.kind == "crash":
            v.crash(until)
        elif e.kind == "reboot":
            v.reboot(float(e.params.get("down_s", 3.0)))
        elif e.kind == "gps_jump":
            ang = v.rng.uniform(0, 2 * math.pi)
            d = float(e.params.get("jump_m", 30.0))
            v.gps_jump, v.gps_jump_until = (
                np.array([d * math.cos(ang), d * math.sin(ang), 0.0]),
                until,
            )
        elif e.kind == "gps_nan":
            v.gps_nan_until = until
        elif e.kind == "battery":  # params: pct (the charge now), drain_pct_per_min (optional)
            v.battery_pct = float(e.params.get("pct", 20.0))
            if "drain_pct_per_min" in e.params:
                v.spec.battery_drain_pct_per_min = float(e.params["drain_pct_per_min"])
        elif e.kind == "demand_spike":
            v.spike_factor, v.spike_until = float(e.params.get("factor", 3.0)), until
        elif e.kind == "pilot":
            p = e.params
            way = (p["x"], p["y"], p["z"]) if all(k in p for k in "xyz") else None
            v.pilot_take_over(e.mode, way)
        elif e.kind == "link":
            old = v.spec.link
            new = LinkFaults(**{k: float(x) for k, x in e.params.items()})
            v.pipe_out.faults = v.pipe_in.faults = new
            if math.isfinite(until):

                def undo(v: SimVehicle = v, old: LinkFaults = old) -> None:
                    v.pipe_out.faults = v.pipe_in.faults = old

                self._undo.append((until, undo))

    # --- the loop ---
    def tick(self, now: float, dt: float) -> None:
        """One physics step plus whatever is due at ``now`` (simulated seconds)."""
        while self.events and self.events[0].at_s <= now:
            self._apply(self.events.pop(0))
        for due, fn in [u for u in self._undo if u[0] <= now]:
            fn()
            self._undo.remove((due, fn))
        st = self.state
        st.active = st.armed & ~st.landed & (st.crashed_until <= now)
        st.pos, st.vel = step(st.pos, st.vel, st.target, st.active, dt, self.limits)
        self.stats.steps += 1

    def update_modes(self, now: float) -> None:
        st = self.state
        for i in list(st.watch):
            self.vehicles[i].update(now)
        if self.monitor.enabled:
            fgw = self.fgw
            idx = np.nonzero(st.is_fap & st.has_demand & (st.crashed_until <= now))[0]
            if fgw is not None and len(idx):
                g = self._serving_fgw_idx(idx)
                _, snr, req, _, served = link_arrays(
                    st.pos[g],
                    st.txpwr[g],
                    st.pos[idx],
                    st.txpwr[idx],  # type: ignore[arg-type]
                    st.demand_mbps[idx] * 1e6,
                    frequency_hz=self.radio.frequency_hz,
                    noise_dbm=self.radio.noise_dbm,
                    mcs_table=self.radio.mcs_table,
                )
                self.monitor.observe_arrays(self.sysids[idx], snr, req, served)

    def geodetic(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Venue ENU (N, 3) -> latitude, longitude (degrees), altitude AMSL (m), vectorised."""
        o = self.origin
        lat, lon, alt = pymap3d.enu2geodetic(
            enu[:, 0], enu[:, 1], enu[:, 2], o.lat_deg, o.lon_deg, o.alt_amsl_m
        )
        return np.asarray(lat), np.asarray(lon), np.asarray(alt)

    def _positions(self, _: object) -> None:
        """Every alive vehicle's position messages, one vectorised geodetic conversion for all."""
        alive = [v for v in self.vehicles if v.alive]
        if not alive:
            return
        lat, lon, alt = self.geodetic(np.array([v.reported_enu() for v in alive]))
        for v, a, b, c in zip(alive, lat.tolist(), lon.tolist(), alt.tolist(), strict=True):
            v.send_position(a, b, c)

    async def run(self) -> None:
        """Run until cancelled: physics, mode rules at 10 Hz, telemetry at its rates."""
        clock = self.clock
        streams: list[tuple[float, Callable[[SimVehicle], None]]] = [
            (self.rates.heartbeat_hz, SimVehicle.send_heartbeats),
            (self.rates.position_hz, self._positions),
            (self.rates.target_hz, SimVehicle.send_target),
            (self.rates.status_hz, SimVehicle.send_status),
            (self.rates.demand_hz, SimVehicle.send_demand),
            (self.rates.home_hz, SimVehicle.send_home),
        ]
        streams = [(hz, fn) for hz, fn in streams if hz > 0]
        now = clock.now()
        due = [now] * len(streams)
        next_update = now
        last = now
        dt_sim = max(self.physics_dt_s, 0.005 * clock.speed)  # at most ~200 real steps per second
        while True:
            now = self.state.now_s = clock.now()
            dt = min(now - last, 0.25)
            last = now
            self.tick(now, dt)
            if now >= next_update:
                self.update_modes(now)
                next_update = max(next_update + 0.1, now - 0.1)
            for k, (hz, fn) in enumerate(streams):
                if now >= due[k]:
                    if fn == self._positions:
                        self._positions(None)
                    else:
                        for v in self.vehicles:
                            if v.alive:
                                fn(v)
                    period = 1.0 / hz
                    due[k] = due[k] + period if due[k] + period > now - period else now + period
            wait = clock.real_s(dt_sim) - (clock.real_s(clock.now() - now))
            if wait < 0:
                self.stats.late_steps += 1
            await asyncio.sleep(max(wait, 0.0))


@dataclass
class Measured:
    vehicles: int
    speed: float
    sim_s: float
    wall_s: float
    cpu_s: float
    messages: int = 0

    @property
    def cpu_share(self) -> float:
        return self.cpu_s / self.wall_s

    @property
    def messages_per_sim_s(self) -> float:
        return self.messages / self.sim_s


async def measure(fleet: SimFleet, wall_s: float) -> Measured:
    """Run ``fleet`` for ``wall_s`` real seconds; CPU time of this process and simulated time."""
    await fleet.start()
    task = asyncio.create_task(fleet.run())
    await asyncio.sleep(min(0.5, wall_s / 4))  # warm up
    c0, w0, s0 = time.process_time(), time.monotonic(), fleet.clock.now()
    n0 = fleet.stats.messages_sent
    await asyncio.sleep(wall_s)
    m = Measured(
        len(fleet.vehicles),
        fleet.clock.speed,
        fleet.clock.now() - s0,
        time.monotonic() - w0,
        time.process_time() - c0,
        fleet.stats.messages_sent - n0,
    )
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        pass
    fleet.close()
    return m
