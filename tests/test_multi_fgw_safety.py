"""Several FGWs, one of them latched (a pilot flies it): the transition of the others holds a power
that serves every FAP at every instant wherever the pilot takes the latched FGW within its
look-ahead (``safety.follow_lookahead_m``), not only where it was seen; and a transition no order
or detour keeps the separation in is not flown. Against ports whose FGWs fly straight to their
setpoints (no sim); the need is the radio model's formula at each FAP's nearest FGW, with the
latched one moved straight away from the FAP by the look-ahead (the worst point of its sphere).
Kills mutants M03, M04 and M07 of ``tests/mutation/safety_mutants.py`` (see docs/testing.md)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from types import SimpleNamespace

import pytest
from helpers import ConfirmingPort, confirmed_power

from fgwp_mav.radio import k_db, required_tx_power_dbm
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.dispatcher import Dispatcher
from fgwp_mav.service.multi_fgw import MultiDispatch
from fgwp_mav.service.planner import Plan, PlannedFap
from fgwp_mav.service.safety import follow_lookahead_m
from fleet.frames import GeoPoint, geodetic_to_enu
from fleet.params import ParamResult

Vec3 = tuple[float, float, float]
FAP_A: Vec3 = (0.0, 0.0, 10.0)
REQUIRED_SNR_DB = 27.0
PILOT_SPEED_M_S = 10.0


class Powers:
    """Every UAV's TX power, as the dispatcher sets it."""

    def __init__(self, start_dbm: dict[int, float]):
        self.dbm = dict(start_dbm)

    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        self.dbm.update({s: power_dbm for s in systems})
        return {s: confirmed_power(s, power_dbm, power_dbm) for s in systems}

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        return {s: confirmed_power(s, self.dbm[s]) for s in systems}


class FgwPort(ConfirmingPort):
    """One FGW that flies ``step_m`` towards its setpoint per position read (``flies`` False: a
    latched FGW the service does not fly). Records (its position, the lowest power) at every
    read once it has a setpoint (the flight)."""

    def __init__(self, cfg: ServiceConfig, powers: Powers, at: Vec3, flies: bool, step_m=0.5):
        self.cfg, self.powers, self.pos, self.flies, self.step_m = cfg, powers, at, flies, step_m
        self.setpoint: Vec3 | None = None
        self.seen: list[tuple[Vec3, float]] = []

    async def set_power(self, systems, power_dbm):
        return await self.powers.set_power(systems, power_dbm)

    async def read_power(self, systems):
        return await self.powers.read_power(systems)

    def set_fgw_target(self, target: GeoPoint) -> None:
        assert self.flies, "a setpoint for the latched FGW"
        o = self.cfg.venue.origin
        self.setpoint = geodetic_to_enu(target, GeoPoint(o.lat, o.lon, o.alt)).as_tuple()

    def fgw_offboard(self) -> bool:
        return self.flies

    def fgw_speed_m_s(self) -> float:
        """At rest on its setpoint (it steps onto it), else moving."""
        return 0.0 if self.setpoint is None or math.dist(self.pos, self.setpoint) < 1e-9 else 1.0

    def fgw_position_enu(self) -> Vec3:
        if self.flies and self.setpoint is not None:
            d = math.dist(self.pos, self.setpoint)
            f = 1.0 if d <= self.step_m else self.step_m / d
            self.pos = tuple(p + f * (q - p) for p, q in zip(self.pos, self.setpoint, strict=True))
            self.seen.append((self.pos, min(self.powers.dbm.values())))
        return self.pos


def need_dbm(cfg: ServiceConfig, distance_m: float) -> float:
    return float(
        required_tx_power_dbm(
            [distance_m], [REQUIRED_SNR_DB], k_db(cfg.radio.frequency_hz, cfg.radio.noise_dbm)
        )[0]
    )


