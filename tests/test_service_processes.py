"""The service as real processes: `fgwp-mav sim`, `fgwp-mav daemon` (killed and restarted
mid-flight), `fgwp-mav dispatch`, a key-less injector process; and the demo."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
from aio import free_udp_port, free_udp_port_block, run, until
from helpers import PY, cli, start, stop
from test_service import ORIGIN

from fgwp_mav.service.decision_log import read_decisions
from fleet import Fleet, FleetConfig, LinkConfig, parse_endpoint

KEY = bytes(range(7, 39))


def sim_toml(
    tmp: Path,
    gcs_port: int,
    *,
    base_port: int | None = None,
    speed: float = 2.0,
    key: str | None = None,
) -> Path:
    """The sim's config: an FGW and three FAPs sending to ``gcs_port``. Each vehicle listens on
    ``base_port`` + its system id, or (None) on an ephemeral port: a fixed port may already be
    held by another process."""
    p = tmp / "sim.toml"
    p.write_text(
        textwrap.dedent(f"""
        [sim]
        gcs = "127.0.0.1:{gcs_port}"
        speed = {speed}
        {"" if base_port is None else f"base_port = {base_port}"}
        {"signing_key_file = '" + key + "'" if key else ""}
        [fgw]
        position = [0.0, 0.0, 6.0]
        [[fap]]
        system_id = 2
        position = [-6.0, -5.0, 8.0]
        demand = {{ kind = "constant", mbps = 120.0 }}
        [[fap]]
        system_id = 3
        position = [6.0, -4.0, 20.0]
        demand = {{ kind = "constant", mbps = 90.0 }}
        [[fap]]
        system_id = 4
        position = [2.0, 6.5, 12.0]
        demand = {{ kind = "constant", mbps = 60.0 }}
    """)
    )
    return p


def service_toml(
    tmp: Path, port: int, *, key: str | None = None, log: Path | None = None, faps="[2, 3, 4]"
) -> Path:
    p = tmp / "service.toml"
    p.write_text(
        textwrap.dedent(f"""
        [mavlink]
        listen = "udpin:127.0.0.1:{port}"
        {"signing_key_file = '" + key + "'" if key else ""}
        [fleet]
        gateway = 1
        access_points = {faps}
        [planner]
        period_s = 0.5
        [log]
        decision_log = "{log or (tmp / "decisions.jsonl")}"
    """)
    )
    return p


async def observer(base_port: int, n: int):
    """Our own fleet link, talking first to each simulated vehicle's socket (udpout peers), so it
    sees what the vehicles report without being the daemon."""
    cfg = FleetConfig(
        link=LinkConfig(
            peers=tuple(
                parse_endpoint(f"udpout:127.0.0.1:{base_port + s}") for s in range(1, n + 1)
            ),
            system_id=200,
        ),
        origin=ORIGIN,
    )
    return Fleet.open(cfg)


def last_target(log: Path) -> tuple[list[float], float] | None:
    if not log.exists():
        return None
    from fgwp_mav.service.decision_log import read_decisions

    for e in reversed(list(read_decisions(log))):  # full and delta lines, rebuilt
        if e.get("all_confirmed") and e.get("arrived"):
            return e["fgw_target_enu_m"], e["tx_power_dbm"]
    return None


def test_daemon_killed_mid_flight_restarts_and_recovers(tmp_path):
    port, base = free_udp_port(), free_udp_port_block(4)  # the observer talks to B + id
    log = tmp_path / "decisions.jsonl"
    sim = start(
        "sim",
        "--config",
        str(sim_toml(tmp_path, port, base_port=base, speed=1.0)),
        "--status-period-s",
        "5",
    )
    svc = service_toml(tmp_path, port, log=log)
    daemon = start("daemon", "--config", str(svc), "--no-live")

    async def main():
        async with await observer(base, 4) as obs:
            assert not await obs.wait_for_vehicles([1, 2, 3, 4], 10.0, need_position=True)
            # wait until the FGW is on its way (offboard, moving), then kill the daemon hard
            assert await until(lambda: obs.registry.vehicle(1).mode == "OFFBOARD", 15.0)
            await asyncio.sleep(0.5)
            daemon.send_signal(signal.SIGKILL)
            daemon.wait(10)
            # PX4 without setpoints: AUTO.LOITER after COM_OF_LOSS_T, mid-flight
            assert await until(lambda: obs.registry.vehicle(1).mode == "AUTO.LOITER", 5.0)
            p_mid = np.array(obs.registry.snapshot()[1].position_enu_m)
            restarted = start("daemon", "--config", str(svc), "--no-live")
            try:
                assert await until(lambda: last_target(log) is not None, 30.0), (
                    "never converged after restart"
                )
                target, power = last_target(log)
                assert await until(
                    lambda: (
                        np.linalg.norm(np.array(obs.registry.snapshot()[1].position_enu_m) - target)
                        < 0.5
                    ),
                    3.0,
                )
                assert np.linalg.norm(p_mid - target) > 0.3  # it really was stopped mid-flight
                for s in (1, 2, 3, 4):  # every UAV holds the dispatched power (read by us)
                    r = await obs.params.get(s, 191, "WIFI_TXPWR")
                    assert r.ok and r.value == power, (s, r)
            finally:
                out, err = stop(restarted)
            assert restarted.returncode == 0, err[-2000:]
            assert await until(
                lambda: obs.registry.vehicle(1).mode == "AUTO.LOITER", 5.0
            )  # held on SIGTERM

    try:
        run(main(), 90)
    finally:
        stop(daemon)
        stop(sim, signal.SIGINT)


def test_signed_fleet_ignores_a_keyless_injector_and_counts_it(tmp_path):
    keyf = tmp_path / "fleet.key"
    keyf.write_text(KEY.hex())
    keyf.chmod(0o600)  # the service refuses a world-readable key
    port = free_udp_port()
    sim = start(
        "sim",
        "--config",
        str(sim_toml(tmp_path, port, speed=2.0, key=str(keyf))),
        "--status-period-s",
        "5",
    )
    svc = service_toml(tmp_path, port, key=str(keyf))
    metrics_port = free_udp_port()
    svc.write_text(svc.read_text() + f'\n[metrics]\nlisten = "127.0.0.1:{metrics_port}"\n')
    daemon = start("daemon", "--config", str(svc), "--no-live")
    injector = textwrap.dedent(f"""
        import os, socket, time
        from pymavlink.dialects.v20 import common as m
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fake = m.MAVLink(None, 2, 191)
        wrong = m.MAVLink(None, 2, 1)
        wrong.signing.secret_key = bytes(32); wrong.signing.sign_outgoing = True
        wrong.signing.timestamp = int((time.time() - 1420070400) * 100000)
        for i in range(200):
            demand = fake.named_value_float_encode(0, b"DEM_MBPS", 900.0)
            s.sendto(demand.pack(fake), ("127.0.0.1", {port}))
            pos = wrong.global_position_int_encode(
                0, 411000000, -86000000, 500000, 400000, 0, 0, 0, 0
            )
            s.sendto(pos.pack(wrong), ("127.0.0.1", {port}))
            time.sleep(0.005)
    """)
    try:
        log = tmp_path / "decisions.jsonl"
        deadline = time.time() + 30
        while time.time() < deadline and last_target(log) is None:
            time.sleep(0.2)
        before = last_target(log)
        assert before is not None, stop(daemon)[1][-3000:]
        r = subprocess.run([PY, "-c", injector], timeout=30)  # a process without the key
        assert r.returncode == 0
        time.sleep(1.5)
        import urllib.request

        text = (
            urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5)
            .read()
            .decode()
        )
        assert 'fgwp_link_dropped_total{reason="unsigned"} 200' in text, text
        assert 'fgwp_link_dropped_total{reason="bad_signature"} 200' in text, text
        lines = list(read_decisions(log))
        assert lines and all(
            (e["snapshot"].get("2") or {}).get("demand_mbps") in (None, 120.0) for e in lines
        )
        assert last_target(log) == before  # nothing moved
    finally:
        out, err = stop(daemon)
        stop(sim, signal.SIGINT)
    assert daemon.returncode == 0, err[-2000:]


def test_dispatch_one_shot_confirms_prints_json_and_names_missing_faps(tmp_path):
    port = free_udp_port()
    sim = start(
        "sim", "--config", str(sim_toml(tmp_path, port, speed=3.0)), "--status-period-s", "5"
    )
    try:
        svc = service_toml(tmp_path, port)
        r = cli(
            "dispatch",
            "--config",
            str(svc),
            "--json",
            "--wait-arrival",
            "--timeout",
            "10",
            timeout_s=90,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        out = json.loads(r.stdout)
        assert out["all_confirmed"] and out["arrived"] and out["status"] == "optimal"
        assert set(out["confirmed"]) == {"1", "2", "3", "4"}
        assert all(c["value"] == out["tx_power_dbm"] for c in out["confirmed"].values())
        svc2 = service_toml(tmp_path, port, faps="[2, 3, 4, 9]")
        r = cli("dispatch", "--config", str(svc2), "--timeout", "1.5", timeout_s=60)
        assert r.returncode == 3 and "FAP 9" in r.stderr and "FAP 2" not in r.stderr
        svc3 = service_toml(tmp_path, port, faps='"auto"')
        r = cli("dispatch", "--config", str(svc3), "--json", "--timeout", "2", timeout_s=60)
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads(r.stdout)["faps"] == [2, 3, 4]
    finally:
        stop(sim, signal.SIGINT)


def test_daemon_bad_config_one_line_naming_the_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[planner]\nperiod_s = -1\n")
    r = cli("daemon", "--config", str(f), timeout_s=30)
    assert r.returncode == 1 and "planner.period_s" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_demo_smoke(tmp_path):
    # 10 s at speed 3: 30 simulated s, the first placement and the demand rise at 20 s re-planned
    # (raise, move, lower) with some 3 s to spare; the FAP's own move at 35 s is not reached
    r = cli("demo", "--duration-s", "10", "--speed", "3", "--out", str(tmp_path), timeout_s=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert (
        s["dispatches"] >= 1
        and all(s["served"].values())
        and s["fgw_mode_after_stop"] == "AUTO.LOITER"
    )
    assert (
        s["lowest_margin_while_moving_db"] and min(s["lowest_margin_while_moving_db"].values()) >= 0
    )
    assert (tmp_path / "demo.png").stat().st_size > 20_000
    assert "fgwp-mav demo" in r.stdout


def test_bench_service_smoke(tmp_path):
    r = cli(
        "bench-service",
        "--repeats",
        "8",
        "--seconds",
        "1",
        "--small",
        "4",
        "--big",
        "6",
        "--calm-periods",
        "600",  # 10 minutes of the calm-flight trace (an hour in a real run)
        "--out",
        str(tmp_path),
        timeout_s=180,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((tmp_path / "bench-service.json").read_text())
    assert (
        res["notes"] == []
        and 0 < res["plan_to_wire_ms"] < 100
        and 0 < res["all_confirmed_ms"] < 500
    )
    assert 0 < res["daemon_cpu_share"] < 1 and res["daemon_messages_per_s"] > 50
    assert res["calm_trace_periods"] == 600 and len(res["calm_trace"]) == 600
    assert res["moves_per_hour_calm"] < res["moves_per_hour_optimal"]  # today's rule shuttles
