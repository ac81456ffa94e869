"""Two FGWs flown together against the simulated fleet (real MAVLink 2 over loopback UDP).

Independent views: the exact K-center of the sim's own truth, the sim's TX powers, and the sim's
radio model at every step (each FAP served by its nearest FGW)."""

from __future__ import annotations

import asyncio
import itertools
import math
from typing import Any

import numpy as np
import pytest
from aio import run, until
from test_service import daemon_and_sim

from fgwp_mav import Scenario, solve
from fgwp_mav.service.config import ConfigError, ServiceConfig, load_config
from fgwp_mav.service.metrics import metrics_text
from fgwp_mav.service.multi_fgw import served_level_s, transition_for
from fgwp_mav.service.observe import status
from sim.demand import Constant
from sim.fleet import SimFleet
from sim.vehicle import VehicleSpec

VENUE = {"min": [-60.0, -30.0, 5.0], "max": [60.0, 30.0, 40.0]}
GWS = [1, 8]


def cfg_for(faps: list[int], **over: Any) -> ServiceConfig:
    """Two FGWs (``GWS``) and ``faps``; the setpoints at 25 Hz of real time, 6 Hz of the sim's
    (speed 4): PX4 takes OFFBOARD only after 1 s of more than 2 Hz (simulated), which the default
    10 Hz (2.5 Hz simulated: 2 or 3 setpoints in a simulated second) meets only half the time, and
    the 0.3 s between the retries of one DO_SET_MODE keep the same phase of the stream, so a
    switch refused once is refused on every retry and no FGW is flown by that plan."""
    data: dict[str, Any] = {
        "mavlink": {"listen": "udpin:127.0.0.1:0"},
        "venue": VENUE,
        "fleet": {"gateway": GWS, "access_points": faps, "setpoint_rate_hz": 25.0},
        "log": {"decision_log": None},
        "planner": {"period_s": 0.5},
    }
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return ServiceConfig.model_validate(data)


def two_clusters(flavour: str = "px4", demand_2=None, demand_4=None) -> list[VehicleSpec]:
    """Two mirrored clusters on the x axis: {2, 3} on the west, {4, 5} on the east."""
    return [
        VehicleSpec(1, flavour=flavour, role="fgw", start_enu_m=(-30.0, 0.0, 12.0)),
        VehicleSpec(8, flavour=flavour, role="fgw", start_enu_m=(30.0, 0.0, 12.0)),
        VehicleSpec(
            2, flavour=flavour, start_enu_m=(-50.0, 0.0, 10.0), demand=demand_2 or Constant(60.0)
        ),
        VehicleSpec(3, flavour=flavour, start_enu_m=(-14.0, 3.0, 10.0), demand=Constant(20.0)),
        VehicleSpec(
            4, flavour=flavour, start_enu_m=(50.0, 0.0, 10.0), demand=demand_4 or Constant(60.0)
        ),
        VehicleSpec(5, flavour=flavour, start_enu_m=(14.0, -3.0, 10.0), demand=Constant(20.0)),
    ]


def truth(sim: SimFleet, cfg: ServiceConfig):
    sc = Scenario.model_validate(
        {
            "venue": VENUE,
            "radio": {"p_min_dbm": cfg.radio.p_min_dbm, "p_max_dbm": cfg.radio.p_max_dbm},
            "min_separation_m": cfg.planner.min_separation_m,
            "gateways": 2,
            "faps": [
                {
                    "id": f"fap{v.sysid}",
                    "position": [float(x) for x in v.position_enu],
                    "demand_bps": max(v.demand_mbps() * 1e6, 1.0),
                }
                for v in sim.faps
            ],
        }
    )
    return solve(sc)


