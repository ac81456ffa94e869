"""The operator-override safety core: the pure latch and classifier, the last-line setpoint rule,
the follow power; end to end over UDP against the simulated fleet (a pilot takes the FGW over
mid-transition, a second ground station hands it back), with a mutated service that must fail."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aio import run, until
from helpers import prom
from pymavlink.dialects.v20 import common as mavlink2
from test_service import ORIGIN, converged, real_time_offboard_loss, service_cfg

from fgwp_mav.service import safety
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.daemon import Daemon
from fgwp_mav.service.metrics import metrics_text
from fgwp_mav.service.safety import (
    ModeClass,
    ModeObservation,
    OverrideLatch,
    classify_mode,
    classify_mode_change,
    follow_power_dbm,
    observation,
    setpoint_violation,
)
from fgwp_mav.service.view import status_table
from fleet import Fleet, FleetConfig, LinkConfig, parse_endpoint
from fleet.codec import new_codec
from fleet.modes import Flavour, px4_custom_mode
from sim.demand import Constant
from sim.faults import FaultEvent
from sim.fleet import SimFleet
from sim.motion import MotionLimits
from sim.radio import link_states
from sim.vehicle import VehicleSpec


def view_text(d) -> str:
    """The terminal view of ``d`` as plain text."""
    import io

    from rich.console import Console

    c = Console(width=160, record=True, file=io.StringIO())
    c.print(status_table(d))
    return c.export_text()


ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
PX4 = {
    "OFFBOARD": px4_custom_mode(6),
    "POSCTL": px4_custom_mode(3),
    "AUTO.LOITER": px4_custom_mode(4, 3),
    "AUTO.RTL": px4_custom_mode(4, 5),
    "AUTO.LAND": px4_custom_mode(4, 6),
    "AUTO.TAKEOFF": px4_custom_mode(4, 2),
}
ARDU = {
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "BRAKE": 17,
    "SMART_RTL": 21,
    "AUTO_RTL": 27,
    "ALT_HOLD": 2,
}


def px4(mode: str, t: float = 0.0, armed: bool = True) -> ModeObservation:
    base = ARMED if armed else mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return observation(Flavour.PX4, base, PX4[mode], t)


def ardu(mode: str, t: float = 0.0, armed: bool = True) -> ModeObservation:
    base = ARMED if armed else mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return observation(Flavour.ARDUPILOT, base, ARDU[mode], t)


# --- pure -----------------------------------------------------------------------------------------


def test_classify_modes_of_both_flavours():
    assert classify_mode(Flavour.PX4, ARMED, PX4["OFFBOARD"]) == ("OFFBOARD", ModeClass.OFFBOARD)
    assert classify_mode(Flavour.PX4, ARMED, PX4["AUTO.LOITER"])[1] is ModeClass.HOLD
    for m in ("AUTO.RTL", "AUTO.LAND"):
        assert classify_mode(Flavour.PX4, ARMED, PX4[m])[1] is ModeClass.RETURN_OR_LAND
    assert classify_mode(Flavour.PX4, ARMED, PX4["POSCTL"])[1] is ModeClass.OTHER
    assert classify_mode(Flavour.ARDUPILOT, ARMED, 4)[1] is ModeClass.OFFBOARD
    for m in ("RTL", "LAND", "SMART_RTL", "AUTO_RTL", "BRAKE"):
        assert classify_mode(Flavour.ARDUPILOT, ARMED, ARDU[m])[1] is ModeClass.RETURN_OR_LAND, m
    assert classify_mode(Flavour.ARDUPILOT, ARMED, ARDU["ALT_HOLD"])[1] is ModeClass.OTHER


def test_classify_mode_change_rules():
    # leaving offboard: an override unless it is the hold the service itself commanded
    assert classify_mode_change(px4("OFFBOARD"), px4("POSCTL"), "offboard")
    assert classify_mode_change(
        px4("OFFBOARD"), px4("AUTO.LOITER"), "offboard"
    )  # PX4's own failsafe
    assert classify_mode_change(px4("OFFBOARD"), px4("AUTO.LOITER"), "hold") is None
    assert classify_mode_change(ardu("GUIDED"), ardu("LOITER"), "hold") is None
    assert classify_mode_change(ardu("GUIDED"), ardu("LOITER"), "offboard")
    # landing, return, failsafe: always (even from the service's hold), disarm: always
    assert classify_mode_change(px4("AUTO.LOITER"), px4("AUTO.RTL"), "hold")
    assert classify_mode_change(ardu("LOITER"), ardu("SMART_RTL"), "hold")
    assert classify_mode_change(px4("OFFBOARD"), px4("OFFBOARD", armed=False), "offboard")
    # a pilot's mode from hold, before the service took offboard control
    assert classify_mode_change(px4("AUTO.LOITER"), px4("POSCTL"), None)
    # what the service does itself
    assert classify_mode_change(px4("AUTO.LOITER"), px4("OFFBOARD"), "offboard") is None
    assert classify_mode_change(px4("OFFBOARD"), px4("OFFBOARD"), "offboard") is None
    assert classify_mode_change(px4("AUTO.TAKEOFF"), px4("AUTO.LOITER"), None) is None
    # the first heartbeat: an armed FGW in a pilot's or a return mode is someone else's
    assert classify_mode_change(None, px4("POSCTL"), None)
    assert classify_mode_change(None, ardu("RTL"), None)
    assert classify_mode_change(None, px4("POSCTL"), None, first_sight_counts=False) is None
    assert classify_mode_change(None, px4("AUTO.LOITER"), None) is None
    assert classify_mode_change(None, px4("POSCTL", armed=False), None) is None  # on the ground


def test_latch_refuses_commands_and_hands_back_only_after_a_fresh_position():
    latch = OverrideLatch(resume="mode")
    assert latch.command("offboard")
    assert latch.observe_mode(px4("AUTO.LOITER", 1.0)) is None
    assert latch.observe_mode(px4("OFFBOARD", 2.0)) is None
    assert latch.observe_mode(px4("POSCTL", 3.0)) == "latched"
    assert latch.latched and latch.pilot_mode == "POSCTL" and "POSCTL" in latch.reason
    assert not latch.command("offboard") and not latch.command("hold")  # nothing of any kind
    assert latch.observe_position(3.5) is None  # no hand-back yet
    latch.observe_mode(px4("OFFBOARD", 4.0))
    assert latch.observe_position(4.0) is None  # not newer than the heartbeat that showed it
    latch.observe_mode(px4("OFFBOARD", 5.0))  # later heartbeats keep the first sighting
    assert latch.observe_position(4.2) == "resumed" and not latch.latched
    assert latch.observe_mode(px4("AUTO.LAND", 6.0)) == "latched" and latch.times == 2
    # the pilot switches to offboard and away again before a position: no hand-back
    latch.observe_mode(px4("OFFBOARD", 7.0))
    latch.observe_mode(px4("POSCTL", 7.5))
    assert latch.observe_position(8.0) is None and latch.latched
    never = OverrideLatch(resume="never")
    never.command("offboard")
    never.observe_mode(px4("OFFBOARD", 1.0))
    never.observe_mode(px4("POSCTL", 2.0))
    never.observe_mode(px4("OFFBOARD", 3.0))
    assert never.observe_position(4.0) is None and never.latched  # "never": until a restart


def test_an_accepted_offboard_command_a_pilot_undid_before_any_heartbeat_showed_it():
    """ArduPilot at 1 Hz heartbeats: GUIDED accepted, the pilot switches to LOITER before the next
    heartbeat; the service never saw GUIDED, yet must not send GUIDED again."""
    latch = OverrideLatch()
    latch.observe_mode(ardu("LOITER", 0.0))
    assert latch.command("offboard")
    latch.offboard_accepted(1.0)
    assert latch.offboard_pending
    assert latch.observe_mode(ardu("LOITER", 1.3)) is None  # may predate the switch (link jitter)
    assert latch.observe_mode(ardu("LOITER", 2.2)) == "latched" and "LOITER" in latch.reason
    ok = OverrideLatch()
    ok.observe_mode(ardu("LOITER", 0.0))
    ok.command("offboard")
    ok.offboard_accepted(1.0)
    assert ok.observe_mode(ardu("GUIDED", 1.5)) is None and not ok.offboard_pending
    assert ok.observe_mode(ardu("GUIDED", 2.5)) is None and not ok.latched


def test_setpoint_violation_venue_and_separation():
    lo, hi = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)
    faps = [(0.0, 0.0, 10.0)]
    assert setpoint_violation((3.0, 0.0, 10.0), faps, lo, hi, 1.0) is None
    assert (
        setpoint_violation((1.0, 0.0, 10.0), faps, lo, hi, 1.0) is None
    )  # on the sphere: what the solver does
    assert "separation" in setpoint_violation((0.5, 0.0, 10.0), faps, lo, hi, 1.0)
    assert "venue" in setpoint_violation((8.0, 0.0, 10.0), faps, lo, hi, 1.0)
    assert "venue" in setpoint_violation((0.0, 0.0, 4.0), faps, lo, hi, 1.0)
    assert "venue" in setpoint_violation((math.nan, 0.0, 10.0), faps, lo, hi, 1.0)


def test_follow_power_covers_the_position_and_the_lookahead():
    cfg = ServiceConfig()
    faps = [((-6.0, 0.0, 10.0), 100.0), ((6.0, 0.0, 10.0), 100.0), ((0.0, 6.0, 10.0), 100.0)]
    here = (-6.0, -6.0, 14.0)
    p0 = follow_power_dbm(here, faps, cfg, 0.0)
    p_look = follow_power_dbm(here, faps, cfg, 2.5)
    assert p_look > p0 > follow_power_dbm((0.0, 0.0, 10.0), faps, cfg, 0.0)
    # the sim's radio model: every FAP served at p0 from here, and from anywhere within 2.5 m at
    # p_look
    ids, pos, dem = [2, 3, 4], np.array([f[0] for f in faps]), np.array([f[1] * 1e6 for f in faps])
    assert all(ls.served for ls in link_states(np.array(here), p0, ids, pos, np.full(3, p0), dem))
    rng = np.random.default_rng(1)
    for _ in range(200):
        u = rng.normal(size=3)
        q = np.array(here) + 2.5 * u / np.linalg.norm(u)
        assert all(ls.served for ls in link_states(q, p_look, ids, pos, np.full(3, p_look), dem))
    assert follow_power_dbm(None, faps, cfg, 0.0) == cfg.radio.p_max_dbm  # when in doubt: p_max
    assert (
        follow_power_dbm(here, [((0.0, 0.0, 10.0), 5000.0)], cfg, 0.0) == cfg.radio.p_max_dbm
    )  # over capacity


# --- end to end -----------------------------------------------------------------------------------


def send_set_mode(address: tuple[str, int], mode: str, system_id: int = 200) -> None:
    """A second ground station (its own socket and system id) commands a mode."""
    mav = new_codec(system_id, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
    p2, p3 = {"OFFBOARD": (6, 0), "POSCTL": (3, 0), "GUIDED": (4, 0), "LOITER": (5, 0)}[mode]
    msg = mav.command_long_encode(
        1,
        1,
        mavlink2.MAV_CMD_DO_SET_MODE,
        0,
        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        p2,
        p3,
        0,
        0,
        0,
        0,
    )
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(msg.pack(mav), address)


FAPS = [((-6.0, 0.0, 10.0), 100.0), ((6.0, 0.0, 10.0), 100.0), ((0.0, 6.0, 10.0), 100.0)]
PILOT_WAYPOINT = (-7.0, -7.0, 22.0)  # 12 dBm needed there, 9-10 where the pilot takes over


async def pilot_takeover_scenario(
    flavour: str, *, hand_back: bool = True, follow_s: float = 30.0
) -> dict[str, Any]:
    """The daemon flies the FGW; mid-transition a pilot switches it to their mode and flies it to
    PILOT_WAYPOINT; for ``follow_s`` simulated seconds every rule is checked; then a second ground
    station puts it back in offboard control. Returns what was seen, with ``violations``."""
    pilot_mode = "POSCTL" if flavour == "px4" else "LOITER"
    specs = [VehicleSpec(1, flavour=flavour, role="fgw", start_enu_m=(-6.0, 6.0, 7.0))]
    # FAP 2's demand falls during the override: a new plan the service must make without a
    # mode command (a service that missed the override would re-take offboard for it)
    demand_2 = Constant(FAPS[0][1])
    specs += [
        VehicleSpec(i, flavour=flavour, start_enu_m=p, demand=demand_2 if i == 2 else Constant(d))
        for i, (p, d) in enumerate(FAPS, 2)
    ]
    # 25 Hz real = 6 Hz at the sim's speed 4: PX4 wants > 2 Hz (simulated) before OFFBOARD
    import tempfile

    log_path = Path(tempfile.mkdtemp()) / "decisions.jsonl"
    cfg = service_cfg(
        [2, 3, 4], fleet={"setpoint_rate_hz": 25.0}, log={"decision_log": str(log_path)}
    )
    d = Daemon(cfg)
    box: dict[str, Any] = {}
    out: dict[str, Any] = {"violations": []}
    v = out["violations"]

    def ready(dd: Daemon) -> None:
        box["sim"] = SimFleet(
            specs,
            gcs=[dd.fleet.link.local_address],
            origin=ORIGIN,
            speed=4.0,
            limits=MotionLimits(max_speed_m_s=2.0),
        )
        real_time_offboard_loss(box["sim"], 4.0)

    task = asyncio.create_task(d.run(ready=ready))
    assert await until(lambda: "sim" in box or task.done(), 5.0)
    sim: SimFleet = box["sim"]
    await sim.start()
    sim_task = asyncio.create_task(sim.run())
    fgw = sim.fgw
    start = fgw.position_enu.copy()
    try:
        offboard = "OFFBOARD" if flavour == "px4" else "GUIDED"
        # mid-transition: under offboard control and on its way (1 m out of its ~6 m move)
        assert await until(
            lambda: fgw.mode == offboard and np.linalg.norm(fgw.position_enu - start) > 1.0, 20.0
        ), f"the FGW never started its move ({fgw.mode}, {fgw.position_enu})"
        sent_before = fgw.counters.get("set_mode_from_255", 0)
        t0 = sim.clock.now()
        sim.monitor.reset()
        sim.events.append(
            FaultEvent(
                t0,
                1,
                "pilot",
                params=dict(zip("xyz", PILOT_WAYPOINT, strict=True)),
                mode=pilot_mode,
            )
        )
        assert await until(lambda: fgw.counters.get("pilot_mode_changes", 0) == 1, 3.0)
        demand_2.mbps = 60.0
        p_start = sim.tx_powers_dbm()[1]
        took = fgw.position_enu.copy()
        modes: set[str] = set()
        powers: list[float] = []
        while (
            sim.clock.now() < t0 + follow_s
        ):  # every rule at every look (the monitor: every sim step)
            modes.add(fgw.mode)
            powers.append(sim.tx_powers_dbm()[1])
            await asyncio.sleep(0.02)
        out["moved_m"] = float(np.linalg.norm(fgw.position_enu - took))
        out["mode_commands"] = fgw.counters.get("set_mode_from_255", 0) - sent_before
        out["modes"] = modes
        low = int(np.argmin(powers))
        out["power_dbm"] = {
            "at_takeover": p_start,
            "lowest": powers[low],
            "after_lowest": max(powers[low:]),
            "end": powers[-1],
        }
        out["unserved"] = dict(sim.monitor.unserved_samples)
        out["samples"] = sim.monitor.samples
        out["metrics"] = metrics_text(d)
        out["title"] = view_text(d)
        if out["mode_commands"]:
            v.append(f"{out['mode_commands']} mode commands sent to the FGW during the override")
        if modes != {pilot_mode}:
            v.append(f"the FGW left the pilot's mode: {modes}")
        if sim.monitor.ever_unserved:
            v.append(f"the power fell below what the FGW's position needs: {out['unserved']}")
        if (
            prom(out["metrics"]).get('fgwp_operator_override{system="1"}') != 1
            or "OVERRIDE" not in out["title"]
        ):
            v.append("the override is not shown in the metrics / status")
        if out["moved_m"] < 5.0:
            v.append(f"the pilot did not really fly the FGW away ({out['moved_m']:.1f} m)")
        if hand_back and not v:
            send_set_mode(fgw.address, offboard)  # the other GCS hands it back
            assert await until(lambda: fgw.mode == offboard, 5.0), (
                f"hand-back refused: {fgw.mode} {fgw.counters}"
            )
            assert await until(lambda: not d.safety.latched, 5.0)
            ok, why = await converged(d, sim, cfg, 25.0)
            out["resumed"] = ok
            if not ok:
                v.append(f"no convergence after the hand-back: {why}")
            out["metrics_after"] = metrics_text(d)
    finally:
        d.stop()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 10.0)
        sim_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sim_task
        sim.close()
    from fgwp_mav.service.decision_log import read_decisions

    entries = list(read_decisions(log_path))  # full and delta lines, rebuilt
    latched = [
        e
        for e in entries
        if str(e.get("action", "")).startswith(("none: operator override", "operator override"))
    ]
    out["decisions_latched"] = len(latched)
    if not latched or not all(
        "would" in e and "follow_power_dbm" in e["override"] for e in latched
    ):
        v.append("no decision-log entry per plan saying what the service would have done")
    out["final_mode"] = fgw.mode
    out["mode_commands_total"] = fgw.counters.get("set_mode_from_255", 0)
    fap_modes = {f.sysid: f.counters.get("set_mode_from_255", 0) for f in sim.faps}
    if any(fap_modes.values()):  # the FAPs' flight modes are not the service's business
        v.append(f"mode commands to FAPs: {fap_modes}")
    return out


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_pilot_takes_over_mid_transition_the_service_never_fights_and_the_network_follows(flavour):
    out = run(pilot_takeover_scenario(flavour), 120)
    assert not out["violations"], out
    assert out["samples"] > 50  # the radio model really looked, every sim step
    pw = out["power_dbm"]
    # it followed the FGW: down from p_max to what the pilot's path needs (never below: the
    # monitor), and up to the far point's 12 dBm (the take-over point needs 9-10)
    assert pw["lowest"] < pw["at_takeover"] and pw["end"] >= 12.0, pw
    assert out["resumed"]
    assert prom(out["metrics_after"]).get('fgwp_operator_override{system="1"}') == 0
    assert prom(out["metrics_after"]).get("fgwp_operator_overrides_total") == 1
    assert out["final_mode"] == (
        "AUTO.LOITER" if flavour == "px4" else "LOITER"
    )  # resumed: shutdown holds


def test_latched_at_shutdown_nothing_is_sent():
    out = run(pilot_takeover_scenario("px4", hand_back=False, follow_s=6.0), 90)
    assert not out["violations"], out
    assert out["final_mode"] == "POSCTL"  # the pilot's mode, untouched by the shutdown


def test_mutation_without_the_latch_the_scenario_fails(monkeypatch):
    monkeypatch.setattr(safety, "classify_mode_change", lambda *a, **k: None)
    out = run(pilot_takeover_scenario("px4", hand_back=False, follow_s=8.0), 90)
    assert out["violations"], out
    assert any("mode commands" in x for x in out["violations"]), out["violations"]


def test_last_line_refuses_a_mutated_planner_target(monkeypatch):
    """A planner bug that puts the target on a FAP, and a path check that lets it through: the
    FGW never gets that setpoint."""
    from fgwp_mav.service import daemon as daemon_mod
    from fgwp_mav.service import dispatcher as dispatcher_mod

    real_plan = daemon_mod.plan

    def bad_plan(cfg, snap, previous=None, *args, **kw):
        p = real_plan(cfg, snap, previous, *args, **kw)
        if not p.faps:
            return p
        from dataclasses import replace

        from fleet.frames import EnuPoint, enu_to_geodetic

        tgt = p.faps[0].position_enu_m
        return replace(
            p, fgw_target_enu_m=tgt, fgw_target_geo=enu_to_geodetic(EnuPoint(*tgt), ORIGIN)
        )

    monkeypatch.setattr(daemon_mod, "plan", bad_plan)
    monkeypatch.setattr(dispatcher_mod, "safe_path", lambda start, target, *a: [target])

    async def main():
        specs = [VehicleSpec(1, role="fgw", start_enu_m=(0.0, -5.0, 12.0))]
        specs += [
            VehicleSpec(i, start_enu_m=p, demand=Constant(dm)) for i, (p, dm) in enumerate(FAPS, 2)
        ]
        cfg = service_cfg([2, 3, 4])
        d = Daemon(cfg)
        box: dict[str, Any] = {}
        task = asyncio.create_task(
            d.run(
                ready=lambda dd: box.setdefault(
                    "sim",
                    SimFleet(specs, gcs=[dd.fleet.link.local_address], origin=ORIGIN, speed=4.0),
                )
            )
        )
        assert await until(lambda: "sim" in box, 5.0)
        sim = box["sim"]
        await sim.start()
        st = asyncio.create_task(sim.run())
        try:
            assert await until(lambda: d.safety.counters["setpoint_refused"] >= 2, 15.0)
            closest = min(
                float(np.linalg.norm(sim.fgw.position_enu - sim.by_id[i].position_enu))
                for i in (2, 3, 4)
            )
            assert closest > 3.0  # never sent towards the FAP
            assert "fgwp_setpoints_refused_total" in metrics_text(d)
        finally:
            d.stop()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(task, 10.0)
            st.cancel()
            sim.close()

    run(main(), 60)


def test_sim_pilot_event_from_toml_and_mode_change_from_another_gcs(tmp_path):
    from sim.config import build_fleet, load_config

    f = tmp_path / "sim.toml"
    f.write_text("""
