"""Calm flight and detours with several FGWs.

Pure: the calm rule's decisions on hand-built cases and hypothesis properties (staying never
leaves a FAP below its need, checked with the radio model's own power formula; a move happens
when the saving reaches the threshold); the K-center with fixed FGWs against a dense grid; the
detour's legs against sampled separations. End to end against the sim (two FGWs, real MAVLink 2
over loopback UDP): a dithering demand moves each FGW at most once (today's rule shuttles), and a
blocked straight path is flown round a waypoint, the separation kept at every sim step."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import after_each_step
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgwp_mav.benchmarks.service import calm_trace
from fgwp_mav.placement.fixed import fixed_levels_s, k_center_fixed
from fgwp_mav.placement.legs import leg_clearance_m, leg_from_clearance_m
from fgwp_mav.radio import dispatch_power_dbm, k_db, required_tx_power_dbm
from fgwp_mav.service.calm import replay_moves
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.multi_calm import calm_plan_multi
from fgwp_mav.service.multi_fgw import served_level_s, transition_for
from fgwp_mav.service.multi_path import detour_transition
from fgwp_mav.service.planner import plan
from fleet.modes import Flavour
from fleet.registry import VehicleSnapshot

VENUE = {"min": [-60.0, -30.0, 5.0], "max": [60.0, 30.0, 40.0]}
GWS = [1, 8]
# two clusters 60 m apart; FAP 2's demand dithers around 19.5 Mbit/s (the MCS 1 rate shared by 6)
FAPS = {
    2: (-36.0, -2.0, 10.0),
    3: (-25.0, -4.0, 12.0),
    4: (-29.0, 6.0, 9.0),
    5: (24.0, -2.0, 10.0),
    6: (35.0, -4.0, 12.0),
    7: (31.0, 6.0, 9.0),
}
OTHER_MBPS = {3: 12.0, 4: 10.0, 5: 15.0, 6: 12.0, 7: 10.0}


def cfg_for(rule: str = "calm", ratio: float = 0.1, faps=FAPS, **planner: Any) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "mavlink": {"listen": "udpin:127.0.0.1:0"},
            "venue": VENUE,
            "fleet": {"gateway": GWS, "access_points": sorted(faps)},
            "log": {"decision_log": None},
            "planner": {"move_rule": rule, "mcs_down_ratio": ratio, **planner},
        }
    )


def snap(demands: dict[int, float], positions=FAPS) -> dict[int, VehicleSnapshot]:
    return {
        s: VehicleSnapshot(
            s, Flavour.PX4, "AUTO.LOITER", True, True, p, 0.1, None, None, demands[s], 0.5, False
        )
        for s, p in positions.items()
    }


def need_dbm(cfg: ServiceConfig, p, positions, margin_db: float = 0.0) -> float:
    """The power every FAP needs from its nearest of ``positions`` (the radio model's formula,
    not the rule's levels), rounded up to the step; inf above p_max."""
    by_id = {f.id: f for f in p.placement.faps}
    d = [min(math.dist(f.position_enu_m, x) for x in positions) for f in p.faps]
    snr = [by_id[f"fap{f.system_id}"].required_snr_db + margin_db for f in p.faps]
    raw = float(
        max(required_tx_power_dbm(d, snr, k_db(cfg.radio.frequency_hz, cfg.radio.noise_dbm)))
    )
    r = cfg.radio
    if raw > r.p_max_dbm + 1e-9:
        return math.inf
    return dispatch_power_dbm(raw, r.tx_power_step_db, r.p_min_dbm, r.p_max_dbm)


# ---- the rule on hand-built cases ----


def test_fgws_near_their_targets_stay_at_the_plans_power():
    cfg = cfg_for()
    p = plan(cfg, snap({2: 18.0, **OTHER_MBPS}))
    assert p.status == "optimal" and len(p.fgw_targets_enu_m) == 2
    near = {s: tuple(x + 0.4 for x in t) for s, t in zip(GWS, p.fgw_targets_enu_m, strict=True)}
    out, why = calm_plan_multi(cfg, p, near)
    assert why and "still serve the plan" in why and why in out.notes
    assert out.fgw_targets_enu_m == [near[1], near[8]] and out.tx_power_dbm == p.tx_power_dbm
    assert out.fgw_target_enu_m == near[1] and len(out.fgw_targets_geo) == 2
    assert need_dbm(cfg, p, out.fgw_targets_enu_m) <= out.tx_power_dbm
    # the same positions under today's rule, before any dispatch, or with an FGW latched: no rule
    assert calm_plan_multi(cfg_for("optimal"), p, near) == (p, None)
    assert calm_plan_multi(cfg, p, None) == (p, None)
    assert calm_plan_multi(cfg, p, {1: near[1]}) == (p, None)
    assert calm_plan_multi(cfg, p, near, latched=[8]) == (p, None)


def test_only_the_fgw_that_is_off_moves_when_that_alone_gives_the_saving():
    cfg = cfg_for()
    p = plan(cfg, snap({s: 100.0 for s in FAPS}))  # high demands: the power matters
    assert p.status == "optimal" and p.tx_power_dbm > cfg.radio.p_min_dbm
    west, east = sorted(p.fgw_targets_enu_m)  # by x
    current = {1: west, 8: (east[0] + 9.0, east[1] + 7.0, east[2] + 8.0)}  # FGW 8 far off
    assert need_dbm(cfg, p, [current[1], current[8]]) - p.tx_power_dbm >= 3.0
    out, why = calm_plan_multi(cfg, p, current)
    assert why and "only FGW 8 moves" in why, why
    assert out.fgw_targets_enu_m[0] == west  # FGW 1 stays where it was sent
    assert math.dist(out.fgw_targets_enu_m[1], current[8]) > 1.0  # FGW 8 moves
    assert out.tx_power_dbm - p.tx_power_dbm < cfg.planner.power_threshold_db
    assert need_dbm(cfg, p, out.fgw_targets_enu_m) <= out.tx_power_dbm
    # both off: moving one alone does not give the saving, both move (the plan itself)
    both = {1: (west[0] - 9.0, west[1] + 7.0, west[2] + 8.0), 8: current[8]}
    out, why = calm_plan_multi(cfg, p, both)
    assert why is None and out.fgw_targets_enu_m == p.fgw_targets_enu_m
    assert (
        out.tx_power_dbm == p.tx_power_dbm
        and "every FGW moves (staying would need" in out.notes[-1]
    )


def test_a_small_saving_keeps_the_fgws_where_they_are_at_the_power_they_need_there():
    cfg = cfg_for(power_threshold_db=6.0)
    p = plan(cfg, snap({s: 100.0 for s in FAPS}))
    off = {
        s: (t[0] + 1.5, t[1] - 1.0, t[2] + 1.0)
        for s, t in zip(GWS, p.fgw_targets_enu_m, strict=True)
    }
    stay = need_dbm(cfg, p, list(off.values()))
    assert 0 < stay - p.tx_power_dbm < 6.0  # it would save something, under the threshold
    out, why = calm_plan_multi(cfg, p, off)
    assert why and "would save only" in why, why
    assert out.fgw_targets_enu_m == [off[1], off[8]] and out.tx_power_dbm == stay
    # the same positions with a 0.5 dB threshold: the saving is worth a move
    out2, why2 = calm_plan_multi(cfg_for(), p, off)
    assert why2 is None or "only FGW" in why2


def test_an_fgw_a_fap_came_close_to_always_moves():
    cfg = cfg_for()
    p = plan(cfg, snap({2: 18.0, **OTHER_MBPS}))
    on_fap = {1: tuple(x + 0.3 for x in FAPS[2]), 8: p.fgw_targets_enu_m[1]}
    if math.dist(on_fap[8], FAPS[5]) > math.dist(p.fgw_targets_enu_m[0], FAPS[5]):
        on_fap[8] = p.fgw_targets_enu_m[0]
    out, why = calm_plan_multi(cfg, p, on_fap)
    assert all(
        math.dist(t, FAPS[2]) >= cfg.planner.min_separation_m - 1e-6 for t in out.fgw_targets_enu_m
    )
    assert why is None or "only FGW 1 moves" in why, why


# ---- properties ----

coord = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    faps=st.lists(st.tuples(coord, coord, st.floats(6.0, 30.0)), min_size=2, max_size=6),
    demands=st.lists(st.floats(0.5, 60.0), min_size=6, max_size=6),
    fgws=st.lists(st.tuples(coord, coord, st.floats(6.0, 30.0)), min_size=2, max_size=2),
    threshold=st.sampled_from([0.5, 3.0]),
)
def test_staying_never_leaves_a_fap_below_its_need_and_a_saving_moves(
    faps, demands, fgws, threshold
):
    positions = {i + 2: p for i, p in enumerate(faps)}
    cfg = cfg_for(faps=positions, power_threshold_db=threshold)
    p = plan(cfg, snap({s: demands[i] for i, s in enumerate(positions)}, positions))
    current = dict(zip(GWS, fgws, strict=True))
    out, why = calm_plan_multi(cfg, p, current)
    if p.status != "optimal":
        assert why is None
        return
    d = cfg.planner.min_separation_m
    stay_valid = all(
        min(math.dist(x, q) for q in positions.values()) >= d - 1e-6 for x in fgws
    ) and math.dist(*fgws) >= d * (1 - 1e-7)
    stay = need_dbm(cfg, p, fgws) if stay_valid else math.inf
    if why is None:  # every FGW moves: staying would not have served, or the saving is worth it
        assert out.fgw_targets_enu_m == p.fgw_targets_enu_m and out.tx_power_dbm == p.tx_power_dbm
        assert stay - p.tx_power_dbm >= threshold - 1e-9
        return
    # some FGW stays: every FAP served from the returned positions at the returned power
    assert need_dbm(cfg, p, out.fgw_targets_enu_m) <= out.tx_power_dbm + 1e-9
    assert out.tx_power_dbm >= p.tx_power_dbm and out.tx_power_dbm - p.tx_power_dbm < threshold
    for x in out.fgw_targets_enu_m:  # and every position is a valid setpoint
        assert min(math.dist(x, q) for q in positions.values()) >= d - 1e-6
        assert all(
            lo - 1e-6 <= v <= hi + 1e-6
            for v, lo, hi in zip(x, VENUE["min"], VENUE["max"], strict=True)
        )
    assert math.dist(*out.fgw_targets_enu_m) >= d * (1 - 1e-7)
    stays = [s for s, x in zip(GWS, out.fgw_targets_enu_m, strict=True) if x == tuple(current[s])]
    assert stays, out.fgw_targets_enu_m
    if len(stays) == 2:
        assert stay - p.tx_power_dbm < threshold  # all stay: the move would save too little


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 7))
def test_the_k_center_with_a_fixed_fgw_is_no_worse_than_a_dense_grid(seed, n):
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([15.0, 15.0, 20.0])
    P = rng.uniform(lo, hi, (n, 3))
    a = rng.uniform(0.5, 2.0, n)
    F = rng.uniform(lo, hi, (1, 3))
    r = k_center_fixed(P, a, lo, hi, 1.0, F, 1)
    c = fixed_levels_s(P, a, F)
    g = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], 21) for i in range(3)]), -1).reshape(-1, 3)
    D = np.linalg.norm(P[None] - g[:, None], axis=2)
    ok = (D.min(1) >= 1.0) & (np.linalg.norm(g - F, axis=1) >= 1.0)
    grid = np.minimum(c[None], D / a[None]).max(1)[ok].min()
    assert r.s <= grid + 1e-9  # exact: never worse than any grid point
    assert r.s <= c.max() + 1e-12  # the free FGW never makes it worse than staying
    if r.positions_m is not None:  # attained by the positions it returns, separations kept
        X = r.positions_m[0]
        assert np.minimum(c, np.linalg.norm(P - X, axis=1) / a).max() == pytest.approx(
            r.s, rel=1e-6
        )
        assert np.linalg.norm(P - X, axis=1).min() >= 1.0 - 1e-6
        assert np.linalg.norm(F[0] - X) >= 1.0 - 1e-6


