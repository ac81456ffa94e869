"""Make-before-break across re-assignments, two FGWs against the simulated fleet (real MAVLink 2
over loopback UDP), and the mutants that must fail it.

Each scenario is checked with the pure core first, against the dispatcher's own choice (what
``MultiDispatch`` flies: ``match_targets`` with its detours, the order of ``transition_for``): the
exact need of that flight, both end points, p_max, a FAP whose nearest FGW changes on the way. A
dispatcher change that makes a scenario trivial fails there, with a message saying what changed,
before the sim tests run. Then the daemon flies it against the sim and
every physics step of the sim is recorded (a hook on ``SimFleet.tick``): the FGW positions, every
UAV's TX power and the sim's own radio check (each FAP served by its nearest FGW). The verdict is
taken on those samples, independently of what the dispatcher says it did.

Why the need is above both end points: the dispatcher flies the FGWs one after the other (it does
not know their speeds, see ``fgwp_mav/service/multi_fgw.py``), so between the two flights one FGW
is at its target and the other still at its start, a configuration neither end point shows. While
one FGW flies and the other holds, a FAP's level is ``min(convex, constant)``, whose maximum is at
an end of that flight, so the exact need is the worst of the start, that intermediate
configuration and the end (``placement.transition.phase_level`` computes it exactly all the same).
A detour's legs are phases of their own (the need then includes the waypoints).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from aio import run, until
from helpers import after_each_apply, after_each_step
from test_service import daemon_and_sim

import fgwp_mav.service.multi_fgw as multi_fgw
from fgwp_mav import Scenario, solve
from fgwp_mav.placement.transition import phase_level
from fgwp_mav.radio import dispatch_power_dbm, k_db
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.multi_fgw import (
    MultiDispatch,
    MultiTransition,
    match_targets,
    radius_per_s_m,
    served_level_s,
)
from sim.demand import Constant
from sim.vehicle import VehicleSpec

VENUE = {"min": [-60.0, -30.0, 5.0], "max": [60.0, 30.0, 40.0]}
GWS = [1, 8]
P_MAX_DBM = 20.0

# Scenario "re-assignment": FAP 3's demand rises; the K-center's FGWs go from the north-west
# (FGW 1) and the south (FGW 8) to the west and the east, FAPs 3 and 5 change FGW, and FGW 1
# flies first (the cheapest flight, 6.5 dBm): until FGW 8 has left the south, FAP 5 (north-east)
# is far from both. The other matching flies straight too but needs 8.0 dBm or more: the
# dispatcher chooses this flight on power.
# (system id, position, demand before, demand after, in Mbit/s)
REASSIGN_FAPS = [
    (2, (25.0, -29.0, 10.0), 5.0, 5.0),
    (3, (-25.0, -26.0, 10.0), 5.0, 20.0),
    (4, (-30.0, 12.5, 10.0), 20.0, 20.0),
    (5, (9.0, 25.0, 10.0), 10.0, 10.0),
]
REASSIGN_SEPARATION_M = 1.0

# Scenario "order": three pairs of FAPs at y = +-6 m, so the K-center's FGWs sit on the x axis.
# After the change one target is just west of FGW 8's start (x 20.3 m, FGW 8 at 21 m), the other
# east (x 32 m). The cheapest straight flight (FGW 1 to x 20.3 m first, 7.8 dBm, the start's need)
# passes 0.7 m from FGW 8; its safe order (FGW 8 first) needs 10.8 dBm, and the dispatcher flies
# it. (The other matching, FGW 1 to x 32 m round a waypoint 12 m above FGW 8, would cost 7.8 dBm,
# but its leg down from the waypoint is curved, and the rectangle of its monotone ways holds FGW 8
# itself: an autopilot that descends first flies into it. The dispatcher judges a leg on that
# rectangle, placement.legs.leg_clearance_m.)
ORDER_FAPS = [
    (2, (32.0, -6.0, 10.0), 5.0, 45.0),
    (3, (32.0, 6.0, 10.0), 5.0, 45.0),
    (4, (-6.0, -6.0, 10.0), 90.0, 10.0),
    (5, (-6.0, 6.0, 10.0), 90.0, 10.0),
    (6, (21.0, -6.0, 10.0), 60.0, 60.0),
    (7, (21.0, 6.0, 10.0), 60.0, 60.0),
]
ORDER_SEPARATION_M = 3.0


def _db(level_s: float) -> float:
    return 20.0 * math.log10(level_s) if level_s > 0 else -math.inf


def _scenario(faps: list[tuple], which: int, separation_m: float) -> Scenario:
    """The two-FGW scenario of these FAPs with their demands before (2) or after (3)."""
    return Scenario.model_validate(
        {
            "venue": VENUE,
            "radio": {"p_max_dbm": P_MAX_DBM},
            "min_separation_m": separation_m,
            "gateways": 2,
            "faps": [
                {"id": f"fap{f[0]}", "position": f[1], "demand_bps": f[which] * 1e6} for f in faps
            ],
        }
    )


def _config(faps: list[tuple], separation_m: float) -> ServiceConfig:
    """The daemon's config for these FAPs (the pure core reads the dispatcher's parameters)."""
    return ServiceConfig.model_validate(
        {
            "mavlink": {"listen": "udpin:127.0.0.1:0"},
            "venue": VENUE,
            "fleet": {"gateway": GWS, "access_points": [f[0] for f in faps]},
            "log": {"decision_log": None},
            # every plan moves the FGWs (calm flight, the default, is tested in test_multi_calm.py)
            "planner": {
                "period_s": 0.5,
                "min_separation_m": separation_m,
                "move_rule": "optimal",
            },
            "radio": {"p_max_dbm": P_MAX_DBM},
        }
    )


def sequential_level_s(
    start_m: np.ndarray,
    end_m: np.ndarray,
    order: list[int],
    fap_m: np.ndarray,
    a: np.ndarray,
    waypoints: dict[int, list] | None = None,
) -> float:
    """The reference: the exact worst level of flying FGW ``order[0]``, then ``order[1]`` ...,
    each through its ``waypoints`` (by FGW index) if any, every leg a phase of its own
    (``placement.transition.phase_level`` per leg, the end points included)."""
    cur, level = start_m.copy(), served_level_s(start_m, fap_m, a)
    for k in order:
        for w in [*(waypoints or {}).get(k, []), end_m[k]]:
            nxt = cur.copy()
            nxt[k] = w
            level = max(level, phase_level(cur, nxt, np.ones(len(cur)), fap_m, a).level_s)
            cur = nxt
    return max(level, served_level_s(end_m, fap_m, a))


@dataclass
class Figures:
    start_m: np.ndarray
    end_m: np.ndarray
    order: list[int]
    waypoints: dict[int, list]  # the detours (by FGW index), as the dispatcher flies them
    min_fgw_fgw_m: float
    need_dbm: float
    start_dbm: float
    end_dbm: float
    plan_dbm: float
    reassigned: list[int]  # FAPs (system ids) whose nearest FGW changes during the flight
    fap_m: np.ndarray
    a: np.ndarray  # the radii per level of the demands after (the daemon's radius_per_s_m)


def pure_core(faps: list[tuple], separation_m: float) -> Figures:
    """The scenario in the pure core, flown as the dispatcher flies it: the K-centers before and
    after, the dispatcher's own matching, order and detours (``match_targets`` with
    ``MultiDispatch._detour``, the parameters from the daemon's config), the exact need of that
    flight and its end points. Mutants patched into ``multi_fgw`` apply here as in the daemon."""
    cfg = _config(faps, separation_m)
    before, after = (solve(_scenario(faps, w, separation_m)) for w in (2, 3))
    X0 = np.array(before.positions, float)
    P = np.array([f[1] for f in faps], float)
    by_id = {f.id: f for f in after.faps}
    a = radius_per_s_m(cfg, [by_id[f"fap{f[0]}"].required_snr_db for f in faps])
    dispatch = MultiDispatch(None, {}, {}, cfg)  # type: ignore[arg-type]  # only its pure parts
    ends, tr = match_targets(
        GWS,
        {1: tuple(X0[0]), 8: tuple(X0[1])},
        [tuple(q) for q in after.positions],
        [],
        P,
        a,
        cfg.planner.min_separation_m,
        lambda A, B: dispatch._detour(A, B, P, a),
    )
    X1 = np.array([ends[s] for s in GWS], float)
    order = [g[0] for g in tr.phases]
    # who serves each FAP, sampled densely along the flight flown
    nearest, cur = [], X0.copy()
    for k in order:
        for w in [*tr.waypoints.get(k, []), X1[k]]:
            here = cur[k].copy()
            for t in np.linspace(0.0, 1.0, 201):
                x = cur.copy()
                x[k] = here + t * (np.asarray(w) - here)
                nearest.append(np.argmin(np.linalg.norm(P[:, None] - x[None], axis=2), axis=1))
            cur[k] = w
    nearest_a = np.array(nearest)
    changed = [faps[i][0] for i in range(len(faps)) if len(set(nearest_a[:, i])) > 1]
    return Figures(
        X0,
        X1,
        order,
        dict(tr.waypoints),
        tr.min_fgw_fgw_m,
        _db(sequential_level_s(X0, X1, order, P, a, tr.waypoints)),
        _db(served_level_s(X0, P, a)),
        _db(served_level_s(X1, P, a)),
        float(after.dispatch_tx_power_dbm),
        changed,
        P,
        a,
    )


@dataclass
class Switch:
    """A demand that steps from ``before_mbps`` to ``after_mbps`` at ``at_s`` (sim seconds), set
    by the test once both FGWs are under offboard control and the first plan is flown."""

    before_mbps: float
    after_mbps: float
    at_s: float = math.inf

    def value_mbps(self, t_s: float) -> float:
        return self.after_mbps if t_s >= self.at_s else self.before_mbps


@dataclass
class Step:
    t_s: float
    fgw_m: dict[int, np.ndarray]
    power_dbm: dict[int, float]
    served: dict[int, bool]
    fap_m: np.ndarray


@dataclass
class Run:
    steps: list[Step] = field(default_factory=list)
    phases: list[tuple[str, float, Any]] = field(default_factory=list)
    outcomes: list[tuple[Any, Any]] = field(default_factory=list)


def _plans_after_change(plan: Any, faps: list[tuple]) -> bool:
    """Whether ``plan`` plans with the demands after the change."""
    sid, _, _, after = next(f for f in faps if f[2] != f[3])
    return any(f.system_id == sid and abs(f.demand_mbps - after) < 0.5 for f in plan.faps)


async def fly(
    faps: list[tuple], separation_m: float, after_s: float = 3.0, tamper: Any = None
) -> Run:
    """The daemon against the sim: the FGWs start at the K-center of the demands before; once
    both are under offboard control and no transition is in flight the demands change; every
    sim step, every dispatch phase and outcome recorded until ``after_s`` sim seconds after the
    transition that plans with the new demands ended. ``tamper(daemon)`` mutates the daemon
    before the demands change."""
    X0 = np.array(solve(_scenario(faps, 2, separation_m)).positions, float)
    specs = [
        VehicleSpec(1, role="fgw", start_enu_m=tuple(float(x) for x in X0[0])),
        VehicleSpec(8, role="fgw", start_enu_m=tuple(float(x) for x in X0[1])),
    ]
    demands = {sid: Constant(d0) if d0 == d1 else Switch(d0, d1) for sid, _, d0, d1 in faps}
    specs += [VehicleSpec(sid, start_enu_m=pos, demand=demands[sid]) for sid, pos, _, _ in faps]
    switches = [x for x in demands.values() if isinstance(x, Switch)]
    cfg = _config(faps, separation_m)
    rec = Run()
    fap_ids = [f[0] for f in faps]
    async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):

        def record(now: float) -> None:  # every physics step of the sim
            rec.steps.append(
                Step(
                    now,
                    {s: sim.by_id[s].position_enu.copy() for s in GWS},
                    sim.tx_powers_dbm(),
                    {ls.fap_id: ls.served for ls in sim.links()},
                    np.array([sim.by_id[s].position_enu for s in fap_ids], float),
                )
            )

        after_each_step(sim, record)
        after_each_apply(d.multi, lambda plan, out: rec.outcomes.append((plan, out)))
        d.dispatcher.on_phase = lambda name, p: rec.phases.append((name, sim.clock.now(), p))

        def settled() -> bool:  # both FGWs flown by the service, nothing in flight
            return (
                all(sim.by_id[s].mode == "OFFBOARD" for s in GWS)
                and d.multi.flying is None
                and any(n == "done" for n, _, _ in rec.phases)
            )

        assert await until(settled, 45.0), rec.phases
        if tamper is not None:
            tamper(d)
        for sw in switches:
            sw.at_s = sim.clock.now()

        def ended() -> float | None:
            return next(
                (t for n, t, p in rec.phases if n == "done" and _plans_after_change(p, faps)),
                None,
            )

        assert await until(lambda: ended() is not None, 60.0), [
            (n, round(t, 2), [f.demand_mbps for f in p.faps]) for n, t, p in rec.phases
        ]
        t_end = ended()
        assert await until(lambda: sim.clock.now() > t_end + after_s, 30.0)  # type: ignore[operator]
    return rec


@dataclass
class Verdict:
    """What the sim's samples show for the transition after the demand change."""

    transition: dict
    need_dbm: float  # the exact need of the flight flown, from the start the dispatcher saw
    hold_dbm: float  # what the dispatcher says it held
    min_power_in_flight_dbm: float  # the lowest power on any UAV from "moving" to the arrival
    lowered_at_s: float | None  # the first step after "moving" with a UAV below the hold
    arrived_at_s: float | None  # the first step with both FGWs at their targets (the sim's truth)
    unserved: dict[int, int]  # FAP -> steps unserved from "moving" to the end (served there)
    min_fgw_fgw_m: float  # over every step of the run
    min_fgw_fap_m: float
    steps: int
    start_dbm: float  # the need at the start and at the targets (the new demands)
    end_dbm: float
    flown_need_dbm: float  # the worst need of the sim's own positions, from "moving" to arrival
    reassigned: list[int]  # FAPs whose nearest FGW (the sim's positions) changed in flight


