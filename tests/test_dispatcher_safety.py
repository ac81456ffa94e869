"""One FGW's dispatcher against a port whose FGW flies straight to each setpoint (no sim, no
sockets): at every position the port reports, every UAV holds at least what that position needs
(an independent check, :func:`calm.power_needed_dbm`), the power is lowered only within the
arrival tolerance of the target and never when the FGW does not arrive, raised before the FGW
moves, at ``p_max`` for a detour's way round and first for a UAV whose power nobody knows; and
:func:`path.safe_path`'s ways keep the separation and the venue on every leg. Each test kills a
mutant of ``tests/mutation/safety_mutants.py`` (see docs/testing.md)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from helpers import ConfirmingPort, confirmed_power
from test_service import ORIGIN

from fgwp_mav.service.calm import power_needed_dbm
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.dispatcher import Dispatcher
from fgwp_mav.service.multi_path import detour_waypoints
from fgwp_mav.service.path import safe_path, segment_clearance_m
from fgwp_mav.service.planner import Plan, PlannedFap
from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic, geodetic_to_enu
from fleet.params import ParamResult, ParamStatus

Vec3 = tuple[float, float, float]
LO, HI = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)


def cfg(**dispatch: float) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "fleet": {"access_points": [2, 3]},
            "log": {"decision_log": None},
            "dispatch": {"arrival_timeout_s": 10.0, **dispatch},
        }
    )


class FlyingPort(ConfirmingPort):
    """A FleetPort whose FGW flies ``step_m`` towards its setpoint per position read (``stuck``:
    not at all). It records every power change with the FGW's position then, every setpoint, and
    at every position read the lowest power any UAV holds."""

    def __init__(
        self,
        c: ServiceConfig,
        start: Vec3,
        powers: dict[int, float],
        *,
        step_m: float = 0.4,
        stuck: bool = False,
        unknown: frozenset[int] = frozenset(),
    ):
        self.cfg, self.pos, self.powers = c, start, dict(powers)
        self.step_m, self.stuck, self.unknown = step_m, stuck, unknown
        self.setpoint: Vec3 | None = None
        self.events: list[tuple] = []  # ("power", systems, dBm, pos) | ("setpoint", enu)
        self.seen: list[tuple[Vec3, float]] = []

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        self.events.append(("power", tuple(systems), power_dbm, self.pos))
        self.powers.update({s: power_dbm for s in systems})
        return {s: confirmed_power(s, power_dbm, power_dbm) for s in systems}

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        return {
            s: ParamResult(ParamStatus.TIMED_OUT, s, 191, "WIFI_TXPWR", None, None, 3, 1.0)
            if s in self.unknown
            else confirmed_power(s, self.powers[s])
            for s in systems
        }

    def set_fgw_target(self, target: GeoPoint) -> None:
        o = self.cfg.venue.origin
        enu = geodetic_to_enu(target, GeoPoint(o.lat, o.lon, o.alt)).as_tuple()
        self.setpoint = enu
        self.events.append(("setpoint", enu))

    def fgw_speed_m_s(self) -> float:
        """At rest on its setpoint (it steps onto it), else moving."""
        return 0.0 if self.setpoint is None or math.dist(self.pos, self.setpoint) < 1e-9 else 1.0

    def fgw_position_enu(self) -> Vec3:
        if self.setpoint is not None and not self.stuck:
            d = math.dist(self.pos, self.setpoint)
            f = 1.0 if d <= self.step_m else self.step_m / d
            self.pos = tuple(p + f * (q - p) for p, q in zip(self.pos, self.setpoint, strict=True))
        self.seen.append((self.pos, min(self.powers.values())))
        return self.pos


def fap(sid: int, enu: Vec3, mbps: float = 100.0) -> PlannedFap:
    return PlannedFap(sid, enu, False, mbps, 0.5, False)


def plan_to(c: ServiceConfig, faps: list[PlannedFap], target: Vec3) -> Plan:
    power = power_needed_dbm(c, target, faps, 0.0)
    assert power <= c.radio.p_max_dbm, "the test's target must be servable"
    geo = enu_to_geodetic(EnuPoint(*target), ORIGIN)
    return Plan(faps, {}, None, target, geo, power)


def fly(
    c: ServiceConfig, faps: list[PlannedFap], start: Vec3, target: Vec3, held_dbm: float, **kw
) -> tuple[FlyingPort, object]:
    """The FGW at ``start`` with every UAV at ``held_dbm`` (what ``start`` needs, when None),
    dispatched to ``target`` (waiting for the arrival, as the daemon does)."""
    port = FlyingPort(c, start, {1: held_dbm, **{f.system_id: held_dbm for f in faps}}, **kw)
    d = Dispatcher(port, c)
    d.target_enu = start
    out = asyncio.run(d.apply(plan_to(c, faps, target), wait_arrival=True))
    return port, out


def shortfalls(port: FlyingPort, c: ServiceConfig, faps: list[PlannedFap]) -> list:
    """Every position reported at which some UAV held less than that position needs."""
    return [
        (pos, held, need)
        for pos, held in port.seen
        if (need := power_needed_dbm(c, pos, faps, 0.0)) > held + 1e-9
    ]


FAR_FAPS = [fap(2, (-6.0, 0.0, 10.0)), fap(3, (-6.0, 3.0, 10.0))]
FAR, NEAR = (6.0, 0.0, 20.0), (-4.0, 1.5, 10.0)  # NEAR needs less power than FAR


def test_power_down_lowers_only_once_arrived_and_every_position_on_the_way_is_served():
    c = cfg()
    held = power_needed_dbm(c, FAR, FAR_FAPS, 0.0)
    assert power_needed_dbm(c, NEAR, FAR_FAPS, 0.0) < held - 3.0  # a real power-down
    port, out = fly(c, FAR_FAPS, FAR, NEAR, held)
    assert out.arrived and out.lowered, out
    lowering = [e for e in port.events if e[0] == "power"]
    assert len(lowering) == 1 and lowering[0][2] < held  # one change: down, after the move
    assert math.dist(lowering[0][3], NEAR) <= c.dispatch.arrival_tolerance_m, lowering
    assert not shortfalls(port, c, FAR_FAPS)
    assert len(port.seen) > 20  # the check really looked along the way


def test_an_fgw_that_does_not_arrive_keeps_the_power_up():
    c = cfg(arrival_timeout_s=0.3)
    held = power_needed_dbm(c, FAR, FAR_FAPS, 0.0)
    port, out = fly(c, FAR_FAPS, FAR, NEAR, held, stuck=True)
    assert out.arrived is False and not out.lowered, out
    assert [e for e in port.events if e[0] == "power"] == []
    assert set(port.powers.values()) == {held}


def test_power_up_raises_every_uav_before_the_fgw_moves():
    c = cfg()
    low = power_needed_dbm(c, NEAR, FAR_FAPS, 0.0)
    port, out = fly(c, FAR_FAPS, NEAR, FAR, low)
    assert out.arrived, out
    kinds = [e[0] for e in port.events]
    assert kinds.index("power") < kinds.index("setpoint"), port.events
    raised = port.events[kinds.index("power")]
    assert set(raised[1]) == {1, 2, 3} and raised[2] > low and raised[3] == NEAR
    assert not shortfalls(port, c, FAR_FAPS)


def test_a_uav_whose_power_nobody_knows_goes_to_p_max_first():
    c = cfg()
    low = power_needed_dbm(c, NEAR, FAR_FAPS, 0.0)
    port, out = fly(c, FAR_FAPS, NEAR, NEAR, low, unknown=frozenset({3}))
    first = next(e for e in port.events if e[0] == "power" and 3 in e[1])
    assert first[2] == c.radio.p_max_dbm, port.events


def test_a_detour_is_flown_at_p_max_and_keeps_the_separation():
    c = cfg()
    faps = [fap(2, (0.0, 0.0, 10.0), 20.0), fap(3, (6.0, 1.5, 11.0))]  # FAP 2 on the way
    start, target = (-6.0, 0.0, 10.0), (5.0, 0.0, 10.0)
    held = power_needed_dbm(c, start, faps, 0.0)
    port, out = fly(c, faps, start, target, held)
    assert out.action.value.startswith("detour_") and out.arrived, out
    kinds = [e[0] for e in port.events]
    first_setpoint = kinds.index("setpoint")
    at_p_max = {
        s
        for e in port.events[:first_setpoint]
        if e[0] == "power" and e[2] == c.radio.p_max_dbm
        for s in e[1]
    }
    assert at_p_max == {1, 2, 3}, port.events  # every UAV at p_max before the way round
    way = [pos for pos, _ in port.seen]
    d = c.planner.min_separation_m
    assert min(math.dist(p, faps[0].position_enu_m) for p in way) >= d * (1 - 1e-6)
    assert not shortfalls(port, c, faps)


# --- the path alone -------------------------------------------------------------------------------


def _cases(n: int, seed: int = 7):
    """Random moves in the venue with FAPs scattered near the straight way (some within 2 d of
    the start, some on the way, starts and targets near the venue's walls)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(LO), np.array(HI)
    for _ in range(n):
        d = float(rng.uniform(0.8, 2.5))
        a = rng.uniform(lo, hi)
        b = rng.uniform(lo, hi)
        t = rng.uniform(0.0, 1.0, size=int(rng.integers(1, 5)))
        near = a + t[:, None] * (b - a) + rng.normal(scale=d, size=(len(t), 3))
        yield a, b, np.clip(near, lo, hi), d


def test_every_way_keeps_the_separation_on_every_leg_and_stays_in_the_venue():
    detours = 0
    for a, b, faps, d in _cases(1500):
        path = safe_path(a, b, faps, d, LO, HI)
        if path is None:
            continue
        held = faps[np.linalg.norm(faps - a, axis=1) >= d * (1 - 1e-9)]  # the others: moving away
        legs = list(zip([tuple(a), *path[:-1]], path, strict=True))
        detours += len(path) > 1
        for u, w in legs:
            assert all(lo - 1e-9 <= x <= hi + 1e-9 for x, lo, hi in zip(w, LO, HI, strict=True))
            if len(held):
                assert segment_clearance_m(u, w, held).min() >= d * (1 - 1e-6), (a, b, faps, d)
    assert detours > 50  # the detours were really exercised


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_detour_candidate_of_several_fgws_is_in_the_venue(seed):
    for a, b, _, d in _cases(200, seed):
        for w in detour_waypoints(a, b, d, LO, HI):
            assert all(lo - 1e-9 <= x <= hi + 1e-9 for x, lo, hi in zip(w, LO, HI, strict=True))


def test_a_target_no_path_reaches_is_not_flown():
    """A FAP within the separation of the target: neither the straight way nor a detour keeps it
    (both end there), so nothing is sent to the FGW and the powers stay as they are."""
    c = cfg()
    target = (5.0, 0.0, 10.0)
    faps = [fap(2, (5.0, 0.5, 10.0), 20.0), fap(3, (6.0, 3.0, 11.0))]
    start = (-4.0, 0.0, 10.0)
    held = c.radio.p_max_dbm
    port, out = fly(c, faps, start, target, held)
    assert out.action.value.endswith("blocked"), out
    assert [e for e in port.events if e[0] == "setpoint"] == [], port.events
    assert set(port.powers.values()) == {held}
