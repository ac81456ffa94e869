"""The simulated fleet: flavour rules, motion, parameters, telemetry, radio, faults, config, CLI.

The vehicles are driven over real UDP by the fleet link (an independent party here: it was
tested against scripted vehicles), by raw pymavlink, and read directly where a test needs the
simulator's own view (positions, TX powers, link margins)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from pathlib import Path

import numpy as np
import pytest
from aio import free_udp_port, run, until
from helpers import ORIGIN, cli

from fgwp_mav.radio import k_db
from fleet import Fleet, FleetConfig, GeoPoint, LinkConfig, parse_endpoint
from fleet.commands import CommandStatus
from fleet.frames import EnuPoint, enu_to_geodetic
from fleet.params import ParamStatus, ParamType
from sim.config import SimConfigError, build_fleet, load_config
from sim.demand import Piecewise, RandomWalk
from sim.faults import FaultEvent, LinkFaults
from sim.fleet import SimFleet
from sim.motion import MotionLimits, step
from sim.radio import link_states
from sim.vehicle import VehicleSpec

ROOT = Path(__file__).resolve().parents[1]


def geo(e, n, u) -> GeoPoint:
    return enu_to_geodetic(EnuPoint(e, n, u), ORIGIN)


@contextlib.asynccontextmanager
async def sim_and_fleet(specs, speed=1.0, events=None, **fleet_kw):
    async with Fleet.open(
        FleetConfig(
            link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")), origin=ORIGIN, **fleet_kw
        )
    ) as fleet:
        sim = SimFleet(
            specs, gcs=[fleet.link.local_address], origin=ORIGIN, speed=speed, events=events
        )
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            missing = await fleet.wait_for_vehicles(
                [s.system_id for s in specs], 5.0, need_position=True
            )
            assert not missing
            yield sim, fleet
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()


# --- pure parts -----------------------------------------------------------------------------------


def test_motion_respects_speed_climb_and_stops_on_target():
    lim = MotionLimits(max_speed_m_s=5.0, max_climb_m_s=2.0, max_accel_m_s2=3.0)
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    tgt = np.array([[40.0, 0.0, 10.0]])
    vmax_h = vmax_v = 0.0
    for _ in range(600):
        pos, vel = step(pos, vel, tgt, np.array([True]), 0.05, lim)
        vmax_h = max(vmax_h, float(np.hypot(*vel[0, :2])))
        vmax_v = max(vmax_v, abs(float(vel[0, 2])))
    assert vmax_h <= 5.0 + 1e-9 and vmax_v <= 2.0 + 1e-9 and vmax_h > 4.9
    assert np.allclose(pos, tgt) and np.allclose(vel, 0.0)
    held, _ = step(np.zeros((1, 3)), np.zeros((1, 3)), tgt, np.array([False]), 0.05, lim)
    assert np.allclose(held, 0.0)  # inactive (landed, crashed): stays


def test_a_climbing_move_is_curved_but_monotone_on_each_axis_and_never_overshoots():
    """Horizontal and vertical motion limited apart (speed and acceleration): from rest, the
    horizontal progress along the line to the target and the height are each monotone, so the
    way stays in the rectangle of the two (what the dispatcher's power and separation rules
    assume), and it stops on the target. One shared acceleration budget overshot by metres."""
    rng = np.random.default_rng(7)
    lim = MotionLimits()
    curved = 0
    for _ in range(200):
        a, b = rng.uniform(-25, 25, 3), rng.uniform(-25, 25, 3)
        pos, vel = a[None].copy(), np.zeros((1, 3))
        u = (b - a)[:2] / np.linalg.norm((b - a)[:2])
        s_prev, z_prev, off_line = 0.0, float(a[2]), 0.0
        for _ in range(1000):
            pos, vel = step(pos, vel, b[None], np.array([True]), 0.05, lim)
            p = pos[0]
            s = float((p[:2] - a[:2]) @ u)  # horizontal progress along the line
            side = float(np.linalg.norm(p[:2] - a[:2] - s * u))
            assert side <= 1e-9, (a, b, p)  # on the horizontal line
            assert s_prev - 1e-9 <= s <= float(np.linalg.norm((b - a)[:2])) + 1e-9, (a, b, p)
            lo, hi = min(z_prev, float(b[2])), max(z_prev, float(b[2]))
            assert lo - 1e-9 <= p[2] <= hi + 1e-9, (a, b, p)  # towards b's height, never past
            # how far the way is from the straight segment (the curve)
            t = s / float(np.linalg.norm((b - a)[:2]))
            off_line = max(off_line, abs(float(p[2]) - float(a[2] + t * (b - a)[2])))
            s_prev, z_prev = s, float(p[2])
            if np.array_equal(p, b):
                break
        assert np.array_equal(pos[0], b) and np.allclose(vel, 0.0), (a, b, pos)
        curved += off_line > 1.0
    assert curved > 50  # the ways are curved (not the straight segment)


def test_link_model_matches_the_placement_core_golden_values():
    k = k_db(5.25e9, -85.0)
    st = link_states(
        np.zeros(3),
        20.0,
        [2, 3],
        np.array([[10.0, 0, 0], [0, 150.0, 0]]),
        np.array([15.0, 20.0]),
        np.array([100e6, 100e6]),
    )
    assert st[0].snr_db == pytest.approx(15.0 + k - 20.0)  # the weaker end (15 dBm) at 10 m
    assert st[1].snr_db == pytest.approx(20.0 + k - 20 * math.log10(150.0))  # 14.6 dB
    assert (
        st[0].required_snr_db == 20.0
    )  # 2 x 100 Mbit/s -> MCS 3 (234 Mbit/s) of the 160 MHz table
    assert (
        st[0].served
        and not st[1].served
        and st[1].mcs == 1
        and st[0].margin_db == pytest.approx(13.149, abs=1e-3)
    )


def test_demand_profiles():
    p = Piecewise([(0, 10.0), (5, 20.0)])
    assert (p.value_mbps(0), p.value_mbps(4.9), p.value_mbps(5), p.value_mbps(99)) == (
        10,
        10,
        20,
        20,
    )
    w = RandomWalk(50.0, 5.0, 40.0, 60.0, seed=1)
    vals = [w.value_mbps(t) for t in range(200)]
    assert min(vals) >= 40 and max(vals) <= 60 and len(set(vals)) > 50
    assert RandomWalk(50.0, 5.0, 40.0, 60.0, seed=1).value_mbps(150) == vals[150]  # deterministic


# --- PX4 rules over UDP ---------------------------------------------------------------------------


def test_px4_offboard_needs_a_stream_then_flies_there_and_holds_when_setpoints_stop():
    async def main():
        async with sim_and_fleet(
            [VehicleSpec(1, role="fgw", start_enu_m=(0, 0, 10))], speed=4.0
        ) as (sim, fleet):
            v = sim.by_id[1]
            assert (
                fleet.registry.vehicle(1).mode == "AUTO.LOITER" and fleet.registry.vehicle(1).armed
            )
            # no stream yet: PX4 rejects the switch (temporarily)
            r = await fleet.commands.command_long(1, 1, 176, [1, 6, 0], retries=0)
            assert r.status is CommandStatus.TEMPORARILY_REJECTED
            target = geo(6.0, -4.0, 14.0)
            fleet.offboard.set_target(1, target)
            res = await fleet.offboard.start(1)
            assert res.ok and v.mode == "OFFBOARD"
            assert await until(
                lambda: np.linalg.norm(v.position_enu - [6.0, -4.0, 14.0]) < 0.05, 8.0
            )
            # what GLOBAL_POSITION_INT says (cm resolution), once the next report is in
            assert await until(
                lambda: np.allclose(
                    fleet.registry.snapshot()[1].position_enu_m, (6.0, -4.0, 14.0), atol=0.06
                ),
                2.0,
            )
            snap = fleet.registry.snapshot()[1]
            assert np.allclose(
                snap.target_enu_m, (6.0, -4.0, 14.0), atol=0.05
            )  # its POSITION_TARGET
            fleet.offboard.stop(1)  # silence: COM_OF_LOSS_T (1 s) later, AUTO.LOITER
            assert await until(lambda: v.mode == "AUTO.LOITER", 2.0)
            assert v.offboard_lost == 1
            assert await until(lambda: fleet.registry.vehicle(1).mode == "AUTO.LOITER", 2.0)

    run(main())


def test_px4_ground_arm_takeoff_land_and_geofence():
    async def main():
        spec = VehicleSpec(
            1,
            role="fgw",
            start_enu_m=(0, 0, 0),
            airborne=False,
            geofence_min_enu_m=(-20, -20, -1),
            geofence_max_enu_m=(20, 20, 30),
        )
        async with sim_and_fleet([spec], speed=5.0) as (sim, fleet):
            v = sim.by_id[1]
            assert v.landed and not v.armed and fleet.registry.vehicle(1).mode == "AUTO.READY"
            r = await fleet.offboard.takeoff(1, 5.0)
            assert r.status is CommandStatus.DENIED  # not armed
            assert (await fleet.offboard.arm(1)).ok
            assert (await fleet.offboard.takeoff(1, 5.0)).ok  # PX4: param 7 AMSL, sent as such
            assert await until(
                lambda: v.mode == "AUTO.LOITER" and abs(v.position_enu[2] - 5.0) < 0.06, 6.0
            )
            fleet.offboard.set_target(1, geo(50.0, 0.0, 5.0))  # outside the fence: refused
            await asyncio.sleep(0.3)
            assert v.counters.get("geofence_refused", 0) >= 1 and v.offboard_target is None
            r = await fleet.commands.command_long(1, 1, 21)  # NAV_LAND
            assert r.ok
            assert await until(lambda: v.landed and not v.armed, 6.0)

    run(main())


# --- parameters -----------------------------------------------------------------------------------


def test_params_full_protocol_tx_power_range_and_step_and_flavour_encodings():
    async def main():
        specs = [
            VehicleSpec(
                1,
                role="fgw",
                start_enu_m=(0, 0, 10),
                tx_power_range_dbm=(0.0, 20.0),
                tx_power_step_db=0.5,
            ),
            VehicleSpec(2, flavour="ardupilot", start_enu_m=(3, 0, 8)),
        ]
        async with sim_and_fleet(specs) as (sim, fleet):
            assert (await fleet.params.set(1, 191, "WIFI_TXPWR", 12.5)).ok
            assert sim.tx_powers_dbm()[1] == 12.5
            r = await fleet.params.set(
                1, 191, "WIFI_TXPWR", 25.0, retries=1
            )  # beyond the radio's range
            assert r.status is ParamStatus.REJECTED and r.value == 12.5
            r = await fleet.params.set(
                1, 191, "WIFI_TXPWR", 7.3, retries=0
            )  # snapped to the 0.5 dB step
            assert r.status is ParamStatus.REJECTED and r.value == 7.5
            # integer parameters: PX4 byte-wise, ArduPilot cast (the client picks from the
            # heartbeat)
            assert (await fleet.params.set(1, 1, "COM_OBL_RC_ACT", 5, ParamType.INT32)).value == 5
            assert sim.by_id[1].params[1]["COM_OBL_RC_ACT"].value == 5
            assert (await fleet.params.set(2, 1, "SYSID_MYGCS", 250, ParamType.INT16)).value == 250
            # the whole list, with index and count
            got = []
            fleet.link.subscribe(
                lambda m, a, t: (
                    got.append(m) if m.get_srcSystem() == 1 and m.get_srcComponent() == 1 else None
                ),
                ["PARAM_VALUE"],
            )
            fleet.link.send(fleet.link.codec.param_request_list_encode(1, 1), 1, 1)
            n = len(sim.by_id[1].params[1])
            assert await until(lambda: len(got) >= n)
            assert sorted(m.param_index for m in got[-n:]) == list(range(n)) and all(
                m.param_count == n for m in got[-n:]
            )
            r = await fleet.params.get(1, 1, "COM_OF_LOSS_T")
            assert r.ok and r.value == pytest.approx(1.0)

    run(main())


# --- telemetry, FAPs, radio -----------------------------------------------------------------------


def test_fap_demand_moves_local_frames_and_served_links():
    async def main():
        specs = [
            VehicleSpec(1, role="fgw", start_enu_m=(0, 0, 10)),
            VehicleSpec(
                2,
                start_enu_m=(5, 0, 8),
                demand=Piecewise([(0, 30.0), (1.0, 60.0)]),
                moves=[(0.5, (5.0, 3.0, 9.0))],
            ),
            VehicleSpec(3, start_enu_m=(5, 0, 8), demand=RandomWalk(20.0, seed=3)),
        ]
        async with sim_and_fleet(specs, speed=2.0) as (sim, fleet):
            assert await until(
                lambda: (
                    (fleet.registry.vehicle(2).demand_mbps or None) is not None
                    and fleet.registry.vehicle(2).demand_mbps.value == 60.0
                ),
                3.0,
            )
            assert fleet.registry.vehicle(2).demand_component == 191
            assert await until(lambda: fleet.registry.vehicle(2).target is not None, 2.0)
            t = fleet.registry.vehicle(2).target.value.enu
            assert (t.east_m, t.north_m, t.up_m) == pytest.approx((5.0, 3.0, 9.0), abs=0.02)
            assert await until(
                lambda: np.allclose(sim.by_id[2].position_enu, (5, 3, 9), atol=0.02), 4.0
            )
            # LOCAL_POSITION_NED: two FAPs at the same place report different local positions
            locs = {}
            fleet.link.subscribe(
                lambda m, a, tt: locs.__setitem__(m.get_srcSystem(), (m.x, m.y, m.z)),
                ["LOCAL_POSITION_NED"],
            )
            sim.by_id[3].set_target(np.array([5.0, 3.0, 9.0]))
            assert await until(
                lambda: np.allclose(sim.by_id[3].position_enu, (5, 3, 9), atol=0.02), 4.0
            )
            await asyncio.sleep(0.3)
            assert np.linalg.norm(np.subtract(locs[2], locs[3])) > 1.0
            links = {s.fap_id: s for s in sim.links()}
            assert set(links) == {2, 3} and all(s.served for s in links.values())
            assert sim.monitor.samples > 0 and not sim.monitor.ever_unserved

    run(main())


# --- faults ---------------------------------------------------------------------------------------


def test_crash_reboot_gps_glitch_and_demand_spike():
    async def main():
        specs = [
            VehicleSpec(1, role="fgw", start_enu_m=(0, 0, 10)),
            VehicleSpec(2, start_enu_m=(5, 0, 8), demand=Piecewise([(0, 30.0)])),
            VehicleSpec(3, start_enu_m=(-5, 0, 8), demand=Piecewise([(0, 30.0)])),
        ]
        events = [
            FaultEvent(1.0, 2, "crash", 1.5),
            FaultEvent(1.0, 3, "demand_spike", 2.0, {"factor": 3.0}),
            FaultEvent(1.0, 1, "gps_jump", 2.0, {"jump_m": 40.0}),
        ]
        async with sim_and_fleet(specs, events=events, heartbeat_timeout_s=0.8) as (sim, fleet):
            assert (await fleet.params.set(3, 191, "WIFI_TXPWR", 11.0)).ok
            assert await until(lambda: not fleet.registry.vehicle(2).alive, 3.0)  # crash: silence
            assert await until(lambda: fleet.registry.vehicle(3).demand_mbps.value == 90.0, 2.0)
            p = fleet.registry.snapshot()[1].position_enu_m
            assert 39.0 < math.hypot(p[0], p[1]) < 41.0  # the GPS jumped 40 m
            assert await until(lambda: fleet.registry.vehicle(2).alive, 3.0)  # back after 1.5 s
            v3 = sim.by_id[3]
            origin_before = v3.ekf_origin_enu.copy()
            v3.reboot(0.5)
            assert v3.tx_power_dbm == 20.0  # params back to defaults
            assert not np.allclose(origin_before, v3.ekf_origin_enu)
            r = await fleet.params.get(3, 191, "WIFI_TXPWR", retries=8)
            assert r.ok and r.value == 20.0

    run(main())


def test_link_faults_lose_duplicate_and_reorder():
    async def main():
        spec = VehicleSpec(
            1,
            role="fgw",
            start_enu_m=(0, 0, 10),
            link=LinkFaults(loss=0.3, duplicate=0.2, reorder=0.2, corrupt=0.05),
        )
        async with sim_and_fleet([spec], speed=5.0) as (sim, fleet):
            await asyncio.sleep(2.0)
            v = sim.by_id[1]
            c = v.pipe_out.counts
            assert (
                c["dropped"] > 0
                and c["duplicated"] > 0
                and c["reordered"] > 0
                and c["corrupted"] > 0
            )
            st = fleet.vehicle_link_stats(1)
            assert st.lost > 0 and st.out_of_order > 0
            assert fleet.link.counters["bad_crc"] + fleet.link.counters["bad_frame"] > 0
            assert (await fleet.params.set(1, 191, "WIFI_TXPWR", 9.0, retries=10, timeout_s=0.1)).ok

    run(main())


# --- pymavlink mavutil, ArduPilot: GUIDED, takeoff, position target -------------------------------


def test_pymavlink_mavutil_flies_an_ardupilot_vehicle():
    from pymavlink import mavutil

    async def main():
        sock_port = free_udp_port()
        spec = VehicleSpec(
            1, flavour="ardupilot", role="fgw", start_enu_m=(0, 0, 0), airborne=False
        )
        sim = SimFleet([spec], gcs=[("127.0.0.1", sock_port)], origin=ORIGIN, speed=3.0)
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            await asyncio.to_thread(_mavutil_session, sock_port, mavutil)
        finally:
            task.cancel()
            sim.close()
        v = sim.by_id[1]
        assert np.allclose(v.position_enu, (4.0, 3.0, 6.0), atol=0.05) and v.mode == "GUIDED"

    run(main(), 60)


def _mavutil_session(port: int, mavutil) -> None:
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    # the vehicle's autopilot heartbeat (its onboard computer, component 191, sends one too)
    hb = m.recv_match(
        type="HEARTBEAT", condition="HEARTBEAT.autopilot != 8", blocking=True, timeout=5
    )
    assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    m.target_system, m.target_component = hb.get_srcSystem(), hb.get_srcComponent()
    assert m.flightmode == "STABILIZE"

    def cmd(command, *p):
        m.mav.command_long_send(
            m.target_system, m.target_component, command, 0, *(list(p) + [0] * (7 - len(p)))
        )
        ack = m.recv_match(
            type="COMMAND_ACK",
            condition=f"COMMAND_ACK.command=={command}",
            blocking=True,
            timeout=3,
        )
        assert ack is not None, command
        return ack.result

    assert (
        cmd(22, 0, 0, 0, 0, 0, 0, 5.0) == mavutil.mavlink.MAV_RESULT_DENIED
    )  # not armed, not GUIDED
    m.set_mode("GUIDED")
    deadline = time.monotonic() + 5
    while m.flightmode != "GUIDED" and time.monotonic() < deadline:
        m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
    assert m.flightmode == "GUIDED"
    assert cmd(400, 1) == 0  # arm
    assert cmd(22, 0, 0, 0, 0, 0, 0, 6.0) == 0  # takeoff to 6 m above home
    t0 = time.monotonic()
    while time.monotonic() - t0 < 8:
        msg = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1)
        if msg and abs(msg.relative_alt / 1000 - 6.0) < 0.05:
            break
    else:
        raise AssertionError("never reached 6 m")
    g = enu_to_geodetic(EnuPoint(4.0, 3.0, 6.0), ORIGIN)
    m.mav.set_position_target_global_int_send(
        0,
        m.target_system,
        m.target_component,
        6,
        0x0DF8,
        int(g.lat_deg * 1e7),
        int(g.lon_deg * 1e7),
        6.0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < 8:  # GUIDED targets persist: sent once, it flies there
        msg = m.recv_match(type="POSITION_TARGET_GLOBAL_INT", blocking=True, timeout=1)
        pos = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1)
        if msg and pos and abs(pos.lat - msg.lat_int) <= 2 and abs(pos.lon - msg.lon_int) <= 2:
            break
    else:
        raise AssertionError("never arrived")
    m.close()


# --- config and command ---------------------------------------------------------------------------


def test_example_config_builds_and_bad_keys_are_named(tmp_path):
    cfg, base = load_config(ROOT / "configs" / "sim-fleet.toml")
    fleet = build_fleet(cfg, base)
    assert [v.sysid for v in fleet.vehicles] == [1, 2, 3, 4] and fleet.fgw.sysid == 1
    assert fleet.by_id[4].spec.moves and fleet.events[0].kind == "link"
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\nspeeed = 2\n")
    with pytest.raises(SimConfigError, match="sim.speeed"):
        load_config(bad)
    bad.write_text('[[fap]]\nsystem_id = 2\ndemand = { kind = "constant" }\n')
    with pytest.raises(SimConfigError, match="mbps"):
        load_config(bad)
    bad.write_text("[link]\nloss = 1.5\n")
    with pytest.raises(SimConfigError, match="link.loss"):
        load_config(bad)


def test_sim_command_runs_prints_status_and_rejects_bad_flags():
    r = cli(
        "sim",
        "--faps",
        "2",
        "--duration-s",
        "1.3",
        "--gcs",
        "127.0.0.1:9",
        "--speed",
        "2",
        "--scenario",
        str(ROOT / "configs" / "porto-city-park.json"),
        timeout_s=60,
    )
    assert r.returncode == 0, r.stderr
    assert "3 vehicles (px4)" in r.stderr and "served 2/2" in r.stderr
    r = cli("sim", "--origin", "91,0", timeout_s=60)
    assert r.returncode == 1 and "--origin" in r.stderr and "Traceback" not in r.stderr


def test_bench_sim_smoke(tmp_path):
    r = cli(
        "bench-sim",
        "--cases",
        "20:5:reduced,10:1:full",
        "--seconds",
        "1",
        "--out",
        str(tmp_path),
        timeout_s=120,
    )
    assert r.returncode == 0, r.stderr
    import json

    rows = json.loads((tmp_path / "bench-sim.json").read_text())
    assert [(x["vehicles"], x["speed"]) for x in rows] == [(20, 5.0), (10, 1.0)]
    for x in rows:  # the telemetry went out at its rates (within 15 %), and the CPU share is sane
        assert abs(x["messages_per_sim_s"] / x["expected_per_sim_s"] - 1) < 0.15
        assert 0 < x["cpu_share"] < 1.0
