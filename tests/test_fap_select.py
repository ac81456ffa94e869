"""FAP selection over the snapshot's columns (fgwp_mav.service.fap_select) gives exactly what the
rules give one FAP after the other: the same PlannedFaps in the same order, the same reasons in
the same order, on random snapshots that sit on every gate's edge."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgwp_mav.benchmarks.service import scale_snapshot
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.fap_select import select_faps_columns, select_faps_one_by_one
from fgwp_mav.service.planner import JUMP_SLACK_M, Fix, PlannedFap, plan, select_faps
from fleet.registry import Flavour, VehicleSnapshot

LO, HI = (-10.0, -10.0, 5.0), (10.0, 10.0, 25.0)
FAR_M, SPEED, STALE_S, DEMAND_MAX_S = 30.0, 15.0, 3.0, 20.0


def cfg_for(stale_demand: str, ids: list[int]) -> ServiceConfig:
    return ServiceConfig.model_validate(
        {
            "venue": {"min": list(LO), "max": list(HI)},
            "fleet": {"access_points": ids, "position_stale_s": STALE_S},
            "planner": {
                "max_distance_from_venue_m": FAR_M,
                "max_speed_m_s": SPEED,
                "stale_demand": stale_demand,
                "stale_demand_max_s": DEMAND_MAX_S,
            },
            "log": {"decision_log": None},
        }
    )


def mostly(good, edge):
    """``good`` three times in four, else ``edge``: most FAPs reach every gate, many sit on one."""
    return st.integers(0, 3).flatmap(lambda k: good if k else edge)


inside = st.tuples(*(st.floats(a, b) for a, b in zip(LO, HI, strict=True)))
# coordinates on and around the venue, at the distance gate's edge, and not finite
edge_coord = st.one_of(
    st.floats(-60, 60),
    st.sampled_from([LO[0], HI[0], LO[2], HI[2], HI[0] + FAR_M, LO[0] - FAR_M, HI[2] + FAR_M]),
    st.sampled_from([HI[2] + FAR_M + 1e-12, LO[0] - FAR_M * (1 + 1e-16), HI[0] + FAR_M - 1e-12]),
    st.sampled_from([500.0, -500.0, 1e300]),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)
position = mostly(inside, st.none() | st.tuples(edge_coord, edge_coord, edge_coord))
edge_age = st.sampled_from([None, 0.0, STALE_S, STALE_S + 1e-9, math.nan, DEMAND_MAX_S, 40.0])
age = mostly(st.floats(0, STALE_S * 0.9), edge_age | st.floats(0, 40))
demand_age = mostly(st.floats(0.1, DEMAND_MAX_S), edge_age | st.just(DEMAND_MAX_S + 1e-9))
flag = st.sampled_from([True, False, None])


@st.composite
def vehicle(draw, sid: int) -> VehicleSnapshot | None:
    if draw(st.integers(0, 15)) == 0:
        return None  # never heard
    common = draw(st.integers(0, 3)) > 0  # mostly plannable, so the gates are reached
    return VehicleSnapshot(
        sid,
        Flavour.PX4,
        "OFFBOARD",
        True if common else draw(flag),
        True if common else draw(flag),
        draw(position),
        draw(age),
        draw(st.none() | position),
        draw(age),
        draw(mostly(st.floats(0, 100), st.none() | st.just(0))),
        draw(demand_age),
        draw(st.booleans()),
        landed=False if common else draw(flag),
    )


@st.composite
def fix_for(draw, v: VehicleSnapshot | None) -> Fix | None:
    if v is None or v.position_enu_m is None or draw(st.integers(0, 4)) == 0:
        return None
    at = draw(st.floats(0, 10) | st.just(math.nan))
    if draw(st.booleans()):  # a jump right at its limit: max_speed x dt + slack, from the fix
        dt = max(100.0 - (v.position_age_s or 0.0) - at, 0.0)
        limit = SPEED * dt + JUMP_SLACK_M
        x, y, z = v.position_enu_m
        return Fix(
            (x - draw(st.sampled_from([limit, limit * (1 - 1e-15), limit + 1e-9])), y, z), at
        )
    near = st.tuples(*(st.floats(-5, 5).map(lambda d, c=c: c + d) for c in v.position_enu_m))
    return Fix(draw(mostly(near, st.tuples(edge_coord, edge_coord, edge_coord))), at)


@st.composite
def snapshots(draw):
    n = draw(st.integers(0, 12))
    ids = list(range(2, 2 + n))
    snap = {s: v for s in ids if (v := draw(vehicle(s))) is not None}
    now = draw(st.none() | st.just(100.0))
    fixes = {s: f for s in ids if (f := draw(fix_for(snap.get(s)))) is not None}
    return draw(st.sampled_from(["last", "exclude"])), ids, snap, fixes, now


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(snapshots())
def test_columns_select_exactly_what_the_rules_select_one_by_one(case):
    stale_demand, ids, snap, fixes, now = case
    cfg = cfg_for(stale_demand, ids)
    try:
        want = select_faps_one_by_one(cfg, snap, fixes, now)
    except Exception as e:  # a value the rules themselves cannot format: the same error
        try:
            select_faps_columns(cfg, snap, fixes, now)
        except Exception as e2:
            assert type(e2) is type(e)
            return
        raise AssertionError(f"the rules raised {e!r}, the columns did not") from None
    got = select_faps_columns(cfg, snap, fixes, now)
    assert repr(got[0]) == repr(want[0])  # NaN positions compare unequal; their repr does not
    assert list(got[1].items()) == list(want[1].items())
    assert all(type(f) is PlannedFap for f in got[0])


def test_columns_at_scale_and_planned_values_are_plain_planned_faps():
    cfg, snap = scale_snapshot(1000)
    fixes = {s: Fix(tuple(x + 0.5 for x in v.position_enu_m), 99.0) for s, v in snap.items()}
    snap[5] = VehicleSnapshot(5, Flavour.PX4, "OFFBOARD", True, True, (1e4, 0.0, 10.0), 0.1,
                              None, None, 1.0, 0.1, False, landed=False)  # fmt: skip
    for fx, now in ((None, None), (fixes, 100.0)):
        got, want = select_faps(cfg, snap, fx, now), select_faps_one_by_one(cfg, snap, fx, now)
        assert got == want and len(got[0]) == 999
        assert got[1][5].startswith("implausible position: ")
    f = got[0][0]
    twin = PlannedFap(f.system_id, f.position_enu_m, f.from_target, f.demand_mbps,
                      f.demand_age_s, f.stale_demand)  # fmt: skip
    assert f == twin and hash(f) == hash(twin) and repr(f) == repr(twin)
    p = plan(cfg, snap)
    assert p.status == "optimal" and len(p.faps) == 999 and 5 in p.excluded


def _v(pos=(0.0, 0.0, 10.0), age=0.1, target=None, target_age=None, demand_age=0.1, stale=False):
    return VehicleSnapshot(2, Flavour.PX4, "OFFBOARD", True, True, pos, age, target, target_age,
                           5.0, demand_age, stale, landed=False)  # fmt: skip


EDGE_X = HI[0] + FAR_M  # a FAP this far east of the venue is exactly at the distance gate
EDGES = {
    "at the distance gate": (_v(pos=(EDGE_X, 0.0, 10.0)), None),
    "just past the distance gate": (_v(pos=(EDGE_X + 1e-12, 0.0, 10.0)), None),
    "position exactly stale_s old": (_v(age=STALE_S), None),
    "position just older": (_v(age=STALE_S + 1e-12), None),
    "far target exactly stale_s old": (_v(target=(500.0, 0, 10.0), target_age=STALE_S), None),
    "far target just older (not used)": (_v(target=(500.0, 0, 10.0), target_age=3.000001), None),
    "target at the distance gate": (_v(target=(EDGE_X, 0.0, 10.0), target_age=0.1), None),
    "target just past it": (_v(target=(EDGE_X + 1e-12, 0.0, 10.0), target_age=0.1), None),
    "stale demand, age 0": (_v(demand_age=0.0, stale=True), None),
    "stale demand, at its max age": (_v(demand_age=DEMAND_MAX_S, stale=True), None),
    "stale demand, just older": (_v(demand_age=DEMAND_MAX_S + 1e-9, stale=True), None),
    "jump at its limit": (_v(), Fix((-SPEED * 1.0 - JUMP_SLACK_M, 0.0, 10.0), 98.9)),
    "jump just past it": (_v(), Fix((-SPEED * 1.0 - JUMP_SLACK_M - 1e-9, 0.0, 10.0), 98.9)),
    "jump with no time between": (_v(), Fix((-JUMP_SLACK_M, 0.0, 10.0), 200.0)),
    "a NaN coordinate": (_v(pos=(math.nan, 0.0, 10.0)), None),
    "a NaN age": (_v(age=math.nan), None),
}


def test_every_gate_edge_is_decided_as_the_rule_decides_it():
    for stale_demand in ("last", "exclude"):
        cfg = cfg_for(stale_demand, [2])
        for name, (v, fix) in EDGES.items():
            fixes = {2: fix} if fix else None
            got = select_faps_columns(cfg, {2: v}, fixes, 100.0)
            want = select_faps_one_by_one(cfg, {2: v}, fixes, 100.0)
            assert repr(got) == repr(want), (stale_demand, name, got, want)


def test_bench_service_measures_the_chain_and_the_baseline_side_by_side():
    from fgwp_mav.benchmarks.service import ServiceBench, markdown, plan_at_scale, scale_targets

    assert len(set(scale_targets(1000))) == 1001
    assert all(0 < s <= 255 and 0 < c <= 255 for s, c in scale_targets(1000))
    res = ServiceBench()
    plan_at_scale(res, sizes=(100,), repeats=3)
    (x,) = res.scale
    assert not res.notes and x.status == "optimal" and x.repeats == 3
    for v in (x.select_ms, x.scenario_ms, x.solve_ms, x.baseline_select_ms, x.socket_ms):
        assert v > 0
    assert 0 < x.plan_to_wire_cpu_ms and 0 < x.baseline_plan_to_wire_cpu_ms
    assert 0 < x.framing_ms and 0 < x.baseline_framing_ms and 0 < x.setpoint_ms < x.framing_ms
    assert 0 < x.packer_ms < x.encoder_ms  # one template re-addressed, against the encoder
    assert "baseline plan-to-wire" in markdown(res)
