"""``fgwp-mav dispatch`` with several FGWs (``[fleet] gateway = [1, 8]``): one shot of the daemon's
transition (:class:`~fgwp_mav.service.multi_fgw.MultiDispatch`, no second implementation).

Every UAV is raised to the power the whole flight needs before anything moves, the FGWs fly one
after the other in the order :func:`~fgwp_mav.service.multi_fgw.match_targets` chose, the power is
lowered only after the last FGW has arrived, and every UAV's power is confirmed. With several FGWs
the command therefore always waits for every FGW's arrival (``--wait-arrival`` or not): the next
FGW leaves only when the one before has arrived.

Each FGW has its own preflight gate (any FGW not fit to fly: exit 7, nothing sent to any FGW and
no power changed), its own operator-override latch and its own :class:`SafePort`. The exit codes
are those of one FGW, applied to any of them: a pilot takes any FGW over → the transition stops
at once (a cancelled transition never lowers a power), no mode command or setpoint goes to that
FGW again, every other FGW is switched to hold where it is (the service's own FGWs; their
setpoint streams end with the command), exit 6.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from fleet.fleet import Fleet

from .config import ServiceConfig
from .daemon import outcome_summary
from .dispatcher import Dispatcher, DispatchOutcome
from .multi_fgw import MultiDispatch, _geo, more_fgw_ports
from .oneshot import (
    EXIT_INFEASIBLE,
    EXIT_MISSING,
    EXIT_OK,
    EXIT_OVERRIDE,
    EXIT_PREFLIGHT,
    EXIT_UNCONFIRMED,
    OneShotResult,
    _arrived,
    _hand_over,
    fgw_ports,
    fgw_summary,
)
from .planner import Plan
from .preflight import Preflight
from .safety import SafePort, Safety


async def preflight_all(fleet: Fleet, cfg: ServiceConfig) -> tuple[str | None, dict[str, Any]]:
    """Every FGW's failsafe audit, fence and flight gate (all at once; the GCS-identity watch
    once). Returns the first FGW's reason not to fly (``"FGW 8: landed"``, None: all fit) and
    each FGW's preflight report keyed by system id."""
    gws = cfg.fleet.gateways
    pres = {sid: Preflight(fleet, cfg, gw=sid) for sid in gws}
    pres[gws[0]].watch_identity()
    try:
        await asyncio.gather(*(pf.prepare_fgw() for pf in pres.values()))
        snap = fleet.registry.snapshot()
        block = None
        for sid, pf in pres.items():
            why = pf.gate(snap)  # every gate (each alarms on its own)
            if block is None and why is not None:
                block = f"FGW {sid}: {why}"
        return block, {str(sid): pf.to_json() for sid, pf in pres.items()}
    finally:
        for pf in pres.values():
            pf.close()


async def dispatch_several(
    fleet: Fleet,
    cfg: ServiceConfig,
    p: Plan,
    summary: dict[str, Any],
    t0: float,
    stack: contextlib.AsyncExitStack,
    timeout_s: float,
) -> OneShotResult:
    """Fly plan ``p`` to every FGW of ``cfg.fleet.gateways`` once (see the module's docstring);
    ``summary`` is the plan's summary, completed here; ``stack`` closes the FGWs' MAVSDK
    instances (``fgw_backend = "mavsdk"``, connected within ``timeout_s``)."""
    block, summary["preflight"] = await preflight_all(fleet, cfg)
    if block is not None:
        summary["action"] = f"none: FGW not flown: {block}"
        return OneShotResult(
            EXIT_PREFLIGHT, f"FGW not flown: {block}", p, summary, time.monotonic() - t0
        )
    gws = cfg.fleet.gateways
    first = gws[0]
    try:
        inner = await fgw_ports(fleet, cfg, stack, timeout_s)
    except (TimeoutError, ConnectionError) as e:
        return OneShotResult(EXIT_MISSING, str(e), p, summary, time.monotonic() - t0)
    applying: asyncio.Future[DispatchOutcome] | None = None

    def on_event(what: str, _s: Any) -> None:
        if what == "latched" and applying is not None:
            applying.cancel()  # a cancelled transition never lowers a power

    def fap_positions() -> list[tuple[float, float, float]]:
        return [f.position_enu_m for f in p.faps]

    safety = Safety(cfg, first_sight_counts=False)  # taking control is what the operator asked
    unwatch = safety.attach(fleet.link)
    port = SafePort(inner[first], safety, fap_positions, lambda: fleet.offboard.stop(first))
    safety.on_event(on_event)
    ports, safeties, detach = more_fgw_ports(
        fleet,
        cfg,
        fap_positions,
        on_event,
        lambda: None,
        inner_ports=inner,
        first_sight_counts=False,
    )
    multi = MultiDispatch(
        Dispatcher(port, cfg),
        {first: port, **ports},
        {first: safety, **safeties},
        cfg,
        fleet.registry,
    )
    try:
        applying = asyncio.ensure_future(multi.apply(p))
        if multi.latched():  # latched before the transition could be told
            applying.cancel()
        out: DispatchOutcome | None = None
        try:
            out = await applying
        except asyncio.CancelledError:
            if not multi.latched():
                raise
        latched = multi.latched()
        if latched:
            return await _after_override(fleet, cfg, p, summary, t0, multi, latched, inner)
        assert out is not None
        summary.update(outcome_summary(out, "one-shot"))
        summary["fgws"] = await _hand_over_all(fleet, cfg, multi, out, inner)
        return _result(p, out, summary, t0)
    finally:
        unwatch()
        detach()