def verdict(rec: Run, faps: list[tuple], arrival_tol_m: float = 0.35) -> Verdict:
    """The transition of the first dispatch that plans with the new demands, checked on every
    sim step from its "moving" on."""
    new_plan, out = next(
        (p, o) for p, o in rec.outcomes if o.transition and _plans_after_change(p, faps)
    )
    t_moving = next(t for n, t, p in rec.phases if n == "moving" and p is new_plan)
    tr = out.transition
    X0 = np.array([tr["from_enu_m"][str(s)] for s in GWS], float)
    X1 = np.array([out.targets_enu_m[str(s)] for s in GWS], float)
    by_id = {f.id: f for f in new_plan.placement.faps}
    P = np.array([f.position_enu_m for f in new_plan.faps], float)
    snr = np.array([by_id[f"fap{f.system_id}"].required_snr_db for f in new_plan.faps])
    a = 10.0 ** ((k_db() - snr) / 20.0)
    order = [GWS.index(s) for s in tr["order"]]
    waypoints = {GWS.index(int(s)): ws for s, ws in tr.get("waypoints_enu_m", {}).items()}
    need = _db(sequential_level_s(X0, X1, order, P, a, waypoints))
    hold = float(tr["hold_power_dbm"])
    steps = [s for s in rec.steps if s.t_s >= t_moving]
    arrived = next(
        (
            s.t_s
            for s in steps
            if all(np.linalg.norm(s.fgw_m[g] - X1[i]) <= arrival_tol_m for i, g in enumerate(GWS))
        ),
        None,
    )
    in_flight = [s for s in steps if arrived is None or s.t_s <= arrived]
    lowered = next((s.t_s for s in steps if min(s.power_dbm.values()) < hold - 1e-9), None)
    at_start = steps[0].served
    unserved: dict[int, int] = {}
    for s in steps:
        for f, ok in s.served.items():
            if not ok and at_start.get(f):
                unserved[f] = unserved.get(f, 0) + 1
    fgw_fgw = min(float(np.linalg.norm(s.fgw_m[1] - s.fgw_m[8])) for s in rec.steps)
    fgw_fap = min(
        float(np.linalg.norm(s.fap_m - s.fgw_m[g], axis=1).min()) for s in rec.steps for g in GWS
    )
    a_of_sid = dict(zip([f.system_id for f in new_plan.faps], a, strict=True))
    a_steps = np.array([a_of_sid[f[0]] for f in faps])  # in the order of Step.fap_m
    flown = [
        served_level_s(np.array([s.fgw_m[g] for g in GWS]), s.fap_m, a_steps) for s in in_flight
    ]
    nearest = np.array(
        [
            np.argmin(
                np.linalg.norm(
                    s.fap_m[:, None] - np.array([s.fgw_m[g] for g in GWS])[None], axis=2
                ),
                axis=1,
            )
            for s in in_flight
        ]
    )
    reassigned = [f[0] for i, f in enumerate(faps) if len(set(nearest[:, i])) > 1]
    return Verdict(
        tr,
        need,
        hold,
        min(min(s.power_dbm.values()) for s in in_flight),
        lowered,
        arrived,
        unserved,
        fgw_fgw,
        fgw_fap,
        len(steps),
        _db(served_level_s(X0, P, a)),
        _db(served_level_s(X1, P, a)),
        _db(max(flown)),
        reassigned,
    )