async def converged(
    d, sim: SimFleet, cfg: ServiceConfig, timeout_s: float, tol_m: float = 0.6
) -> tuple[bool, str]:
    """Both FGWs within ``tol_m`` of the truth's K-center targets (either matching), every UAV
    at the dispatched common power, every FAP served by the sim's radio model."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    why = ""
    while asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.3)
        pl = truth(sim, cfg)
        fgws = [sim.by_id[s].position_enu for s in GWS]
        err = min(
            max(float(np.linalg.norm(f - np.array(t))) for f, t in zip(fgws, perm, strict=True))
            for perm in itertools.permutations(pl.positions)
        )
        powers = set(sim.tx_powers_dbm().values())
        served = all(ls.served for ls in sim.links())
        why = (
            f"FGW error {err:.2f} m, powers {powers}, plan {pl.dispatch_tx_power_dbm}, "
            f"served {served}"
        )
        if err <= tol_m and powers == {pl.dispatch_tx_power_dbm} and served:
            return True, why
    return False, why


def test_gateway_list_config_and_checks(tmp_path):
    c = cfg_for([2, 3])
    assert c.fleet.gateway == 1 and c.fleet.gateways == [1, 8]
    assert ServiceConfig.model_validate(
        {"fleet": {"gateway": 3, "access_points": [2]}}
    ).fleet.gateways == [3]
    f = tmp_path / "bad.toml"
    f.write_text("[fleet]\ngateway = [1, 8]\naccess_points = [2, 8]\n")
    with pytest.raises(ConfigError, match="gateway 8 cannot also be a FAP"):
        load_config(f)
    f.write_text("[fleet]\ngateway = [1, 1]\naccess_points = [2]\n")
    with pytest.raises(ConfigError, match="duplicate"):
        load_config(f)
    f.write_text("[fleet]\ngateway = [1, 300]\naccess_points = [2]\n")
    with pytest.raises(ConfigError, match="gateway"):
        load_config(f)


def test_transition_for_holds_the_worst_instant_one_fgw_at_a_time():
    """A pure check: the level of the chosen order is the exact worst instant (dense sampling
    agrees), and it exceeds both end configurations when the intermediate one is worse."""
    fap = np.array([[-10.0, 0, 10], [0.0, 0, 10], [10.0, 0, 10]])
    a = np.ones(3)
    X0 = np.array([[-10.0, 0, 10], [5.0, 0, 10]])
    X1 = np.array([[-5.0, 0, 10], [10.0, 0, 10]])
    tr = transition_for(X0, X1, fap, a, 1.0)
    assert tr.phases == ((0,), (1,))  # the west FGW first: FAP 0 m stays within 5 m of one FGW
    assert tr.level_s == pytest.approx(5.0)
    # the other order leaves the middle FAP 10 m from both: the sampled worst of that order
    cur, worst = X0.copy(), 0.0
    for k in (1, 0):
        for t in np.linspace(0, 1, 201):
            x = cur.copy()
            x[k] = X0[k] + t * (X1[k] - X0[k])
            worst = max(worst, served_level_s(x, fap, a))
        cur[k] = X1[k]
    assert worst == pytest.approx(10.0)
    # swapped ends (a FAP changes FGW): the sampled flight never exceeds the computed level
    X1s = np.array([[10.0, 0, 10], [-10.0, 0, 10]])
    tr2 = transition_for(X0, X1s, fap, a, 1.0)
    cur, worst = X0.copy(), 0.0
    for (k,) in tr2.phases:
        for t in np.linspace(0, 1, 401):
            x = cur.copy()
            x[k] = X0[k] + t * (X1s[k] - X0[k])
            worst = max(worst, served_level_s(x, fap, a))
        cur[k] = X1s[k]
    assert worst <= tr2.level_s + 1e-9 and worst >= tr2.level_s - 0.1


HEAVY_MBPS, LIGHT_MBPS = 150.0, 20.0  # FAPs 2 and 4 before and after their demands fall
FLOWN_M = 10.0  # the flight after the fall: each FGW from 47.9 m to 32.0 m from the middle


async def _transition_run(mutant: bool) -> list[dict]:
    """The two clusters with FAPs 2 and 4 at ``HEAVY_MBPS``: the FGWs fly out to them (7 dBm).
    Once both are really there (the sim's truth) and every FAP is served at the plan's power, the
    test drops both demands to ``LIGHT_MBPS`` at once (an event, not a sim time): the K-center
    moves both FGWs about 16 m back towards the middle FAPs 3 and 5 and the common power falls to
    1 dBm, so lowering before the FGWs arrive leaves 3 and 5 short for every step of that flight.
    One window per transition (its "moving" to when every FGW is really at its target and the
    transition is over, else to the next "moving"), with what the sim saw in it; the run ends when
    the window of a plan made after the fall that lowered the power has closed."""
    demand_2, demand_4 = Constant(HEAVY_MBPS), Constant(HEAVY_MBPS)
    specs = two_clusters(demand_2=demand_2, demand_4=demand_4)
    # every plan moves the FGWs here (calm flight with several FGWs: tests/test_multi_calm.py)
    cfg = cfg_for([2, 3, 4, 5], planner={"move_rule": "optimal"})
    checks: list[dict] = []
    fallen = asyncio.Event()  # a window of a plan made after the fall closed, having lowered
    async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
        if mutant:  # lowers early: claims every FGW arrived as soon as its target is sent

            async def no_wait(sids, targets, **_):
                return []

            d.multi._wait_all = no_wait

        def fgw_at() -> dict[int, np.ndarray]:
            return {g: sim.by_id[g].position_enu.copy() for g in GWS}

        def really_there() -> bool:  # every FGW at its target by the sim's truth, not by telemetry
            tol = cfg.dispatch.arrival_tolerance_m + 0.05
            return len(d.multi.targets_enu) == len(GWS) and all(
                float(np.linalg.norm(sim.by_id[g].position_enu - np.array(t))) <= tol
                for g, t in d.multi.targets_enu.items()
            )

        def close() -> None:
            c = checks[-1] if checks else None
            if c is None or "unserved" in c:
                return
            c.update(
                unserved=dict(sim.monitor.unserved_samples),
                samples=sim.monitor.samples,
                min_fgw_fgw_m=min_fgw_fgw[0],
                flown_m=max(
                    float(np.linalg.norm(sim.by_id[g].position_enu - c["from"][g])) for g in GWS
                ),
                t_end=sim.clock.now(),
            )
            if c["after_fall"] and c["lowered_t"] is not None:
                fallen.set()

        def on_phase(name: str, p: Any) -> None:
            if name == "moving":
                close()
                sim.monitor.reset()
                min_fgw_fgw[0] = math.inf
                demands = {f.system_id: f.demand_mbps for f in p.faps}
                checks.append(
                    {
                        "start": {ls.fap_id: ls.served for ls in sim.links()},
                        "plan": p.tx_power_dbm,
                        "t": sim.clock.now(),
                        "from": fgw_at(),
                        # the plan saw both demands fall (the event the run waits for)
                        "after_fall": all(demands.get(s, math.inf) <= LIGHT_MBPS for s in (2, 4)),
                        "lowered_t": None,
                        "lowered_far_m": None,
                        "tol_m": cfg.dispatch.arrival_tolerance_m + 0.05,  # as really_there
                    }
                )
            elif name == "lowered" and checks and "unserved" not in checks[-1]:
                tgt = d.multi.targets_enu
                checks[-1]["lowered_t"] = sim.clock.now()
                # how far the farthest FGW still was from its target when the power came down
                checks[-1]["lowered_far_m"] = max(
                    float(np.linalg.norm(sim.by_id[g].position_enu - np.array(tgt[g]))) for g in GWS
                )
            elif name == "done" and really_there():
                close()  # else (a dispatcher claiming it early) the window stays open

        min_fgw_fgw = [math.inf]

        async def watch() -> None:  # every 20 ms (real): the FGW-FGW distance; a window whose
            # transition is over closes when the FGWs are really there (the mutant's "done" is not)
            while True:
                min_fgw_fgw[0] = min(
                    min_fgw_fgw[0],
                    float(np.linalg.norm(sim.by_id[1].position_enu - sim.by_id[8].position_enu)),
                )
                if d.multi.flying is None and really_there():
                    close()
                await asyncio.sleep(0.02)

        def settled() -> bool:  # the FGWs at the heavy FAPs' K-center, every FAP served
            last = d.state.last_plan
            return (
                last is not None
                and d.multi.flying is None
                and really_there()
                and set(sim.tx_powers_dbm().values()) == {last.tx_power_dbm}
                and all(ls.served for ls in sim.links())
            )

        d.dispatcher.on_phase = on_phase
        w = asyncio.create_task(watch())
        try:
            assert await until(settled, 30.0), checks
            demand_2.mbps = demand_4.mbps = LIGHT_MBPS  # the fall, now that nothing is in flight
            await asyncio.wait_for(fallen.wait(), 30.0)
            if not mutant:
                ok, why = await converged(d, sim, cfg, 15.0)
                assert ok, why
                assert d.state.last_outcome is not None and d.state.last_outcome.all_confirmed
        finally:
            w.cancel()
    return [c for c in checks if "unserved" in c]


def _after_fall(done: list[dict]) -> dict:
    """The window of the transition after the fall: planned after it, the power lowered in it,
    an FGW flown at least ``FLOWN_M`` in it, every FAP served when it started (the scenario's
    premise, checked, not assumed: a plan that saw only one demand fall may have moved the other
    FGW already, in a window of its own)."""
    after = [c for c in done if c["after_fall"] and c["lowered_t"] is not None]
    assert after, done
    c = after[-1]
    assert c["plan"] < 7.0 and c["flown_m"] >= FLOWN_M, c
    assert all(c["start"].values()), c  # every FAP served when it started
    return c


def test_two_fgws_make_before_break_at_every_sim_step():
    """The transition after the demands fall: the FGWs fly back (``FLOWN_M`` at least), the power
    is lowered only once both are really at their targets, every FAP served at the start stays
    served at every sim step (nearest FGW), the FGWs keep their separation on the way, they
    converge to the K-center of the truth with the common power confirmed on every UAV."""
    done = run(_transition_run(False), 90)
    c = _after_fall(done)
    assert c["lowered_far_m"] <= c["tol_m"], c  # lowered only once both were really there
    for c in done:
        broken = [f for f, n in c["unserved"].items() if n and c["start"].get(f)]
        assert not broken, c
        assert c["min_fgw_fgw_m"] >= 1.0 - 1e-6
    assert sum(c["samples"] for c in done) > 20, done


def test_the_mutant_that_lowers_early_fails_the_step_check():
    """The dispatcher that claims every FGW arrived once its target is sent: in the transition
    after the fall it lowers while an FGW is still ``FLOWN_M`` or more from its target, and the
    step check sees a FAP served at the start fall short (3 or 5, far from their FGW)."""
    done = run(_transition_run(True), 90)
    c = _after_fall(done)
    assert c["lowered_far_m"] >= FLOWN_M, c  # it did lower early (the mutant is in effect)
    broken = [f for f, n in c["unserved"].items() if n and c["start"].get(f)]
    assert broken, c


def test_two_ardupilot_fgws_converge_and_one_override_latches_only_that_fgw():
    async def main():
        specs = two_clusters("ardupilot")
        cfg = cfg_for([2, 3, 4, 5])
        async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
            ok, why = await converged(d, sim, cfg, 30.0)
            assert ok, why
            assert sim.by_id[1].mode == "GUIDED" and sim.by_id[8].mode == "GUIDED"
            sim.by_id[8].pilot_take_over("LOITER", None)  # the pilot takes FGW 8 only
            assert await until(lambda: d.multi.safeties[8].latched, 15.0)
            assert not d.multi.safeties[1].latched and not d.safety.latched
            assert await until(lambda: sim.by_id[8].mode == "LOITER", 5.0)
            await asyncio.sleep(2.0)  # plans keep running: FGW 8 is never commanded back
            assert sim.by_id[8].mode == "LOITER" and sim.by_id[1].mode == "GUIDED"
            assert await until(
                lambda: all(ls.served for ls in sim.links()), 10.0
            )  # the power follows
            assert len(set(sim.tx_powers_dbm().values())) == 1  # still one common power
            st = status(d)  # the views: both FGWs, the latch per system in the metrics
            assert (
                st["gateways"] == GWS
                and sorted(v["system_id"] for v in st["vehicles"] if v["role"] == "fgw") == GWS
            )
            text = metrics_text(d)
            assert (
                'fgwp_operator_override{system="8"} 1.0' in text
                and 'fgwp_operator_override{system="1"} 0.0' in text
            )
            # preflight per FGW: each audited (ArduPilot's defaults), one metric family, a sample
            # each
            assert (
                'fgwp_failsafe_audit_ok{system="1"}' in text
                and 'fgwp_failsafe_audit_ok{system="8"}' in text
            )
            assert text.count("# TYPE fgwp_failsafe_audit_ok gauge") == 1

    run(main(), 90)


def test_match_targets_never_swaps_fgws_through_each_other():
    """Swapped targets would fly the FGWs through each other (FGW-FGW separation): the matching
    keeps each FGW on its own side, and a swap on its own breaks the separation in every order."""
    from fgwp_mav.service.multi_fgw import match_targets

    fap = np.array([[-10.0, 5.0, 10.0], [10.0, 5.0, 10.0]])
    a = np.ones(2)
    starts = {1: (-6.0, 0.0, 10.0), 8: (6.0, 0.0, 10.0)}
    targets = [(5.0, 0.0, 10.0), (-5.0, 0.0, 10.0)]  # the K-center's order: east first
    ends, tr = match_targets([1, 8], starts, targets, [], fap, a, 1.0)
    assert ends == {1: (-5.0, 0.0, 10.0), 8: (5.0, 0.0, 10.0)} and tr.separation_ok
    swap = transition_for(np.array([starts[1], starts[8]]), np.array(targets), fap, a, 1.0)
    assert not swap.separation_ok and swap.min_fgw_fgw_m < 1.0
    # a latched FGW keeps its own position; the free one takes the target left
    ends, _ = match_targets([1, 8], starts, targets, [8], fap, a, 1.0)
    assert ends == {1: (-5.0, 0.0, 10.0), 8: starts[8]}


def test_dispatch_table_shows_the_fgw_after_the_move():
    from rich.console import Console

    from fgwp_mav.service.oneshot import OneShotResult, summary_table

    s = {
        "snapshot": {
            "1": {"position": [0.0, 0.0, 12.0]},
            "2": {"position": [3.0, 0.0, 10.0], "demand_mbps": 20.0},
        },
        "margins_db": {"2": 1.25},
        "confirmed": {"1": {"status": "confirmed", "value": 5.0}},
        "fgw": {
            "system_id": 1,
            "flavour": "px4",
            "mode_used": "OFFBOARD",
            "hand_over": "hold",
            "position_after_enu_m": [4.5, -1.0, 11.0],
        },
        "fgw_target_enu_m": [4.5, -1.0, 11.0],
        "status": "optimal",
        "tx_power_dbm": 5.0,
        "action": "move",
    }
    console = Console(width=200, record=True)
    console.print(summary_table(OneShotResult(0, "all confirmed", None, s)))
    text = " ".join(console.export_text().split())
    assert "(4.5, -1.0, 11.0)" in text and "(0.0, 0.0, 12.0)" not in text
    assert "+1.25" in text and "px4 in OFFBOARD, hand-over hold" in text


def test_an_unfit_second_fgw_is_gated_by_its_own_preflight():
    """Preflight per FGW: FGW 8 misconfigured (it would answer another ground station) with
    ``failsafe_policy = "require"``: its own gate names it, and no FGW is flown."""

    async def main():
        specs = two_clusters("ardupilot")
        specs[0].params = {"FS_GCS_ENABLE": 1.0}  # FGW 1 fit to fly
        specs[1].params = {"SYSID_MYGCS": 254.0, "FS_GCS_ENABLE": 1.0}
        cfg = cfg_for([2, 3, 4, 5], safety={"failsafe_policy": "require"})
        async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
            pf = d.multi.preflights[8]
            assert await until(lambda: pf.blocked is not None and d.state.plans >= 3, 20.0), (
                pf.blocked
            )
            assert "SYSID_MYGCS" in pf.blocked and d.preflight.blocked is None, d.preflight.blocked
            assert sim.by_id[8].mode != "GUIDED" and 8 not in d.fleet.offboard.streams
            await asyncio.sleep(2.0)  # plans keep coming: still nothing flown
            assert d.multi.targets_enu.get(8) is None and sim.by_id[8].mode != "GUIDED"

    run(main(), 60)
