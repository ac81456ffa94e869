"""Dispatch: turn a Plan into setpoints and TX-power parameters, make-before-break.

* **Power up** (the new power is above what some UAV holds): raise it on every UAV first, wait for
  the confirmations, then move the FGW.
* **Power down**: move the FGW first at the old power, and lower the power only once it has
  arrived (within ``arrival_tolerance_m``); if it never arrives, the power stays up.

Why no link drops during a move: along the straight path from the old position to the new one the
distance to each FAP never exceeds the larger of its two end distances (distance is convex), and
the power during the move is the larger of the two powers, so each FAP's SNR on the way is at
least the smaller of its two end SNRs, both of which serve it.

**Separation on the way** (:mod:`path`): the straight path is used when it keeps the minimum
separation from every FAP; otherwise the FGW goes round through one waypoint, with every UAV at
``p_max`` for the way round (the waypoint is outside the convexity argument); with no safe path
it stays where it is and the dispatch says so. A leg's clearance is judged on the rectangle of
every monotone way along it (a leg that climbs is curved), the leg from the waypoint from
anywhere within the arrival tolerance of it (the FGW turns for the target anywhere that close).

**Hysteresis**: no re-dispatch when the FGW would move less than ``move_threshold_m`` and the power
would change by less than ``power_threshold_db``. While a transition is under way (``flying``) a new
plan is compared with that transition's plan (its target and its final power, and its FAPs), not
with the powers held on the way (``p_max`` round a detour, a climb's hold): the way is not
re-planned from wherever the moving FGW is at every period (a plan started while the FGW has
velocity is not held to the rectangle its leg was judged on), only on a real change.

The dispatcher talks to the fleet through a small :class:`FleetPort`, so the FGW may be driven by
the pymavlink fleet link or by MAVSDK.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

from fleet.fleet import Fleet
from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic
from fleet.offboard import ModeResult
from fleet.params import ParamResult, ParamType

from .config import ServiceConfig
from .path import safe_path
from .planner import Plan

log = logging.getLogger("fgwp_mav.dispatch")


def refuse_if_cancelled() -> None:
    """Raise :class:`asyncio.CancelledError` when the running task has a cancel pending. Python
    3.11's ``asyncio.wait_for`` returns what it awaited, instead of raising, when a cancel lands
    in the same turn as that result (a command's ACK, a parameter's echo): the cancel is lost and
    a transition would go on as if never cancelled (``Task.cancelling()`` still counts it). Called
    just before the power comes down, so a cancelled transition never lowers."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError("a cancel an await swallowed: not lowering")


class FleetPort(Protocol):
    """What the dispatcher needs from the fleet."""

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]: ...

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]: ...

    def set_fgw_target(self, target: GeoPoint) -> None: ...

    async def start_offboard(self) -> ModeResult: ...

    async def hold_fgw(self) -> ModeResult: ...

    def fgw_offboard(self) -> bool: ...

    def fgw_position_enu(self) -> tuple[float, float, float] | None: ...

    def fgw_speed_m_s(self) -> float | None:
        """The FGW's own speed estimate (m/s) with its latest position; None: it reports none."""
        ...

    def fgw_alive(self) -> bool: ...


class MavlinkPort:
    """The FGW and the FAPs through the pymavlink fleet link."""

    def __init__(self, fleet: Fleet, cfg: ServiceConfig):
        self.fleet, self.cfg = fleet, cfg
        self.gw = cfg.fleet.gateway_id

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        r = self.cfg.radio
        res = await self.fleet.params.set_many(
            [(s, r.tx_power_component) for s in systems],
            r.tx_power_param,
            power_dbm,
            ParamType.REAL32,
        )
        return {s: v for (s, _), v in res.items()}

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        r = self.cfg.radio
        async with asyncio.TaskGroup() as tg:
            tasks = {
                s: tg.create_task(self.fleet.params.get(s, r.tx_power_component, r.tx_power_param))
                for s in systems
            }
        return {s: t.result() for s, t in tasks.items()}

    def set_fgw_target(self, target: GeoPoint) -> None:
        self.fleet.offboard.set_target(self.gw, target)

    async def start_offboard(self) -> ModeResult:
        return await self.fleet.offboard.start(self.gw)

    async def hold_fgw(self) -> ModeResult:
        return await self.fleet.offboard.hold(
            self.gw, fresh=True
        )  # sent and confirmed afresh, never assumed

    def fgw_offboard(self) -> bool:
        from fleet.modes import is_offboard

        v = self.fleet.registry.vehicle(self.gw)
        ap = v.autopilot if v else None
        return bool(v and ap and is_offboard(v.flavour, ap.base_mode, ap.custom_mode))

    def fgw_position_enu(self) -> tuple[float, float, float] | None:
        v = self.fleet.registry.vehicle(self.gw)
        return v.position.value.enu.as_tuple() if v and v.position else None

    def fgw_speed_m_s(self) -> float | None:
        v = self.fleet.registry.vehicle(self.gw)
        return v.position.value.speed_m_s if v and v.position else None

    def fgw_alive(self) -> bool:
        v = self.fleet.registry.vehicle(self.gw)
        return bool(v and v.alive)