def assert_make_before_break(v: Verdict, separation_m: float) -> None:
    assert v.steps > 100, v
    assert not v.unserved, v  # no served FAP below its required SNR at any sim step
    assert v.arrived_at_s is not None, v
    assert v.min_power_in_flight_dbm >= v.need_dbm - 1e-9, v  # the exact need held in flight
    assert v.lowered_at_s is None or v.lowered_at_s >= v.arrived_at_s, v  # lowered only after
    assert v.min_fgw_fgw_m >= separation_m * (1 - 1e-6), v  # at every step
    assert v.min_fgw_fap_m >= separation_m * (1 - 1e-6), v


# --- the mutants (each replaces the dispatcher's transition computation) ---


def endpoints_only(start_m, end_m, fap_m, a, min_separation_m) -> MultiTransition:
    """Mutant (a): the real order and separations, but the level of the end points only."""
    tr = real_transition_for(start_m, end_m, fap_m, a, min_separation_m)
    level = max(served_level_s(start_m, fap_m, a), served_level_s(end_m, fap_m, a))
    return dataclasses.replace(tr, level_s=level)


def frozen_assignment(start_m, end_m, fap_m, a, min_separation_m) -> MultiTransition:
    """Mutant (b): the real order and separations, the level with each FAP served all the way by
    the FGW nearest to it at the start (its distance to that FGW is convex along each flight, so
    the ends of the flights decide)."""
    tr = real_transition_for(start_m, end_m, fap_m, a, min_separation_m)
    X0, X1 = np.asarray(start_m, float), np.asarray(end_m, float)
    P = np.asarray(fap_m, float)
    own = np.argmin(np.linalg.norm(P[:, None] - X0[None], axis=2), axis=1)
    cur, level = X0.copy(), float((np.linalg.norm(P - X0[own], axis=1) / a).max())
    for (k,) in tr.phases:
        cur[k] = X1[k]
        level = max(level, float((np.linalg.norm(P - cur[own], axis=1) / a).max()))
    return dataclasses.replace(tr, level_s=level)


