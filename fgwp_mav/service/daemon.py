"""The edge daemon: telemetry -> F-GWP -> setpoints and TX power, until SIGINT/SIGTERM.

One ``asyncio.TaskGroup`` holds the fleet link (with its own tasks), the planner loop, the current
transition, the status view and the optional metrics endpoint.

* The planner runs every ``period_s``, and at once on a significant change (the set of FAPs, a
  demand, a FAP target; see :func:`planner.significant_change`).
* A new plan outside the hysteresis cancels the transition in progress (a cancelled power-down
  never lowers the power) and starts its own, make-before-break (:mod:`dispatcher`). While a
  transition is under way the hysteresis compares with its plan (target, final power, FAPs),
  not with the powers held on the way, so a detour or a climb is not re-planned every period.
* **Degradation**: a lost FAP is left out and the plan redone; a lost FGW raises an alarm and,
  by ``lost_fgw_policy``: ``hold`` keeps every power and the last target (the FGW picks it up when
  it comes back, and the plan is redone at once), ``p_max`` also raises every FAP to ``p_max`` so
  that a returning FGW finds them reachable wherever it is. Infeasible demand: ``p_max`` and the
  smallest-shortfall position, the under-served FAPs reported. Stale demand: see the planner.
* **Plausibility** (:func:`planner.implausible_position`): a FAP far from the venue or jumping
  faster than ``max_speed_m_s`` is left out, the reason in the decision log.
* **Planning errors** back off (1 s, 2 s, ... 30 s), logged once with a count (:mod:`backoff`).
* **Decision log**: written by its own thread; a failing disk is an alarm of its own and control
  goes on (:mod:`decision_log`).
* **Shutdown** (SIGINT, SIGTERM and SIGHUP alike): the FGW is switched to hold (always sent, and
  confirmed from a heartbeat heard after the command, with a timeout) before the setpoint stream
  stops; a restart rebuilds its state from telemetry and the vehicles' parameters.
* **Operator override** (:mod:`safety`): a mode change of the FGW the service did not make is
  latched: no mode command from then on (not at shutdown either), the network follows the pilot
  (the power the FGW's actual position needs), hand-back by ``[safety] override_resume``.
* **Several FGWs** (``[fleet] gateway = [1, 8]``, :mod:`multi_fgw`): one setpoint stream, target,
  latch and preflight per FGW, one common power, the transition's power held until every FGW
  arrived.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fleet.fleet import Fleet, FleetConfig
from fleet.link import LinkConfig, parse_endpoint
from fleet.offboard import AltitudeFrame
from fleet.registry import VehicleSnapshot
from fleet.tlog import TlogRecorder

from .alarms import Alarm, AlarmLog
from .backoff import RepeatedFailure
from .calm import calm_plan
from .config import ServiceConfig
from .decision_log import DecisionLog
from .dispatcher import Dispatcher, DispatchOutcome, FleetPort, MavlinkPort
from .multi_calm import calm_plan_multi
from .observe import RecentDecisions
from .planner import (
    Fix,
    Plan,
    next_fixes,
    origin_of,
    plan,
    reason_class,
    significant_change,
)
from .preflight import Preflight
from .radio_limits import max_demand_mbps
from .safety import FOLLOW_WAKE_M, FgwMotion, SafePort, Safety, follow_lookahead_m, follow_power_dbm
from .startup import StartupError, check_startup, one_line_startup_error
from .tlog_wiring import start_tlog

log = logging.getLogger("fgwp_mav.daemon")
CANCEL_AGAIN_S = 0.5  # a transition still running this long after its cancel is cancelled again


def fleet_config(cfg: ServiceConfig) -> FleetConfig:
    m, f = cfg.mavlink, cfg.fleet
    from pathlib import Path

    listen = parse_endpoint(m.listen) if m.listen else None
    links = tuple(m.links)
    if (
        listen is not None and listen.mode != "udpin"
    ):  # `listen` as the one-link shorthand of any kind
        links = (listen, *links)
        listen = None
    return FleetConfig(
        link=LinkConfig(
            listen=listen,
            links=links,
            forward=tuple(m.forward),
            forward_commands=m.forward_commands,
            read_only=cfg.dispatch.dry_run,  # a dry run: nothing that changes a vehicle goes out
            peers=tuple(parse_endpoint(p) for p in m.peers),
            system_id=m.system_id,
            component_id=m.component_id,
            allowed_systems=f.allowed_systems,
            max_datagrams_per_s_per_peer=m.max_datagrams_per_s_per_peer,
        ),
        origin=origin_of(cfg),
        heartbeat_timeout_s=f.heartbeat_timeout_s,
        demand_stale_s=f.demand_stale_s,
        param_timeout_s=f.param_timeout_s,
        param_retries=f.param_retries,
        command_timeout_s=f.command_timeout_s,
        command_retries=f.command_retries,
        setpoint_rate_hz=f.setpoint_rate_hz,
        altitude_frame=AltitudeFrame(f.altitude_frame),
        mode_timeout_s=cfg.dispatch.mode_timeout_s,
        signing_key_file=Path(m.signing_key_file) if m.signing_key_file else None,
        max_demand_mbps=max_demand_mbps(cfg),
    )


@dataclass
class DaemonState:
    """What the status view and the metrics read."""

    started_s: float = field(default_factory=time.monotonic)
    plans: int = 0
    dispatches: int = 0
    last_plan: Plan | None = None
    last_plan_s: float | None = None
    last_outcome: DispatchOutcome | None = None
    last_reason: str = ""
    alarms: list[str] = field(default_factory=list)  # the plain-text view of the last few
    alarm_log: AlarmLog = field(default_factory=AlarmLog)  # structured, bounded (service/alarms.py)
    planner_beat_s: float | None = (
        None  # the planner loop's heartbeat (monotonic), for the watchdog
    )
    solve_ms: list[float] = field(default_factory=list)
    fgw_lost: bool = False
    stopping: bool = False
    errors: int = 0
    follow_from_enu_m: tuple[float, float, float] | None = (
        None  # where the last follow plan saw the FGW
    )
    follow_moved: bool = False  # latched and the FGW moved FOLLOW_WAKE_M since: plan at once
    would: str = ""  # a dry run: the last "dry run: would fly ..." line


class Daemon:
    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        port_factory: Callable[[Fleet], FleetPort] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.cfg = cfg
        self.clock = clock
        self.state = DaemonState()
        self._offboard_refused: set[int] = set()  # FGWs whose refusal of offboard is alarmed
        self._custom_port = port_factory
        self.port_factory = port_factory or (lambda fl: MavlinkPort(fl, cfg))
        self.fleet: Fleet | None = None
        self.dispatcher: Dispatcher | None = None
        self.preflight: Preflight | None = None
        lg = cfg.log
        self.decisions = RecentDecisions(
            DecisionLog(  # + an in-memory ring for the views
                lg.decision_log,
                max_bytes=int(lg.decision_log_max_mb * (1 << 20)),
                keep=lg.decision_log_keep,
                full_every=lg.decision_log_full_every,
                buffer_lines=lg.decision_log_buffer_lines,
                on_alarm=lambda text: self._alarm(text, "decision_log"),
            )
        )
        self.fixes: dict[
            int, Fix
        ] = {}  # each FAP's last plausible position (the jump gate's reference)
        self.planning = RepeatedFailure(
            log, "planning", base_s=min(cfg.planner.period_s, 1.0), cap_s=30.0
        )
        self.tlog: TlogRecorder | None = None
        self._excluded: dict[int, str] = {}  # FAP -> the class of why the last plan left it out
        self.safety = Safety(cfg)
        self._transition: asyncio.Task | None = None
        self.multi: Any = None  # service/multi_fgw.MultiDispatch with several FGWs
        self._stop = asyncio.Event()
        self._wake = asyncio.Event()

    def stop(self) -> None:
        self._stop.set()

    # --- the run ---
    async def run(self, *, ready: Callable[[Daemon], None] | None = None) -> None:
        async with Fleet.open(fleet_config(self.cfg)) as fleet:
            self.fleet = fleet
            self.tlog = start_tlog(self.cfg, fleet, self._alarm)
            mavsdk_ports: list[Any] = []  # every FGW through MAVSDK: one MavsdkPort each
            if self.cfg.fleet.fgw_backend == "mavsdk" and self._custom_port is None:
                from .mavsdk_port import connect_all

                if ready:
                    ready(self)  # the FGW must be out there before MAVSDK can find it
                    ready = None
                mavsdk_ports = await connect_all(fleet, self.cfg)
                port: FleetPort = mavsdk_ports[0]
            else:
                port = self.port_factory(fleet)
            gw = self.cfg.fleet.gateway_id
            dry_ports: dict[int, FleetPort] = {}
            if self.cfg.dispatch.dry_run:  # every FGW's port reads and sends nothing (dry_run.py)
                from .dry_run import DryRunPort

                port = DryRunPort(port, gw, self.cfg)
                for sid in self.cfg.fleet.gateways[1:]:
                    inner = MavlinkPort(fleet, self.cfg)
                    inner.gw = sid
                    dry_ports[sid] = DryRunPort(inner, sid, self.cfg)
            unwatch = self.safety.attach(fleet.link)
            port = SafePort(
                port, self.safety, self._planned_fap_positions, lambda: fleet.offboard.stop(gw)
            )
            self.safety.on_event(self._on_safety_event)
            self.safety.on_position(self._on_fgw_position)
            self.dispatcher = Dispatcher(port, self.cfg, self.clock, registry=fleet.registry)
            unwatch_more = self._attach_more_fgws(
                fleet, port, dry_ports or {p.gw: p for p in mavsdk_ports}
            )
            fleet.registry.on_event(self._on_vehicle_event)
            self.preflight = Preflight(fleet, self.cfg, self._alarm, self.clock)
            self.preflight.start()
            fleet.on_alarm(
                lambda kind, text: self._alarm(text, kind=kind)
            )  # address/identity conflicts, links down
            if ready:
                ready(self)
            try:
                async with asyncio.TaskGroup() as tg:
                    planner = tg.create_task(self._planner_loop(), name="planner")
                    await self._stop.wait()
                    self.state.stopping = True
                    planner.cancel()
                    if self._transition is not None:
                        self._transition.cancel()
            finally:
                self.preflight.close()
                await self._shutdown(port)
                if self.tlog is not None:
                    await asyncio.to_thread(self.tlog.stop)
                unwatch()
                unwatch_more()
                await asyncio.to_thread(self.decisions.close)
                for mp in mavsdk_ports:
                    await mp.close()

    async def _shutdown(self, port: FleetPort) -> None:
        """Hold the FGW before the stream stops (PX4 would fail-safe otherwise)."""
        assert self.fleet is not None
        gw = self.cfg.fleet.gateway_id
        if self.cfg.dispatch.dry_run:  # nothing was flown: no stream to hand over, no mode command
            log.info("shutdown: dry run: no hold sent (the FGW was never commanded)")
            return
        if self.safety.latched:
            log.warning("shutdown: operator override latched: no mode command sent to the FGW")
        elif port.fgw_alive() and (gw in self.fleet.offboard.streams or port.fgw_offboard()):
            try:
                async with asyncio.timeout(self.cfg.dispatch.mode_timeout_s + 2.0):
                    res = await port.hold_fgw()
                log.info("shutdown: FGW hold %s (%s)", res.status, res.detail)
            except TimeoutError:
                log.error("shutdown: FGW hold not confirmed in time")
        self.fleet.offboard.stop(gw)
        if self.multi is not None:
            from .multi_fgw import shutdown_more

            await shutdown_more(self.multi, self.fleet, self.cfg.dispatch.mode_timeout_s + 2.0)

    def _attach_more_fgws(
        self, fleet: Fleet, port: FleetPort, inner_ports: dict[int, FleetPort]
    ) -> Callable[[], None]:
        """Several FGWs (``[fleet] gateway = [..]``): one Safety and SafePort for each of the
        others (service/multi_fgw.py; over ``inner_ports[sid]`` when given, e.g. MAVSDK); the
        first keeps the daemon's own."""
        gws = self.cfg.fleet.gateways
        if len(gws) < 2:
            return lambda: None
        from .multi_fgw import MultiDispatch, more_fgw_ports

        assert self.dispatcher is not None
        ports, safeties, unwatch = more_fgw_ports(
            fleet,
            self.cfg,
            self._planned_fap_positions,
            self._on_safety_event,
            self._wake.set,
            inner_ports=inner_ports,
        )
        self.multi = MultiDispatch(
            self.dispatcher,
            {gws[0]: port, **ports},
            {gws[0]: self.safety, **safeties},
            self.cfg,
            fleet.registry,
        )
        for sid in gws[
            1:
        ]:  # the audit, fence and flight gate of each FGW (the first: self.preflight)
            self.multi.preflights[sid] = pf = Preflight(
                fleet, self.cfg, self._alarm, self.clock, gw=sid
            )
            pf.start(identity=False)

        def detach() -> None:
            unwatch()
            for pf in self.multi.preflights.values():
                pf.close()

        return detach

    def _on_vehicle_event(self, what: str, v: Any) -> None:
        if v.system_id in self.cfg.fleet.gateways:
            if what == "lost":
                self.state.fgw_lost = True
                self._alarm(
                    f"FGW (system {v.system_id}) lost: policy {self.cfg.dispatch.lost_fgw_policy}",
                    "fgw_lost",
                    v.system_id,
                    True,
                )
            elif what == "returned":
                self.state.fgw_lost = False
                self._alarm(
                    f"FGW (system {v.system_id}) back: planning again",
                    "fgw_lost",
                    v.system_id,
                    False,
                )
        elif what in ("lost", "returned"):
            self._alarm(
                f"FAP (system {v.system_id}) "
                + ("lost: left out of the plan" if what == "lost" else "back"),
                "fap_lost",
                v.system_id,
                what == "lost",
            )
        self._wake.set()  # a FAP lost or back: plan at once

    def _planned_fap_positions(self) -> list[tuple[float, float, float]]:
        p = self.state.last_plan
        return [f.position_enu_m for f in p.faps] if p else []

    def _on_safety_event(self, what: str, s: Safety) -> None:
        if what == "latched":
            self._alarm(s.alarm_text(), "operator_override", s.gw, True)
            if self._transition is not None and not self._transition.done():
                self._transition.cancel()  # a cancelled power-down never lowers the power
        elif what == "crossed":  # our own late offboard command, not the pilot's hand-back
            self._alarm(s.crossing_text(), "operator_override", s.gw, True)
        elif what == "resumed":
            self._alarm(
                f"operator hand-back: FGW (system {s.gw}) in "
                f"{s.latch.last.mode if s.latch.last else '?'}, "
                "position confirmed: dispatching the plan again",
                "operator_override",
                s.gw,
                False,
            )
            if self.dispatcher is not None:
                self.dispatcher.target_enu = (
                    None  # the FGW is wherever the pilot left it: dispatch again
                )
        self.state.follow_from_enu_m = None
        self._wake.set()

    def _on_fgw_position(self, m: FgwMotion) -> None:
        last = self.state.follow_from_enu_m
        if self.safety.latched and last is not None and math.dist(m.enu_m, last) >= FOLLOW_WAKE_M:
            self.state.follow_from_enu_m = None
            self.state.follow_moved = True
            self._wake.set()

    def _alarm(
        self,
        text: str,
        kind: str = "other",
        system_id: int | None = None,
        active: bool | None = None,
    ) -> None:
        """Raise (``active`` True), clear (False) or report (None) an alarm of ``kind`` (see
        :data:`alarms.ALARM_KINDS`), kept in ``state.alarm_log`` and, as text, ``state.alarms``."""
        log.warning("ALARM %s", text)
        a = Alarm(time.time(), kind, text, system_id, active)
        self.state.alarm_log.add(a)
        self.state.alarms = (self.state.alarms + [a.line()])[-5:]

    def snapshot(self) -> dict[int, VehicleSnapshot]:
        assert self.fleet is not None
        return self.fleet.registry.snapshot()

    async def _planner_loop(self) -> None:
        """Plan every ``period_s`` on absolute deadlines (no drift: N periods take N x period_s),
        and at once on a significant change; a failing plan backs off (:class:`RepeatedFailure`)."""
        assert self.fleet is not None and self.dispatcher is not None
        cfg = self.cfg
        period = cfg.planner.period_s
        next_t = self.clock()
        # not ``while True``: Python 3.11's wait_for returns the result instead of raising when a
        # cancel meets the wake-up in the same turn (the cancel is lost), so the stop is checked
        # here too, or a lost cancel at shutdown keeps this loop (and the FGW's hold) waiting
        while not self._stop.is_set():
            self.state.planner_beat_s = time.monotonic()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(0.1, max(next_t - self.clock(), 0.0))):
                    await self._wake.wait()
            self._wake.clear()
            snap = self.snapshot()
            now = self.clock()
            if not self.planning.may_run(now):
                continue
            reason = significant_change(cfg, self.state.last_plan, snap, self.fixes, now)
            if reason is None and self.state.follow_moved:
                reason = "FGW moved (operator override)"
            self.state.follow_moved = False
            if reason is None and now < next_t:
                continue
            if reason is None:
                # the next deadline, not now + period: a late wake-up does not accumulate
                next_t += period
                if next_t <= now:
                    next_t = now + period  # fell behind by a whole period: skip, do not burst
            else:
                next_t = now + period
            try:
                await self._plan_once(snap, reason or "period", now_s=now)
            except (
                Exception
            ) as e:  # a bug must not take the service down: logged once, counted, backed off
                self.state.errors += 1
                if self.planning.failed(e, self.clock()):
                    self._alarm(f"planning failed: {e!r} (retrying with back-off)", "planning")
            else:
                self.planning.succeeded()

    async def _plan_once(
        self, snap: dict[int, VehicleSnapshot], reason: str, *, now_s: float | None = None
    ) -> None:
        assert self.dispatcher is not None
        cfg = self.cfg
        now_s = self.clock() if now_s is None else now_s
        t0 = time.perf_counter()
        last, fixes = self.state.last_plan, self.fixes
        p = (
            await asyncio.to_thread(plan, cfg, snap, last, "exact", fixes, now_s)
            if len(snap) > 200
            else plan(cfg, snap, last, "exact", fixes, now_s)
        )
        self.fixes = next_fixes(fixes, p, snap, now_s)
        self._log_exclusions(p)
        dry = cfg.dispatch.dry_run  # a dry run: from where the last plan would have sent the FGW
        # calm flight: move only when it buys something, from where the FGW is bound (mid-
        # transition: its target, not the one it left; a dry run: where it would have been sent)
        p, _ = calm_plan(cfg, p, self.dispatcher.bound_enu)
        if self.multi is not None:  # ... with several FGWs, from where each was last sent
            p, _ = calm_plan_multi(
                cfg,
                p,
                self.dispatcher.would_targets_enu if dry else self.multi.targets_enu,
                self.multi.latched(),
            )
        plan_ms = (time.perf_counter() - t0) * 1e3
        self.state.plans += 1
        self.state.last_plan, self.state.last_plan_s = p, self.clock()
        self.state.solve_ms = (self.state.solve_ms + [p.solve_time_s * 1e3])[-100:]
        entry: dict[str, Any] = {
            "t": time.time(),
            "reason": reason,
            **plan_summary(p, snap),
            "plan_ms": plan_ms,
        }
        if dry:
            entry["dry_run"] = True
        if (
            self.state.fgw_lost
            or not self.dispatcher.port.fgw_alive()
            or (self.multi and not self.multi.all_alive())
        ):
            entry["action"] = "none: FGW lost"
            if cfg.dispatch.lost_fgw_policy == "p_max" and p.faps:
                res = await self.dispatcher.set_power(
                    [f.system_id for f in p.faps], cfg.radio.p_max_dbm
                )
                entry["action"] = "FGW lost: FAPs to p_max"
                entry["confirmed"] = {str(s): r.status.value for s, r in res.items()}
            await self.decisions.write(entry)
            return
        block = self.preflight.gate(snap) if self.preflight is not None else None
        for sid, pf in self.multi.preflights.items() if self.multi is not None else ():
            why_not = pf.gate(snap)  # every FGW's gate (each alarms on its own change)
            if block is None and why_not is not None:
                block = f"FGW {sid}: {why_not}"
        if block is not None:  # not fit to fly: no setpoint, no mode command, powers as they are
            entry["action"] = f"none: FGW not flown: {block}"
            await self.decisions.write(entry)
            return
        if self.multi is not None:  # several FGWs: per-FGW latches, one transition for all
            await self._plan_multi(p, entry)
            return
        why = self.dispatcher.reason_to_dispatch(p)
        if self.safety.latched:
            await self._follow(p, entry, why)
            return
        if why is None:
            entry["action"] = "unchanged (hysteresis)"
            await self.decisions.write(entry)
            return
        await self._cancel_transition()
        if self.safety.latched:  # the pilot took over meanwhile
            await self._follow(p, entry, why)
            return
        self.state.last_reason = why
        self._transition = asyncio.create_task(self._dispatch(p, entry, why), name="transition")

    def _log_exclusions(self, p: Plan) -> None:
        """A line when a FAP is left out of the plan for a new reason (an implausible position,
        a stale demand, ...), and when it is planned again: not once per plan."""
        now = {s: reason_class(why) for s, why in p.excluded.items()}
        for s, c in sorted(now.items()):
            if self._excluded.get(s) != c:
                log.warning("FAP %d left out of the plan: %s", s, p.excluded[s])
        for s in sorted(self._excluded.keys() - now.keys()):
            log.info("FAP %d planned again (was: %s)", s, self._excluded[s])
        self._excluded = now

    async def _cancel_transition(self) -> None:
        """Cancel the transition in progress and wait for it (a power-down in progress never lowers
        once cancelled). Cancelled again every :data:`CANCEL_AGAIN_S` until it ends: Python 3.11's
        ``asyncio.wait_for`` loses a cancel that lands in the same turn as the result it awaited
        (a command's ACK, a parameter's echo), and the transition would fly on to its end (up to
        ``arrival_timeout_s``) with the planner waiting here, re-planning nothing meanwhile (its
        lowering is refused all the same: :func:`dispatcher.refuse_if_cancelled`)."""
        t = self._transition
        if t is None or t.done():
            return
        while not t.done():
            t.cancel()
            await asyncio.wait({t}, timeout=CANCEL_AGAIN_S)
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await t

    async def _plan_multi(self, p: Plan, entry: dict[str, Any]) -> None:
        why = (
            self.dispatcher.reason_to_dispatch(p)  # a dry run: against what it would have sent
            if self.cfg.dispatch.dry_run and self.dispatcher is not None
            else self.multi.reason_to_dispatch(p)
        )
        if why is None:
            entry["action"] = "unchanged (hysteresis)"
            await self.decisions.write(entry)
            return
        await self._cancel_transition()
        self.state.last_reason = why
        self._transition = asyncio.create_task(self._dispatch(p, entry, why), name="transition")

    async def _follow(self, p: Plan, entry: dict[str, Any], why: str | None) -> None:
        """Latched: nothing to the FGW; the common power follows the FGW's actual position (raised
        before it is needed, with the look-ahead of :func:`safety.follow_lookahead_m`)."""
        assert self.dispatcher is not None
        cfg, d, m = self.cfg, self.dispatcher, self.safety.motion
        pos = m.enu_m if m is not None else None
        look = follow_lookahead_m(m.speed_m_s if m is not None else 0.0, cfg.planner.period_s)
        faps = [(f.position_enu_m, f.demand_mbps) for f in p.faps]
        power = follow_power_dbm(pos, faps, cfg, look)
        self.state.follow_from_enu_m = pos
        entry["action"] = "none: operator override"
        entry["would"] = {
            "dispatch": why or "unchanged (hysteresis)",
            "fgw_target_enu_m": p.fgw_target_enu_m,
            "tx_power_dbm": p.tx_power_dbm,
        }
        entry["override"] = {
            "reason": self.safety.latch.reason,
            "pilot_mode": self.safety.latch.pilot_mode,
            "fgw_position_enu_m": pos,
            "lookahead_m": round(look, 3),
            "needed_here_dbm": follow_power_dbm(pos, faps, cfg, 0.0),
            "follow_power_dbm": power,
        }
        if p.faps:
            uavs = d.uavs(p)
            up = [s for s in uavs if d.power_dbm.get(s, -math.inf) < power - 1e-9]
            step = max(cfg.planner.power_threshold_db, cfg.radio.tx_power_step_db)
            down = [s for s in uavs if s in d.power_dbm and d.power_dbm[s] >= power + step - 1e-9]
            res = {}
            if up:  # raise first: the look-ahead covers the way until the next plan
                res.update(await d.set_power(up, power))
            if down and not up:  # never below what the position (plus the look-ahead) needs
                res.update(await d.set_power(down, power))
            if res:
                entry["action"] = (
                    f"operator override: power {'raised' if up else 'lowered'} to {power:g} dBm "
                    "for the FGW's position"
                )
                entry["confirmed"] = {str(s): r.status.value for s, r in res.items()}
        await self.decisions.write(entry)

    async def _dispatch(self, p: Plan, entry: dict[str, Any], why: str) -> None:
        assert self.dispatcher is not None
        if self.safety.latched and self.multi is None:
            return
        try:
            out = await (
                self.multi.apply(p)
                if self.multi is not None  # the transition lasts until arrival
                and not self.cfg.dispatch.dry_run  # a dry run: the dispatcher's would, for all
                else self.dispatcher.apply(p, wait_arrival=True)
            )
        except asyncio.CancelledError:
            entry["action"] = "cancelled by a newer plan"
            await self.decisions.write(entry)
            raise
        except Exception as e:
            self.state.errors += 1
            log.exception("dispatch failed")
            self._alarm(f"dispatch failed: {e!r}", "dispatch")
            return
        self.state.dispatches += 1
        self.state.last_outcome = out
        self._note_offboard(out)
        entry.update(outcome_summary(out, why))
        await self.decisions.write(entry)
        if out.dry_run:
            self.state.would = out.detail
            log.info("%s", out.detail)
            return
        log.info(
            "dispatched %s: %s dBm to (%.2f, %.2f, %.2f), %s",
            p.status,
            out.power_dbm,
            *(out.target_enu_m or (0, 0, 0)),
            out.action,
        )

    def _note_offboard(self, out: DispatchOutcome) -> None:
        """An alarm (``offboard_refused``) when an FGW refuses offboard control: the transition
        then flies nothing and keeps the power up, and every later plan retries, so without it
        the operator would see only the decision log. Raised once per FGW, cleared when that FGW
        is under offboard control in a later dispatch (a mode confirmed, or the transition
        arrived). The override latch's own refusals are not the vehicle's and do not count."""
        if out.dry_run:
            return
        results = ([out.mode] if out.mode is not None else []) + list(out.modes.values())
        refused = {
            r.system_id: r
            for r in results
            if not r.ok and not r.detail.startswith("not sent: operator override")
        }
        for sid, r in refused.items():
            if sid not in self._offboard_refused:
                self._offboard_refused.add(sid)
                self._alarm(
                    f"FGW (system {sid}) refused offboard control ({r.status}: {r.detail}): "
                    "not flown, the power stays up; every plan retries (check its setpoint "
                    "stream, its pre-arm state and its RC)",
                    kind="offboard_refused",
                    system_id=sid,
                    active=True,
                )
        flown = {r.system_id for r in results if r.ok}
        for sid in sorted(self._offboard_refused - set(refused)):
            if sid in flown or out.arrived:
                self._offboard_refused.discard(sid)
                self._alarm(
                    f"FGW (system {sid}) under offboard control again",
                    kind="offboard_refused",
                    system_id=sid,
                    active=False,
                )


