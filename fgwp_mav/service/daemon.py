"""The edge daemon: telemetry -> F-GWP -> setpoints and TX power, until SIGINT/SIGTERM.

One ``asyncio.TaskGroup`` holds the fleet link (with its own tasks), the planner loop, the current
transition, the status view and the optional metrics endpoint.

* The planner runs every ``period_s``, and at once on a significant change (the set of FAPs, a
  demand, a FAP target; see :func:`planner.significant_change`).
* A new plan outside the hysteresis cancels the transition in progress (a cancelled power-down
  never lowers the power) and starts its own, make-before-break (:mod:`dispatcher`).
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
* **Shutdown** (SIGINT, SIGTERM and SIGHUP alike): the FGW is switched to hold (and that is confirmed, with a timeout) before the
  setpoint stream stops; a restart rebuilds its state from telemetry and the vehicles' parameters.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from fleet.fleet import Fleet, FleetConfig
from fleet.link import LinkConfig, parse_endpoint
from fleet.offboard import AltitudeFrame
from fleet.registry import VehicleSnapshot

from .backoff import RepeatedFailure
from .config import ServiceConfig
from .decision_log import DecisionLog
from .dispatcher import DispatchOutcome, Dispatcher, FleetPort, MavlinkPort
from .planner import Fix, Plan, next_fixes, origin_of, plan, significant_change
from .radio_limits import max_demand_mbps
from .startup import StartupError, check_startup, one_line_startup_error

log = logging.getLogger("fgwp_mav.daemon")


def fleet_config(cfg: ServiceConfig) -> FleetConfig:
    m, f = cfg.mavlink, cfg.fleet
    allowed = None
    if f.access_points != "auto":
        allowed = frozenset([f.gateway, *f.access_points])
    from pathlib import Path

    return FleetConfig(
        link=LinkConfig(listen=parse_endpoint(m.listen) if m.listen else None,
                        peers=tuple(parse_endpoint(p) for p in m.peers), system_id=m.system_id,
                        component_id=m.component_id, allowed_systems=allowed,
                        max_datagrams_per_s_per_peer=m.max_datagrams_per_s_per_peer),
        origin=origin_of(cfg), heartbeat_timeout_s=f.heartbeat_timeout_s, demand_stale_s=f.demand_stale_s,
        param_timeout_s=f.param_timeout_s, param_retries=f.param_retries, command_timeout_s=f.command_timeout_s,
        command_retries=f.command_retries, setpoint_rate_hz=f.setpoint_rate_hz,
        altitude_frame=AltitudeFrame(f.altitude_frame), mode_timeout_s=cfg.dispatch.mode_timeout_s,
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
    alarms: list[str] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    fgw_lost: bool = False
    stopping: bool = False
    errors: int = 0


class Daemon:
    def __init__(self, cfg: ServiceConfig, *, port_factory: Callable[[Fleet], FleetPort] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.cfg = cfg
        self.clock = clock
        self.state = DaemonState()
        self._custom_port = port_factory
        self.port_factory = port_factory or (lambda fl: MavlinkPort(fl, cfg))
        self.fleet: Fleet | None = None
        self.dispatcher: Dispatcher | None = None
        lg = cfg.log
        self.decisions = DecisionLog(lg.decision_log, max_bytes=int(lg.decision_log_max_mb * (1 << 20)),
                                     keep=lg.decision_log_keep, full_every=lg.decision_log_full_every,
                                     buffer_lines=lg.decision_log_buffer_lines, on_alarm=self._alarm)
        self.fixes: dict[int, Fix] = {}  # each FAP's last plausible position (the jump gate's reference)
        self.planning = RepeatedFailure(log, "planning", base_s=min(cfg.planner.period_s, 1.0), cap_s=30.0)
        self._transition: asyncio.Task | None = None
        self._stop = asyncio.Event()
        self._wake = asyncio.Event()

    def stop(self) -> None:
        self._stop.set()

    # --- the run ---
    async def run(self, *, ready: Callable[["Daemon"], None] | None = None) -> None:
        async with Fleet.open(fleet_config(self.cfg)) as fleet:
            self.fleet = fleet
            mavsdk_port = None
            if self.cfg.fleet.fgw_backend == "mavsdk" and self._custom_port is None:
                from .mavsdk_port import MavsdkPort

                if ready:
                    ready(self)  # the FGW must be out there before MAVSDK can find it
                    ready = None
                mavsdk_port = await MavsdkPort.connect(fleet, self.cfg)
                port: FleetPort = mavsdk_port
            else:
                port = self.port_factory(fleet)
            self.dispatcher = Dispatcher(port, self.cfg, self.clock)
            fleet.registry.on_event(self._on_vehicle_event)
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
                await self._shutdown(port)
                await asyncio.to_thread(self.decisions.close)
                if mavsdk_port is not None:
                    await mavsdk_port.close()

    async def _shutdown(self, port: FleetPort) -> None:
        """Hold the FGW before the stream stops (PX4 would fail-safe otherwise)."""
        assert self.fleet is not None
        gw = self.cfg.fleet.gateway
        if port.fgw_alive() and (gw in self.fleet.offboard.streams or port.fgw_offboard()):
            try:
                res = await asyncio.wait_for(port.hold_fgw(), self.cfg.dispatch.mode_timeout_s + 2.0)
                log.info("shutdown: FGW hold %s (%s)", res.status, res.detail)
            except asyncio.TimeoutError:
                log.error("shutdown: FGW hold not confirmed in time")
        self.fleet.offboard.stop(gw)

    def _on_vehicle_event(self, what: str, v: Any) -> None:
        if v.system_id == self.cfg.fleet.gateway:
            if what == "lost":
                self.state.fgw_lost = True
                self._alarm(f"FGW (system {v.system_id}) lost: policy {self.cfg.dispatch.lost_fgw_policy}")
            elif what == "returned":
                self.state.fgw_lost = False
                self._alarm(f"FGW (system {v.system_id}) back: planning again")
        self._wake.set()  # a FAP lost or back: plan at once

    def _alarm(self, text: str) -> None:
        log.warning("ALARM %s", text)
        self.state.alarms = (self.state.alarms + [f"{time.strftime('%H:%M:%S')} {text}"])[-5:]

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
        while True:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), min(0.1, max(next_t - self.clock(), 0.0)))
            self._wake.clear()
            snap = self.snapshot()
            now = self.clock()
            if not self.planning.may_run(now):
                continue
            reason = significant_change(cfg, self.state.last_plan, snap, self.fixes, now)
            if reason is None and now < next_t:
                continue
            if reason is None:
                next_t += period  # the next deadline, not now + period: a late wake-up does not accumulate
                if next_t <= now:
                    next_t = now + period  # fell behind by a whole period: skip, do not burst
            else:
                next_t = now + period
            try:
                await self._plan_once(snap, reason or "period", now_s=now)
            except Exception as e:  # a bug must not take the service down: logged once, counted, backed off
                self.state.errors += 1
                if self.planning.failed(e, self.clock()):
                    self._alarm(f"planning failed: {e!r} (retrying with back-off)")
            else:
                self.planning.succeeded()

    async def _plan_once(self, snap: dict[int, VehicleSnapshot], reason: str, *, now_s: float | None = None) -> None:
        assert self.dispatcher is not None
        cfg = self.cfg
        now_s = self.clock() if now_s is None else now_s
        t0 = time.perf_counter()
        fixes = self.fixes
        p = (await asyncio.to_thread(plan, cfg, snap, fixes, now_s) if len(snap) > 200
             else plan(cfg, snap, fixes, now_s))
        self.fixes = next_fixes(fixes, p, snap, now_s)
        plan_ms = (time.perf_counter() - t0) * 1e3
        self.state.plans += 1
        self.state.last_plan, self.state.last_plan_s = p, self.clock()
        self.state.solve_ms = (self.state.solve_ms + [p.solve_time_s * 1e3])[-100:]
        entry: dict[str, Any] = {"t": time.time(), "reason": reason, **plan_summary(p, snap), "plan_ms": plan_ms}
        if self.state.fgw_lost or not self.dispatcher.port.fgw_alive():
            entry["action"] = "none: FGW lost"
            if cfg.dispatch.lost_fgw_policy == "p_max" and p.faps:
                res = await self.dispatcher._set_power([f.system_id for f in p.faps], cfg.radio.p_max_dbm)
                entry["action"] = "FGW lost: FAPs to p_max"
                entry["confirmed"] = {str(s): r.status.value for s, r in res.items()}
            await self.decisions.write(entry)
            return
        why = self.dispatcher.reason_to_dispatch(p)
        if why is None:
            entry["action"] = "unchanged (hysteresis)"
            await self.decisions.write(entry)
            return
        if self._transition is not None and not self._transition.done():
            self._transition.cancel()  # a power-down in progress never lowers once cancelled
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._transition
        self.state.last_reason = why
        self._transition = asyncio.create_task(self._dispatch(p, entry, why), name="transition")

    async def _dispatch(self, p: Plan, entry: dict[str, Any], why: str) -> None:
        assert self.dispatcher is not None
        try:
            out = await self.dispatcher.apply(p, wait_arrival=True)  # the transition lasts until arrival
        except asyncio.CancelledError:
            entry["action"] = "cancelled by a newer plan"
            await self.decisions.write(entry)
            raise
        except Exception as e:
            self.state.errors += 1
            log.exception("dispatch failed")
            self._alarm(f"dispatch failed: {e!r}")
            return
        self.state.dispatches += 1
        self.state.last_outcome = out
        entry.update(outcome_summary(out, why))
        await self.decisions.write(entry)
        log.info("dispatched %s: %s dBm to (%.2f, %.2f, %.2f), %s", p.status, out.power_dbm, *(out.target_enu_m or (0, 0, 0)),
                 out.action)


def plan_summary(p: Plan, snap: dict[int, VehicleSnapshot]) -> dict[str, Any]:
    return {
        # rounded (positions to 1 mm, ages: see _ds) so that a delta line holds only what changed
        "snapshot": {str(s): {"alive": v.alive, "mode": v.mode, "position": _mm(v.position_enu_m),
                              "position_age_s": _ds(v.position_age_s), "target": _mm(v.target_enu_m),
                              "demand_mbps": v.demand_mbps, "demand_age_s": _ds(v.demand_age_s)}
                     for s, v in snap.items()},
        "faps": [f.system_id for f in p.faps],
        "excluded": {str(k): v for k, v in p.excluded.items()},
        "status": p.status,
        "fgw_target_enu_m": p.fgw_target_enu_m,
        "tx_power_dbm": p.tx_power_dbm,
        "required_tx_power_dbm": p.placement.required_tx_power_dbm if p.placement else None,
        "underserved": p.placement.underserved if p.placement else [],
        "margins_db": {f.id: round(f.dispatch_margin_db, 3) for f in p.placement.faps} if p.placement else {},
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
    return {
        "action": out.action, "why": why, "sent_ms": out.sent_s * 1e3, "elapsed_ms": out.elapsed_s * 1e3,
        "confirmed": {str(s): {"status": r.status.value, "value": r.value, "attempts": r.attempts}
                      for s, r in {**out.power_results, **out.lowered}.items()},
        "mode": out.mode.status.value if out.mode else None, "arrived": out.arrived, "detail": out.detail,
        "all_confirmed": out.all_confirmed,
    }


# --- status view and metrics --------------------------------------------------------------------


def status_table(d: Daemon) -> Any:
    from rich.table import Table

    st, cfg = d.state, d.cfg
    snap = d.snapshot() if d.fleet else {}
    p = st.last_plan
    title = "fgwp-mav daemon"
    if p is not None:
        age = d.clock() - (st.last_plan_s or 0)
        tgt = p.fgw_target_enu_m
        title += (f" | plan {p.status} {p.tx_power_dbm} dBm -> "
                  f"({tgt[0]:.1f}, {tgt[1]:.1f}, {tgt[2]:.1f})" if tgt else f" | plan {p.status}")
        title += f" | age {age:.1f} s | plans {st.plans} dispatches {st.dispatches}"
    t = Table(title=title, caption=" ; ".join(st.alarms[-2:]) or None)
    for col in ("system", "role", "alive", "mode", "position (m)", "demand Mbit/s", "TX dBm", "margin dB", "loss"):
        t.add_column(col, justify="right")
    margins = {f.id: f.dispatch_margin_db for f in p.placement.faps} if p and p.placement else {}
    for s, v in sorted(snap.items()):
        role = "FGW" if s == cfg.fleet.gateway else "FAP"
        pos = "-" if v.position_enu_m is None else "(%.1f, %.1f, %.1f)" % v.position_enu_m
        pw = d.dispatcher.power_dbm.get(s) if d.dispatcher else None
        ls = d.fleet.vehicle_link_stats(s) if d.fleet else None
        m = margins.get(f"fap{s}")
        t.add_row(str(s), role, "yes" if v.alive else "LOST", v.mode, pos,
                  "-" if v.demand_mbps is None else f"{v.demand_mbps:.1f}" + (" (stale)" if v.demand_stale else ""),
                  "-" if pw is None else f"{pw:g}", "-" if m is None else f"{m:+.1f}",
                  "-" if ls is None else f"{ls.loss_ratio:.0%}")
    return t


async def status_view(d: Daemon, period_s: float = 0.5) -> None:
    from rich.live import Live

    with Live(status_table(d), refresh_per_second=4, transient=False) as live:
        while True:
            await asyncio.sleep(period_s)
            live.update(status_table(d))


def metrics_text(d: Daemon) -> str:
    st = d.state
    lines = ["# TYPE fgwp_plans_total counter", f"fgwp_plans_total {st.plans}",
             "# TYPE fgwp_dispatches_total counter", f"fgwp_dispatches_total {st.dispatches}"]
    if st.solve_ms:
        lines += ["# TYPE fgwp_solve_seconds gauge", f"fgwp_solve_seconds {st.solve_ms[-1] / 1e3:.6f}"]
    if st.last_plan_s is not None:
        lines += ["# TYPE fgwp_plan_age_seconds gauge", f"fgwp_plan_age_seconds {d.clock() - st.last_plan_s:.3f}"]
    if st.last_plan is not None and st.last_plan.tx_power_dbm is not None:
        lines += ["# TYPE fgwp_dispatch_power_dbm gauge", f"fgwp_dispatch_power_dbm {st.last_plan.tx_power_dbm}"]
    dl = d.decisions
    lines += ["# TYPE fgwp_decision_log_errors_total counter", f"fgwp_decision_log_errors_total {dl.errors}",
              "# TYPE fgwp_decision_log_dropped_total counter", f"fgwp_decision_log_dropped_total {dl.dropped}",
              "# TYPE fgwp_decision_log_held_lines gauge", f"fgwp_decision_log_held_lines {dl.held}",
              "# TYPE fgwp_planning_errors_total counter", f"fgwp_planning_errors_total {st.errors}"]
    if d.fleet is not None:
        lines += ["# TYPE fgwp_vehicle_alive gauge", "# TYPE fgwp_vehicle_loss_ratio gauge",
                  "# TYPE fgwp_vehicle_last_seen_seconds gauge"]
        for s, v in sorted(d.fleet.registry.vehicles.items()):
            ls = d.fleet.vehicle_link_stats(s)
            lines.append(f'fgwp_vehicle_alive{{system="{s}"}} {int(v.alive)}')
            lines.append(f'fgwp_vehicle_loss_ratio{{system="{s}"}} {ls.loss_ratio:.4f}')
            if ls.last_seen_age_s is not None:
                lines.append(f'fgwp_vehicle_last_seen_seconds{{system="{s}"}} {ls.last_seen_age_s:.3f}')
        c = d.fleet.params.counters
        lines += ["# TYPE fgwp_param_retries_total counter", f"fgwp_param_retries_total {c['set_retry']}",
                  "# TYPE fgwp_link_dropped_total counter"]
        for k, n in sorted(d.fleet.link.counters.items()):
            if k not in ("datagrams", "messages", "sent"):
                lines.append(f'fgwp_link_dropped_total{{reason="{k}"}} {n}')
    return "\n".join(lines) + "\n"


async def serve_metrics(d: Daemon, host: str, port: int) -> None:
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
            body = metrics_text(d).encode()
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\n"
                         + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode() + body)
            await writer.drain()
        except (asyncio.TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    server = await asyncio.start_server(handle, host, port)
    async with server:
        await server.serve_forever()


async def run_daemon(cfg: ServiceConfig, *, live: bool = False) -> int:
    """The daemon until SIGINT, SIGTERM or SIGHUP (all three: hold the FGW, then exit 0). A
    resource it cannot have raises :class:`StartupError` (one line; the CLI exits 1)."""
    try:
        await asyncio.wait_for(asyncio.to_thread(check_startup, cfg), 15.0)
    except asyncio.TimeoutError:
        raise StartupError("start-up checks did not finish in 15 s (name resolution of a listen host?)") from None
    try:
        return await _run_daemon(cfg, live=live)
    except BaseExceptionGroup as eg:  # the TaskGroup wraps what failed (e.g. a port taken since the check)
        one = one_line_startup_error(eg)
        if one is None:
            raise
        raise one from None


async def _run_daemon(cfg: ServiceConfig, *, live: bool = False) -> int:
    d = Daemon(cfg)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: an SSH session dropped; hold too
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, d.stop)
    async with asyncio.TaskGroup() as tg:
        main = tg.create_task(d.run())
        extras = []
        if live:
            extras.append(tg.create_task(status_view(d)))
        if cfg.metrics.listen:
            host, _, port = cfg.metrics.listen.rpartition(":")
            extras.append(tg.create_task(serve_metrics(d, host, int(port))))
        await asyncio.wait([main])
        for t in extras:
            t.cancel()
    return 0


def to_json(obj: Any) -> str:
    return json.dumps(obj, default=str)


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)