def test_replay_applies_the_same_rule_with_two_fgws():
    demands = [{2: x / 3.0, **OTHER_MBPS} for x in calm_trace(80)]
    calm = replay_moves(cfg_for(), FAPS, demands, (0.0, 0.0, 10.0))
    today = replay_moves(cfg_for("optimal", 0.0), FAPS, demands, (0.0, 0.0, 10.0))
    assert all(n <= 1 for n in calm["moves_per_fgw"].values()), calm
    assert today["moves"] > 3, today  # the same trace shuttles an FGW under today's rule


# ---- detours ----


def sampled_min_distances(X0, X1, ways, order, P, samples=200):
    cur, fap_min, fgw_min = np.array(X0, float), math.inf, math.inf
    for k in order:
        pts = [cur[k], *[np.array(w) for w in ways.get(k, [])], np.array(X1[k])]
        for a_, b_ in itertools.pairwise(pts):
            for t in np.linspace(0, 1, samples):
                x = cur.copy()
                x[k] = a_ + t * (b_ - a_)
                fap_min = min(fap_min, float(np.linalg.norm(P[:, None] - x[None], axis=2).min()))
                fgw_min = min(fgw_min, float(np.linalg.norm(x[0] - x[1])))
        cur[k] = X1[k]
    return fap_min, fgw_min