async def _after_override(
    fleet: Fleet,
    cfg: ServiceConfig,
    p: Plan,
    summary: dict[str, Any],
    t0: float,
    multi: MultiDispatch,
    latched: list[int],
    inner: dict[int, Any],
) -> OneShotResult:
    """A pilot took ``latched`` over: nothing more to them; every other FGW holds where it is."""
    fgws: dict[str, Any] = {}
    for sid in cfg.fleet.gateways:
        if sid in latched:
            fleet.offboard.stop(sid)  # no hand-over, no mode command, no setpoint
            if hasattr(inner[sid], "close"):
                await inner[sid].close()  # a MAVSDK stream ends with its instance
            done = "none (operator override)"
        elif multi.safeties[sid].latch.command("hold") and fleet.registry.vehicle(sid):
            await inner[sid].hold_fgw()  # the service's own FGW: a fresh hold
            fleet.offboard.stop(sid)
            done = "hold"
        else:
            fleet.offboard.stop(sid)
            done = "none"
        fgws[str(sid)] = {**fgw_summary(fleet, sid, done), "target_enu_m": _target(multi, sid)}
    summary["fgws"] = fgws
    summary["override"] = {str(s): multi.safeties[s].latch.reason for s in latched}
    who = "; ".join(f"FGW {s}: {multi.safeties[s].latch.reason}" for s in latched)
    return OneShotResult(
        EXIT_OVERRIDE,
        f"operator override of {who}; its mode was left alone, the other FGWs hold where they are",
        p,
        summary,
        time.monotonic() - t0,
    )


def _target(multi: MultiDispatch, sid: int) -> list[float] | None:
    t = multi.targets_enu.get(sid)
    return None if t is None else [round(x, 3) for x in t]


async def _hand_over_all(
    fleet: Fleet,
    cfg: ServiceConfig,
    multi: MultiDispatch,
    out: DispatchOutcome,
    inner: dict[int, Any],
) -> dict[str, Any]:
    """Hand every FGW over before its stream stops (as for one FGW: hold when it has arrived,
    else PX4 DO_REPOSITION to its target, ArduPilot keeps its GUIDED target)."""
    fgws: dict[str, Any] = {}
    tol = cfg.dispatch.arrival_tolerance_m
    for sid in cfg.fleet.gateways:
        target = out.targets_enu_m.get(str(sid))
        done = "none (operator override)"
        if target is None:
            done = "none"
            fleet.offboard.stop(sid)
        elif multi.safeties[sid].latch.command("hold"):
            there = _arrived(fleet, sid, target, tol)
            done = await _hand_over(fleet, sid, _geo(cfg, target), there, inner[sid])
        fgws[str(sid)] = {
            **fgw_summary(fleet, sid, done),
            "target_enu_m": None if target is None else [round(x, 3) for x in target],
        }
    return fgws


def _result(p: Plan, out: DispatchOutcome, summary: dict[str, Any], t0: float) -> OneShotResult:
    """The exit code of a finished transition, as for one FGW."""
    reason, code = "all confirmed", EXIT_OK
    if not out.all_confirmed:
        bad = {
            s: r.status.value for s, r in {**out.power_results, **out.lowered}.items() if not r.ok
        }
        reason = f"not confirmed: {bad or ''} {out.detail}".strip()
        bad_modes = {s: r.status.value for s, r in out.modes.items() if not r.ok}
        if bad_modes:
            reason += f"; offboard {bad_modes}"
        code = EXIT_UNCONFIRMED
    elif not out.arrived:
        reason = f"not every FGW arrived: {out.detail or out.action.value}"
        code = EXIT_UNCONFIRMED
    elif p.status != "optimal":
        reason, code = f"plan {p.status}: " + "; ".join(p.notes), EXIT_INFEASIBLE
    return OneShotResult(code, reason, p, summary, time.monotonic() - t0)
