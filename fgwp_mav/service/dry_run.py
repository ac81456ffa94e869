"""The dry run (``[dispatch] dry_run = true``, ``--dry-run``): plan as always, command nothing.

Two layers keep a dry run from changing a vehicle:

* the fleet link is read-only (``LinkConfig.read_only``, :func:`fleet.link.read_only_refuses`):
  its one send path refuses, counts and logs every frame of ours that is not a heartbeat or a read
  request (no SET_POSITION_TARGET_*, no PARAM_SET, no mode / arm / move command, no mission or
  fence upload);
* the service does not even try (this module and the dispatcher's dry-run branch): instead of the
  make-before-break phases :func:`would_dispatch` works out what they would do from the powers
  the vehicles report (read, as in a real run) and the FGW's position, and returns it as an
  outcome with ``dry_run`` set and nothing sent, so no acknowledgement is waited for, no power is
  raised and no arrival timeout runs.

What it would do is one line (:func:`would_text`), e.g. ``dry run: would fly FGW 1 to (1.20,
-0.40, 12.00) m and set WIFI_TXPWR to 5 dBm on 1, 2, 3 (raise_then_move)``, in the decision log
(``"dry_run": true``, ``"dry_run_would"``), ``dispatch --json`` and the status view.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from .path import safe_path
from .planner import Plan

if TYPE_CHECKING:
    from .dispatcher import Dispatcher, DispatchOutcome

Vec3 = tuple[float, float, float]


def _ids(systems: list[int]) -> str:
    return ", ".join(str(s) for s in sorted(systems)) or "no UAV"


def _xyz(p: Vec3) -> str:
    return "({:.2f}, {:.2f}, {:.2f}) m".format(*p)


async def would_dispatch(d: Dispatcher, plan: Plan) -> DispatchOutcome:
    """What :meth:`Dispatcher.apply` (one FGW) or ``MultiDispatch.apply`` (several) would do with
    ``plan``, without sending anything that changes a vehicle: the powers unknown to the
    dispatcher are read from the vehicles (PARAM_REQUEST_READ, as a real run does first); the
    action, the UAVs whose power would change and the FGWs' targets are worked out as the real
    phases would (the climb hold, the separation's detour or block with one FGW). Remembers the
    plan's power and targets for the dry run's hysteresis."""
    from .dispatcher import DispatchAction, DispatchOutcome

    cfg = d.cfg
    p_max = cfg.radio.p_max_dbm
    power, target = plan.tx_power_dbm, plan.fgw_target_enu_m
    gws = list(cfg.fleet.gateways)
    if power is None or target is None:
        return DispatchOutcome(
            DispatchAction.UNCHANGED,
            None,
            None,
            detail="dry run: nothing to dispatch",
            dry_run=True,
        )
    targets = list(plan.fgw_targets_enu_m) if len(gws) > 1 else [target]
    out = DispatchOutcome(DispatchAction.MOVE, power, target, dry_run=True)
    uavs = d.uavs(plan)
    unknown = [s for s in uavs if s not in d.power_dbm]
    if unknown:
        await d.seed(unknown)  # reads only: what the vehicles hold now
    held = dict(d.power_dbm)
    raise_to: dict[int, float] = {}  # the raise phase(s): UAV -> the power it would be set to
    still = [s for s in uavs if s not in held]  # unknown after the read: p_max first (always safe)
    for s in still:
        held[s] = raise_to[s] = p_max
    start = d.port.fgw_position_enu() if len(gws) == 1 else None
    hold = power if start is None else max(power, d._climb_hold_dbm(plan, start, target))
    up = [s for s in uavs if held[s] < hold - 1e-9]
    for s in up:
        held[s] = raise_to[s] = hold
    down = [s for s in uavs if held[s] > power + 1e-9]
    if up:
        out.action = (
            DispatchAction.RAISE_THEN_MOVE_THEN_LOWER if down else DispatchAction.RAISE_THEN_MOVE
        )
    elif down:
        out.action = DispatchAction.MOVE_THEN_LOWER
    path: list[Vec3] | None = [target]
    if start is not None:
        path = safe_path(
            start,
            target,
            [f.position_enu_m for f in plan.faps],
            cfg.planner.min_separation_m,
            cfg.venue.min,
            cfg.venue.max,
        )
    if path is None:
        out.action = out.action.blocked()
        down = []  # blocked: nothing moves, nothing is lowered
    elif len(path) > 1:  # the way round: every UAV at p_max, lowered at the target
        out.action = out.action.detour()
        for s in uavs:
            if held[s] < p_max - 1e-9:
                held[s] = raise_to[s] = p_max
        down = [s for s in uavs if held[s] > power + 1e-9]
    d.would_power_dbm = power
    d.would_targets_enu = dict(zip(gws, targets, strict=False))
    changed = sorted(s for s in uavs if s in still or abs(d.power_dbm[s] - power) > 1e-9)
    out.would = {
        "fgw_targets_enu_m": {str(g): list(t) for g, t in d.would_targets_enu.items()},
        "tx_power_param": cfg.radio.tx_power_param,
        "tx_power_dbm": power,
        "hold_dbm": hold,
        "raise": {str(s): v for s, v in sorted(raise_to.items())},
        "lower": sorted(down),
        "changed": changed,
        "unknown_to_p_max": still,
        "waypoint_enu_m": list(path[0]) if path is not None and len(path) > 1 else None,
        "blocked": path is None,
        "from_enu_m": list(start) if start is not None else None,
    }
    out.detail = would_text(cfg, out)
    return out


def would_text(cfg: Any, out: DispatchOutcome) -> str:
    """The dry run's one line for ``out`` (:func:`would_dispatch`): which FGW would fly where, and
    which UAVs' TX power would be set to what."""
    w = out.would
    param = w.get("tx_power_param", cfg.radio.tx_power_param)
    power = w.get("tx_power_dbm")
    targets = w.get("fgw_targets_enu_m", {})
    if not targets or power is None:
        return "dry run: nothing to dispatch"
    where = ", ".join(f"FGW {g} to {_xyz(tuple(t))}" for g, t in targets.items())
    changed = w.get("changed", [])
    power_part = (
        f"set {param} to {power:g} dBm on {_ids(changed)}"
        if changed
        else f"keep {param} at {power:g} dBm (every UAV holds it)"
    )
    if w.get("blocked"):
        raised = w.get("raise", {})
        return (
            f"dry run: would not fly ({where}: no path keeps the separation from every FAP, the "
            "FGW would stay); "
            + (
                "would raise " + ", ".join(f"{s} to {v:g} dBm" for s, v in raised.items())
                if raised
                else f"would keep every {param} as it is"
            )
        )
    extra = []
    if w.get("waypoint_enu_m"):
        extra.append(f"round the waypoint {_xyz(tuple(w['waypoint_enu_m']))} at p_max")
    hold = w.get("hold_dbm")
    if hold is not None and power is not None and hold > power + 1e-9 and w.get("raise"):
        extra.append(f"held at {hold:g} dBm on the way")
    return (
        f"dry run: would fly {where} and {power_part} ({out.action.value}"
        + "".join(f"; {e}" for e in extra)
        + ")"
    )


def would_reason(d: Dispatcher, plan: Plan) -> str | None:
    """The dry run's hysteresis: what :meth:`Dispatcher.reason_to_dispatch` says of a real run,
    against the last plan the dry run would have dispatched (nothing was sent, so the vehicles'
    own powers and positions would ask for the same plan again every period). None: within it."""
    if plan.tx_power_dbm is None or plan.fgw_target_enu_m is None:
        return None
    p = d.cfg.planner
    gws = list(d.cfg.fleet.gateways)
    targets = list(plan.fgw_targets_enu_m) if len(gws) > 1 else [plan.fgw_target_enu_m]
    if d.would_power_dbm is None or not d.would_targets_enu:
        return "first plan (dry run)"
    if abs(d.would_power_dbm - plan.tx_power_dbm) >= max(p.power_threshold_db, 1e-9):
        return "power change"
    for g, t in zip(gws, targets, strict=False):
        was = d.would_targets_enu.get(g)
        if was is None or math.dist(was, t) >= max(p.move_threshold_m, 1e-9):
            return "FGW move"
    return None


class DryRunPort:
    """A :class:`~fgwp_mav.service.dispatcher.FleetPort` that reads through ``inner`` and sends
    nothing: a setpoint is remembered, not streamed (no SET_POSITION_TARGET_*); a mode command is
    answered at once as not sent; a power is not set (every result ``dry_run``). What wraps it
    (the daemon's :class:`~fgwp_mav.service.safety.SafePort`, e.g. its PX4 hold-where-it-is stream
    on an operator override) therefore sends nothing either, and waits for no acknowledgement."""

    def __init__(self, inner: Any, gw: int, cfg: Any):
        self.inner, self.gw, self.cfg = inner, gw, cfg
        self.target: Any = None  # the last setpoint it would have streamed (a GeoPoint)
        self.would: list[str] = []  # what it would have sent, oldest first (the last 100)

    def _note(self, text: str) -> None:
        import logging

        logging.getLogger("fgwp_mav.dry_run").debug("dry run: FGW %d: would %s", self.gw, text)
        self.would = [*self.would[-99:], text]

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, Any]:
        from fleet.params import ParamResult, ParamStatus

        r = self.cfg.radio
        self._note(f"set {r.tx_power_param} to {power_dbm:g} dBm on {_ids(systems)}")
        return {
            s: ParamResult(
                ParamStatus.DRY_RUN,
                s,
                r.tx_power_component,
                r.tx_power_param,
                power_dbm,
                None,
                0,
                0.0,
                "dry run: not sent",
            )
            for s in systems
        }

    async def read_power(self, systems: list[int]) -> dict[int, Any]:
        return dict(await self.inner.read_power(systems))

    def set_fgw_target(self, target: Any) -> None:
        self.target = target
        self._note(f"stream the setpoint {target}")

    def _not_sent(self, mode: str) -> Any:
        from fleet.offboard import ModeResult, ModeStatus

        self._note(f"switch to {mode}")
        return ModeResult(ModeStatus.REJECTED, self.gw, mode, 0.0, detail="dry run: not sent")

    async def start_offboard(self) -> Any:
        return self._not_sent("offboard")

    async def hold_fgw(self) -> Any:
        return self._not_sent("hold")

    def fgw_offboard(self) -> bool:
        return bool(self.inner.fgw_offboard())

    def fgw_position_enu(self) -> tuple[float, float, float] | None:
        return self.inner.fgw_position_enu()  # type: ignore[no-any-return]

    def fgw_speed_m_s(self) -> float | None:
        return self.inner.fgw_speed_m_s()  # type: ignore[no-any-return]

    def fgw_alive(self) -> bool:
        return bool(self.inner.fgw_alive())
