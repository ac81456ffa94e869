"""`fgwp-mav dispatch` (one shot) with two FGWs, and the daemon's MAVSDK backend with two FGWs.

The dispatch runs as a real process against the simulated fleet (real MAVLink 2 over loopback
UDP): a PX4 FGW and an ArduPilot FGW. Independent views: the exact K-center of the sim's own
truth, the sim's TX powers and mode-command counters, and the sim's radio check at every step
(each FAP served by its nearest FGW)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
from aio import free_udp_port, run, until
from helpers import ORIGIN, PY, ROOT
from test_multi_fgw import VENUE, cfg_for, truth
from test_service import real_time_offboard_loss

from sim.demand import Constant
from sim.faults import FaultEvent
from sim.fleet import SimFleet
from sim.motion import MotionLimits
from sim.vehicle import VehicleSpec

GWS = [1, 8]
SPEED = 3.0  # simulated seconds per real second
GCS_ID = 255  # the service's MAVLink system id (the default)


def mixed_fleet(fgw8_start=(22.0, 8.0, 14.0)) -> list[VehicleSpec]:
    """Two clusters on the x axis, a PX4 FGW (1) on the west and an ArduPilot FGW (8) on the
    east, both a few metres from their K-center targets; every FAP served at 20 dBm."""
    return [
        VehicleSpec(1, flavour="px4", role="fgw", start_enu_m=(-26.0, -4.0, 12.0)),
        VehicleSpec(8, flavour="ardupilot", role="fgw", start_enu_m=fgw8_start),
        VehicleSpec(2, start_enu_m=(-44.0, 0.0, 10.0), demand=Constant(60.0)),
        VehicleSpec(3, start_enu_m=(-20.0, 3.0, 10.0), demand=Constant(20.0)),
        VehicleSpec(4, start_enu_m=(44.0, 0.0, 10.0), demand=Constant(60.0)),
        VehicleSpec(5, start_enu_m=(20.0, -3.0, 10.0), demand=Constant(20.0)),
    ]


def service_toml(
    tmp: Path,
    port: int,
    fleet_extra: str = "",
    mavlink_extra: str = "",
    gateway: object = GWS,
    faps: object = (2, 3, 4, 5),
) -> Path:
    p = tmp / "service.toml"
    p.write_text(
        textwrap.dedent(f"""
        [venue]
        min = {VENUE["min"]}
        max = {VENUE["max"]}
        [mavlink]
        listen = "udpin:127.0.0.1:{port}"
        {mavlink_extra}
        [fleet]
        gateway = {gateway}
        access_points = {list(faps)}
        {fleet_extra}
        [dispatch]
        arrival_timeout_s = 20.0
        [log]
        decision_log = "{tmp / "decisions.jsonl"}"
    """)
    )
    return p


@contextlib.asynccontextmanager
async def sim_for(
    port: int, specs: list[VehicleSpec], max_speed_m_s: float = 8.0, more_gcs: tuple = ()
):
    sim = SimFleet(
        specs,
        gcs=[("127.0.0.1", port), *more_gcs],
        origin=ORIGIN,
        speed=SPEED,
        limits=MotionLimits(max_speed_m_s=max_speed_m_s),
    )
    real_time_offboard_loss(sim, SPEED, 2.0)
    await sim.start()
    task = asyncio.create_task(sim.run())
    try:
        yield sim
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        sim.close()


async def dispatch_process(
    svc: Path, args: tuple[str, ...] = ("--json", "--timeout", "10")
) -> asyncio.subprocess.Process:
    """``fgwp-mav dispatch --config svc`` with ``args`` (default: JSON, a 10 s wait)."""
    return await asyncio.create_subprocess_exec(
        PY,
        "-m",
        "fgwp_mav.cli",
        "dispatch",
        "--config",
        str(svc),
        *args,
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


def assert_fgws_at_truth(sim: SimFleet, cfg):
    """Every FGW within the arrival tolerance (+ 0.1 m) of a K-center position of the sim's
    truth (in whichever order they were matched); that placement."""
    pl = truth(sim, cfg)
    tol = cfg.dispatch.arrival_tolerance_m + 0.1
    fgws = [sim.by_id[s].position_enu for s in GWS]
    err_m = min(
        max(float(np.linalg.norm(f - np.array(t))) for f, t in zip(fgws, perm, strict=True))
        for perm in itertools.permutations(pl.positions)
    )
    assert err_m <= tol, (err_m, pl.positions, fgws)
    return pl


async def finish(proc: asyncio.subprocess.Process, timeout_s: float) -> tuple[str, str]:
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    return out.decode(), err.decode()


@pytest.mark.timeout(60)
def test_dispatch_flies_a_px4_and_an_ardupilot_fgw_make_before_break(tmp_path):
    """One shot, two FGWs: both end at the K-center of the sim's truth (within the arrival
    tolerance), the common power is confirmed on every UAV and is the truth's, no FAP is below
    its required SNR at any sim step of the run, exit 0; the JSON has both FGWs."""
    port = free_udp_port()
    svc = service_toml(tmp_path, port)
    cfg = cfg_for([2, 3, 4, 5])

    async def main():
        async with sim_for(port, mixed_fleet()) as sim:
            assert await until(lambda: sim.monitor.samples > 0, 5.0)
            assert all(ls.served for ls in sim.links())  # served before anything is sent
            sim.monitor.reset()
            proc = await dispatch_process(svc)
            out, err = await finish(proc, 45.0)
            assert proc.returncode == 0, (proc.returncode, err[-3000:])
            res = json.loads(out)
            # the radio check at every step of the whole run: nobody below the required SNR
            assert sim.monitor.samples > 20 and not sim.monitor.ever_unserved, (
                sim.monitor.unserved_samples,
                sim.monitor.min_margin_db,
            )
            pl = assert_fgws_at_truth(sim, cfg)
            tol = cfg.dispatch.arrival_tolerance_m + 0.1
            powers = sim.tx_powers_dbm()
            assert set(powers.values()) == {res["tx_power_dbm"]} == {pl.dispatch_tx_power_dbm}
            assert set(res["confirmed"]) == {"1", "2", "3", "4", "5", "8"}
            assert all(c["status"] == "confirmed" for c in res["confirmed"].values())
            assert res["all_confirmed"] and res["arrived"] and res["status"] == "optimal"
            # the JSON: each FGW by system id, its flavour, mode, target, position, hand-over
            f = res["fgws"]
            assert set(f) == {"1", "8"}
            assert (f["1"]["flavour"], f["1"]["mode_used"]) == ("px4", "OFFBOARD")
            assert (f["8"]["flavour"], f["8"]["mode_used"]) == ("ardupilot", "GUIDED")
            for s in ("1", "8"):
                assert f[s]["hand_over"] == "hold"
                assert f[s]["target_enu_m"] == pytest.approx(res["fgw_targets_enu_m"][s], abs=1e-3)
                after = np.array(f[s]["position_after_enu_m"])
                assert np.linalg.norm(after - f[s]["target_enu_m"]) <= tol
                assert np.linalg.norm(sim.by_id[int(s)].position_enu - after) <= tol
            assert sorted(res["transition"]["order"]) == GWS  # both moved, one after the other
            assert set(res["preflight"]) == {"1", "8"}
            # handed over: both hold (PX4 AUTO.LOITER; ArduPilot's hold), no stream left
            assert sim.by_id[1].mode == "AUTO.LOITER" and sim.by_id[8].mode != "GUIDED"

    run(main(), 55)


@pytest.mark.timeout(60)
def test_dispatch_exits_6_when_a_pilot_takes_fgw_8_over_mid_dispatch(tmp_path):
    """The sim's scripted ``pilot`` event takes FGW 8 (ArduPilot) over while the dispatch flies:
    the command exits 6 naming FGW 8, sends it no mode command afterwards (the sim's counters),
    leaves it in the pilot's mode, and never lowers a power (a cancelled transition)."""
    port = free_udp_port()
    svc = service_toml(tmp_path, port)

    async def main():
        # FGW 8 far from its target and slow: it is still flying when the pilot takes it
        specs = mixed_fleet(fgw8_start=(24.0, 20.0, 20.0))
        async with sim_for(port, specs, max_speed_m_s=1.5) as sim:
            fgw8 = sim.by_id[8]
            before = dict(sim.tx_powers_dbm())
            proc = await dispatch_process(svc)
            try:
                assert await until(lambda: fgw8.mode == "GUIDED", 30.0), fgw8.mode
                sim.events.append(  # the scripted pilot event, due now
                    FaultEvent(sim.clock.now(), 8, "pilot", mode="LOITER")
                )
                assert await until(lambda: fgw8.mode == "LOITER", 10.0), fgw8.mode
                sent = fgw8.counters.get(f"set_mode_from_{GCS_ID}", 0)
            finally:
                out, err = await finish(proc, 30.0)
            assert proc.returncode == 6, (proc.returncode, err[-3000:])
            assert "operator override of FGW 8" in err
            assert fgw8.counters.get(f"set_mode_from_{GCS_ID}", 0) == sent  # left alone
            assert fgw8.mode == "LOITER"
            res = json.loads(out)
            assert set(res["override"]) == {"8"}
            assert res["fgws"]["8"]["hand_over"] == "none (operator override)"
            assert res["fgws"]["1"]["hand_over"] == "hold"  # the service's own FGW: held
            assert sim.by_id[1].mode == "AUTO.LOITER"
            # never lowered: every UAV at least at the power it had before the dispatch
            now = sim.tx_powers_dbm()
            assert all(now[s] >= before[s] - 1e-9 for s in before), (before, now)

    run(main(), 55)


@pytest.mark.timeout(60)
def test_dispatch_names_a_missing_fgw_and_flies_none_when_one_is_unfit(tmp_path):
    """FGW 8 not heard: exit 3 naming it. FGW 8 on the ground (its own preflight gate): exit 7
    naming it, and nothing is sent to any FGW (no mode command, no setpoint) nor any power."""
    port = free_udp_port()
    svc = service_toml(tmp_path, port)

    async def main():
        without_8 = [v for v in mixed_fleet() if v.system_id != 8]
        async with sim_for(port, without_8):
            proc = await dispatch_process(svc, ("--timeout", "1.5"))
            _, err = await finish(proc, 30.0)
            assert proc.returncode == 3 and "FGW 8" in err and "FGW 1" not in err, err[-2000:]
        specs = mixed_fleet()
        specs[1].airborne = False  # FGW 8 landed, disarmed
        async with sim_for(port, specs) as sim:
            proc = await dispatch_process(svc)
            out, err = await finish(proc, 30.0)
            assert proc.returncode == 7, (proc.returncode, err[-2000:])
            res = json.loads(out)
            assert res["action"].startswith("none: FGW not flown: FGW 8: ")
            assert res["preflight"]["8"]["blocked"] and res["preflight"]["1"]["blocked"] is None
            for s in GWS:
                v = sim.by_id[s]
                assert not v.counters.get(f"set_mode_from_{GCS_ID}"), (s, v.counters)
                assert v.last_setpoint_s == -math.inf, s
            assert not any(v.counters.get("param_set") for v in sim.vehicles)

    run(main(), 55)


@pytest.mark.timeout(60)
def test_no_fgw_is_flown_while_one_refuses_offboard_and_the_next_plan_retries():
    """The daemon: FGW 8's first switch to offboard is refused. That transition flies no FGW
    (FGW 1 stays where it is, the power stays raised) instead of waiting for an arrival that
    cannot come; the next plan dispatches again and both FGWs converge."""
    from test_multi_fgw import converged, two_clusters
    from test_service import daemon_and_sim

    from fleet.offboard import ModeResult, ModeStatus

    async def main():
        specs = two_clusters("px4")
        specs[0].start_enu_m = (-24.0, 6.0, 14.0)  # both a few metres from their targets
        specs[1].start_enu_m = (24.0, -6.0, 14.0)
        cfg = cfg_for([2, 3, 4, 5])
        async with daemon_and_sim(specs, cfg, speed=SPEED) as (d, sim):
            assert await until(lambda: d.multi is not None, 10.0)
            port8, refused = d.multi.ports[8], []
            real_start = port8.start_offboard

            async def refuse_once() -> ModeResult:
                if not refused:
                    refused.append(sim.by_id[1].position_enu.copy())
                    return ModeResult(ModeStatus.REJECTED, 8, "offboard", 0.0, detail="test")
                return await real_start()

            port8.start_offboard = refuse_once
            done_at: list = []  # FGW 1's position when the refused transition ended

            def on_phase(name: str, _p) -> None:
                if name == "done" and refused and not done_at:
                    done_at.append(sim.by_id[1].position_enu.copy())

            d.dispatcher.on_phase = on_phase
            assert await until(lambda: bool(done_at), 20.0), "the refused transition never ended"
            assert np.linalg.norm(done_at[0] - refused[0]) < 0.2, (refused, done_at)
            entries = [e for e in d.decisions.since(None, 200) if e.get("detail")]
            assert any("FGW(s) 8 not under offboard control" in e["detail"] for e in entries)
            ok, why = await converged(d, sim, cfg, 30.0)  # dispatched again: both arrive
            assert ok, why

    run(main(), 55)


@pytest.mark.timeout(60)
def test_dispatch_flies_both_fgws_through_their_own_mavsdk(tmp_path):
    """``fgwp-mav dispatch`` with ``fgw_backend = "mavsdk"`` and one URL per FGW: every setpoint
    either FGW receives comes from MAVSDK (component 190; the service's pymavlink link is given
    component 200 here, and the sim records who sent each setpoint), both end at the K-center
    of the truth, the common power is confirmed on every UAV, both are held, exit 0."""
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    port, mports = free_udp_port(), [free_udp_port() for _ in GWS]
    urls = [f"udpin://127.0.0.1:{m}" for m in mports]
    svc = service_toml(
        tmp_path,
        port,
        fleet_extra=f'fgw_backend = "mavsdk"\nfgw_mavsdk_url = {json.dumps(urls)}',
        mavlink_extra="component_id = 200",
    )
    cfg = cfg_for([2, 3, 4, 5])

    async def main():
        specs = [v for v in mixed_fleet() if v.system_id != 8]
        specs.insert(1, VehicleSpec(8, role="fgw", start_enu_m=(22.0, 8.0, 14.0)))  # PX4 too
        more = tuple(("127.0.0.1", m) for m in mports)
        async with sim_for(port, specs, more_gcs=more) as sim:
            senders: dict[int, set[int]] = {s: set() for s in GWS}
            for s in GWS:
                modes = sim.by_id[s].modes
                real = modes.position_target

                def spy(m, s=s, real=real):
                    senders[s].add(m.get_srcComponent())
                    return real(m)

                modes.position_target = spy
            proc = await dispatch_process(svc)
            out, err = await finish(proc, 45.0)
            assert proc.returncode == 0, (proc.returncode, err[-3000:])
            res = json.loads(out)
            assert senders == {1: {190}, 8: {190}}, senders  # MAVSDK's, never the link's 200
            pl = assert_fgws_at_truth(sim, cfg)
            assert set(sim.tx_powers_dbm().values()) == {pl.dispatch_tx_power_dbm}
            assert res["all_confirmed"] and set(res["confirmed"]) == {"1", "2", "3", "4", "5", "8"}
            assert {k: f["hand_over"] for k, f in res["fgws"].items()} == {"1": "hold", "8": "hold"}
            assert sim.by_id[1].mode == "AUTO.LOITER" and sim.by_id[8].mode == "AUTO.LOITER"

    run(main(), 55)


@pytest.mark.timeout(60)
def test_dispatch_flies_one_fgw_through_mavsdk_too(tmp_path):
    """One FGW, ``fgw_backend = "mavsdk"`` with the single URL string: the one shot drives it
    through MAVSDK as well (every setpoint from component 190), exit 0, held at the end."""
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    port, mport = free_udp_port(), free_udp_port()
    svc = service_toml(
        tmp_path,
        port,
        fleet_extra=f'fgw_backend = "mavsdk"\nfgw_mavsdk_url = "udpin://127.0.0.1:{mport}"',
        mavlink_extra="component_id = 200",
        gateway=1,
        faps=(2, 3),
    )

    async def main():
        specs = [v for v in mixed_fleet() if v.system_id in (1, 2, 3)]
        async with sim_for(port, specs, more_gcs=(("127.0.0.1", mport),)) as sim:
            senders: set[int] = set()
            modes = sim.by_id[1].modes
            real = modes.position_target

            def spy(m):
                senders.add(m.get_srcComponent())
                return real(m)

            modes.position_target = spy
            proc = await dispatch_process(svc)
            out, err = await finish(proc, 45.0)
            assert proc.returncode == 0, (proc.returncode, err[-3000:])
            res = json.loads(out)
            assert senders == {190}, senders
            assert res["all_confirmed"] and res["fgw"]["hand_over"] in ("hold", "reposition")
            assert set(sim.tx_powers_dbm().values()) == {res["tx_power_dbm"]}

    run(main(), 55)


@pytest.mark.timeout(60)
def test_mavsdk_backend_flies_both_fgws_through_their_own_mavsdk():
    """``fgw_backend = "mavsdk"`` with two FGWs: each FGW through its own MAVSDK instance and
    System (one URL each; every vehicle is heard on both URLs, and each instance takes only its
    own FGW), never a pymavlink setpoint stream to either; both converge to the K-center of the
    truth with the common power confirmed on every UAV, and both are held at shutdown."""
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    from test_multi_fgw import converged, two_clusters

    from fgwp_mav.service.daemon import Daemon
    from fgwp_mav.service.mavsdk_port import MavsdkPort
    from fleet.mavsdk_backend import MavsdkVehicle

    set_through_mavsdk: list[tuple[int, str, float]] = []  # a spy: the real call, recorded
    real_set_param = MavsdkVehicle.set_param

    async def spy(self, name, value, *a, **kw):
        set_through_mavsdk.append((self.system_id, name, value))
        return await real_set_param(self, name, value, *a, **kw)

    async def main():
        urls = [f"udpin://127.0.0.1:{free_udp_port()}" for _ in GWS]
        cfg = cfg_for(
            [2, 3, 4, 5],
            fleet={"fgw_backend": "mavsdk", "fgw_mavsdk_url": urls},
        )
        specs = two_clusters("px4")
        d = Daemon(cfg)
        box: dict = {}

        def ready(dd: Daemon) -> None:
            sim = SimFleet(
                specs,
                gcs=[
                    dd.fleet.link.local_address,
                    *(("127.0.0.1", int(u.rsplit(":", 1)[1])) for u in urls),
                ],
                origin=ORIGIN,
                speed=SPEED,
            )
            real_time_offboard_loss(sim, SPEED, 2.0)
            box["sim"] = sim
            box["start"] = asyncio.ensure_future(sim.start())

        task = asyncio.create_task(d.run(ready=ready))
        assert await until(lambda: "start" in box, 5.0)
        await box["start"]
        sim: SimFleet = box["sim"]
        sim_task = asyncio.create_task(sim.run())
        pymavlink_streams: set[int] = set()

        async def watch_streams() -> None:
            while True:
                if d.fleet is not None:
                    pymavlink_streams.update(d.fleet.offboard.streams)
                await asyncio.sleep(0.05)

        w = asyncio.create_task(watch_streams())
        try:
            assert await until(lambda: d.multi is not None, 20.0)
            ports = {1: d.dispatcher.port.inner, 8: d.multi.ports[8].inner}
            assert all(isinstance(p, MavsdkPort) for p in ports.values()), ports
            assert {s: p.fgw.system_id for s, p in ports.items()} == {1: 1, 8: 8}
            assert {s: p.fgw.url for s, p in ports.items()} == {1: urls[0], 8: urls[1]}
            ok, why = await converged(d, sim, cfg, 30.0)
            assert ok, why
            assert sim.by_id[1].mode == "OFFBOARD" and sim.by_id[8].mode == "OFFBOARD"
            for s, p in ports.items():  # positions and the FGW's own TX power through MAVSDK
                assert p.fgw.counters.get("positions", 0) > 0, (s, p.fgw.counters)
                last = [v for sid, n, v in set_through_mavsdk if sid == s and n == "WIFI_TXPWR"]
                assert last and last[-1] == sim.by_id[s].tx_power_dbm, (s, set_through_mavsdk)
            assert not pymavlink_streams & set(GWS), pymavlink_streams
        finally:
            w.cancel()
            d.stop()
            await asyncio.wait_for(task, 20.0)
            sim_task.cancel()
            sim.close()
        assert sim.by_id[1].mode == "AUTO.LOITER" and sim.by_id[8].mode == "AUTO.LOITER"

    MavsdkVehicle.set_param = spy  # type: ignore[method-assign]
    try:
        run(main(), 55)
    finally:
        MavsdkVehicle.set_param = real_set_param  # type: ignore[method-assign]


def test_fgw_mavsdk_url_one_per_fgw_named_with_its_source(tmp_path):
    """``fgw_mavsdk_url``: a string for one FGW, a list as long as ``gateway`` for several; a
    wrong one is a one-line error naming the key and where the value came from."""
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    from fgwp_mav.service.config import ConfigError, load_config

    f = tmp_path / "c.toml"
    head = '[fleet]\ngateway = [1, 8]\naccess_points = [2]\nfgw_backend = "mavsdk"\n'
    a, b = "udpin://127.0.0.1:14541", "udpin://127.0.0.1:14542"
    f.write_text(head + f'fgw_mavsdk_url = ["{a}", "{b}"]\n')
    assert load_config(f, {}).fleet.fgw_mavsdk_urls == [a, b]
    for bad, why in (
        (f'"{a}"', "one URL for the 2 FGWs"),
        (f'["{a}"]', "1 URL(s) for the 2 FGW(s)"),
        (f'["{a}", "{a}"]', "the same URL twice"),
    ):
        f.write_text(head + f"fgw_mavsdk_url = {bad}\n")
        with pytest.raises(ConfigError) as e:
            load_config(f, {})
        text = str(e.value)
        assert text.startswith(f"{f}: fleet.fgw_mavsdk_url: ") and why in text, text
        assert "\n" not in text
    f.write_text(head)  # the value from the environment: the variable is named
    env = {"FGWP_FLEET__FGW_MAVSDK_URL": f'["{a}"]'}
    with pytest.raises(ConfigError, match="environment variable FGWP_FLEET__FGW_MAVSDK_URL"):
        load_config(f, env)
    # one FGW: the single string keeps working (and a one-element list too)
    f.write_text(f'[fleet]\ngateway = 1\naccess_points = [2]\nfgw_mavsdk_url = "{a}"\n')
    assert load_config(f, {}).fleet.fgw_mavsdk_urls == [a]


def test_dispatch_table_shows_every_fgw_after_the_move():
    from rich.console import Console

    from fgwp_mav.service.oneshot import OneShotResult, summary_table

    def fgw(sid: int, flavour: str, mode: str, after: list[float]) -> dict:
        return {
            "system_id": sid,
            "flavour": flavour,
            "mode_used": mode,
            "hand_over": "hold",
            "position_after_enu_m": after,
            "target_enu_m": after,
        }

    s = {
        "snapshot": {
            "1": {"position": [-30.0, 0.0, 12.0]},
            "2": {"position": [-44.0, 0.0, 10.0], "demand_mbps": 60.0},
            "8": {"position": [30.0, 0.0, 12.0]},
        },
        "confirmed": {k: {"status": "confirmed", "value": 2.0} for k in ("1", "2", "8")},
        "fgws": {
            "1": fgw(1, "px4", "OFFBOARD", [-38.2, 0.7, 10.0]),
            "8": fgw(8, "ardupilot", "GUIDED", [38.2, -0.7, 10.0]),
        },
        "fgw_target_enu_m": [-38.2, 0.7, 10.0],
        "transition": {"order": [1, 8]},
        "status": "optimal",
        "tx_power_dbm": 2.0,
        "action": "move_then_lower",
        "arrived": True,
    }
    console = Console(width=250, record=True)
    console.print(summary_table(OneShotResult(0, "all confirmed", None, s)))
    text = " ".join(console.export_text().split())
    assert "(-38.2, 0.7, 10.0)" in text and "(38.2, -0.7, 10.0)" in text
    assert "(-30.0, 0.0, 12.0)" not in text and "(30.0, 0.0, 12.0)" not in text
    assert "FGW 1 to (-38.20, 0.70, 10.00) px4 in OFFBOARD, hand-over hold" in text
    assert "FGW 8 to (38.20, -0.70, 10.00) ardupilot in GUIDED, hand-over hold" in text
    assert "flown in the order [1, 8]" in text
    assert "1 │ FGW │ (-38.2, 0.7, 10.0)" in text and "8 │ FGW │ (38.2, -0.7, 10.0)" in text
    assert "2 │ FAP │ (-44.0, 0.0, 10.0)" in text
