"""One FGW whose move climbs: PX4, ArduPilot and the sim limit the horizontal and the vertical
speed apart, so the FGW does not fly the straight segment, and the powers of its two ends do not
bound what the FAPs need on the way. The dispatcher holds the need of the path's mixed corners
(``Dispatcher._climb_hold_dbm``) until it has arrived; without it a FAP is short on the way."""

from __future__ import annotations

import asyncio
import math

import pytest
from helpers import ConfirmingPort, confirmed_power

from fgwp_mav.service.calm import power_needed_dbm
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.dispatcher import Dispatcher
from fgwp_mav.service.planner import Plan, PlannedFap
from fleet.frames import GeoPoint

START = (-20.0, 0.0, 10.0)
TARGET = (20.0, 0.0, 40.0)


def _curved_way() -> list[tuple[float, float, float]]:
    """The way the sim flies it: 8 m/s horizontally, 3 m/s up, each axis on its own (0.1 s
    steps)."""
    p, out = list(START), []
    while tuple(p) != TARGET:
        for i, v in ((0, 0.8), (2, 0.3)):
            dx = TARGET[i] - p[i]
            p[i] = TARGET[i] if abs(dx) <= v else p[i] + math.copysign(v, dx)
        out.append((p[0], p[1], p[2]))
    return out


WAY = _curved_way()[::4] + [TARGET]  # a position read every 0.4 s
# one FAP up and behind the start: served at both ends at 9 dBm, on the way it needs 10
FAPS = [PlannedFap(2, (-40.0, 0.0, 50.0), False, 20.0, 0.5, False)]


def cfg() -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "venue": {"min": [-40.0, -40.0, 5.0], "max": [40.0, 40.0, 60.0]},
            "fleet": {"access_points": [2]},
            "log": {"decision_log": None},
            "planner": {"min_separation_m": 1.0},
        }
    )


class CurvedFlight(ConfirmingPort):
    """A FleetPort whose FGW flies WAY once it has a target, one point per position read; it
    records, at every position it reports, the lowest power any UAV holds there."""

    def __init__(self, c: ServiceConfig, power_dbm: float):
        self.cfg, self.powers = c, {1: power_dbm, 2: power_dbm}
        self.way: list[tuple[float, float, float]] = []
        self.pos = START
        self.seen: list[tuple[tuple[float, float, float], float]] = []

    async def set_power(self, systems, power_dbm):
        out = {}
        for s in systems:
            self.powers[s] = power_dbm
            out[s] = confirmed_power(s, power_dbm, power_dbm)
        return out

    async def read_power(self, systems):
        return {s: confirmed_power(s, self.powers[s]) for s in systems}

    def set_fgw_target(self, target: GeoPoint) -> None:
        self.way = list(WAY)

    def fgw_speed_m_s(self):
        return 0.0  # each position of its way is a stop

    def fgw_position_enu(self):
        if self.way:
            self.pos = self.way.pop(0)
        self.seen.append((self.pos, min(self.powers.values())))
        return self.pos


def run_move() -> tuple[CurvedFlight, ServiceConfig]:
    c = cfg()
    start_need = power_needed_dbm(c, START, FAPS, 0.0)
    port = CurvedFlight(c, start_need)
    d = Dispatcher(port, c)
    d.power_dbm = dict(port.powers)
    d.target_enu = START
    plan = Plan(
        FAPS, {}, None, TARGET, GeoPoint(41.0, -8.0, 140.0), power_needed_dbm(c, TARGET, FAPS, 0.0)
    )
    out = asyncio.run(d.apply(plan, wait_arrival=True))
    assert out.arrived, out
    return port, c


def shortfalls(port: CurvedFlight, c: ServiceConfig) -> list:
    return [
        (pos, held, need)
        for pos, held in port.seen
        if (need := power_needed_dbm(c, pos, FAPS, 0.0)) > held + 1e-9
    ]


def test_the_corners_need_more_than_both_ends():
    c = cfg()
    ends = max(power_needed_dbm(c, p, FAPS, 0.0) for p in (START, TARGET))
    corner = power_needed_dbm(c, (TARGET[0], TARGET[1], START[2]), FAPS, 0.0)
    assert corner >= ends + 1.0 and corner <= c.radio.p_max_dbm  # the scenario means something


def test_a_climbing_move_holds_the_corners_need_until_it_has_arrived():
    port, c = run_move()
    assert not shortfalls(port, c)
    assert port.powers[1] == power_needed_dbm(c, TARGET, FAPS, 0.0)  # lowered once arrived


