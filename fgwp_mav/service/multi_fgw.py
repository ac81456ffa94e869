"""Several FGWs flown together (``[fleet] gateway = [1, 8]``): one setpoint stream and one target
per FGW, one common TX power, make-before-break across re-assignments.

**Transition rule.** Each FAP is served by its nearest FGW. Before any FGW moves, every UAV is
raised to the power that keeps every FAP served at every instant of the flight to the new
targets (:func:`transition_for`, exact: :func:`~fgwp_mav.placement.transition.phase_level`);
that power is held until the last FGW has arrived, and only then lowered to the plan's power.
The service does not know the FGWs' speeds, so when several FGWs move they fly **one after the
other** (every order is compared and the cheapest kept): with one FGW moving at a time the worst
instant does not depend on the speed, so the power is exact whatever the FGWs really fly at.
(:func:`~fgwp_mav.placement.transition.plan_transition`'s "together" plan assumes known equal
speeds, which a real pair of FGWs does not guarantee.) An order is flown only when its paths keep
``min_separation_m`` from every FAP and between the FGWs at every instant; with no such order each
moving FGW may go round one waypoint (:mod:`multi_path`, the power exact on every leg), and with no
safe detour either the FGWs stay and the dispatch says so (``blocked``).

**Safety per FGW.** Each FGW has its own :class:`~fgwp_mav.service.safety.Safety` (its own
operator-override latch) and its own :class:`~fgwp_mav.service.safety.SafePort` (the setpoint
rule, no mode command once latched). A latched FGW is left where the pilot flies it: its start and
end are its real position, and the power follows the nearest-FGW assignment with that FGW at its
real position (plus the pilot look-ahead of :func:`safety.follow_lookahead_m` on its distances) and
the others at their K-center targets; the K-center is not re-solved around it.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..placement.transition import phase_level
from ..radio import dispatch_power_dbm, k_db
from .config import ServiceConfig
from .dispatcher import (
    DispatchAction,
    Dispatcher,
    DispatchOutcome,
    FleetPort,
    refuse_if_cancelled,
    wait_at_point,
)
from .path import first_leg_tolerance_m, leg_clearance_m
from .planner import Plan

log = logging.getLogger("fgwp_mav.dispatch")

Vec3 = tuple[float, float, float]
_MAX_ORDER_MOVERS = 5  # beyond this many moving FGWs only the index order is tried
MOVE_EPS_M = 1e-3  # an FGW closer than this to its target does not move


@dataclass(frozen=True)
class MultiTransition:
    """The flight from the FGWs' positions to their targets: ``phases`` are groups of FGW
    indices flown one group after the other; ``level_s`` the exact worst level on the way
    (power ``20 log10``); the exact minimum FGW-FAP and FGW-FGW distances on the way;
    ``waypoints`` the detours (:mod:`multi_path`): per FGW index, the waypoints before its
    target."""

    phases: tuple[tuple[int, ...], ...]
    level_s: float
    min_fgw_fap_m: float
    min_fgw_fgw_m: float
    separation_ok: bool
    waypoints: dict[int, list[Vec3]] = field(default_factory=dict)

    @property
    def power_dbm(self) -> float:
        return 20.0 * math.log10(self.level_s) if self.level_s > 0 else -math.inf


def radius_per_s_m(cfg: ServiceConfig, required_snr_db: Sequence[float]) -> NDArray[np.float64]:
    """``a_i = 10 ** ((K_dB - SNR_i) / 20)``: FAP i is served at power P when its FGW is within
    ``a_i * 10 ** (P / 20)`` metres (the placement core's model)."""
    k = k_db(cfg.radio.frequency_hz, cfg.radio.noise_dbm)
    return 10.0 ** ((k - np.asarray(required_snr_db, dtype=float)) / 20.0)


def served_level_s(
    fgw_m: NDArray[np.float64],
    fap_m: NDArray[np.float64],
    a: NDArray[np.float64],
    slack_m: NDArray[np.float64] | None = None,
) -> float:
    """``max_i min_k (|x_k - p_i| + slack_k) / a_i``: the level that serves every FAP from its
    nearest FGW with each FGW anywhere within ``slack_k`` of ``x_k``."""
    if not len(fap_m):
        return 0.0
    d = np.linalg.norm(
        np.asarray(fap_m, float)[:, None, :] - np.asarray(fgw_m, float)[None, :, :], axis=2
    )
    if slack_m is not None:
        d = d + np.asarray(slack_m, float)[None, :]
    return float((d.min(axis=1) / a).max())


def climb_level_s(
    start_m: NDArray[np.float64],
    end_m: NDArray[np.float64],
    phases: tuple[tuple[int, ...], ...],
    waypoints: dict[int, list],
    fap_m: NDArray[np.float64],
    a: NDArray[np.float64],
) -> float:
    """An upper bound of the level on the way when the FGWs do not fly straight legs: PX4,
    ArduPilot and the sim limit the horizontal and the vertical speed apart, so a leg that climbs
    is curved, its horizontal and vertical progress each monotone. An FGW on such a leg from u to
    w is then an affine function of the two progresses over the unit square, its distance to a
    FAP convex in them, so at most the largest of its distances from the four corners (u, w, u's
    horizontal position at w's height, w's at u's). Per phase (``phases``, in flight order; a
    detour's ``waypoints`` per FGW index flown as legs), FAP i's level is at most the smallest,
    over the FGWs, of that bound for a moving FGW and of the distance of one that holds, over
    ``a_i``; the largest over the phases and FAPs is returned."""
    P = np.asarray(fap_m, float).reshape(-1, 3)
    if not len(P):
        return 0.0
    cur = np.asarray(start_m, float).reshape(-1, 3).copy()
    X1 = np.asarray(end_m, float).reshape(-1, 3)
    r = np.asarray(a, float)
    worst = 0.0
    for ph in phases:
        legs = (
            [[*waypoints.get(ph[0], []), X1[ph[0]]]]
            if len(ph) == 1
            else [[X1[k]] for k in ph]  # several together: each straight to its target
        )
        steps = max(len(leg) for leg in legs)
        for n in range(steps):
            d = np.linalg.norm(P[:, None, :] - cur[None, :, :], axis=2)  # holding FGWs
            nxt = cur.copy()
            for k, leg in zip(ph, legs, strict=True):
                if n >= len(leg):
                    continue
                u, w = cur[k], np.asarray(leg[n], float)
                corners = np.array([u, w, [u[0], u[1], w[2]], [w[0], w[1], u[2]]])
                d[:, k] = np.linalg.norm(P[:, None, :] - corners[None, :, :], axis=2).max(axis=1)
                nxt[k] = w
            worst = max(worst, float((d.min(axis=1) / r).max()))
            cur = nxt
    return worst


def transition_for(
    start_m: NDArray[np.float64],
    end_m: NDArray[np.float64],
    fap_m: NDArray[np.float64],
    a: NDArray[np.float64],
    min_separation_m: float,
) -> MultiTransition:
    """The cheapest speed-independent flight from ``start_m`` to ``end_m`` (see the module
    docstring): one FGW at a time, every order of the moving FGWs compared (exact levels and
    separations by :func:`phase_level`, a climbing leg's separation on its rectangle:
    ``curved_legs``); among the orders that keep the separation the lowest level wins, else the
    lowest level is returned with ``separation_ok`` False. The separation from the FAPs is each
    moving FGW's own leg's (:func:`leg_clearance_m`, its rectangle) FAP by FAP: ``d``, or, for a
    FAP already closer than ``d`` to that FGW's start, never closer than it is
    (:func:`path.first_leg_tolerance_m`; an FGW that holds is not the flight's to keep clear);
    ``min_fgw_fap_m`` reports the true minimum on the way all the same."""
    X0, X1 = np.asarray(start_m, float).reshape(-1, 3), np.asarray(end_m, float).reshape(-1, 3)
    P = np.asarray(fap_m, float).reshape(-1, 3)
    movers = [k for k in range(len(X0)) if float(np.linalg.norm(X1[k] - X0[k])) > MOVE_EPS_M]
    orders = (
        list(itertools.permutations(movers))
        if len(movers) <= _MAX_ORDER_MOVERS
        else [tuple(movers)]
    )
    tol = min_separation_m * (1.0 - 1e-7)
    # each moving FGW's own leg, FAP by FAP: d, or no closer than it already is (path.py)
    legs_ok = {
        k: not len(P)
        or bool(
            np.all(
                leg_clearance_m(X0[k], X1[k], P)
                >= first_leg_tolerance_m(X0[k], P, min_separation_m, 1e-7)
            )
        )
        for k in movers
    }
    plans = []
    for order in orders:
        cur, level, min_fap, min_fgw = X0.copy(), served_level_s(X0, P, a), math.inf, math.inf
        for k in order:
            nxt = cur.copy()
            nxt[k] = X1[k]
            ph = phase_level(cur, nxt, np.ones(len(X0)), P, a, curved_legs=True)
            level, min_fap, min_fgw = (
                max(level, ph.level_s),
                min(min_fap, ph.min_fgw_fap_m),
                min(min_fgw, ph.min_fgw_fgw_m),
            )
            cur = nxt
        level = max(level, served_level_s(X1, P, a))
        plans.append(
            MultiTransition(
                tuple((k,) for k in order),
                level,
                min_fap,
                min_fgw,
                bool(all(legs_ok[k] for k in order) and min_fgw >= tol),
            )
        )
    ok = [p for p in plans if p.separation_ok] or plans
    return min(ok, key=lambda p: p.level_s)


def match_targets(
    gateways: list[int],
    starts: dict[int, Vec3],
    targets: Sequence[Vec3],
    latched: list[int],
    fap_m: NDArray[np.float64],
    a: NDArray[np.float64],
    min_separation_m: float,
    detour: Callable[[NDArray[np.float64], NDArray[np.float64]], MultiTransition | None]
    | None = None,
) -> tuple[dict[int, Vec3], MultiTransition]:
    """Which FGW flies to which K-center target (the K-center's order is arbitrary): the
    assignment whose transition keeps the separation at the lowest level, then the shortest total
    flight. A latched FGW's end is its own position; the free FGWs share the targets left once the
    target nearest to each latched FGW is taken out. ``detour(start, end)``: the transition round
    waypoints for an assignment no straight order can fly (None: none either)."""
    free = [s for s in gateways if s not in latched]
    left = list(targets)
    for s in latched:
        left.pop(int(np.argmin([math.dist(starts[s], t) for t in left])))
    X0 = np.array([starts[s] for s in gateways], float)
    best: tuple[tuple[bool, float, float], dict[int, Vec3], MultiTransition] | None = None
    perms = itertools.permutations(left) if len(free) <= _MAX_ORDER_MOVERS else [tuple(left)]
    for perm in perms:
        ends = {s: starts[s] for s in latched} | dict(zip(free, perm, strict=True))
        X1 = np.array([ends[s] for s in gateways], float)
        tr = transition_for(X0, X1, fap_m, a, min_separation_m)
        if not tr.separation_ok and detour is not None:
            tr = detour(X0, X1) or tr
        key = (
            not tr.separation_ok,
            round(tr.level_s, 12),
            float(np.linalg.norm(X1 - X0, axis=1).sum()),
        )
        if best is None or key < best[0]:
            best = (key, ends, tr)
    assert best is not None
    return best[1], best[2]


class MultiDispatch:
    """Dispatches a K-FGW plan through one :class:`FleetPort` per FGW (each a SafePort with its
    own latch) and the :class:`Dispatcher`'s power bookkeeping (``set_power``, ``power_dbm``)."""

    def __init__(
        self,
        d: Dispatcher,
        ports: dict[int, FleetPort],
        safeties: dict[int, Any],
        cfg: ServiceConfig,
        registry: Any = None,
    ):
        self.d, self.ports, self.safeties, self.cfg = d, ports, safeties, cfg
        self.registry = (
            registry  # fleet.registry.Registry: arrival waits on its events (None: polled)
        )
        self.targets_enu: dict[int, Vec3] = {}  # where each FGW was last sent
        self.flying: Plan | None = None  # the plan of the transition in progress
        self.preflights: dict[int, Any] = {}  # the FGWs after the first: their Preflight (daemon)

    @property
    def gateways(self) -> list[int]:
        return self.cfg.fleet.gateways

    def latched(self) -> list[int]:
        return [s for s in self.gateways if self.safeties[s].latched]

    def all_alive(self) -> bool:
        return all(p.fgw_alive() for p in self.ports.values())

    def reason_to_dispatch(self, plan: Plan) -> str | None:
        """None: within the hysteresis (power and every free FGW's target)."""
        if plan.tx_power_dbm is None or len(plan.fgw_targets_enu_m) != len(self.gateways):
            return None
        p, d = self.cfg.planner, self.d
        uavs = d.uavs(plan)
        flying = self.flying
        if (
            flying is not None and flying.tx_power_dbm is not None
        ):  # mid-transition: compare with its plan
            if abs(flying.tx_power_dbm - plan.tx_power_dbm) >= max(p.power_threshold_db, 1e-9):
                return "power change"
            if {f.system_id for f in flying.faps} != {f.system_id for f in plan.faps}:
                return "FAP set changed"
        else:
            if any(s not in d.power_dbm for s in uavs):
                return "power unknown on some UAV"
            if any(
                abs(d.power_dbm[s] - plan.tx_power_dbm) >= max(p.power_threshold_db, 1e-9)
                for s in uavs
            ):
                return "power change"
        latched = self.latched()
        free = [s for s in self.gateways if s not in latched]
        sent = [self.targets_enu.get(s) for s in free]
        if any(t is None for t in sent):
            return "FGW move"
        left = list(plan.fgw_targets_enu_m)  # the K-center's order is arbitrary (match_targets)
        for s in latched:
            pos = self.ports[s].fgw_position_enu()
            if pos is not None:
                left.pop(int(np.argmin([math.dist(pos, t) for t in left])))
        for t in left:
            if min(math.dist(t, q) for q in sent) >= max(p.move_threshold_m, 1e-9):  # type: ignore[arg-type]
                return "FGW move"
        if (
            flying is not None
        ):  # the transition in progress takes (or confirms) offboard control itself
            return None
        for sid in free:
            if not self.ports[sid].fgw_offboard():
                return f"FGW {sid} not under offboard control"
        if latched:
            return "operator override: power follows"
        return None

    def _detour(
        self,
        X0: NDArray[np.float64],
        X1: NDArray[np.float64],
        fap_m: NDArray[np.float64],
        a: NDArray[np.float64],
    ) -> MultiTransition | None:
        """The one-waypoint detours (:func:`multi_path.detour_transition`, with the arrival
        tolerance as clearance and the radio's step) when no straight order keeps the separation."""
        from .multi_path import detour_transition

        v = self.cfg.venue
        return detour_transition(
            X0,
            X1,
            fap_m,
            a,
            self.cfg.planner.min_separation_m,
            v.min,
            v.max,
            clearance_m=self.cfg.dispatch.arrival_tolerance_m,
            level_step_db=self.cfg.radio.tx_power_step_db,
        )

    async def _wait_all(
        self, sids: list[int], targets: dict[int, Vec3], *, settle: bool = False
    ) -> list[int]:
        """Wait for each of ``sids`` to reach its target (``settle``: a detour's waypoint, and
        its speed at most ``waypoint_settle_speed_m_s``, :func:`dispatcher.at_point`); the ones
        that did not, in time."""
        late = []
        c = self.cfg.dispatch
        tol, timeout = c.arrival_tolerance_m, c.arrival_timeout_s
        speed = c.waypoint_settle_speed_m_s if settle else None
        for sid in sids:
            ok = await wait_at_point(
                self.ports[sid],
                targets[sid],
                tol,
                timeout,
                settle_speed_m_s=speed,
                registry=self.registry,  # woken by the FGW's own messages, no polling
                system_id=sid,
                clock=self.d.clock,
            )
            if not ok:
                late.append(sid)
        return late

    async def apply(self, plan: Plan) -> DispatchOutcome:
        """Raise to the transition's power, fly the FGWs (one after the other when several move),
        hold until every FGW has arrived, then lower. Cancellable: a cancelled transition never
        lowers the power."""
        self.flying = plan
        try:
            return await self._apply(plan)
        finally:
            self.flying = None

    def _first_setpoint_on_its_way(
        self, order: list[int], latched: list[int], starts: dict[int, Vec3], plan: Plan
    ) -> int | None:
        """The first FGW of the flight when it is not under offboard control yet and its start
        is inside the separation from a FAP (it came there, or was flown there by hand): the
        setpoint that holds it where it is would be refused (:func:`safety.setpoint_violation`),
        PX4 would get no stream and the FGW could never leave. That one FGW's stream starts at
        the first point of its way instead (its first leg is the flight's first, checked never
        to come closer to the FAP), and it is switched to offboard last, only when every other
        FGW was (no FGW flown while one is not under offboard control). None otherwise."""
        from .safety import setpoint_violation

        if not order or order[0] in latched or self.ports[order[0]].fgw_offboard():
            return None
        v = self.cfg.venue
        why = setpoint_violation(
            starts[order[0]],
            [f.position_enu_m for f in plan.faps],
            v.min,
            v.max,
            self.cfg.planner.min_separation_m,
        )
        return order[0] if why is not None else None

    async def _apply(self, plan: Plan) -> DispatchOutcome:
        d, cfg = self.d, self.cfg
        t0 = d.clock()
        power = plan.tx_power_dbm
        if (
            power is None
            or len(plan.fgw_targets_enu_m) != len(self.gateways)
            or plan.placement is None
        ):
            return DispatchOutcome(
                DispatchAction.UNCHANGED, None, None, detail="nothing to dispatch"
            )
        uavs = d.uavs(plan)
        out = DispatchOutcome(DispatchAction.MOVE, power, plan.fgw_target_enu_m)
        unknown = [s for s in uavs if s not in d.power_dbm]
        if unknown:  # ask the vehicles; what stays unknown goes to p_max first (always safe)
            await d.seed(unknown)
            still = [s for s in unknown if s not in d.power_dbm]
            if still:
                out.power_results.update(await d.set_power(still, cfg.radio.p_max_dbm))
        known = {s: self.ports[s].fgw_position_enu() for s in self.gateways}
        if any(v is None for v in known.values()):
            out.action = DispatchAction.BLOCKED
            out.detail = "an FGW's position is unknown: nothing moves, the powers stay"
            out.elapsed_s = d.clock() - t0
            return out
        starts = {s: v for s, v in known.items() if v is not None}  # every one, known above
        latched = self.latched()
        by_id = {f.id: f for f in plan.placement.faps}
        fap_m = np.array([f.position_enu_m for f in plan.faps], float).reshape(-1, 3)
        a = radius_per_s_m(cfg, [by_id[f"fap{f.system_id}"].required_snr_db for f in plan.faps])
        ends, tr = match_targets(
            self.gateways,
            starts,
            plan.fgw_targets_enu_m,
            latched,
            fap_m,
            a,  # type: ignore[arg-type]
            cfg.planner.min_separation_m,
            lambda X0, X1: self._detour(X0, X1, fap_m, a),  # when every straight order is blocked
        )
        X1 = np.array([ends[s] for s in self.gateways], float)
        out.targets_enu_m = {str(s): ends[s] for s in self.gateways}
        waypoints = {self.gateways[k]: w for k, w in tr.waypoints.items()}
        if not tr.separation_ok:
            out.action = DispatchAction.BLOCKED
            out.detail = (
                f"no order of the FGWs keeps the minimum separation on the way (FGW-FAP "
                f"{tr.min_fgw_fap_m:.2f} m, FGW-FGW {tr.min_fgw_fgw_m:.2f} m from {starts} to "
                f"{ends}): the FGWs stay"
            )
            log.error("%s", out.detail)
            out.elapsed_s = d.clock() - t0
            return out
        X0 = np.array([starts[s] for s in self.gateways], float)
        # the legs are curved when they climb: hold what any monotone way needs, too
        level = max(tr.level_s, climb_level_s(X0, X1, tr.phases, tr.waypoints, fap_m, a))
        final = served_level_s(X1, fap_m, a)
        if latched:  # the pilot may fly the latched FGWs anywhere within the look-ahead meanwhile
            from .safety import follow_lookahead_m

            slack = np.zeros(len(self.gateways))
            for s in latched:
                m = self.safeties[s].motion
                slack[self.gateways.index(s)] = follow_lookahead_m(
                    m.speed_m_s if m else 0.0, cfg.planner.period_s
                )
            final = served_level_s(X1, fap_m, a, slack)
            level = max(level + float(slack.max()) / float(a.min()), final) if len(a) else level
        step, p_min, p_max = cfg.radio.tx_power_step_db, cfg.radio.p_min_dbm, cfg.radio.p_max_dbm

        def to_db(s: float) -> float:
            return 20.0 * math.log10(s) if s > 0 else -math.inf

        end_power = max(power, dispatch_power_dbm(to_db(final), step, p_min, p_max))
        hold = max(end_power, dispatch_power_dbm(to_db(level), step, p_min, p_max))
        out.power_dbm = end_power
        out.transition = {
            "order": [self.gateways[g[0]] for g in tr.phases],
            "hold_power_dbm": hold,
            "needed_dbm": round(to_db(level), 3),
            "min_fgw_fap_m": round(tr.min_fgw_fap_m, 3),
            "min_fgw_fgw_m": round(tr.min_fgw_fgw_m, 3),
            "latched": latched,
            "from_enu_m": {str(k): [round(x, 3) for x in v] for k, v in starts.items()},
        }
        if waypoints:
            out.transition["waypoints_enu_m"] = {
                str(s): [[round(x, 3) for x in w] for w in ws] for s, ws in waypoints.items()
            }
        if to_db(level) > p_max + 1e-9:
            out.detail = f"the transition needs {to_db(level):.1f} dBm, above p_max: flown at p_max"
        up = [s for s in uavs if d.power_dbm.get(s, -math.inf) < hold - 1e-9]
        if up:
            out.action = DispatchAction.RAISE_THEN_MOVE
            out.power_results.update(await d.set_power(up, hold))
            d._phase("raised", plan)
        order = [self.gateways[g[0]] for g in tr.phases]
        for s in self.gateways:
            if s not in latched:  # where each is bound (the hysteresis compares with these)
                self.targets_enu[s] = ends[s]  # type: ignore[assignment]
        early = self._first_setpoint_on_its_way(order, latched, starts, plan)
        for s in self.gateways:  # the ones waiting their turn hold where they are
            if s not in latched:
                first = ends[s] if s not in order else starts[s]
                if s == early:  # its start is inside the separation: the first point of its way
                    first = [*waypoints.get(s, []), ends[s]][0]
                self.ports[s].set_fgw_target(_geo(cfg, first))  # type: ignore[arg-type]
        d._phase("moving", plan)
        out.sent_s = d.clock() - t0
        for s in [g for g in self.gateways if g != early] + ([early] if early is not None else []):
            if s not in latched and not self.ports[s].fgw_offboard():
                if s == early and any(not r.ok for r in out.modes.values()):
                    continue  # the others are not all flown: it is not started either
                res = await self.ports[s].start_offboard()
                out.mode = res if out.mode is None or res.ok is False else out.mode
                out.modes[str(s)] = res
        failed = [s for s, r in out.modes.items() if not r.ok]
        if failed:  # no FGW flown while one is not under offboard control: the next plan retries
            for s in order:  # bound where they hold (their start), so the hysteresis sees a move
                self.targets_enu[s] = starts[s]  # type: ignore[assignment]
            out.arrived = False
            out.detail = (
                f"FGW(s) {', '.join(failed)} not under offboard control "
                f"({'; '.join(f'{out.modes[s].status}: {out.modes[s].detail}' for s in failed)}): "
                f"nothing flown, the power stays at {hold:g} dBm"
            )
            out.elapsed_s = d.clock() - t0
            d._phase("done", plan)
            return out
        for s in order:
            legs = [*waypoints.get(s, []), ends[s]]  # a detour's waypoint, then the target
            for i, w in enumerate(legs):
                self.ports[s].set_fgw_target(_geo(cfg, w))  # type: ignore[arg-type]
                way = i < len(legs) - 1  # at a waypoint it settles before it turns
                late = await self._wait_all([s], {s: w}, settle=way)  # type: ignore[dict-item]
                if late:
                    break
            if late:
                out.arrived = False
                out.detail = f"FGW {s} did not arrive: the power stays at {hold:g} dBm"
                out.elapsed_s = d.clock() - t0
                d._phase("done", plan)
                return out
        late = await self._wait_all([s for s in self.gateways if s not in latched], ends)  # type: ignore[arg-type]
        out.arrived = not late
        if late:
            out.detail = f"FGW(s) {late} did not arrive: the power stays at {hold:g} dBm"
        else:
            d._phase("arrived", plan)
            down = [s for s in uavs if d.power_dbm.get(s, -math.inf) > end_power + 1e-9]
            if down:
                out.action = (
                    DispatchAction.RAISE_THEN_MOVE_THEN_LOWER
                    if up
                    else DispatchAction.MOVE_THEN_LOWER
                )
                refuse_if_cancelled()  # a cancel swallowed on the way never lowers
                out.lowered = await d.set_power(down, end_power)
                d._phase("lowered", plan)
        out.elapsed_s = d.clock() - t0
        d._phase("done", plan)
        return out


def _geo(cfg: ServiceConfig, enu: Vec3) -> Any:
    from fleet.frames import EnuPoint, enu_to_geodetic

    from .planner import origin_of

    return enu_to_geodetic(EnuPoint(*enu), origin_of(cfg))


def more_fgw_ports(
    fleet: Any,
    cfg: ServiceConfig,
    fap_positions: Any,
    on_event: Any,
    wake: Any,
    *,
    inner_ports: dict[int, FleetPort] | None = None,
    first_sight_counts: bool = True,
) -> tuple[dict[int, FleetPort], dict[int, Any], Any]:
    """A :class:`SafePort` over a pymavlink port (or ``inner_ports[sid]``, e.g. a MAVSDK port),
    with its own :class:`Safety` (latch), for every FGW after the first; ``on_event`` gets each
    latch's events, ``wake`` is called when a latched FGW has moved :data:`safety.FOLLOW_WAKE_M`
    (the power follows it); ``first_sight_counts`` as for :class:`Safety` (``False``: one-shot
    dispatch). Returns the ports, the safeties and a function that detaches them all."""
    from .dispatcher import MavlinkPort
    from .safety import FOLLOW_WAKE_M, SafePort, Safety

    ports: dict[int, FleetPort] = {}
    safeties: dict[int, Any] = {}
    unwatch = []
    for sid in cfg.fleet.gateways[1:]:
        if inner_ports is not None and sid in inner_ports:
            inner: Any = inner_ports[sid]
        else:
            inner = MavlinkPort(fleet, cfg)
            inner.gw = sid
        s = Safety(cfg, gw=sid, first_sight_counts=first_sight_counts)
        unwatch.append(s.attach(fleet.link))

        def stop_stream(sid: int = sid) -> None:
            fleet.offboard.stop(sid)

        ports[sid] = SafePort(inner, s, fap_positions, stop_stream)
        s.on_event(on_event)
        seen: dict[str, Any] = {}

        def moved(m: Any, s: Any = s, seen: dict[str, Any] = seen) -> None:
            last = seen.get("at")
            if not s.latched:
                seen.pop("at", None)
            elif last is None or math.dist(m.enu_m, last) >= FOLLOW_WAKE_M:
                seen["at"] = m.enu_m
                wake()

        s.on_position(moved)
        safeties[sid] = s

    def detach() -> None:
        for u in unwatch:
            u()

    return ports, safeties, detach


async def _hold_one(
    sid: int, port: FleetPort, safety: Any, fleet_stop: Any, timeout_s: float
) -> None:
    import asyncio

    if safety.latched:
        log.warning("shutdown: operator override of FGW %d latched: no mode command sent", sid)
    elif port.fgw_alive():
        try:
            async with asyncio.timeout(timeout_s):
                res = await port.hold_fgw()
            log.info("shutdown: FGW %d hold %s (%s)", sid, res.status, res.detail)
        except TimeoutError:
            log.error("shutdown: FGW %d hold not confirmed in time", sid)
    fleet_stop(sid)


async def shutdown_more(m: MultiDispatch, fleet: Any, timeout_s: float) -> None:
    """Hold every FGW after the first (the daemon holds the first) before its stream stops;
    never a mode command to a latched FGW. All at once, each with ``timeout_s``."""
    import asyncio

    sids = [s for s in m.gateways[1:] if s in fleet.offboard.streams or m.ports[s].fgw_offboard()]
    await asyncio.gather(
        *(_hold_one(s, m.ports[s], m.safeties[s], fleet.offboard.stop, timeout_s) for s in sids)
    )
    for s in m.gateways[1:]:
        fleet.offboard.stop(s)