def blind_to_other_fgws(*args: Any, **kw: Any):
    """Mutant (c): the phase computation reports no FGW-FGW distance, so the order (and the
    matching) is chosen on FGW-FAP separation and power only."""
    return dataclasses.replace(real_phase_level(*args, **kw), min_fgw_fgw_m=math.inf)


real_transition_for = multi_fgw.transition_for
real_phase_level = multi_fgw.phase_level


# --- the tests ---


def _mutated_core(monkeypatch: pytest.MonkeyPatch, name: str, mutant: Any, faps, sep) -> Figures:
    """``pure_core`` with ``multi_fgw.<name>`` replaced by ``mutant`` (the matching and the order
    then follow the mutant, as in the daemon)."""
    with monkeypatch.context() as m:
        m.setattr(multi_fgw, name, mutant)
        return pure_core(faps, sep)


def test_the_reassignment_scenario_in_the_pure_core(monkeypatch):
    """The figures the sim tests rely on, from the dispatcher's own choice (matching, detours,
    order): the flight's exact need is at least 1 dB above both end points and below p_max, FAPs
    change FGW on the way, the other matching is dearer, and the two mutants fly the same flight
    and hold what they claim (endpoints: below the need; frozen assignment: above it)."""
    f = pure_core(REASSIGN_FAPS, REASSIGN_SEPARATION_M)
    trivial = (
        "the dispatcher's own choice (match_targets with its detours) no longer flies this "
        "change through a configuration that needs more than both end points: the re-assignment "
        "scenario has become trivial, find a new one (see the module docstring)"
    )
    assert f.need_dbm >= max(f.start_dbm, f.end_dbm) + 1.0, (trivial, f)
    assert f.need_dbm < P_MAX_DBM, ("the flight needs more than p_max", f)
    assert f.reassigned == [3, 5], ("FAPs 3 and 5 should change FGW on the way", f)
    assert f.order == [0, 1] and not f.waypoints, ("FGW 1 first, both straight", f)
    assert f.need_dbm == pytest.approx(6.54, abs=0.01), f
    assert (round(f.start_dbm, 2), round(f.end_dbm, 2)) == (3.83, 1.84), f
    hold = max(f.plan_dbm, dispatch_power_dbm(f.need_dbm, 1.0, 0.0, P_MAX_DBM))
    assert hold == 7.0
    # the other matching keeps the separation (straight) and needs at least 1 dB more: the
    # dispatcher chooses this flight on power, not for want of a safe alternative
    swapped = real_transition_for(f.start_m, f.end_m[::-1], f.fap_m, f.a, REASSIGN_SEPARATION_M)
    assert swapped.separation_ok and swapped.power_dbm >= f.need_dbm + 1.0, swapped
    # both mutants fly the same flight (the sim tests check their holds on it)
    for mutant in (endpoints_only, frozen_assignment):
        g = _mutated_core(
            monkeypatch, "transition_for", mutant, REASSIGN_FAPS, REASSIGN_SEPARATION_M
        )
        assert np.allclose(g.end_m, f.end_m) and g.order == f.order, (mutant.__name__, g)
    ep = endpoints_only(f.start_m, f.end_m, f.fap_m, f.a, REASSIGN_SEPARATION_M)
    fz = frozen_assignment(f.start_m, f.end_m, f.fap_m, f.a, REASSIGN_SEPARATION_M)
    assert ep.power_dbm <= f.need_dbm - 2.5  # 3.8 dBm (4 held) where 6.5 are needed
    assert fz.power_dbm >= f.need_dbm + 2.5  # 9.5 dBm (10 held) where 7 suffice