def two_fgws(
    start_1: Vec3, at_8: Vec3, power_dbm: float, latched_8: bool
) -> tuple[ServiceConfig, MultiDispatch, dict[int, FgwPort], Powers]:
    """FGW 1 (flown) at ``start_1``, FGW 8 at ``at_8`` (latched: a pilot flies it at
    PILOT_SPEED_M_S), FAP 2; every UAV at ``power_dbm``."""
    cfg = ServiceConfig.model_validate(
        {
            "venue": {"min": [-40.0, -40.0, 5.0], "max": [40.0, 40.0, 40.0]},
            "fleet": {"gateway": [1, 8], "access_points": [2]},
            "log": {"decision_log": None},
        }
    )
    powers = Powers({1: power_dbm, 8: power_dbm, 2: power_dbm})
    ports = {
        1: FgwPort(cfg, powers, start_1, flies=True),
        8: FgwPort(cfg, powers, at_8, flies=not latched_8),
    }
    pilot = SimpleNamespace(latched=latched_8, motion=SimpleNamespace(speed_m_s=PILOT_SPEED_M_S))
    safeties = {1: SimpleNamespace(latched=False, motion=None), 8: pilot}
    d = Dispatcher(ports[1], cfg)
    d.power_dbm = dict(powers.dbm)
    return cfg, MultiDispatch(d, ports, safeties, cfg), ports, powers  # type: ignore[arg-type]


def plan_for(fap: Vec3, targets: list[Vec3], power_dbm: float) -> Plan:
    placement = SimpleNamespace(faps=[SimpleNamespace(id="fap2", required_snr_db=REQUIRED_SNR_DB)])
    return Plan(
        [PlannedFap(2, fap, False, 50.0, 0.5, False)],
        {},
        placement,  # type: ignore[arg-type]
        targets[0],
        None,
        power_dbm,
        fgw_targets_enu_m=targets,
    )


def test_the_transition_holds_what_the_latched_fgw_lookahead_needs():
    """FAP A is served by the latched FGW 8 (10 m) while FGW 1 is 20 m away; FGW 1 flies to 3 m
    from A. A pilot at 10 m/s may take FGW 8 11 m farther before the next plan: at the start A
    needs the power of 20 m (FGW 1), not of 10 m."""
    start_1, target_1, at_8 = (20.0, 0.0, 10.0), (3.0, 0.0, 10.0), (-10.0, 0.0, 10.0)
    probe = ServiceConfig()
    now_dbm = math.ceil(need_dbm(probe, 10.0))  # what A needs before anything moves (from FGW 8)
    cfg, multi, ports, _ = two_fgws(start_1, at_8, now_dbm, latched_8=True)
    p = plan_for(FAP_A, [target_1, at_8], cfg.radio.p_min_dbm)
    out = asyncio.run(multi.apply(p))
    assert out.arrived, out
    look = follow_lookahead_m(PILOT_SPEED_M_S, cfg.planner.period_s)
    assert look > 10.0
    far_8 = math.dist(at_8, FAP_A) + look  # the pilot flies FGW 8 straight away from A
    short = [
        (pos, held, need)
        for pos, held in ports[1].seen
        if (need := need_dbm(cfg, min(math.dist(pos, FAP_A), far_8))) > held + 1e-9
    ]
    assert len(ports[1].seen) > 20 and not short, short[:3]
    assert need_dbm(cfg, 20.0) < cfg.radio.p_max_dbm  # the hold was not simply p_max


def test_a_transition_no_order_or_detour_keeps_the_separation_in_is_not_flown():
    """FGW 1's target is 0.5 m from FAP 2 (1 m separation): every way ends inside it."""
    cfg, multi, ports, powers = two_fgws((20.0, 0.0, 10.0), (-10.0, 0.0, 10.0), 15.0, False)
    out = asyncio.run(
        multi.apply(plan_for((3.0, 0.5, 10.0), [(3.0, 0.0, 10.0), (-10.0, 0.0, 10.0)], 5.0))
    )
    assert out.action.value.endswith("blocked"), out
    assert ports[1].setpoint is None and ports[8].setpoint is None  # nothing flown
    assert set(powers.dbm.values()) == {15.0}  # nothing lowered


def _swallows_one_cancel():
    """An arrival wait that loses the first cancel (as Python 3.11's ``asyncio.wait_for`` does when
    the result it awaited lands in the same turn) and then reports every FGW there."""
    lost = asyncio.Event()

    async def wait_all(sids, targets, **_):
        if not lost.is_set():
            try:
                await asyncio.sleep(3600)  # the flight ...
            except asyncio.CancelledError:
                lost.set()  # ... and the cancel lost with the arrival
        return []

    return wait_all, lost


