"""Calm flight: the FGW moves only when it buys something; MCS hysteresis. Pure: the real planner
(exact solver) and the calm rule replayed on a recorded demand trace."""

from __future__ import annotations

import math

from fgwp_mav.benchmarks.service import CALM_FAPS, CALM_OTHER_DEMANDS_MBPS, calm_trace
from fgwp_mav.service.calm import calm_plan, hold_mcs, power_needed_dbm, replay_moves
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.planner import PlannedFap, plan
from fleet.modes import Flavour
from fleet.registry import VehicleSnapshot


def cfg_for(rule: str = "calm", ratio: float = 0.1, **planner) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "fleet": {"access_points": sorted(CALM_FAPS)},
            "log": {"decision_log": None},
            "planner": {"move_rule": rule, "mcs_down_ratio": ratio, **planner},
        }
    )


def snap(demands: dict[int, float], positions=CALM_FAPS) -> dict[int, VehicleSnapshot]:
    return {
        s: VehicleSnapshot(
            s, Flavour.PX4, "AUTO.LOITER", True, True, p, 0.1, None, None, demands[s], 0.5, False
        )
        for s, p in positions.items()
    }


def test_demand_dithering_around_an_mcs_threshold_moves_the_fgw_at_most_once():
    demands = [{2: x, **CALM_OTHER_DEMANDS_MBPS} for x in calm_trace(300)]
    calm = replay_moves(cfg_for(), CALM_FAPS, demands, (0.0, 0.0, 10.0))
    today = replay_moves(cfg_for("optimal", 0.0), CALM_FAPS, demands, (0.0, 0.0, 10.0))
    assert calm["moves"] <= 1, calm
    assert today["moves"] > 5, (
        today
    )  # the same trace shuttles the FGW under today's rule: the test can fail
    # and calm flight costs no power here (p_min either way)
    assert calm["mean_power_dbm"] <= today["mean_power_dbm"] + 1.0


def test_mcs_steps_down_only_well_below_the_threshold():
    cfg = cfg_for(ratio=0.1)
    thr = 3 * 58.5 / 3  # MCS 2 rate shared by three FAPs: 58.5 Mbit/s each

    def fap(s, d, held=None):
        return PlannedFap(s, CALM_FAPS[s], False, d, 0.5, False, held)

    prev = plan(cfg, snap({2: thr + 2.0, **CALM_OTHER_DEMANDS_MBPS}))
    just_below = [fap(2, thr - 3.0), fap(3, 40.0), fap(4, 30.0)]
    held, notes = hold_mcs(cfg, just_below, prev)
    assert held[0].mcs_demand_mbps == thr + 2.0 and notes  # 5 % below: the higher MCS is kept
    far_below = [fap(2, thr * 0.85), fap(3, 40.0), fap(4, 30.0)]
    assert hold_mcs(cfg, far_below, prev)[0][0].mcs_demand_mbps is None  # 15 % below: steps down
    up = [fap(2, thr + 20.0), fap(3, 40.0), fap(4, 30.0)]
    assert hold_mcs(cfg, up, prev)[0][0].mcs_demand_mbps is None  # up: at once
    assert hold_mcs(cfg_for(ratio=0.0), just_below, prev)[0][0].mcs_demand_mbps is None  # off


def test_calm_rule_stays_while_served_and_moves_when_not_or_when_it_saves_power():
    cfg = cfg_for()
    p = plan(cfg, snap({2: 50.0, 3: 40.0, 4: 30.0}))
    assert p.status == "optimal"
    near = tuple(
        x + 0.5 for x in p.fgw_target_enu_m
    )  # a previous target close by: still serves at p_min
    stayed, why = calm_plan(cfg, p, near)
    assert why and stayed.fgw_target_enu_m == near and stayed.tx_power_dbm == p.tx_power_dbm
    assert power_needed_dbm(cfg, near, p.faps, 0.0) <= p.tx_power_dbm
    # high demands: power matters; a target far off would need more power than the move saves
    hp = plan(cfg, snap({2: 150.0, 3: 150.0, 4: 150.0}))
    far = (-6.0, 6.0, 20.0)
    assert (
        power_needed_dbm(cfg, far, hp.faps, 0.0) - hp.tx_power_dbm >= cfg.planner.power_threshold_db
    )
    moved, why = calm_plan(cfg, hp, far)
    assert why is None and moved.fgw_target_enu_m == hp.fgw_target_enu_m
    # a FAP came within the separation of the old target: move
    on_fap = tuple(CALM_FAPS[2][i] + (0.3 if i == 0 else 0.0) for i in range(3))
    assert calm_plan(cfg, p, on_fap)[1] is None
    # today's rule: never stays
    assert calm_plan(cfg_for("optimal"), p, near)[1] is None
    assert math.isclose(calm_plan(cfg, p, None)[0].fgw_target_enu_m[0], p.fgw_target_enu_m[0])


async def _dithering_moves(rule: str, ratio: float) -> tuple[int, list]:
    """The daemon against the sim, FAP 2's demand dithering across the MCS 2 threshold every 2
    simulated seconds for 20 s: how many times the FGW was sent somewhere new after its first
    move."""

    from aio import until
    from test_service import daemon_and_sim, service_cfg

    from sim.demand import Constant, Piecewise
    from sim.vehicle import VehicleSpec

    dither = Piecewise([(2.0 * i, 54.0 if i % 2 else 63.0) for i in range(11)])
    specs = [VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 10.0))]
    specs += [
        VehicleSpec(
            s, start_enu_m=p, demand=dither if s == 2 else Constant(CALM_OTHER_DEMANDS_MBPS[s])
        )
        for s, p in CALM_FAPS.items()
    ]
    cfg = service_cfg(sorted(CALM_FAPS), planner={"move_rule": rule, "mcs_down_ratio": ratio})
    targets: list = []
    async with daemon_and_sim(specs, cfg, speed=6.0) as (d, sim):

        def on_phase(name: str, p) -> None:
            if len(p.faps) < len(CALM_FAPS):
                return  # a FAP not heard yet: a changing FAP set is a reason to move
            if name == "moving" and (
                not targets
                or max(abs(a - b) for a, b in zip(targets[-1], p.fgw_target_enu_m, strict=True))
                > 1e-3
            ):
                targets.append(p.fgw_target_enu_m)

        d.dispatcher.on_phase = on_phase
        assert await until(lambda: sim.clock.now() > 22.0, 20.0)
    return max(len(targets) - 1, 0), targets


def test_daemon_demand_dithering_at_most_one_move_and_today_shuttles():
    import asyncio

    from aio import run

    async def both() -> list:
        # the two rules side by side, each its own daemon and sim on its own ports (nothing
        # shared): the same 22 simulated seconds each, in the wall time of one
        return await asyncio.gather(_dithering_moves("calm", 0.1), _dithering_moves("optimal", 0.0))

    (calm, t1), (today, t2) = run(both(), 120)
    assert calm <= 1, t1
    assert today > 1, t2  # the same demand under today's rule: the check can fail