def test_reassignment_make_before_break_at_every_sim_step():
    """FAPs change FGW during the flight and the flight needs 6.5 dBm, above both end points
    (3.8 and 1.8 dBm): at every sim step every FAP is served by its nearest FGW, every UAV holds
    at least the exact need until both FGWs are at their targets (the sim's truth), the power
    comes down only after that, and the FGWs keep the separation from each other and the FAPs.
    The dispatcher holds exactly the need rounded up to the radio's step."""
    rec = run(fly(REASSIGN_FAPS, REASSIGN_SEPARATION_M), 120)
    v = verdict(rec, REASSIGN_FAPS)
    assert_make_before_break(v, REASSIGN_SEPARATION_M)
    assert v.need_dbm == pytest.approx(v.transition["needed_dbm"], abs=2e-3)
    assert v.need_dbm > 6.0, v  # the re-assignment flight, not a small correction
    assert v.reassigned, v  # a FAP changed FGW during the flight (the sim's positions)
    # the sim really flew through the configuration that needs more than both end points, and
    # the exact need bounds it (0.1 dB: the next FGW leaves within the arrival tolerance)
    assert v.flown_need_dbm >= max(v.start_dbm, v.end_dbm) + 1.0, v
    assert v.flown_need_dbm <= v.need_dbm + 0.1, v
    assert v.hold_dbm == dispatch_power_dbm(v.need_dbm, 1.0, 0.0, P_MAX_DBM), v
    assert v.lowered_at_s is not None, v  # and it does come down