def test_the_mutant_holding_only_the_ends_leaves_a_fap_short_on_the_way(monkeypatch):
    monkeypatch.setattr(Dispatcher, "_climb_hold_dbm", lambda self, *a: -math.inf)
    port, c = run_move()
    assert shortfalls(port, c), port.seen


@pytest.mark.parametrize(
    "corner", [(START[0], START[1], TARGET[2]), (TARGET[0], TARGET[1], START[2])]
)
def test_every_point_between_the_corners_is_served_by_the_hold(corner):
    """Any monotone curved path stays in the rectangle of the two progresses: its points are
    served by the corners' need (the distance is convex over the rectangle)."""
    c = cfg()
    d = Dispatcher(CurvedFlight(c, 0.0), c)
    plan = Plan(
        FAPS, {}, None, TARGET, GeoPoint(41.0, -8.0, 140.0), power_needed_dbm(c, TARGET, FAPS, 0.0)
    )
    hold = max(
        plan.tx_power_dbm,
        power_needed_dbm(c, START, FAPS, 0.0),
        d._climb_hold_dbm(plan, START, TARGET),
    )
    for i in range(11):
        for j in range(11):
            h, v = i / 10, j / 10
            p = (START[0] + h * (TARGET[0] - START[0]), 0.0, START[2] + v * (TARGET[2] - START[2]))
            assert power_needed_dbm(c, p, FAPS, 0.0) <= hold + 1e-9, (p, corner)


def test_the_several_fgw_curved_bound_covers_every_monotone_way():
    """``multi_fgw.climb_level_s`` against sampled ways: random networks, FGWs flown one after
    the other, each leg's horizontal and vertical progress random monotone sequences; the level
    (each FAP by its nearest FGW) never exceeds the bound, and on level legs (straight) it is at
    least the straight flight's exact level."""
    import numpy as np

    from fgwp_mav.service.multi_fgw import climb_level_s, served_level_s, transition_for

    rng = np.random.default_rng(5)
    for _ in range(60):
        k, n = int(rng.integers(2, 4)), int(rng.integers(3, 9))
        X0, X1 = rng.uniform(-30, 30, (k, 3)), rng.uniform(-30, 30, (k, 3))
        P, a = rng.uniform(-30, 30, (n, 3)), rng.uniform(0.5, 2.0, n)
        phases = tuple((i,) for i in rng.permutation(k))
        bound = climb_level_s(X0, X1, phases, {}, P, a)
        cur = X0.copy()
        for (i,) in phases:
            h, v = np.sort(rng.uniform(0, 1, 40)), np.sort(rng.uniform(0, 1, 40))
            for sh, sv in zip(h, v, strict=True):
                x = cur.copy()
                x[i, :2] = cur[i, :2] + sh * (X1[i, :2] - cur[i, :2])
                x[i, 2] = cur[i, 2] + sv * (X1[i, 2] - cur[i, 2])
                assert served_level_s(x, P, a) <= bound * (1 + 1e-12), (x, bound)
            cur[i] = X1[i]
        flat0, flat1 = X0.copy(), X1.copy()
        flat1[:, 2] = flat0[:, 2]  # level legs: straight
        tr = transition_for(flat0, flat1, P, a, 0.0)
        assert climb_level_s(flat0, flat1, tr.phases, {}, P, a) >= tr.level_s * (1 - 1e-9)


def test_the_several_fgw_bound_holds_the_climbing_flight_of_one_fgw():
    """The one-FGW scenario with a second FGW holding far away: the curved way needs more than
    both ends, and the bound covers the way the sim flies (a bound of the two ends alone would
    not)."""
    import numpy as np

    from fgwp_mav.service.multi_fgw import climb_level_s, served_level_s

    X0 = np.array([START, (0.0, 300.0, 10.0)])
    X1 = np.array([TARGET, (0.0, 300.0, 10.0)])
    P, a = np.array([FAPS[0].position_enu_m]), np.ones(1)
    ends = max(served_level_s(X0, P, a), served_level_s(X1, P, a))
    way = max(served_level_s(np.array([w, X0[1]]), P, a) for w in _curved_way())
    bound = climb_level_s(X0, X1, ((0,),), {}, P, a)
    assert way > ends * 1.05  # the curve is worse than both ends
    assert bound >= way