def at_point(
    port: FleetPort,
    point: tuple[float, float, float],
    tol_m: float,
    settle_speed_m_s: float | None = None,
) -> bool:
    """The FGW is within ``tol_m`` of ``point`` (and, with ``settle_speed_m_s``, its own speed
    estimate is at most that: a FGW turned for the next leg at speed carries on past the point,
    v^2 / 2a beyond it, off the legs the separation was checked on; no speed reported is not
    settled)."""
    pos = port.fgw_position_enu()
    if pos is None or math.dist(pos, point) > tol_m:
        return False
    if settle_speed_m_s is None:
        return True
    speed = port.fgw_speed_m_s()
    return speed is not None and speed <= settle_speed_m_s


async def wait_at_point(
    port: FleetPort,
    point: tuple[float, float, float],
    tol_m: float,
    timeout_s: float,
    *,
    settle_speed_m_s: float | None = None,
    registry: Any = None,
    system_id: int | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Wait (at most ``timeout_s``) for :func:`at_point`: woken by ``registry``'s messages from
    ``system_id`` (a ``fleet.registry.Registry``), or without one polled every 50 ms on
    ``clock``. False at the timeout."""
    if registry is not None:
        return bool(
            await registry.wait_for(
                lambda: at_point(port, point, tol_m, settle_speed_m_s),
                timeout_s,
                system_id=system_id,
            )
        )
    deadline = clock() + timeout_s
    while True:
        if at_point(port, point, tol_m, settle_speed_m_s):
            return True
        if clock() >= deadline:
            return False
        await asyncio.sleep(0.05)


def _speed_text(port: FleetPort) -> str:
    s = port.fgw_speed_m_s()
    return "not reported" if s is None else f"{s:.2f} m/s"


class DispatchAction(StrEnum):
    """What a dispatch did, as the decision log and ``dispatch --json`` show it (the value).

    * ``unchanged``: nothing to dispatch (no plan, or no target).
    * ``move``: the power stays; the FGW(s) fly to the new target(s).
    * ``raise_then_move``: every UAV below the new power raised (confirmed) first, then the move.
    * ``move_then_lower``: the move at the old power, lowered once the FGW(s) arrived.
    * ``raise_then_move_then_lower``: some UAVs below, some above the new power: raise, move,
      lower on arrival (several FGWs: raised to the transition's power, lowered after arrival).
    * ``detour_<one of the four above>``: the straight path breaks the separation from a FAP, the
      FGW goes round one waypoint with every UAV at ``p_max``, lowered on arrival.
    * ``<one of the four above> blocked``: no path keeps the separation (with several FGWs: no
      order of them does): nothing moves, the powers as they are (or raised), the detail says why.
    """

    UNCHANGED = "unchanged"
    MOVE = "move"
    RAISE_THEN_MOVE = "raise_then_move"
    MOVE_THEN_LOWER = "move_then_lower"
    RAISE_THEN_MOVE_THEN_LOWER = "raise_then_move_then_lower"
    DETOUR_MOVE = "detour_move"
    DETOUR_RAISE_THEN_MOVE = "detour_raise_then_move"
    DETOUR_MOVE_THEN_LOWER = "detour_move_then_lower"
    DETOUR_RAISE_THEN_MOVE_THEN_LOWER = "detour_raise_then_move_then_lower"
    MOVE_BLOCKED = "move blocked"
    RAISE_THEN_MOVE_BLOCKED = "raise_then_move blocked"
    MOVE_THEN_LOWER_BLOCKED = "move_then_lower blocked"
    RAISE_THEN_MOVE_THEN_LOWER_BLOCKED = "raise_then_move_then_lower blocked"
    BLOCKED = MOVE_BLOCKED

    def detour(self) -> DispatchAction:
        """The same transition by way of a detour."""
        return DispatchAction("detour_" + self.value)

    def blocked(self) -> DispatchAction:
        """The same transition, blocked (no safe path)."""
        return DispatchAction(self.value + " blocked")


@dataclass
class DispatchOutcome:
    action: DispatchAction  # see DispatchAction for every value
    power_dbm: float | None
    target_enu_m: tuple[float, float, float] | None
    power_results: dict[int, ParamResult] = field(default_factory=dict)
    lowered: dict[int, ParamResult] = field(default_factory=dict)
    mode: ModeResult | None = None
    arrived: bool | None = None
    sent_s: float = 0.0  # plan -> every setpoint and PARAM_SET sent
    elapsed_s: float = 0.0
    detail: str = ""
    # several FGWs (service/multi_fgw.py): each FGW's target and mode result by system id (as a
    # string), and the transition: order flown, power held until every FGW arrived
    targets_enu_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    modes: dict[str, ModeResult] = field(default_factory=dict)
    transition: dict[str, Any] = field(default_factory=dict)
    # a dry run (service/dry_run.py): nothing was sent; ``would`` says what would have been
    dry_run: bool = False
    would: dict[str, Any] = field(default_factory=dict)

    @property
    def all_confirmed(self) -> bool:
        res = list(self.power_results.values()) + list(self.lowered.values())
        mode_ok = self.mode is None or self.mode.ok
        return mode_ok and all(r.ok for r in res)


class Dispatcher:
    """Holds what every UAV was last confirmed to have (power) and where the FGW was sent."""

    def __init__(
        self,
        port: FleetPort,
        cfg: ServiceConfig,
        clock: Callable[[], float] = time.monotonic,
        *,
        registry: Any = None,
    ):
        self.port, self.cfg, self.clock = port, cfg, clock
        # fleet.registry.Registry: arrival waits are woken by the FGW's own messages (None: polled)
        self.registry = registry
        self.power_dbm: dict[int, float] = {}  # confirmed, per system
        self.target_enu: tuple[float, float, float] | None = None
        self.target_geo: GeoPoint | None = None
        self.flying: Plan | None = None  # the plan of the transition in progress (apply)
        self.flying_offboard = False  # ... which has had the FGW under offboard control
        self.on_phase: Callable[[str, Plan], None] | None = (
            None  # "raised", "moving", "lowered", "done"
        )
        # a dry run: apply() and set_power() send nothing (service/dry_run.py); the last plan it
        # would have dispatched, for its hysteresis
        self.dry_run = cfg.dispatch.dry_run
        self.would_power_dbm: float | None = None
        self.would_targets_enu: dict[int, tuple[float, float, float]] = {}

    def _phase(self, name: str, plan: Plan) -> None:
        if self.on_phase is not None:
            try:
                self.on_phase(name, plan)
            except Exception:
                log.exception("phase listener failed")

    def uavs(self, plan: Plan) -> list[int]:
        return list(self.cfg.fleet.gateways) + [f.system_id for f in plan.faps]

    @property
    def bound_enu(self) -> tuple[float, float, float] | None:
        """Where the FGW is bound: the target of the transition in progress (a detour's FGW is
        still on its way to the waypoint), else where it was last sent; in a dry run, where the
        last plan would have sent it."""
        if self.dry_run:
            return self.would_targets_enu.get(self.cfg.fleet.gateway_id)
        f = self.flying
        return f.fgw_target_enu_m if f is not None and f.fgw_target_enu_m else self.target_enu

    def reason_to_dispatch(self, plan: Plan) -> str | None:
        """None: within the hysteresis (or nothing to do). While a transition is under way, the
        plan is compared with the transition's (:meth:`_reason_mid_flight`)."""
        if self.dry_run:
            from .dry_run import would_reason

            return would_reason(self, plan)
        if plan.tx_power_dbm is None or plan.fgw_target_enu_m is None:
            return None
        if self.flying is not None:
            return self._reason_mid_flight(self.flying, plan)
        return self._reason_at_rest(plan)

    def _reason_at_rest(self, plan: Plan) -> str | None:
        """No transition under way: the plan against what every UAV holds and where the FGW was
        sent."""
        assert plan.tx_power_dbm is not None and plan.fgw_target_enu_m is not None
        p = self.cfg.planner
        uavs = self.uavs(plan)
        if any(s not in self.power_dbm for s in uavs):
            return "power unknown on some UAV"
        if any(
            abs(self.power_dbm[s] - plan.tx_power_dbm) >= max(p.power_threshold_db, 1e-9)
            for s in uavs
        ):
            return "power change"
        if self.target_enu is None or math.dist(self.target_enu, plan.fgw_target_enu_m) >= max(
            p.move_threshold_m, 1e-9
        ):
            return "FGW move"
        if not self.port.fgw_offboard():
            return "FGW not under offboard control"
        return None

    def _reason_mid_flight(self, flying: Plan, plan: Plan) -> str | None:
        """A transition is under way (``flying``, its plan): only a real change cancels it: its
        target moved by at least ``move_threshold_m``, a different final power (at least
        ``power_threshold_db``), a different set of FAPs, or the FGW out of offboard control
        after the transition had it there (a mode change the override latch did not take). The
        powers held on the way (a detour's ``p_max``, a climb's hold) are the transition's own,
        not a change; until it has the FGW under offboard control, the mode is the transition's
        to take (it starts offboard control itself)."""
        assert plan.tx_power_dbm is not None and plan.fgw_target_enu_m is not None
        p = self.cfg.planner
        if flying.tx_power_dbm is None or flying.fgw_target_enu_m is None:
            return "FGW move"  # nothing was flown: anything is a change
        if abs(flying.tx_power_dbm - plan.tx_power_dbm) >= max(p.power_threshold_db, 1e-9):
            return "power change"
        if {f.system_id for f in flying.faps} != {f.system_id for f in plan.faps}:
            return "FAP set changed"
        if math.dist(flying.fgw_target_enu_m, plan.fgw_target_enu_m) >= max(
            p.move_threshold_m, 1e-9
        ):
            return "FGW move"
        if self.flying_offboard and not self.port.fgw_offboard():
            return "FGW not under offboard control"
        return None

    async def seed(self, systems: list[int]) -> None:
        """After a (re)start: learn every UAV's TX power from the vehicles themselves."""
        res = await self.port.read_power(systems)
        for s, r in res.items():
            if r.ok and r.value is not None:
                self.power_dbm[s] = float(r.value)

    async def wait_arrival(
        self, target: tuple[float, float, float], timeout_s: float, *, settle: bool = False
    ) -> bool:
        """Wait for the FGW within ``arrival_tolerance_m`` of ``target`` (``settle``: a detour's
        waypoint, and its speed at most ``waypoint_settle_speed_m_s``, :func:`at_point`)."""
        c = self.cfg.dispatch
        return await wait_at_point(
            self.port,
            target,
            c.arrival_tolerance_m,
            timeout_s,
            settle_speed_m_s=c.waypoint_settle_speed_m_s if settle else None,
            registry=self.registry,
            system_id=self.cfg.fleet.gateway_id,
            clock=self.clock,
        )

    async def set_power(self, systems: list[int], power: float) -> dict[int, ParamResult]:
        """Set ``power`` (dBm) on ``systems`` and remember what each vehicle holds (confirmed or
        not); the result per system. In a dry run the port is a :class:`dry_run.DryRunPort`:
        nothing is sent, every result is ``dry_run`` and what each vehicle holds stays as it was."""
        res = await self.port.set_power(systems, power)
        for s, r in res.items():
            if r.value is not None:
                self.power_dbm[s] = float(r.value)  # what the vehicle holds, confirmed or not
        return res

    async def apply(self, plan: Plan, wait_arrival: bool = False) -> DispatchOutcome:
        """Dispatch ``plan`` make-before-break (see the module docstring), in named phases:
        :meth:`_phase_raise`, :meth:`_phase_detour` (only when the straight path breaks the
        separation), :meth:`_phase_move`, :meth:`_phase_arrive` and :meth:`_phase_lower`.
        Cancellable
        at any point: a cancelled power-down never lowers the power. A dry run sends nothing and
        returns what it would do (:func:`dry_run.would_dispatch`)."""
        if self.dry_run:
            from .dry_run import would_dispatch

            return await would_dispatch(self, plan)
        self.flying, self.flying_offboard = plan, False
        try:
            return await self._apply(plan, wait_arrival)
        finally:
            self.flying = None

    async def _apply(self, plan: Plan, wait_arrival: bool) -> DispatchOutcome:
        t0 = self.clock()
        power, target, geo = plan.tx_power_dbm, plan.fgw_target_enu_m, plan.fgw_target_geo
        if power is None or target is None or geo is None:
            return DispatchOutcome(
                DispatchAction.UNCHANGED, None, None, detail="nothing to dispatch"
            )
        out = DispatchOutcome(DispatchAction.MOVE, power, target)
        uavs = self.uavs(plan)
        start = self.port.fgw_position_enu()
        hold = power if start is None else max(power, self._climb_hold_dbm(plan, start, target))
        down = await self._phase_raise(plan, uavs, hold, power, out)
        path = (
            [target]
            if start is None
            else safe_path(
                start,
                target,
                [f.position_enu_m for f in plan.faps],
                self.cfg.planner.min_separation_m,
                self.cfg.venue.min,
                self.cfg.venue.max,
                self.cfg.dispatch.arrival_tolerance_m,  # clearance_m: it turns that close
            )
        )
        if path is None:
            out.action = out.action.blocked()
            out.detail = "no path keeps the minimum separation from every FAP: the FGW stays"
            log.error("%s", out.detail)
            return self._finish(plan, out, t0)
        if len(path) > 1:
            if not await self._phase_detour(plan, uavs, path[0], out):
                return self._finish(plan, out, t0)
            down = self._above(uavs, power)
        await self._phase_move(plan, target, geo, out, t0)
        if out.mode is not None and not out.mode.ok:  # refused: nothing will move, do not wait
            out.arrived = False
            out.detail += ": the FGW was not flown, the power stays up (the next plan retries)"
            return self._finish(plan, out, t0)
        if down or wait_arrival:
            out.arrived = await self._phase_arrive(plan, target)
        if down:
            if out.arrived:
                await self._phase_lower(plan, down, power, out)
            else:
                out.detail = "the FGW did not arrive: the power stays up"
        return self._finish(plan, out, t0)

    def _climb_hold_dbm(
        self,
        plan: Plan,
        start: tuple[float, float, float],
        target: tuple[float, float, float],
    ) -> float:
        """The power that keeps every FAP served wherever the FGW is on its way, when it does not
        fly the straight segment: PX4 and ArduPilot (and the sim) limit the horizontal and the
        vertical speed apart, so a move that climbs or descends is curved, each of its horizontal
        and vertical progress monotone. Its position is then an affine function of the two
        progresses over the unit square, every FAP's distance is convex in them, and the worst
        is at a corner: the two ends (the plan's power and today's serve them) or the two mixed
        corners (the start's horizontal position at the target's height, and the reverse), whose
        need this is (up to ``p_max``)."""
        from .calm import power_needed_dbm

        if not plan.faps:
            return -math.inf
        corners = [(start[0], start[1], target[2]), (target[0], target[1], start[2])]
        need = max(power_needed_dbm(self.cfg, c, list(plan.faps), 0.0) for c in corners)
        return min(need, self.cfg.radio.p_max_dbm)

    def _finish(self, plan: Plan, out: DispatchOutcome, t0: float) -> DispatchOutcome:
        out.elapsed_s = self.clock() - t0
        self._phase("done", plan)
        return out

    def _above(self, uavs: list[int], power: float) -> list[int]:
        """The UAVs known to hold more than ``power``: lowered to it once the FGW has arrived."""
        return [s for s in uavs if s in self.power_dbm and self.power_dbm[s] > power + 1e-9]

    async def _phase_raise(
        self, plan: Plan, uavs: list[int], hold: float, power: float, out: DispatchOutcome
    ) -> list[int]:
        """Raise: what no vehicle reports goes to ``p_max`` (always safe); every UAV below
        ``hold`` (the plan's ``power``, or more for a climbing way: :meth:`_climb_hold_dbm`) is
        raised (confirmed) before anything moves. The UAVs above ``power`` after that: to lower
        once arrived."""
        unknown = [s for s in uavs if s not in self.power_dbm]
        if unknown:  # ask the vehicles; what stays unknown goes to p_max first (always safe)
            await self.seed(unknown)
            still = [s for s in unknown if s not in self.power_dbm]
            if still:
                out.power_results.update(await self.set_power(still, self.cfg.radio.p_max_dbm))
        up = [s for s in uavs if self.power_dbm.get(s, -math.inf) < hold - 1e-9]
        if up:
            out.power_results.update(await self.set_power(up, hold))  # every UAV below: raise first
            if not all(r.ok for r in out.power_results.values()):
                out.detail = (
                    "not every UAV confirmed the higher power; moving anyway (the rest "
                    "already hold it)"
                )
        down = self._above(uavs, power)  # after the raise: a climbing way's hold comes down too
        if up:
            out.action = (
                DispatchAction.RAISE_THEN_MOVE
                if not down
                else DispatchAction.RAISE_THEN_MOVE_THEN_LOWER
            )
            self._phase("raised", plan)
        elif down:
            out.action = DispatchAction.MOVE_THEN_LOWER
        return down

    async def _phase_detour(
        self, plan: Plan, uavs: list[int], way: tuple[float, float, float], out: DispatchOutcome
    ) -> bool:
        """Detour: the waypoint is outside the convexity argument, so every UAV goes to ``p_max``
        for the way round (lowered once the FGW is at the target). False: the waypoint was not
        reached (the power stays at ``p_max``)."""
        out.action = out.action.detour()
        p_max = self.cfg.radio.p_max_dbm
        low = [s for s in uavs if self.power_dbm.get(s, -math.inf) < p_max - 1e-9]
        if low:
            out.power_results.update(await self.set_power(low, p_max))
        o = self.cfg.venue.origin
        self.port.set_fgw_target(enu_to_geodetic(EnuPoint(*way), GeoPoint(o.lat, o.lon, o.alt)))
        self._phase("moving", plan)
        if not self.port.fgw_offboard():
            out.mode = await self.port.start_offboard()
            if not out.mode.ok:  # refused: nothing will move, do not wait for the waypoint
                out.detail = (
                    f"offboard: {out.mode.status} ({out.mode.detail}): the FGW was not flown, "
                    "the power stays at p_max (the next plan retries)"
                )
                out.arrived = False
                return False
        self.flying_offboard = True
        if not await self.wait_arrival(way, self.cfg.dispatch.arrival_timeout_s, settle=True):
            out.detail = (
                "the FGW did not reach the detour's waypoint (within "
                f"{self.cfg.dispatch.arrival_tolerance_m:g} m, at most "
                f"{self.cfg.dispatch.waypoint_settle_speed_m_s:g} m/s; speed now "
                f"{_speed_text(self.port)}): the power stays at p_max"
            )
            out.arrived = False
            return False
        return True

    async def _phase_move(
        self,
        plan: Plan,
        target: tuple[float, float, float],
        geo: GeoPoint,
        out: DispatchOutcome,
        t0: float,
    ) -> None:
        """Move: the target to the setpoint stream, offboard (GUIDED) if the FGW is not yet."""
        self.port.set_fgw_target(geo)
        self.target_enu, self.target_geo = target, geo
        self._phase("moving", plan)
        out.sent_s = self.clock() - t0
        if not self.port.fgw_offboard():
            out.mode = await self.port.start_offboard()
            if not out.mode.ok:
                out.detail = f"offboard: {out.mode.status} ({out.mode.detail})"
                return
        self.flying_offboard = True

    async def _phase_arrive(self, plan: Plan, target: tuple[float, float, float]) -> bool:
        """Arrive: wait (``arrival_timeout_s``) for the FGW within ``arrival_tolerance_m``."""
        arrived = await self.wait_arrival(target, self.cfg.dispatch.arrival_timeout_s)
        if arrived:
            self._phase("arrived", plan)
        return arrived

    async def _phase_lower(
        self, plan: Plan, down: list[int], power: float, out: DispatchOutcome
    ) -> None:
        """Lower: only once the FGW has arrived, the UAVs above ``power`` come down to it (never
        in a transition that was cancelled: :func:`refuse_if_cancelled`)."""
        refuse_if_cancelled()
        out.lowered = await self.set_power(down, power)
        self._phase("lowered", plan)