def test_a_fap_in_the_way_is_flown_round_with_the_power_of_the_legs():
    P = np.array([[-10.0, 0, 10], [0.0, 0, 10], [12.0, 0, 10]])
    a = np.ones(3)
    X0 = np.array([[-20.0, 0, 10], [20.0, 0, 10]])
    X1 = np.array([[5.0, 0, 10], [20.0, 0, 10]])  # FGW 0 would fly through FAPs 0 and 1
    assert not transition_for(X0, X1, P, a, 1.0).separation_ok
    det = detour_transition(X0, X1, P, a, 1.0, VENUE["min"], VENUE["max"])
    assert det is not None and det.separation_ok and 0 in det.waypoints
    fap_min, fgw_min = sampled_min_distances(X0, X1, det.waypoints, [0], P)
    assert fap_min >= 1.0 - 1e-6 and fgw_min >= 1.0 - 1e-6
    # the level held covers every sampled instant of the legs
    cur, worst = X0.copy(), 0.0
    pts = [X0[0], *map(np.array, det.waypoints[0]), X1[0]]
    for a_, b_ in itertools.pairwise(pts):
        for t in np.linspace(0, 1, 301):
            cur[0] = a_ + t * (b_ - a_)
            worst = max(worst, served_level_s(cur, P, a))
    assert worst <= det.level_s + 1e-9 and worst >= det.level_s - 0.1