def plan_summary(p: Plan, snap: dict[int, VehicleSnapshot]) -> dict[str, Any]:
    return {
        # rounded (positions to 1 mm, ages: see _ds) so that a delta line holds only what changed
        "snapshot": {
            str(s): {
                "alive": v.alive,
                "mode": v.mode,
                "position": _mm(v.position_enu_m),
                "position_age_s": _ds(v.position_age_s),
                "target": _mm(v.target_enu_m),
                "demand_mbps": v.demand_mbps,
                "demand_age_s": _ds(v.demand_age_s),
            }
            for s, v in snap.items()
        },
        "faps": [f.system_id for f in p.faps],
        "excluded": {str(k): v for k, v in p.excluded.items()},
        "status": p.status,
        "fgw_target_enu_m": p.fgw_target_enu_m,
        "tx_power_dbm": p.tx_power_dbm,
        "required_tx_power_dbm": p.placement.required_tx_power_dbm if p.placement else None,
        "underserved": p.placement.underserved if p.placement else [],
        # keyed by system id as a string, as "confirmed", "excluded" and "snapshot" are
        "margins_db": (
            {f.id.removeprefix("fap"): round(f.dispatch_margin_db, 3) for f in p.placement.faps}
            if p.placement
            else {}
        ),
        "solve_ms": p.solve_time_s * 1e3,
        "notes": p.notes,
    }