[sim]
gcs = "127.0.0.1:9"
speed = 8.0
faps = 1
[fgw]
position = [0.0, 0.0, 10.0]
[[faults]]
at_s = 1.0
vehicle = 1
kind = "pilot"
mode = "POSCTL"
params = { x = 4.0, y = 0.0, z = 10.0 }
""")
    cfg, base = load_config(f)

    async def main():
        sim = build_fleet(cfg, base)
        await sim.start()
        t = asyncio.create_task(sim.run())
        try:
            fgw = sim.fgw
            assert await until(lambda: fgw.mode == "POSCTL", 5.0)
            assert await until(lambda: fgw.position_enu[0] > 3.9, 5.0)  # the pilot flies it there
            send_set_mode(fgw.address, "OFFBOARD", system_id=77)  # no stream: PX4 refuses
            assert await until(lambda: fgw.counters.get("set_mode_from_77", 0) == 1, 3.0)
            assert fgw.mode == "POSCTL" and fgw.counters.get("offboard_rejected", 0) == 1
        finally:
            t.cancel()
            sim.close()

    run(main(), 30)


def test_shutdown_hold_is_sent_and_confirmed_from_a_fresh_heartbeat():
    async def main():
        async with Fleet.open(
            FleetConfig(link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")), origin=ORIGIN)
        ) as fleet:
            sim = SimFleet(
                [VehicleSpec(1, role="fgw", start_enu_m=(0, 0, 10))],
                gcs=[fleet.link.local_address],
                origin=ORIGIN,
                speed=4.0,
            )
            await sim.start()
            t = asyncio.create_task(sim.run())
            try:
                assert not await fleet.wait_for_vehicles([1], 5.0)
                assert sim.fgw.mode == "AUTO.LOITER"
                cached = await fleet.offboard.hold(1)  # the old way: assumed from the cached mode
                assert (
                    cached.ok
                    and cached.detail == "already in mode"
                    and not sim.fgw.counters.get("set_mode_from_255")
                )
                res = await fleet.offboard.hold(1, fresh=True)
                assert res.ok and "after the command" in res.detail, res
                assert sim.fgw.counters.get("set_mode_from_255") == 1
            finally:
                t.cancel()
                sim.close()

    run(main(), 30)


def test_dispatch_exits_with_its_own_code_when_the_pilot_takes_over(tmp_path):
    """``fgwp-mav dispatch`` as a real process: it switches the FGW to offboard (what the operator
    asked for); the pilot takes over mid-move; it stops at once, leaves the mode, exits 6."""
    from aio import free_udp_port
    from helpers import PY, ROOT
    from test_service_processes import service_toml

    from fgwp_mav.service.oneshot import EXIT_OVERRIDE

    port = free_udp_port()
    svc = service_toml(tmp_path, port)

    async def main():
        specs = [VehicleSpec(1, role="fgw", start_enu_m=(-6.0, 6.0, 7.0))]
        specs += [
            VehicleSpec(i, start_enu_m=p, demand=Constant(dm)) for i, (p, dm) in enumerate(FAPS, 2)
        ]
        sim = SimFleet(
            specs,
            gcs=[("127.0.0.1", port)],
            origin=ORIGIN,
            speed=1.0,
            limits=MotionLimits(max_speed_m_s=1.0),
        )
        await sim.start()
        st = asyncio.create_task(sim.run())
        proc = await asyncio.create_subprocess_exec(
            PY,
            "-m",
            "fgwp_mav.cli",
            "dispatch",
            "--config",
            str(svc),
            "--wait-arrival",
            "--json",
            cwd=ROOT,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            fgw = sim.fgw
            start = fgw.position_enu.copy()
            # mid-move: 2.5 m on its way at 1 m/s, so the FGW's 1 Hz heartbeats have shown
            # dispatch the offboard mode and it is waiting for the arrival
            assert await until(
                lambda: fgw.mode == "OFFBOARD" and np.linalg.norm(fgw.position_enu - start) > 2.5,
                30.0,
            ), (fgw.mode, fgw.position_enu)
            sent = fgw.counters.get("set_mode_from_255", 0)
            fgw.pilot_take_over("POSCTL", (-6.0, -6.0, 12.0))
            took_over = asyncio.get_running_loop().time()
            out, err = await asyncio.wait_for(proc.communicate(), 30.0)
            # at once: not after the arrival timeout (60 s) of a move the pilot has cancelled
            assert asyncio.get_running_loop().time() - took_over < 10.0
            assert proc.returncode == EXIT_OVERRIDE, (proc.returncode, err.decode()[-2000:])
            assert "operator override" in err.decode()
            assert (
                fgw.mode == "POSCTL" and fgw.counters.get("set_mode_from_255", 0) == sent
            )  # left alone
            last = fgw.last_setpoint_s
            await asyncio.sleep(0.3)
            assert fgw.last_setpoint_s == last  # and no setpoint stream either
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            st.cancel()
            sim.close()

    run(main(), 60)