def test_the_other_fgw_is_an_obstacle_during_each_phase():
    P = np.array([[0.0, 20, 10]])
    a = np.ones(1)
    X0 = np.array([[-10.0, 0, 10], [0.0, 0, 10]])  # FGW 1 holds in the middle of FGW 0's way
    X1 = np.array([[10.0, 0, 10], [0.0, 0, 10]])
    assert not transition_for(X0, X1, P, a, 1.0).separation_ok
    det = detour_transition(X0, X1, P, a, 1.0, VENUE["min"], VENUE["max"])
    assert det is not None
    _, fgw_min = sampled_min_distances(X0, X1, det.waypoints, [0], P)
    assert fgw_min >= 1.0 - 1e-6
    # no room at all (a venue one metre wide around the line): no detour, the FGWs stay
    assert detour_transition(X0, X1, P, a, 1.0, [-20, -0.1, 9.9], [20, 0.1, 10.1]) is None


# ---- end to end against the sim (two FGWs, real MAVLink 2 over loopback UDP) ----


def sim_cfg(rule: str, ratio: float) -> ServiceConfig:
    return cfg_for(rule, ratio, period_s=0.5)


def recording_cfg(rule: str, ratio: float, rec: Path) -> ServiceConfig:
    """``sim_cfg`` with the decision log and the tlog written under ``rec``."""
    return ServiceConfig.model_validate(
        {
            **sim_cfg(rule, ratio).model_dump(),
            "log": {
                "decision_log": str(rec / "decisions.jsonl"),
                "tlog_dir": str(rec / "tlogs"),
                "tlog_min_free_mb": 0,
            },
        }
    )


def sim_specs(demand_2) -> list:
    from sim.demand import Constant
    from sim.vehicle import VehicleSpec

    return [
        VehicleSpec(1, role="fgw", start_enu_m=(-30.0, 0.0, 12.0)),
        VehicleSpec(8, role="fgw", start_enu_m=(30.0, 0.0, 12.0)),
    ] + [
        VehicleSpec(s, start_enu_m=p, demand=demand_2 if s == 2 else Constant(OTHER_MBPS[s]))
        for s, p in FAPS.items()
    ]


