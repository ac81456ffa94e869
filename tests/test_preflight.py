"""Fit to fly: the failsafe audit (pure table and against the sim, both flavours, "warn" and
"require", the dispatch exit code as a real process), the venue fence uploaded/checked by the
daemon over a lossy link, another GCS with our system id, vehicle health (battery, GPS, sensors),
a low FGW battery and a disarmed FAP."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import socket
import textwrap

import pytest
from aio import free_udp_port, run, until
from helpers import ORIGIN, cli, prom, start, stop
from pymavlink.dialects.v20 import common as mavlink2
from test_service import daemon_and_sim, fap_specs, service_cfg

from fgwp_mav.service.metrics import metrics_text
from fgwp_mav.service.observe import status
from fgwp_mav.service.preflight import AuditContext, judge
from fleet.modes import Flavour
from sim.demand import Constant, Piecewise
from sim.faults import FaultEvent, LinkFaults
from sim.vehicle import VehicleSpec

pytestmark = pytest.mark.timeout(120)

CTX = AuditContext(our_system_id=255, venue_top_m=25.0)
PX4_GOOD = {
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 5,
    "NAV_DLL_ACT": 2,
    "GF_ACTION": 2,
    "COM_RC_OVERRIDE": 3,
}
ARDU_GOOD = {
    "FS_GCS_ENABLE": 1,
    "SYSID_MYGCS": 255,
    "FENCE_ENABLE": 1,
    "FENCE_ACTION": 1,
    "FENCE_ALT_MAX": 100.0,
}


def test_audit_tables_judge_each_bad_value():
    assert judge(1, Flavour.PX4, PX4_GOOD, CTX).ok
    assert judge(1, Flavour.ARDUPILOT, ARDU_GOOD, CTX).ok
    cases = [
        (Flavour.PX4, PX4_GOOD, "NAV_DLL_ACT", 0, True),
        (Flavour.PX4, PX4_GOOD, "NAV_DLL_ACT", 6, False),
        (Flavour.PX4, PX4_GOOD, "COM_OBL_RC_ACT", -1, True),
        (Flavour.PX4, PX4_GOOD, "COM_OBL_RC_ACT", 6, True),
        (Flavour.PX4, PX4_GOOD, "COM_OF_LOSS_T", 30.0, False),
        (Flavour.PX4, PX4_GOOD, "GF_ACTION", 0, False),
        (Flavour.PX4, PX4_GOOD, "COM_RC_OVERRIDE", 1, False),
        (Flavour.ARDUPILOT, ARDU_GOOD, "FS_GCS_ENABLE", 0, True),
        (Flavour.ARDUPILOT, ARDU_GOOD, "SYSID_MYGCS", 254, True),
        (Flavour.ARDUPILOT, ARDU_GOOD, "FENCE_ENABLE", 0, False),
        (Flavour.ARDUPILOT, ARDU_GOOD, "FENCE_ACTION", 0, False),
        (Flavour.ARDUPILOT, ARDU_GOOD, "FENCE_ALT_MAX", 20.0, False),
    ]
    for flavour, good, name, value, blocking in cases:
        a = judge(1, flavour, {**good, name: value}, CTX)
        assert [f.param for f in a.findings] == [name], (name, value, a.findings)
        assert a.findings[0].blocking is blocking and a.findings[0].why
        assert bool(a.blocking) is blocking
    unread = judge(1, Flavour.ARDUPILOT, {**ARDU_GOOD, "SYSID_MYGCS": None}, CTX)
    assert unread.blocking and unread.findings[0].value is None  # when in doubt: not flown
    assert judge(1, Flavour.OTHER, {}, CTX).blocking


def test_warn_flies_a_misconfigured_px4_fgw_and_reports_the_audit():
    async def main():
        specs = fap_specs(
            2, seed=3
        )  # PX4 defaults: NAV_DLL_ACT 0 (GCS failsafe off), COM_RC_OVERRIDE 1
        cfg = service_cfg([2, 3])
        async with daemon_and_sim(specs, cfg) as (d, sim):
            assert await until(lambda: d.state.dispatches >= 1, 20.0)
            pre = d.preflight
            assert await until(lambda: pre.audit is not None, 5.0)
            assert {f.param for f in pre.audit.findings} == {"NAV_DLL_ACT", "COM_RC_OVERRIDE"}
            assert any("NAV_DLL_ACT" in a for a in d.state.alarms)
            text = metrics_text(d)
            assert prom(text).get('fgwp_failsafe_audit_ok{system="1"}') == 0
            assert (
                prom(text).get('fgwp_failsafe_finding{blocking="1",param="NAV_DLL_ACT",system="1"}')
                == 1
            )
            # fence "check" (the default): the sim's FGW has no fence, reported, not blocking
            assert await until(lambda: pre.fence is not None, 5.0)
            assert (
                not pre.fence.ok and not pre.fence.contains_venue and "no fence" in pre.fence.detail
            )
            assert (
                prom(text).get('fgwp_fence_contains_venue{system="1"}') == 0
                or prom(metrics_text(d)).get('fgwp_fence_contains_venue{system="1"}') == 0
            )
            assert 'fgwp_vehicle_battery_pct{system="1"}' in prom(text)
            assert pre.blocked is None
            assert "NAV_DLL_ACT" in status(d)["preflight"]["summary"]

    run(main(), 60)


@pytest.mark.parametrize(
    "flavour,bad",
    [("px4", {"NAV_DLL_ACT": 0}), ("ardupilot", {"SYSID_MYGCS": 254, "FS_GCS_ENABLE": 1})],
)
def test_require_keeps_a_misconfigured_fgw_on_hold(flavour, bad, tmp_path):
    log = tmp_path / "decisions.jsonl"

    async def main():
        specs = fap_specs(2, seed=4, flavour=flavour)
        specs[0].params.update(bad)
        cfg = service_cfg(
            [2, 3], safety={"failsafe_policy": "require"}, log={"decision_log": str(log)}
        )
        async with daemon_and_sim(specs, cfg) as (d, sim):
            assert await until(lambda: d.preflight.blocked is not None and d.state.plans >= 3, 20.0)
            assert (
                "failsafe audit" in d.preflight.blocked and next(iter(bad)) in d.preflight.blocked
            )
            await asyncio.sleep(1.0)
            assert d.state.dispatches == 0 and d.dispatcher.target_enu is None
            assert sim.fgw.last_setpoint_s == -math.inf  # not one setpoint
            assert sim.fgw.mode == sim.fgw.rules.hold_mode  # not one mode command
            assert sim.fgw.counters.get("param_set", 0) == 0  # nor a power change
            assert prom(metrics_text(d)).get('fgwp_fgw_flight_blocked{system="1"}') == 1
            assert any("not flown" in a for a in d.state.alarms)

    run(main(), 60)
    from fgwp_mav.service.decision_log import read_decisions

    entries = list(read_decisions(log))  # full and delta lines, rebuilt
    held = [e for e in entries if e["action"].startswith("none: FGW not flown: failsafe audit")]
    assert (
        held and next(iter(bad)) in held[-1]["action"] and held[-1]["fgw_target_enu_m"] is not None
    )


def test_require_flies_a_well_configured_fgw_with_the_fence_uploaded_over_a_lossy_link():
    async def main():
        link = LinkFaults(loss=0.15)
        specs = fap_specs(2, seed=5, flavour="ardupilot", link=link)
        specs[0].params.update({"FS_GCS_ENABLE": 1})
        cfg = service_cfg(
            [2, 3],
            safety={"failsafe_policy": "require", "fence": "upload"},
            fleet={"param_retries": 8},
        )
        async with daemon_and_sim(specs, cfg) as (d, sim):
            assert await until(lambda: d.state.dispatches >= 1, 40.0), (
                d.preflight.blocked,
                d.preflight.fence,
            )
            pre = d.preflight
            assert pre.audit.ok and pre.fence.ok and pre.fence.contains_venue, pre.fence
            assert len(sim.fgw.fence.items) == 4
            p = sim.fgw.params[1]
            assert (
                p["FENCE_ENABLE"].value == 1
                and p["FENCE_ALT_MAX"].value == 27.0
                and p["FENCE_ALT_MIN"].value == 3.0
            )
            assert p["FENCE_TYPE"].value & 4
            # every setpoint the service sent is inside the fence: the FGW never breached
            assert sim.fgw.fence.breach_count == 0
            assert prom(metrics_text(d)).get('fgwp_fence_ok{mode="upload",system="1"}') == 1

    run(main(), 80)


def test_another_gcs_with_our_system_id_is_an_alarm_once_naming_the_address():
    async def main():
        specs = fap_specs(1, seed=2)
        cfg = service_cfg([2])
        async with daemon_and_sim(specs, cfg) as (d, sim):
            mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)  # QGroundControl's ids
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            try:
                for _ in range(5):
                    sock.sendto(
                        mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav), d.fleet.link.local_address
                    )
                    await asyncio.sleep(0.05)
                here = sock.getsockname()
                assert await until(
                    lambda: any(f"{here[0]}:{here[1]}" in a for a in d.state.alarms), 5.0
                )
                assert sum("another ground station" in a for a in d.state.alarms) == 1
                assert d.fleet.link.counters["own_system_id"] >= 5
                assert (
                    "OTHER GCS" in d.preflight.summary()
                    and prom(metrics_text(d)).get("fgwp_gcs_id_conflicts") == 1
                )
                assert d.preflight.to_json()["gcs_id_conflicts"] == [f"{here[0]}:{here[1]}"]
            finally:
                sock.close()

    run(main(), 40)


def test_health_is_tracked_and_a_low_fgw_battery_holds_it():
    async def main():
        demands = {2: Piecewise([(0.0, 40.0), (12.0, 160.0)])}  # a change after the battery fault
        specs = fap_specs(2, seed=7, demands=demands)
        events = [
            FaultEvent(6.0, 1, "battery", params={"pct": 20.0}),
            FaultEvent(2.0, 3, "gps_nan", 30.0),
        ]
        cfg = service_cfg([2, 3])
        async with daemon_and_sim(specs, cfg, speed=4.0, events=events) as (d, sim):

            def snap():
                return {
                    s: d.snapshot().get(s) or d.snapshot()[s]
                    for s in (1, 2, 3)
                    if s in d.snapshot()
                } | {s: None for s in (1, 2, 3) if s not in d.snapshot()}

            assert await until(
                lambda: (
                    snap()[1] is not None
                    and snap()[1].satellites == 14
                    and snap()[1].battery_pct is not None
                ),
                10.0,
            )
            s1 = snap()[1]
            assert (
                s1.gps_fix == 3
                and s1.sensors_healthy is True
                and s1.landed is False
                and 14 < s1.battery_v < 17
            )
            assert await until(
                lambda: (
                    snap()[3] is not None
                    and snap()[3].sensors_healthy is False
                    and snap()[3].gps_fix == 1
                ),
                10.0,
            )
            assert await until(lambda: d.preflight.blocked is not None, 15.0)
            assert "battery 20%" in d.preflight.blocked
            assert any("battery" in a for a in d.state.alarms)
            # a transition already under way goes on to its (already sent) target; nothing new after
            # it
            assert await until(lambda: d._transition is None or d._transition.done(), 15.0)
            n = d.state.dispatches
            power = dict(d.dispatcher.power_dbm)
            assert await until(
                lambda: (
                    d.state.last_plan is not None
                    and any(f.demand_mbps > 100 for f in d.state.last_plan.faps)
                ),
                15.0,
            )
            await asyncio.sleep(0.5)
            assert d.state.dispatches == n and d.dispatcher.power_dbm == power  # sent nowhere new
            v = d.fleet.registry.vehicle(1)
            assert await until(lambda: any("Low battery" in s.text for s in v.statustexts), 5.0)

    run(main(), 60)


def test_a_disarmed_fap_is_not_planned_for():
    async def main():
        specs = fap_specs(3, seed=8)
        specs[2] = VehicleSpec(
            3, start_enu_m=(2.0, 2.0, 0.0), airborne=False, demand=Constant(30.0)
        )
        cfg = service_cfg([2, 3, 4])
        async with daemon_and_sim(specs, cfg) as (d, sim):
            assert await until(
                lambda: (
                    d.state.last_plan is not None
                    and d.state.last_plan.excluded.get(3) == "disarmed"
                ),
                15.0,
            ), d.state.last_plan
            assert {f.system_id for f in d.state.last_plan.faps} == {2, 4}

    run(main(), 40)


def _sim_toml(tmp, gcs_port: int, fgw_params: str) -> str:
    p = tmp / "sim.toml"
    p.write_text(
        textwrap.dedent(f"""
        [sim]
        gcs = "127.0.0.1:{gcs_port}"
        speed = 3.0
        flavour = "ardupilot"
        [fgw]
        position = [0.0, 0.0, 10.0]
        params = {fgw_params}
        [[fap]]
        system_id = 2
        position = [-5.0, -4.0, 8.0]
        demand = {{ kind = "constant", mbps = 60.0 }}
    """)
    )
    return str(p)


def _svc_toml(tmp, port: int, policy: str) -> str:
    p = tmp / f"service-{policy}.toml"
    p.write_text(
        textwrap.dedent(f"""
        [mavlink]
        listen = "udpin:127.0.0.1:{port}"
        [fleet]
        gateway = 1
        access_points = [2]
        [log]
        decision_log = "{tmp / "decisions.jsonl"}"
        [safety]
        failsafe_policy = "{policy}"
    """)
    )
    return str(p)


def test_dispatch_exits_7_when_require_finds_the_fgw_unfit(tmp_path):
    port = free_udp_port()
    sim = start(
        "sim",
        "--config",
        _sim_toml(tmp_path, port, "{ SYSID_MYGCS = 254, FS_GCS_ENABLE = 1 }"),
        "--status-period-s",
        "5",
    )
    try:
        r = cli(
            "dispatch",
            "--config",
            _svc_toml(tmp_path, port, "require"),
            "--json",
            "--timeout",
            "10",
            timeout_s=90,
        )
        assert r.returncode == 7, r.stderr[-3000:]
        out = json.loads(r.stdout)
        assert out["action"] == "none: FGW not flown" and "confirmed" not in out
        pre = out["preflight"]
        assert pre["audit"]["flavour"] == "ardupilot" and not pre["audit"]["ok"]
        assert [f["param"] for f in pre["audit"]["findings"]] == ["SYSID_MYGCS", "FENCE_ENABLE"]
        assert "SYSID_MYGCS" in pre["blocked"] and "SYSID_MYGCS" in r.stderr
        # the same vehicle with "warn": flown, the audit still in the JSON
        r = cli(
            "dispatch",
            "--config",
            _svc_toml(tmp_path, port, "warn"),
            "--json",
            "--timeout",
            "10",
            timeout_s=90,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        out = json.loads(r.stdout)
        assert out["all_confirmed"] and out["preflight"]["blocked"] is None
        assert (
            out["fgw"]["flavour"] == "ardupilot" and out["fgw"]["mode_used"] == "GUIDED"
        )  # one key scheme:
        assert (
            out["fgw"]["hand_over"] in ("hold", "guided target")
            and out["fgw"]["position_after_enu_m"]
        )
        assert (
            set(out["margins_db"]) == {str(s) for s in out["faps"]} <= set(out["confirmed"])
        )  # system ids
        assert out["preflight"]["audit"]["findings"][0]["param"] == "SYSID_MYGCS"
        assert (
            out["preflight"]["fence"]["mode"] == "check"
            and out["preflight"]["fence"]["contains_venue"] is False
        )
    finally:
        stop(sim, signal.SIGINT)


def test_the_gate_names_why_the_fgw_is_not_flown():
    from fgwp_mav.service.preflight import FailsafeAudit, FenceReport, Preflight
    from fleet.registry import VehicleSnapshot

    def snap(armed=True, landed=False, battery=80.0):
        return {
            1: VehicleSnapshot(
                1,
                Flavour.PX4,
                "AUTO.LOITER",
                armed,
                True,
                (0.0, 0.0, 10.0),
                0.1,
                None,
                None,
                None,
                None,
                True,
                battery_pct=battery,
                landed=landed,
            )
        }

    alarms: list[str] = []
    kinds: list[str] = []

    def alarm(text: str, kind: str = "other", system_id: int | None = None) -> None:
        alarms.append(text)
        kinds.append(kind)

    pre = Preflight(
        None,
        service_cfg([2], safety={"failsafe_policy": "require", "fence": "upload"}),  # type: ignore[arg-type]
        alarm,
    )
    assert pre.gate(snap(armed=False)) == "disarmed"
    assert pre.gate(snap(landed=True)) == "landed"
    assert "battery 20%" in pre.gate(snap(battery=20.0))
    assert "preflight not finished" in pre.gate(snap())
    pre.prepared.set()
    pre.audit = judge(1, Flavour.PX4, {**PX4_GOOD, "NAV_DLL_ACT": 0}, CTX)
    assert "NAV_DLL_ACT" in pre.gate(snap())
    pre.audit = judge(1, Flavour.PX4, PX4_GOOD, CTX)
    assert "fence upload not confirmed" in pre.gate(snap())
    pre.fence = FenceReport("upload", True, True, "ok")
    assert pre.gate(snap()) is None and pre.blocked is None
    assert sum("not flown" in a for a in alarms) == 6  # one alarm per change of reason
    assert kinds.count("battery") == 1 and kinds.count("failsafe_audit") == 5
    warn = Preflight(None, service_cfg([2]), alarm)  # type: ignore[arg-type]
    warn.audit = judge(1, Flavour.PX4, {**PX4_GOOD, "NAV_DLL_ACT": 0}, CTX)
    assert warn.gate(snap()) is None  # "warn": flown (the finding is an alarm only)
    assert isinstance(warn.audit, FailsafeAudit)


def test_registry_reads_battery_status_statustext_and_rate_limits_the_log():
    from fleet.registry import STATUSTEXT_KEEP, Registry

    reg = Registry(ORIGIN, clock=lambda: 0.0)
    mav = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)

    def feed(msg, t=0.0):
        m = mavlink2.MAVLink(None).parse_char(msg.pack(mav))
        reg.on_message(m, ("127.0.0.1", 1), t)

    feed(mav.heartbeat_encode(2, 12, 129, 0, 4))
    feed(mav.battery_status_encode(0, 0, 0, 0, [15600] + [65535] * 9, 100, 0, 0, 47))
    feed(mav.extended_sys_state_encode(0, 1))
    feed(mav.gps_raw_int_encode(0, 2, 0, 0, 0, 0, 0, 0, 0, 255))
    snap = reg.snapshot(0.0)[5]
    assert snap.battery_pct == 47.0 and snap.battery_v == 15.6 and snap.landed is True
    assert snap.gps_fix == 2 and snap.satellites is None and snap.sensors_healthy is None
    feed(mav.sys_status_encode(7, 7, 5, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0))
    snap = reg.snapshot(0.0)[5]
    assert (
        snap.sensors_healthy is False and snap.battery_pct == 47.0 and snap.battery_v == 15.6
    )  # -1: unknown there
    for k in range(STATUSTEXT_KEEP + 5):
        feed(mav.statustext_encode(mavlink2.MAV_SEVERITY_WARNING, f"text {k}".encode()), t=0.1 * k)
    texts = reg.vehicle(5).statustexts
    assert len(texts) == STATUSTEXT_KEEP and texts[-1].text == f"text {STATUSTEXT_KEEP + 4}"
    assert texts[-1].severity == mavlink2.MAV_SEVERITY_WARNING
    assert reg.counters["statustext_not_logged"] == STATUSTEXT_KEEP + 5 - 5


def test_a_rebooted_fgw_is_audited_again_and_flown_only_once_handed_back():
    from test_safety import send_set_mode

    async def main():
        specs = fap_specs(2, seed=9)
        specs[0].params.update(
            {"NAV_DLL_ACT": 2, "COM_RC_OVERRIDE": 3}
        )  # kept across the reboot (its storage)
        events = [
            FaultEvent(10.0, 1, "reboot", params={"down_s": 20.0})
        ]  # 5 s of real time at speed 4
        cfg = service_cfg([2, 3], safety={"failsafe_policy": "require"})
        async with daemon_and_sim(specs, cfg, events=events) as (d, sim):
            assert await until(
                lambda: d.preflight.audit is not None and d.state.dispatches >= 1, 20.0
            )
            first = d.preflight.audit.at_s
            assert await until(
                lambda: d.preflight.audit is not None and d.preflight.audit.at_s > first, 20.0
            )
            assert d.preflight.audit.ok and d.fleet.registry.vehicle(1).times_lost == 1
            # the reboot took the FGW out of offboard without the service asking: an override, so it
            # is not flown again until someone hands it back (the pilot always wins), audit or not
            assert d.safety.latched
            n = d.state.dispatches
            for _ in range(
                20
            ):  # another ground station hands it back (PX4 takes it once the hold stream runs)
                send_set_mode(sim.fgw.address, "OFFBOARD")
                if await until(lambda: sim.fgw.mode == "OFFBOARD", 1.0):
                    break
            ok = await until(lambda: d.state.dispatches > n, 20.0)
            assert ok, (
                sim.fgw.mode,
                sim.fgw.counters,
                d.safety.latched,
                d.state.last_reason,
                d.state.alarms,
            )  # flown again: audited and handed back
            assert d.preflight.audit.ok

    run(main(), 60)