def _mm(p: tuple[float, float, float] | None) -> list[float] | None:
    return None if p is None else [round(x, 3) for x in p]


def _ds(age_s: float | None) -> int | None:
    """Ages as logged: 0 while under 2 s (telemetry at 1 Hz or faster), else whole seconds (floor):
    enough to tell fresh from stale, and steady while telemetry flows (small delta lines)."""
    return None if age_s is None else (0 if age_s < 2.0 else math.floor(age_s))


def outcome_summary(out: DispatchOutcome, why: str) -> dict[str, Any]:
    """The decision log's (and ``dispatch --json``'s) view of one dispatch; a dry run's adds
    ``"dry_run": true`` and ``"dry_run_would"`` (what it would have sent, :mod:`dry_run`)."""
    dry = (
        {"dry_run": True, "dry_run_would": {"text": out.detail, **out.would}} if out.dry_run else {}
    )
    return {
        **dry,
        "action": out.action,
        "why": why,
        "sent_ms": out.sent_s * 1e3,
        "elapsed_ms": out.elapsed_s * 1e3,
        "confirmed": {
            str(s): {"status": r.status.value, "value": r.value, "attempts": r.attempts}
            for s, r in {**out.power_results, **out.lowered}.items()
        },
        "mode": out.mode.status.value if out.mode else None,
        "arrived": out.arrived,
        "detail": out.detail,
        "all_confirmed": out.all_confirmed,
        **(
            {
                "fgw_targets_enu_m": out.targets_enu_m,
                "transition": out.transition,
                "modes": {k: r.status.value for k, r in out.modes.items()},
            }
            if out.targets_enu_m
            else {}
        ),
    }