async def _dithering_moves(
    rule: str, ratio: float, rec: Path | None = None
) -> tuple[dict[int, int], list]:
    """FAP 2's demand dithers across the MCS threshold every 2 simulated seconds for 16 s: how
    many times each FGW was sent somewhere new after its first target (all FAPs planned).
    ``rec``: the run's decision log and tlog are written there (``recording_cfg``)."""
    from aio import until
    from test_service import daemon_and_sim

    from sim.demand import Piecewise

    dither = Piecewise([(2.0 * i, 18.0 if i % 2 else 21.0) for i in range(9)])
    cfg = sim_cfg(rule, ratio) if rec is None else recording_cfg(rule, ratio, rec)
    sent: list[dict[int, tuple]] = []
    # speed 2: PX4 takes OFFBOARD only after 1 s of setpoints at > 2 Hz in simulated time (the
    # stream is 10 Hz real): a refusal would leave the transition waiting for its arrival timeout
    async with daemon_and_sim(sim_specs(dither), cfg, speed=2.0) as (d, sim):

        def on_phase(name: str, p) -> None:
            if name == "moving" and len(p.faps) == len(FAPS):
                sent.append(dict(d.multi.targets_enu))

        d.dispatcher.on_phase = on_phase
        assert await until(lambda: sim.clock.now() > 17.0, 30.0)
    moves = dict.fromkeys(GWS, 0)
    for a_, b_ in itertools.pairwise(sent):
        for s in GWS:
            moves[s] += math.dist(a_[s], b_[s]) > 1e-3
    return moves, sent


