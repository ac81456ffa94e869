"""At a detour's waypoint the FGW settles before it turns for the next leg.

The separation is checked on the legs (the leg from a waypoint from anywhere within the arrival
tolerance of it). A FGW that is sent the next leg while it still has speed carries on past the
waypoint (v^2 / 2a beyond it) before it turns, off those legs: in CI, with two FGWs, one came to
0.87 m of a FAP with a 1 m separation after such a turn. So the next leg is sent only once the FGW
is within ``arrival_tolerance_m`` and its own speed estimate (GLOBAL_POSITION_INT's vx, vy, vz) is
at most ``waypoint_settle_speed_m_s``.

Against the sim, one FGW and two, every physics step recorded: the speed at which the FGW is
turned for the next leg is at most the settle speed (a little more one physics step later), and it
keeps the separation. The mutant (no settle, the old rule) turns it at 1.5 m/s, which in CI
carried it 0.5 m past the waypoint (``test_inside_separation``'s several-FGW test caught that in
half of its runs; this one catches the turn at speed in every run).
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
from aio import run, until
from helpers import after_each_apply, after_each_step, fgw_fap_distances_m
from test_dispatcher_safety import FlyingPort, fap, plan_to
from test_dispatcher_safety import cfg as dispatcher_cfg
from test_inside_separation import (
    D_M,
    GWS,
    MULTI_FAPS,
    MULTI_START,
    MULTI_VENUE,
    ONE_FAPS,
    ONE_START,
)
from test_service import daemon_and_sim, service_cfg

from fgwp_mav.service.calm import power_needed_dbm
from fgwp_mav.service.dispatcher import Dispatcher, at_point
from sim.demand import Constant
from sim.vehicle import VehicleSpec

SETTLE_M_S = 0.25
# the sim brakes at 4 m/s^2 onto its setpoint: at the arrival tolerance (0.3 m) it is still at
# sqrt(2 a d) = 1.5 m/s, and v^2 / 2a = 0.3 m more before it stops


def _turns(sim: Any, sid: int, turns: list, last: dict) -> None:
    """After a physics step: a new setpoint of FGW ``sid`` (not its first) is a turn: record the
    speed and where it was, with the setpoint it turned from."""
    v = sim.by_id[sid]
    t = v.current_target()
    if t is None:
        return
    t = tuple(round(float(x), 6) for x in t)
    if last.get(sid) is not None and t != last[sid]:
        turns.append((sid, float(np.linalg.norm(v.state.velocity_enu)), last[sid]))
    last[sid] = t


async def _fly(multi: bool, settle_m_s: float, speed: float = 3.0) -> tuple[np.ndarray, list, list]:
    """Every physics step's distance from each FGW to each FAP, the turns, the outcomes."""
    if multi:
        specs = [
            VehicleSpec(1, role="fgw", start_enu_m=MULTI_START),
            VehicleSpec(20, role="fgw", start_enu_m=(30.0, 0.0, 10.0)),
        ]
        faps, gws, over = MULTI_FAPS, GWS, {"venue": MULTI_VENUE, "fleet": {"gateway": GWS}}
    else:
        specs = [VehicleSpec(1, role="fgw", start_enu_m=ONE_START)]
        faps, gws, over = ONE_FAPS, [1], {}
    specs += [VehicleSpec(s, start_enu_m=p, demand=Constant(m)) for s, p, m in faps]
    cfg = service_cfg(
        [s for s, _, _ in faps],
        planner={"move_rule": "optimal"},
        dispatch={"waypoint_settle_speed_m_s": settle_m_s},
        **over,
    )
    fap_ids = [s for s, _, _ in faps]
    gaps: list[np.ndarray] = []
    turns: list[tuple[int, float, tuple]] = []
    last: dict[int, Any] = {}
    async with daemon_and_sim(specs, cfg, speed=speed) as (d, sim):

        def record(_t: float) -> None:
            gaps.append(fgw_fap_distances_m(sim, gws, fap_ids))
            for s in gws:
                _turns(sim, s, turns, last)

        after_each_step(sim, record)
        outcomes: list[Any] = []
        if multi:
            assert d.multi is not None
            after_each_apply(d.multi, lambda _p, out: outcomes.append(out))
            assert await until(lambda: any(o.arrived for o in outcomes), 40.0), outcomes
        else:
            out = lambda: d.state.last_outcome  # noqa: E731
            assert await until(lambda: out() is not None and bool(out().arrived), 40.0)
            outcomes.append(out())
    return np.array(gaps), turns, outcomes