# --- the views, metrics and systemd: service/view.py, service/metrics.py, service/web.py,
# service/systemd.py (metric families of other modules go into metrics.DaemonCollector) ---------


async def run_daemon(cfg: ServiceConfig, *, live: bool = False) -> int:
    """The daemon until SIGINT, SIGTERM or SIGHUP (all three: hold the FGW, then exit 0). A
    resource it cannot have raises :class:`StartupError` (one line; the CLI exits 1)."""
    try:
        async with asyncio.timeout(15.0):
            await asyncio.to_thread(check_startup, cfg)
    except TimeoutError:
        raise StartupError(
            "start-up checks did not finish in 15 s (name resolution of a listen host?)"
        ) from None
    if cfg.planner.solver_kernel == "numba":
        await warm_solver_kernel()
    try:
        return await _run_daemon(cfg, live=live)
    except (
        BaseExceptionGroup
    ) as eg:  # the TaskGroup wraps what failed (e.g. a port taken since the check)
        one = one_line_startup_error(eg)
        if one is None:
            raise
        raise one from None


async def warm_solver_kernel() -> float:
    """``[planner] solver_kernel = "numba"``: load (or compile) the exact solver's kernels now,
    before any setpoint stream runs (it holds the interpreter for about a second, 10-15 s the
    first time after an install); every later solve of the process uses them. The seconds it
    took; :class:`StartupError` when numba is missing or cannot compile here."""
    from ..placement import fast

    took_s = await asyncio.to_thread(fast.warm_up)
    if fast.kernel() is None:
        raise StartupError(
            'planner.solver_kernel = "numba": the compiled kernels are not available (numba not '
            "installed: pip install 'fgwp-mav[fast]'; FGWP_MAV_NO_NUMBA set; or numba cannot "
            'compile here); use "numpy"'
        )
    log.info("the exact solver's compiled kernels are ready (%.2f s)", took_s)
    return took_s