@pytest.fixture(scope="module")
def dithering_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The dithering demand flown under the calm rule and under today's rule side by side (each
    its own daemon and sim on its own ports: the same 17 simulated seconds each, in the wall time
    of one), no MCS hysteresis (mcs_down_ratio 0): the move rule alone keeps the FGWs where they
    are. The calm run records its decision log and tlog (``recording_cfg``). The dithering test
    reads both runs' moves, the replay test replays the calm run's recording; neither changes a
    run. A run that failed is its exception, raised by the test that reads it."""
    import asyncio

    from aio import run

    rec = tmp_path_factory.mktemp("calm-run")

    async def both() -> list:
        return await asyncio.gather(
            _dithering_moves("calm", 0.0, rec),
            _dithering_moves("optimal", 0.0),
            return_exceptions=True,
        )

    calm, today = run(both(), 120)
    return {"calm": calm, "optimal": today, "rec": rec}


def _run_of(runs: dict[str, Any], rule: str) -> Any:
    out = runs[rule]
    if isinstance(out, BaseException):
        raise out
    return out


def test_daemon_two_fgws_dithering_demand_moves_each_fgw_at_most_once(dithering_runs):
    calm, t1 = _run_of(dithering_runs, "calm")
    assert all(n <= 1 for n in calm.values()), (calm, t1)
    today, t2 = _run_of(dithering_runs, "optimal")
    assert sum(today.values()) > 1, (today, t2)  # today's rule shuttles: the check can fail


def _detour_run(tmp_path, mutant: bool):
    """FGW 1 starts behind FAP 2 on the straight line to its target. ``mutant``: a dispatcher
    that flies a blocked transition straight. Returns (arrived, (FGW 1's position, the targets),
    the decisions, the closest FGW-FAP and FGW-FGW distances over every sim step, the
    separation)."""
    from aio import run, until
    from helpers import ORIGIN
    from test_service import real_time_offboard_loss

    from fgwp_mav.service.decision_log import read_decisions
    from fgwp_mav.service.harness import daemon_against_sim
    from sim.demand import Constant
    from sim.fleet import SimFleet
    from sim.vehicle import VehicleSpec

    log_path = tmp_path / "decisions.jsonl"
    cfg = cfg_for(period_s=0.5)
    cfg = cfg.model_copy(update={"log": cfg.log.model_copy(update={"decision_log": str(log_path)})})
    demands = {2: 18.0, **OTHER_MBPS}
    p = plan(cfg, snap(demands))
    t1 = min(p.fgw_targets_enu_m, key=lambda t: t[0])  # the west target
    p2 = np.array(FAPS[2])
    u = (p2 - np.array(t1)) / np.linalg.norm(p2 - np.array(t1))
    start = tuple(float(x) for x in p2 + 6.0 * u)  # FAP 2 right between FGW 1 and its target
    specs = [
        VehicleSpec(1, role="fgw", start_enu_m=start),
        VehicleSpec(8, role="fgw", start_enu_m=(30.0, 0.0, 12.0)),
    ] + [VehicleSpec(s, start_enu_m=q, demand=Constant(demands[s])) for s, q in FAPS.items()]
    d_m = cfg.planner.min_separation_m
    worst = {"fap": math.inf, "fgw": math.inf, "steps": 0}

    def make_sim(gcs: tuple[str, int]) -> SimFleet:
        # speed 2: PX4 takes OFFBOARD after 1 s of setpoints at > 2 Hz in *simulated* time
        sim = SimFleet(specs, gcs=[gcs], origin=ORIGIN, speed=2.0)
        real_time_offboard_loss(sim, 2.0)
        fgw = [int(np.nonzero(sim.sysids == s)[0][0]) for s in GWS]
        fap = [int(np.nonzero(sim.sysids == s)[0][0]) for s in FAPS]

        def watch(_t: float) -> None:  # every physics step, from the first
            X, P = sim.state.pos[fgw], sim.state.pos[fap]
            worst["fap"] = min(
                worst["fap"], float(np.linalg.norm(X[:, None] - P[None], axis=2).min())
            )
            worst["fgw"] = min(worst["fgw"], float(np.linalg.norm(X[0] - X[1])))
            worst["steps"] += 1

        after_each_step(sim, watch)
        return sim

    async def main():
        async with daemon_against_sim(cfg, make_sim) as (d, sim, _):
            if mutant:  # "detours": the straight flight, its separation claimed kept
                d.multi._detour = lambda X0, X1, fap_m, a: replace(
                    transition_for(X0, X1, fap_m, a, d_m), separation_ok=True
                )

            def there() -> bool:
                out = d.state.last_outcome
                return (
                    out is not None
                    and bool(out.arrived)
                    and len(d.multi.targets_enu) == 2
                    and all(
                        float(np.linalg.norm(sim.by_id[s].position_enu - np.array(t))) <= 0.5
                        for s, t in d.multi.targets_enu.items()
                    )
                    and math.dist(d.multi.targets_enu[1], t1) < 0.5
                )

            ok = await until(there, 60.0)
            return ok, sim.by_id[1].position_enu, dict(d.multi.targets_enu)

    ok, at, targets = run(main(), 120)
    return ok, (at, targets), list(read_decisions(log_path)), worst, d_m


def test_daemon_two_fgws_fly_round_a_fap_in_the_way_keeping_the_separation_at_every_step(tmp_path):
    """Every order of the straight flights is blocked (FAP 2 between FGW 1 and its target): FGW 1
    flies round a waypoint; at every sim step no FGW comes within the minimum separation of a FAP
    or of the other FGW, and both reach their targets."""
    ok, at, entries, worst, d_m = _detour_run(tmp_path, False)
    moves = [e for e in entries if (e.get("transition") or {}).get("order")]
    assert ok, (at, [(e.get("action"), e.get("detail")) for e in entries[-5:]])
    detours = [e for e in moves if "1" in e["transition"].get("waypoints_enu_m", {})]
    assert detours, [(e.get("action"), e.get("detail"), e["transition"]) for e in moves]
    assert detours[0]["arrived"], detours[0]
    w = detours[0]["transition"]["waypoints_enu_m"]["1"][0]
    assert math.dist(w, FAPS[2]) >= d_m  # the waypoint itself keeps the separation
    assert worst["steps"] > 50, worst
    assert worst["fap"] >= d_m - 1e-6 and worst["fgw"] >= d_m - 1e-6, worst


def test_the_mutant_that_flies_a_blocked_path_straight_fails_the_step_check(tmp_path):
    ok, _, _, worst, d_m = _detour_run(tmp_path, True)
    assert worst["fap"] < d_m, worst  # it flew through FAP 2's separation: the check can fail


def test_replay_of_a_two_fgw_run_reproduces_its_calm_decisions(dithering_runs):
    """A recorded two-FGW run with a dithering demand (the calm run of ``dithering_runs``),
    replayed (``replay.replay``) at the decision log's instants: every plan as recorded (power and
    FGW target, after the calm rule), and at least one of them held by calm flight."""
    from fgwp_mav.service.replay import read_recorded_decisions, replay

    _run_of(dithering_runs, "calm")  # the recorded run itself ended well
    rec = dithering_runs["rec"]
    cfg = recording_cfg("calm", 0.0, rec)  # no MCS hysteresis: the move rule holds
    tdir, log = rec / "tlogs", rec / "decisions.jsonl"
    [tlog] = tdir.glob("*.tlog")
    recorded = read_recorded_decisions(log)
    assert len(recorded) >= 10
    res = replay(cfg, [tlog], recorded)
    assert res.compared == len(recorded)
    bad = [(p.reason, p.comparison.differences) for p in res.plans if not p.comparison.matches]
    if bad:  # what the recorded run's dispatches did (a refused or unconfirmed mode leaves the
        # daemon's targets where the FGWs held, which the replay's model of them does not know)
        import json

        entries = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        dispatches = [
            (e.get("t"), e.get("action"), e.get("mode"), e.get("modes"), e.get("arrived"))
            for e in entries
            if e.get("action") not in (None, "unchanged")
        ]
        raise AssertionError((bad[:3], dispatches[:12]))
    held = [p for p in res.plans if any(n.startswith("calm flight") for n in p.plan.notes)]
    assert held, [p.plan.notes for p in res.plans]
    # every FGW's frames reach the replayed registry, not only the first FGW's (a replay that
    # allowed only `gateway` dropped FGW 8 as an unknown system)
    heard = [sorted(p.snapshot) for p in res.plans if p.snapshot]  # the first may precede any frame
    assert heard and all({1, 8} <= set(h) for h in heard), heard
    assert not res.link_counters.get("unknown_system"), res.link_counters


def test_a_parked_fgw_at_the_separation_from_a_fap_does_not_refuse_the_others_detour():
    """The K-center often parks an FGW exactly ``d`` from a FAP. Only the moving FGW's own legs
    are held to the separation plus the arrival clearance, so FGW 0 still goes round the FAP on
    its way while FGW 1 holds at ``d`` from another FAP."""
    d = 1.0
    P = np.array([[0.0, 0.0, 10.0], [0.0, 20.0, 10.0]])  # one FAP on FGW 0's way, one by FGW 1
    a = np.ones(2)
    X0 = np.array([[-10.0, 0, 10], [0.0, 20.0 - d, 10]])
    X1 = np.array([[10.0, 0, 10], [0.0, 20.0 - d, 10]])
    det = detour_transition(X0, X1, P, a, d, VENUE["min"], VENUE["max"], clearance_m=0.5)
    assert det is not None and det.waypoints, det
    fap_min, fgw_min = sampled_min_distances(X0, X1, det.waypoints, [0], P[:1])
    assert fap_min >= d + 0.5 - 1e-6 and fgw_min >= d + 0.5 - 1e-6


def test_an_fgw_starting_within_the_arrival_tolerance_of_the_separation_can_still_detour():
    """Only a leg that starts at a waypoint needs the arrival tolerance on top of the
    separation (the FGW turns for the next leg anywhere that close to the waypoint); the first
    leg starts where the FGW really is, so it keeps ``d``. FGW 0 starts 2.15 m from FAP 0
    (``d`` 2 m, tolerance 0.3 m) with FAP 1 on its straight way: it goes round, its first leg
    keeps 2 m, its leg from the waypoint 2 m from anywhere within 0.3 m of the waypoint
    (``leg_from_clearance_m``). Held to 2.3 m from its start, it could never leave."""
    d, tol = 2.0, 0.3
    P = np.array([[-2.15, 0.0, 10.0], [5.0, 0.0, 10.0]])  # behind the start, and in the way
    a = np.ones(2)
    X0 = np.array([[0.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    X1 = np.array([[10.0, 0.0, 10.0], [0.0, 25.0, 10.0]])
    assert not transition_for(X0, X1, P, a, d).separation_ok
    det = detour_transition(X0, X1, P, a, d, VENUE["min"], VENUE["max"], clearance_m=tol)
    assert det is not None and det.separation_ok and list(det.waypoints) == [0], det
    (w,) = det.waypoints[0]
    obstacles = np.vstack([P, X0[1:]])
    assert leg_clearance_m(X0[0], w, obstacles).min() >= d * (1 - 1e-9)
    assert leg_from_clearance_m(w, X1[0], obstacles, tol).min() >= d * (1 - 1e-7)
    fap_min, fgw_min = sampled_min_distances(X0, X1, det.waypoints, [0], P)
    assert fap_min >= d * (1 - 1e-9) and fgw_min >= d + tol