def test_mutant_endpoint_powers_only_fails_the_step_check(monkeypatch):
    """Mutant (a): the dispatcher holds max(power at the start, power at the targets), 4 dBm. The
    FAP left far from both FGWs between the two flights falls below its required SNR in the sim,
    and the power held in flight is below the exact need (6.5 dBm)."""
    monkeypatch.setattr(multi_fgw, "transition_for", endpoints_only)
    # nor the curved-leg bound (which alone would serve this flight: it is an upper bound)
    monkeypatch.setattr(multi_fgw, "climb_level_s", lambda *a, **k: 0.0)
    v = verdict(run(fly(REASSIGN_FAPS, REASSIGN_SEPARATION_M), 120), REASSIGN_FAPS)
    assert v.unserved, v
    assert v.min_power_in_flight_dbm < v.need_dbm - 1.0, v


def test_mutant_frozen_assignment_over_holds_but_cannot_under_serve(monkeypatch):
    """Mutant (b): the need with each FAP's FGW frozen at the start. This mutant cannot make a FAP
    fall below its SNR: the distance to the start FGW is never below the distance to the nearest
    FGW, so the frozen level bounds the true one from above at every instant, in every scenario.
    What it breaks is the lowest power: here it holds 10 dBm (its level is 9.5 dBm) where 7 dBm
    suffice, and the check that the hold is the exact need rounded up to the step fails."""
    monkeypatch.setattr(multi_fgw, "transition_for", frozen_assignment)
    v = verdict(run(fly(REASSIGN_FAPS, REASSIGN_SEPARATION_M), 120), REASSIGN_FAPS)
    exact_hold = dispatch_power_dbm(v.need_dbm, 1.0, 0.0, P_MAX_DBM)
    assert v.hold_dbm != exact_hold, v
    assert v.hold_dbm >= exact_hold + 2.0, v
    assert not v.unserved, v  # the upper bound holds: over-served, never under-served