async def _run_daemon(cfg: ServiceConfig, *, live: bool = False) -> int:
    from .metrics import serve_metrics
    from .observe import Observer
    from .systemd import Notifier, supervise
    from .view import status_view

    d = Daemon(cfg)
    loop = asyncio.get_running_loop()
    for sig in (
        signal.SIGINT,
        signal.SIGTERM,
        signal.SIGHUP,
    ):  # SIGHUP: an SSH session dropped; hold too
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, d.stop)
    obs = Observer(d)
    link_open = asyncio.Event()
    notifier = Notifier.from_env()
    try:
        async with asyncio.TaskGroup() as tg:
            main = tg.create_task(d.run(ready=lambda _d: link_open.set()))
            extras = [tg.create_task(obs.run(), name="observer")]
            if notifier is not None:
                extras.append(tg.create_task(supervise(d, notifier, link_open), name="systemd"))
            if live:
                extras.append(tg.create_task(status_view(d, obs), name="view"))
            if cfg.metrics.listen:
                host, _, port = cfg.metrics.listen.rpartition(":")
                extras.append(
                    tg.create_task(serve_metrics(d, host, int(port), obs), name="metrics")
                )
            if cfg.web.listen:
                from .secret_files import read_token
                from .web import serve_web

                token = read_token(cfg.web.token_file) if cfg.web.token_file else None
                extras.append(tg.create_task(serve_web(d, obs, cfg.web.listen, token), name="web"))
            await asyncio.wait([main])
            for t in extras:
                t.cancel()
    finally:
        if notifier is not None:
            notifier.close()
    return 0