def test_a_transition_whose_cancel_was_swallowed_never_lowers():
    """FGW 1 flies from 20 m to 3 m from FAP A, every UAV at p_max, the plan at p_min: a newer
    plan cancels the transition during the flight, the arrival wait loses that cancel and reports
    the FGW there; the transition must end cancelled with every power still at p_max."""
    at_8 = (-10.0, 0.0, 10.0)
    probe = ServiceConfig()
    cfg, multi, ports, powers = two_fgws((20.0, 0.0, 10.0), at_8, probe.radio.p_max_dbm, False)
    multi._wait_all, lost = _swallows_one_cancel()
    moving = asyncio.Event()
    multi.d.on_phase = lambda name, plan: moving.set() if name == "moving" else None

    async def main() -> None:
        task = asyncio.create_task(
            multi.apply(plan_for(FAP_A, [(3.0, 0.0, 10.0), at_8], cfg.radio.p_min_dbm))
        )
        await moving.wait()
        await asyncio.sleep(0)  # into the arrival wait
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert lost.is_set()  # the cancel was lost on the way: the guard, not the wait, stopped it

    asyncio.run(asyncio.wait_for(main(), 10.0))
    assert ports[1].setpoint is not None  # it was flown
    assert set(powers.dbm.values()) == {cfg.radio.p_max_dbm}, powers.dbm  # and nothing lowered


def test_the_planner_cancels_again_a_transition_that_swallowed_its_cancel():
    """The planner cancels the transition in progress and waits for it before the next one: a
    transition that lost the cancel would fly on to its end (up to ``arrival_timeout_s``) with
    nothing re-planned meanwhile. It is cancelled again and ends within a second."""
    from fgwp_mav.service.daemon import CANCEL_AGAIN_S, Daemon

    d = Daemon(ServiceConfig.model_validate({"log": {"decision_log": None}}))
    wait_all, lost = _swallows_one_cancel()

    async def transition() -> None:
        await wait_all([1], {})  # loses the first cancel
        await asyncio.sleep(3600)  # the rest of the flight

    async def main() -> float:
        d._transition = asyncio.create_task(transition())
        await asyncio.sleep(0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.wait_for(d._cancel_transition(), 10.0)
        assert lost.is_set() and d._transition.cancelled()
        return loop.time() - t0

    took_s = asyncio.run(main())
    assert took_s < CANCEL_AGAIN_S + 0.5, took_s


def test_one_fgw_whose_cancel_was_swallowed_never_lowers():
    """The same for the one-FGW dispatcher: the arrival wait loses the cancel and reports the FGW
    there; the transition ends cancelled with every power still at p_max."""
    from fleet.frames import EnuPoint, enu_to_geodetic

    probe = ServiceConfig()
    cfg, multi, ports, powers = two_fgws(
        (20.0, 0.0, 10.0), (-10.0, 0.0, 10.0), probe.radio.p_max_dbm, False
    )
    d = multi.d
    wait_all, lost = _swallows_one_cancel()

    async def wait_arrival(target, timeout_s):
        return not await wait_all([1], {})

    d.wait_arrival = wait_arrival  # type: ignore[method-assign]
    moving = asyncio.Event()
    d.on_phase = lambda name, plan: moving.set() if name == "moving" else None
    target = (3.0, 0.0, 10.0)
    o = cfg.venue.origin
    p = dataclasses.replace(
        plan_for(FAP_A, [target], cfg.radio.p_min_dbm),
        fgw_target_geo=enu_to_geodetic(EnuPoint(*target), GeoPoint(o.lat, o.lon, o.alt)),
    )

    async def main() -> None:
        task = asyncio.create_task(d.apply(p, wait_arrival=True))
        await moving.wait()
        await asyncio.sleep(0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert lost.is_set()

    asyncio.run(asyncio.wait_for(main(), 10.0))
    assert ports[1].setpoint is not None
    assert set(powers.dbm.values()) == {cfg.radio.p_max_dbm}, powers.dbm