@pytest.mark.parametrize("multi", [False, True], ids=["one_fgw", "two_fgws"])
def test_the_fgw_settles_at_the_waypoint_and_keeps_the_separation(multi):
    # two FGWs in real time, as the mutant's test: at 3x the stream's period (sim seconds) lets
    # it brake before it turns either way, so a dispatcher without the settle would pass
    gaps, turns, outcomes = run(_fly(multi, SETTLE_M_S, speed=1.0 if multi else 3.0), 120)
    assert outcomes and outcomes[-1].arrived
    if multi:
        assert outcomes[-1].transition.get("waypoints_enu_m"), outcomes[-1]
    else:
        assert "detour" in outcomes[-1].action, outcomes[-1]
    assert turns, "no turn at a waypoint recorded"
    # the physics step after the setpoint changed: a little acceleration on top of the settle
    assert max(s for _, s, _ in turns) <= SETTLE_M_S + 0.2, turns
    # FAP 2 (column 0): the FGW starts 0.5 m from it and never comes closer; the others: d
    assert float(gaps[:, 0, 0].min()) >= 0.5 - 0.02
    assert float(gaps[:, :, 1:].min()) >= D_M - 0.05, float(gaps[:, :, 1:].min())


def test_the_mutant_turning_at_speed_turns_it_fast():
    """No settle (any speed will do, the old rule): the FGW is turned for the next leg as soon
    as a position inside the tolerance arrives, still at about 1.5 m/s (0.3 m from its stop).
    (One FGW's detour here has a short first leg that descends: it comes into the tolerance
    slowly either way; the dispatcher's own test is below.)"""
    # in real time: the setpoint stream's period (sim seconds at 3x) would let it brake first
    gaps, turns, outcomes = run(_fly(True, 1e9, speed=1.0), 120)
    assert turns and max(s for _, s, _ in turns) > 0.8, turns


class _Port:
    def __init__(self, pos: Any, speed: float | None):
        self.pos, self.speed = pos, speed

    def fgw_position_enu(self) -> Any:
        return self.pos

    def fgw_speed_m_s(self) -> float | None:
        return self.speed


def test_at_point_needs_the_speed_only_to_settle():
    p = (0.0, 0.0, 10.0)
    near = (0.2, 0.0, 10.0)
    assert at_point(_Port(near, 3.0), p, 0.3)  # the target: within the tolerance is enough
    assert not at_point(_Port(near, 3.0), p, 0.3, SETTLE_M_S)  # a waypoint: still fast
    assert at_point(_Port(near, 0.2), p, 0.3, SETTLE_M_S)
    assert not at_point(_Port(near, None), p, 0.3, SETTLE_M_S)  # no speed: not settled
    assert not at_point(_Port((0.4, 0.0, 10.0), 0.0), p, 0.3, SETTLE_M_S)
    assert not at_point(_Port(None, 0.0), p, 0.3)


class _CoastingPort(FlyingPort):
    """The pure dispatcher test's FGW (``step_m`` per position read), which on reaching a
    setpoint still reports ``coast_reads`` speed reads of 1 m/s before it is at rest; every
    speed read is an event, so the test sees how fast it was when the next setpoint came."""

    def __init__(self, *a: Any, coast_reads: int = 3, **kw: Any):
        super().__init__(*a, **kw)
        self.coast_reads, self.coasting = coast_reads, coast_reads

    def set_fgw_target(self, target: Any) -> None:
        super().set_fgw_target(target)
        self.coasting = self.coast_reads

    def fgw_speed_m_s(self) -> float:
        speed = super().fgw_speed_m_s()
        if speed == 0.0 and self.coasting > 0:
            self.coasting -= 1
            speed = 1.0
        self.events.append(("speed", speed))
        return speed


@pytest.mark.parametrize("settle_m_s", [SETTLE_M_S, 1e9], ids=["settles", "mutant"])
def test_one_fgw_dispatcher_sends_the_next_leg_only_once_settled(settle_m_s):
    """One FGW, a detour (a FAP 0.5 m ahead on the straight way): the target is sent only after
    a speed read at most the settle speed at the waypoint; the mutant sends it at 1 m/s."""
    c = dispatcher_cfg(waypoint_settle_speed_m_s=settle_m_s)
    faps = [fap(2, (1.0, 0.0, 10.0), 20.0), fap(3, (6.0, 0.0, 10.0), 100.0)]
    start, target = (0.0, 0.0, 10.0), (5.0, 0.0, 10.0)
    held = power_needed_dbm(c, start, faps, 0.0)
    port = _CoastingPort(c, start, {1: held, 2: held, 3: held}, step_m=0.4)
    d = Dispatcher(port, c)
    d.target_enu = start
    out = asyncio.run(d.apply(plan_to(c, faps, target), wait_arrival=True))
    assert "detour" in out.action and out.arrived, out
    setpoints = [i for i, e in enumerate(port.events) if e[0] == "setpoint"]
    assert len(setpoints) == 2, port.events
    turn_speed = [e[1] for e in port.events[: setpoints[1]] if e[0] == "speed"][-1]
    if settle_m_s == SETTLE_M_S:
        assert turn_speed <= SETTLE_M_S
    else:
        assert turn_speed == 1.0