def test_the_order_scenario_in_the_pure_core(monkeypatch):
    """The figures the order tests rely on, from the dispatcher's own choice: the cheapest straight
    flight (FGW 1 to the target next to FGW 8, first) passes 0.7 m from FGW 8, and the dispatcher
    flies the safe order of the same matching (FGW 8 first), 3 dB dearer, keeping the 3 m from
    FGW 8; the other matching's detour over FGW 8 is refused (its leg down from the waypoint is
    curved, and the rectangle of its ways holds FGW 8); the mutant blind to FGW-FGW distances flies
    the cheapest straight flight."""
    from fgwp_mav.placement.legs import leg_clearance_m

    f = pure_core(ORDER_FAPS, ORDER_SEPARATION_M)
    near = f.end_m  # FGW 1 to the target just west of FGW 8's start
    assert near[0][0] == pytest.approx(20.305, abs=0.01) and near[1][0] == pytest.approx(32.0), (
        "the dispatcher's own choice should send FGW 1 to the target next to FGW 8",
        f,
    )
    first = real_phase_level(f.start_m, np.array([near[0], f.start_m[1]]), np.ones(2), f.fap_m, f.a)
    assert first.min_fgw_fgw_m < 1.0, first  # FGW 1 first passes 0.7 m from FGW 8
    cheapest = _db(sequential_level_s(f.start_m, near, [0, 1], f.fap_m, f.a))
    safe_order = _db(sequential_level_s(f.start_m, near, [1, 0], f.fap_m, f.a))
    assert safe_order >= cheapest + 2.0, (cheapest, safe_order)
    assert f.order == [1, 0] and not f.waypoints, ("FGW 8 first, both straight", f)
    assert f.need_dbm == pytest.approx(safe_order, abs=1e-9), f
    assert f.min_fgw_fgw_m >= ORDER_SEPARATION_M, f
    # the detour of the other matching the dispatcher flew before it judged legs on their
    # rectangles: down from 12 m above FGW 8 to x 32 m, a way that descends first meets FGW 8
    assert leg_clearance_m((13.0, 0.0, 22.0), (32.0, 0.0, 10.0), f.start_m[1:])[0] == 0.0
    g = _mutated_core(
        monkeypatch, "phase_level", blind_to_other_fgws, ORDER_FAPS, ORDER_SEPARATION_M
    )
    assert np.allclose(g.end_m, near) and g.order == [0, 1] and not g.waypoints, (
        "the mutant blind to FGW-FGW distances should fly the cheapest straight flight",
        g,
    )


