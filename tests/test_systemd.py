"""Running under systemd: the sd_notify protocol to a fake NOTIFY_SOCKET (in-process and from the
real daemon process), the watchdog's liveness rule against a wedged planner, the unit file, and
where the configuration is found."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from aio import free_udp_port, run, until
from helpers import ROOT, start, stop
from test_service import daemon_and_sim, fap_specs, service_cfg
from test_service_processes import service_toml, sim_toml

from fgwp_mav.service.locate import config_path
from fgwp_mav.service.systemd import Notifier, supervise

UNIT = ROOT / "configs" / "fgwp-mav.service"


@contextlib.contextmanager
def notify_socket(tmp_path: Path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.setblocking(False)
    try:
        yield s, str(path)
    finally:
        s.close()


async def receive(s: socket.socket, into: list[tuple[float, str]]) -> None:
    loop = asyncio.get_running_loop()
    while True:
        data = await loop.sock_recv(s, 4096)
        into.append((time.monotonic(), data.decode()))


def test_notifier_from_env_watchdog_only_for_this_process():
    assert Notifier.from_env({}) is None
    n = Notifier.from_env({"NOTIFY_SOCKET": "@fgwp-test", "WATCHDOG_USEC": "4000000"})
    assert n is not None and n.watchdog_s == 4.0 and n.address == "\0fgwp-test"
    n.close()
    n = Notifier.from_env(
        {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}
    )
    assert n is not None and n.watchdog_s is None  # the watchdog is for another process
    assert not n.notify("READY=1")  # no such socket: logged, not raised
    n.close()


def test_ready_watchdog_stopping_and_a_wedged_planner_stops_the_pings(tmp_path):
    watchdog_s = 1.0

    async def main():
        specs = fap_specs(3, seed=5)
        cfg = service_cfg([2, 3, 4])
        with notify_socket(tmp_path) as (sock, path):
            got: list[tuple[float, str]] = []
            rx = asyncio.create_task(receive(sock, got))
            async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
                n = Notifier(path, watchdog_s)
                link_open = asyncio.Event()
                sup = asyncio.create_task(supervise(d, n, link_open))
                await asyncio.sleep(0.3)
                assert got == [], "READY=1 before the fleet link is open"
                link_open.set()
                assert await until(lambda: sum(m == "WATCHDOG=1" for _, m in got) >= 3, 10.0), got
                assert got[0][1].startswith("READY=1")
                # wedge the planner: the next plan never returns
                wedged = asyncio.Event()
                wedged_at: list[float] = []

                async def stuck(*_a, **_k):
                    wedged_at.append(time.monotonic())
                    await wedged.wait()

                d._plan_once = stuck  # type: ignore[method-assign]
                assert await until(lambda: bool(wedged_at), 5.0)
                await asyncio.sleep(3 * watchdog_s)
                pings = [t for t, m in got if m == "WATCHDOG=1"]
                assert pings and pings[-1] <= wedged_at[0] + watchdog_s + 0.05, (
                    pings[-3:],
                    wedged_at,
                )
                assert time.monotonic() - pings[-1] >= 2 * watchdog_s - 0.2  # and they stay stopped
                d.stop()
                assert await until(lambda: any(m.startswith("STOPPING=1") for _, m in got), 5.0), (
                    got
                )
                await asyncio.wait_for(sup, 5.0)
                n.close()
            rx.cancel()

    run(main(), 60)


def test_daemon_process_notifies_ready_watchdog_and_stopping_config_from_env(tmp_path):
    port = free_udp_port()
    sim = start(
        "sim", "--config", str(sim_toml(tmp_path, port, speed=2.0)), "--status-period-s", "5"
    )
    svc = service_toml(tmp_path, port, log=tmp_path / "decisions.jsonl")

    async def main():
        with notify_socket(tmp_path) as (sock, path):
            got: list[tuple[float, str]] = []
            rx = asyncio.create_task(receive(sock, got))
            env = {
                **os.environ,
                "NOTIFY_SOCKET": path,
                "WATCHDOG_USEC": "1000000",
                "FGWP_CONFIG": str(svc),
            }
            daemon = start("daemon", "--no-live", env=env)  # no --config: $FGWP_CONFIG
            try:
                assert await until(lambda: any(m.startswith("READY=1") for _, m in got), 20.0), got
                assert await until(lambda: sum(m == "WATCHDOG=1" for _, m in got) >= 3, 10.0), got
                assert await until(
                    lambda: (tmp_path / "decisions.jsonl").exists(), 10.0
                )  # its config
                daemon.send_signal(signal.SIGTERM)
                assert await until(lambda: any(m.startswith("STOPPING=1") for _, m in got), 10.0), (
                    got
                )
                rc = await asyncio.to_thread(daemon.wait, 20)
                assert rc == 0, daemon.stderr.read()[-2000:]
            finally:
                stop(daemon)
                rx.cancel()

    try:
        run(main(), 60)
    finally:
        stop(sim, signal.SIGINT)


def test_config_found_as_option_then_env_then_etc(tmp_path):
    etc = tmp_path / "config.toml"
    assert config_path("a.toml", {"FGWP_CONFIG": "b.toml"}, etc) == "a.toml"
    assert config_path(None, {"FGWP_CONFIG": "b.toml"}, etc) == "b.toml"
    assert config_path(None, {}, etc) is None  # no system file: the built-in defaults
    etc.write_text("")
    assert config_path(None, {}, etc) == str(etc)


def test_unit_file_is_a_notify_service_with_a_watchdog_and_verifies(tmp_path):
    text = UNIT.read_text()
    for line in (
        "Type=notify",
        "Restart=on-failure",
        "After=network-online.target",
        "Wants=network-online.target",
        "NotifyAccess=main",
    ):
        assert f"\n{line}\n" in text, line
    assert any(
        ln.startswith("WatchdogSec=") and int(ln.split("=")[1]) > 0 for ln in text.splitlines()
    )
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("no systemd-analyze here (apt-get install systemd) to verify the unit")
    exe = Path(sys.executable).with_name("fgwp-mav")
    if not exe.exists():
        pytest.skip(f"{exe} not installed (pip install -e .) for ExecStart")
    unit = tmp_path / "fgwp-mav.service"
    unit.write_text(text.replace("/usr/local/bin/fgwp-mav", str(exe)))
    r = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    ours = [ln for ln in (r.stdout + r.stderr).splitlines() if "fgwp-mav.service" in ln]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr
