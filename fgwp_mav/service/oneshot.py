"""``fgwp-mav dispatch``: connect, wait for the FAPs, plan once, dispatch, confirm, report, exit.

Exit codes: 0 every UAV confirmed (and the FGW arrived, with ``--wait-arrival``); 2 the plan is
infeasible or a demand exceeds capacity (``p_max`` and the best position were still dispatched);
3 FAPs or the FGW not heard within the timeout (named); 4 dispatched but not everything confirmed
(the reason is printed); 6 an operator override: the FGW was switched away from offboard control
(or landed, returned, disarmed) while the command ran, so it stopped at once, left the mode alone
and sent nothing more to the FGW; 7 the FGW is not fit to fly (preflight, see docs/preflight.md: a
blocking failsafe finding with ``failsafe_policy = "require"``, the fence upload not confirmed with
``fence = "upload"``, the FGW disarmed, landed or below ``fgw_battery_min_pct``): nothing was sent
to it and no power was changed. A power-down always waits for the FGW's arrival (make-before-break).
With several FGWs (``[fleet] gateway = [1, 8]``) the same codes apply to any FGW and the dispatch is
the daemon's transition for all of them: :mod:`oneshot_multi`.

Taking control is what the operator asked for: ``dispatch`` may switch the FGW to offboard at its
start, whatever mode it is in (:mod:`safety`, ``first_sight_counts=False``).

The setpoint stream ends when the command exits, so the FGW is handed over first: when it has
arrived it is switched to hold (it holds the target); when it has not, PX4 gets a
MAV_CMD_DO_REPOSITION to the target (it finishes the move on its own) and ArduPilot's GUIDED target
persists anyway.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.fleet import Fleet
from fleet.frames import GeoPoint
from fleet.modes import Flavour

from .config import ServiceConfig
from .daemon import fleet_config, outcome_summary, plan_summary
from .dispatcher import Dispatcher, MavlinkPort
from .planner import Plan, fap_ids, plan
from .preflight import Preflight
from .safety import SafePort, Safety

EXIT_OK, EXIT_INFEASIBLE, EXIT_MISSING, EXIT_UNCONFIRMED = 0, 2, 3, 4
EXIT_OVERRIDE = 6  # the pilot (or another ground station) took the FGW while dispatch ran
EXIT_PREFLIGHT = 7  # the FGW is not fit to fly: not flown


@dataclass
class OneShotResult:
    exit_code: int
    reason: str
    plan: Plan | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0


async def _wait_heard(
    fleet: Fleet, cfg: ServiceConfig, timeout_s: float
) -> tuple[list[int], list[str]]:
    """FAPs heard with position and demand, and what is missing at the timeout. Listed FAPs: as
    soon as the FGW and every one of them are heard (woken by the registry); ``auto``: after
    listening the whole timeout (another FAP may still appear)."""
    gws = cfg.fleet.gateways
    auto = cfg.fleet.access_points == "auto"
    registry = fleet.registry

    def all_heard() -> bool:
        for gw in gws:
            g = registry.vehicle(gw)
            if g is None or not g.alive or g.position is None:
                return False
        for s in fap_ids(cfg, {}):
            v = registry.vehicle(s)
            if v is None or not v.alive or v.position is None or v.demand_mbps is None:
                return False
        return True

    if auto:
        await asyncio.sleep(timeout_s)
    else:
        await registry.wait_for(all_heard, timeout_s)
    snap = registry.snapshot()
    ids = fap_ids(cfg, snap)
    ready = [
        s
        for s in ids
        if s in snap
        and snap[s].alive
        and snap[s].position_enu_m is not None
        and snap[s].demand_mbps is not None
    ]
    missing = [f"FAP {s}" for s in ids if s not in ready]
    for gw in reversed(gws):
        g = snap.get(gw)
        if g is None or not g.alive or g.position_enu_m is None:
            missing.insert(0, f"FGW {gw}")
    if auto and not ready:
        missing.append("no FAP reported a demand")
    return ready, missing


async def fgw_ports(
    fleet: Fleet, cfg: ServiceConfig, stack: contextlib.AsyncExitStack, timeout_s: float
) -> dict[int, Any]:
    """Every FGW's own port: pymavlink, or with ``fgw_backend = "mavsdk"`` its own MAVSDK
    instance (connected within ``timeout_s``, closed with ``stack``)."""
    if cfg.fleet.fgw_backend != "mavsdk":
        ports: dict[int, Any] = {}
        for sid in cfg.fleet.gateways:
            ports[sid] = MavlinkPort(fleet, cfg)
            ports[sid].gw = sid
        return ports
    from .mavsdk_port import connect_all

    mavsdk = await connect_all(fleet, cfg, timeout_s)
    for mp in mavsdk:
        stack.push_async_callback(mp.close)
    for mp in mavsdk:  # the move starts from the position MAVSDK reports
        if not await mp.fgw.wait_position(timeout_s):
            raise TimeoutError(
                f"{mp.fgw.url}: no position of FGW {mp.gw} through MAVSDK within {timeout_s:g} s"
            )
    return {mp.gw: mp for mp in mavsdk}


async def dispatch_once(
    cfg: ServiceConfig, timeout_s: float = 10.0, wait_arrival: bool = False
) -> OneShotResult:
    t0 = time.monotonic()
    async with Fleet.open(fleet_config(cfg)) as fleet, contextlib.AsyncExitStack() as stack:
        ready, missing = await _wait_heard(fleet, cfg, timeout_s)
        if missing:
            return OneShotResult(
                EXIT_MISSING,
                f"not heard within {timeout_s:g} s: {', '.join(missing)}",
                elapsed_s=time.monotonic() - t0,
            )
        snap = fleet.registry.snapshot()
        p = plan(cfg, snap)
        summary = plan_summary(p, snap)
        if p.tx_power_dbm is None:
            return OneShotResult(
                EXIT_MISSING,
                "nothing to plan: " + "; ".join(p.notes),
                p,
                summary,
                time.monotonic() - t0,
            )
        if cfg.dispatch.dry_run:  # plan, read, report: nothing that changes a vehicle is sent
            return await _dry_run_once(fleet, cfg, p, summary, t0)
        if len(cfg.fleet.gateways) > 1:  # several FGWs: the daemon's transition (multi_fgw)
            from .oneshot_multi import dispatch_several

            return await dispatch_several(fleet, cfg, p, summary, t0, stack, timeout_s)
        pre = Preflight(fleet, cfg)
        pre.watch_identity()
        await pre.prepare_fgw()
        block = pre.gate(fleet.registry.snapshot())
        summary["preflight"] = pre.to_json()
        pre.close()
        if block is not None:
            summary["action"] = "none: FGW not flown"
            return OneShotResult(
                EXIT_PREFLIGHT, f"FGW not flown: {block}", p, summary, time.monotonic() - t0
            )
        gw = cfg.fleet.gateway_id
        try:
            inner = (await fgw_ports(fleet, cfg, stack, timeout_s))[gw]
        except (TimeoutError, ConnectionError) as e:
            return OneShotResult(EXIT_MISSING, str(e), p, summary, time.monotonic() - t0)
        safety = Safety(cfg, first_sight_counts=False)
        unwatch = safety.attach(fleet.link)
        port = SafePort(
            inner,
            safety,
            lambda: [f.position_enu_m for f in p.faps],
            lambda: fleet.offboard.stop(gw),
        )
        d = Dispatcher(port, cfg, registry=fleet.registry)
        applying = asyncio.ensure_future(d.apply(p, wait_arrival=wait_arrival))

        def cancel_on_latch(what: str, s: Safety) -> None:
            if what == "latched":
                applying.cancel()

        safety.on_event(cancel_on_latch)
        try:
            out = await applying
        except asyncio.CancelledError:
            if not safety.latched:
                raise
        if safety.latched:  # stop at once: no hand-over, no mode command, no setpoint
            unwatch()
            fleet.offboard.stop(gw)
            await stack.aclose()  # a MAVSDK stream ends with its instance (no mode command)
            summary["override"] = safety.latch.reason
            return OneShotResult(
                EXIT_OVERRIDE,
                f"operator override: {safety.latch.reason}; the FGW's mode was left alone",
                p,
                summary,
                time.monotonic() - t0,
            )
        summary.update(outcome_summary(out, "one-shot"))
        hand_over = "none (operator override)"
        if safety.latch.command(
            "hold"
        ):  # the hand-over (hold or DO_REPOSITION) is the service's own
            arrived = (
                out.arrived
                if out.arrived is not None
                else _arrived(fleet, gw, p.fgw_target_enu_m, cfg.dispatch.arrival_tolerance_m)
            )
            hand_over = await _hand_over(fleet, gw, p.fgw_target_geo, arrived, inner)
        summary["fgw"] = fgw_summary(fleet, gw, hand_over)
        summary["fgws"] = {str(gw): {**summary["fgw"], "target_enu_m": p.fgw_target_enu_m}}
        unwatch()
        reason, code = "all confirmed", EXIT_OK
        if not out.all_confirmed:
            bad = {
                s: r.status.value
                for s, r in {**out.power_results, **out.lowered}.items()
                if not r.ok
            }
            reason = f"not confirmed: {bad or ''} {out.detail}".strip()
            if out.mode is not None and not out.mode.ok:
                reason += f"; offboard {out.mode.status}"
            code = EXIT_UNCONFIRMED
        elif wait_arrival and not out.arrived:
            reason, code = "the FGW did not arrive in time", EXIT_UNCONFIRMED
        elif p.status != "optimal":
            reason, code = f"plan {p.status}: " + "; ".join(p.notes), EXIT_INFEASIBLE
        return OneShotResult(code, reason, p, summary, time.monotonic() - t0)


async def _dry_run_once(
    fleet: Fleet, cfg: ServiceConfig, p: Plan, summary: dict[str, Any], t0: float
) -> OneShotResult:
    """``dispatch --dry-run`` (one FGW or several): every FGW's preflight (its parameter reads and
    fence download), then what the dispatch would do (:func:`dry_run.would_dispatch`: the powers
    read from the vehicles, nothing sent), no hand-over. Exit 7 when an FGW would not be flown,
    2 when the plan is infeasible, else 0."""
    summary["dry_run"] = True
    gws = cfg.fleet.gateways
    pres = {sid: Preflight(fleet, cfg, gw=sid) for sid in gws}
    pres[gws[0]].watch_identity()
    await asyncio.gather(*(pre.prepare_fgw() for pre in pres.values()))
    snap = fleet.registry.snapshot()
    blocks = {sid: pre.gate(snap) for sid, pre in pres.items()}
    summary["preflight"] = (
        pres[gws[0]].to_json()
        if len(gws) == 1
        else {str(sid): pre.to_json() for sid, pre in pres.items()}
    )
    for pre in pres.values():
        pre.close()
    blocked = {sid: why for sid, why in blocks.items() if why is not None}
    if blocked:
        summary["action"] = "none: FGW not flown"
        why = "; ".join(f"FGW {sid}: {w}" for sid, w in blocked.items())
        return OneShotResult(
            EXIT_PREFLIGHT,
            f"dry run: would not fly: {why}",
            p,
            summary,
            time.monotonic() - t0,
        )
    from .dry_run import DryRunPort

    d = Dispatcher(DryRunPort(MavlinkPort(fleet, cfg), cfg.fleet.gateway_id, cfg), cfg)
    out = await d.apply(p)  # the dry run's would: read, nothing sent
    summary.update(outcome_summary(out, "one-shot"))
    summary["fgws"] = {}
    for sid in gws:
        summary["fgws"][str(sid)] = {
            **fgw_summary(fleet, sid, "none (dry run)"),
            "target_enu_m": out.would.get("fgw_targets_enu_m", {}).get(str(sid)),
        }
    if len(gws) == 1:
        summary["fgw"] = {
            k: v for k, v in summary["fgws"][str(gws[0])].items() if k != "target_enu_m"
        }
    code = EXIT_OK if p.status == "optimal" else EXIT_INFEASIBLE
    reason = out.detail + ("" if code == EXIT_OK else f"; plan {p.status}: " + "; ".join(p.notes))
    return OneShotResult(code, reason, p, summary, time.monotonic() - t0)


def _arrived(
    fleet: Fleet, gw: int, target_enu_m: tuple[float, float, float] | None, tol_m: float
) -> bool:
    """FGW ``gw`` within ``tol_m`` of ``target_enu_m`` (by its latest position)."""
    v = fleet.registry.vehicle(gw)
    if v is None or v.position is None or target_enu_m is None:
        return False
    return math.dist(v.position.value.enu.as_tuple(), target_enu_m) <= tol_m


def fgw_summary(fleet: Fleet, gw: int, hand_over: str) -> dict[str, Any]:
    """FGW ``gw`` after the dispatch, for ``--json`` and the table: system id, flavour, the mode
    used for the move (PX4 OFFBOARD, ArduPilot GUIDED), the hand-over done, its position now."""
    v = fleet.registry.vehicle(gw)
    flavour = v.flavour if v is not None else None
    pos = v.position.value.enu.as_tuple() if v is not None and v.position is not None else None
    return {
        "system_id": gw,
        "flavour": flavour.value if flavour is not None else None,
        "mode_used": {Flavour.PX4: "OFFBOARD", Flavour.ARDUPILOT: "GUIDED"}.get(flavour)
        if flavour
        else None,  # type: ignore[call-overload]
        "hand_over": hand_over,
        "position_after_enu_m": None if pos is None else [round(x, 3) for x in pos],
    }


async def _hand_over(
    fleet: Fleet, gw: int, target_geo: GeoPoint | None, arrived: bool, port: Any
) -> str:
    """Hand FGW ``gw`` over before its stream stops; what was done: "hold" (arrived; through
    ``port``, the FGW's own pymavlink or MAVSDK port), "reposition" (PX4 not arrived:
    DO_REPOSITION to the target), "guided target" (ArduPilot keeps its GUIDED target), "none"
    (FGW or target unknown)."""
    v = fleet.registry.vehicle(gw)
    if v is None or target_geo is None:
        return "none"
    done = "guided target"
    if arrived:
        await port.hold_fgw()  # sent and confirmed afresh
        done = "hold"
    elif v.flavour is Flavour.PX4:
        done = "reposition"
        g = target_geo
        await fleet.commands.command_int(
            gw,
            v.autopilot_component or mavlink2.MAV_COMP_ID_AUTOPILOT1,
            mavlink2.MAV_CMD_DO_REPOSITION,
            [-1.0, 1.0, 0.0, float("nan")],
            x=int(round(g.lat_deg * 1e7)),
            y=int(round(g.lon_deg * 1e7)),
            z=g.alt_amsl_m,
            frame=mavlink2.MAV_FRAME_GLOBAL_INT,
        )
    fleet.offboard.stop(gw)
    return done


def summary_table(res: OneShotResult) -> Any:
    from rich.table import Table

    s = res.summary
    t = Table(
        title=("DRY RUN (nothing sent) " if s.get("dry_run") else "")
        + f"fgwp-mav dispatch: {res.reason} (exit {res.exit_code}, {res.elapsed_s:.1f} s)"
    )
    for col in (
        "system",
        "role",
        "position (m)",
        "demand Mbit/s",
        "margin dB",
        "TX power",
        "confirmed",
    ):
        t.add_column(col, justify="right")
    conf = s.get("confirmed", {})
    margins = s.get("margins_db", {})
    snap = s.get("snapshot", {})
    fgw = s.get("fgw") or {}
    fgws: dict[str, Any] = s.get("fgws") or ({str(fgw["system_id"]): fgw} if fgw else {})
    faps = [f.system_id for f in res.plan.faps] if res.plan else None
    for sid, v in sorted(snap.items(), key=lambda kv: int(kv[0])):
        pos = v.get("position")
        role = "FGW" if sid in fgws or (faps is not None and int(sid) not in faps) else "FAP"
        if sid in fgws and fgws[sid].get("position_after_enu_m") is not None:
            pos = fgws[sid]["position_after_enu_m"]  # after the move, not before
        c = conf.get(sid, {})
        t.add_row(
            sid,
            role,
            "-" if pos is None else "({:.1f}, {:.1f}, {:.1f})".format(*pos),
            "-" if v.get("demand_mbps") is None else f"{v['demand_mbps']:.1f}",
            "-" if sid not in margins else f"{margins[sid]:+.2f}",
            "-" if c.get("value") is None else f"{c['value']:g} dBm",
            c.get("status", "-"),
        )
    tgt = s.get("fgw_target_enu_m")
    if len(fgws) > 1:  # several FGWs: each with its target, flavour, mode and hand-over
        per = "; ".join(
            f"FGW {k} to "
            + (
                "-"
                if g.get("target_enu_m") is None
                else "({:.2f}, {:.2f}, {:.2f})".format(*g["target_enu_m"])
            )
            + f" {g.get('flavour')} in {g.get('mode_used')}, hand-over {g.get('hand_over')}"
            for k, g in sorted(fgws.items(), key=lambda kv: int(kv[0]))
        )
        order = (s.get("transition") or {}).get("order")
        t.caption = (
            f"plan {s.get('status')} at {s.get('tx_power_dbm')} dBm; action {s.get('action')}"
            + (f", flown in the order {order}" if order else "")
            + f"; arrived {_arrived_text(s)}; {per}"
        )
    elif tgt:
        t.caption = (
            f"plan {s.get('status')}: FGW to ({tgt[0]:.2f}, {tgt[1]:.2f}, {tgt[2]:.2f}) m at "
            f"{s.get('tx_power_dbm')} dBm; action {s.get('action')}; arrived {_arrived_text(s)}"
            + (
                f"; {fgw.get('flavour')} in {fgw.get('mode_used')}, hand-over "
                f"{fgw.get('hand_over')}"
                if fgw
                else ""
            )
        )
    return t


def _arrived_text(summary: dict) -> str:
    """The summary's ``arrived`` for the caption: yes, no, or why not known (a dry run flies
    nothing; no move was needed)."""
    arrived = summary.get("arrived")
    if arrived is None:
        return "- (dry run: not flown)" if summary.get("dry_run") else "-"
    return "yes" if arrived else "no"