def test_fgw_order_keeps_the_fgw_fgw_separation_at_every_sim_step():
    """The cheapest straight flight (FGW 1 first, to just west of FGW 8) would bring FGW 1 within
    0.7 m of FGW 8; the dispatcher flies FGW 8 first, then FGW 1, and the FGWs stay at least the
    3 m separation apart at every sim step, with make-before-break as above (the need of that
    order, 10.8 dBm)."""
    v = verdict(run(fly(ORDER_FAPS, ORDER_SEPARATION_M), 120), ORDER_FAPS)
    assert v.transition["order"] == [8, 1], v
    assert "waypoints_enu_m" not in v.transition, v
    assert v.need_dbm == pytest.approx(v.transition["needed_dbm"], abs=2e-3)
    assert_make_before_break(v, ORDER_SEPARATION_M)


def test_mutant_blind_to_fgw_fgw_separation_fails(monkeypatch):
    """Mutant (c): the matching and order chosen without the FGW-FGW distance fly FGW 1 first,
    straight, to just west of FGW 8, and the sim shows the FGWs closer than the separation."""
    monkeypatch.setattr(multi_fgw, "phase_level", blind_to_other_fgws)
    v = verdict(run(fly(ORDER_FAPS, ORDER_SEPARATION_M), 120), ORDER_FAPS)
    assert v.transition["order"] == [1, 8] and "waypoints_enu_m" not in v.transition, v
    assert v.min_fgw_fgw_m < ORDER_SEPARATION_M, v


def test_mutant_lowering_before_the_arrival_fails_the_lowered_after_check():
    """The existing mutant of ``test_multi_fgw`` (every FGW claimed there as soon as its target is
    sent) against this scenario: the power comes down before the FGWs are at their targets."""

    def no_wait(d: Any) -> None:
        async def arrived_at_once(sids: list[int], targets: dict, **_: Any) -> list[int]:
            return []

        d.multi._wait_all = arrived_at_once

    rec = run(fly(REASSIGN_FAPS, REASSIGN_SEPARATION_M, after_s=15.0, tamper=no_wait), 120)
    v = verdict(rec, REASSIGN_FAPS)
    assert v.lowered_at_s is not None and v.arrived_at_s is not None, v
    assert v.lowered_at_s < v.arrived_at_s, v


def test_a_frozen_assignment_bounds_the_exact_need_from_above():
    """Why mutant (b) cannot under-serve, on 150 random flights (two and three FGWs, random FAPs
    and radii): the level with each FAP's FGW frozen at the start is never below the exact level
    of the same order, and strictly above it on many of them."""
    rng = np.random.default_rng(16)
    above = 0
    for _ in range(150):
        k, n = int(rng.integers(2, 4)), int(rng.integers(2, 8))
        X0, X1 = rng.uniform(-30, 30, (k, 3)), rng.uniform(-30, 30, (k, 3))
        P, a = rng.uniform(-30, 30, (n, 3)), rng.uniform(0.5, 5.0, n)
        tr = real_transition_for(X0, X1, P, a, 0.1)
        exact = sequential_level_s(X0, X1, [g[0] for g in tr.phases], P, a)
        assert exact == pytest.approx(tr.level_s, rel=1e-9)
        frozen = frozen_assignment(X0, X1, P, a, 0.1).level_s
        assert frozen >= exact * (1 - 1e-12)
        above += frozen > exact * (1 + 1e-9)
    assert above > 50  # the bound is not tight: the mutant over-holds, it never under-holds
