"""The operator's terminal view and the structured alarms behind every view."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import shutil
import signal
import struct
import subprocess
import sys
import termios
import threading
import time

import pytest
from aio import free_udp_port
from helpers import ROOT, start, stop
from test_service_processes import service_toml, sim_toml

from fgwp_mav.service.alarms import Alarm, AlarmLog
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.daemon import Daemon


def test_alarm_log_keeps_states_events_and_a_bounded_history():
    log = AlarmLog(history=3)
    log.add(Alarm(1.0, "fgw_lost", "FGW lost", 1, True))
    log.add(Alarm(2.0, "planning", "planning failed", None, None))
    log.add(Alarm(3.0, "fap_lost", "FAP 3 lost", 3, True))
    assert [a.kind for a in log.active()] == ["fgw_lost", "fap_lost"]
    log.add(Alarm(4.0, "fgw_lost", "FGW back", 1, False))
    assert [a.kind for a in log.active()] == ["fap_lost"]
    assert len(log.history) == 3 and log.recent(1)[0].text == "FGW back"
    assert log.counts == {"fgw_lost": 2, "planning": 1, "fap_lost": 1}


def test_daemon_alarm_keeps_the_text_view_and_the_structured_one():
    d = Daemon(ServiceConfig.model_validate({"log": {"decision_log": None}}))
    d._alarm("something odd")  # the old call, as others' code makes it
    d._alarm("pilot took over", kind="operator_override", system_id=1, active=True)
    assert d.state.alarms[-1].endswith("pilot took over") and d.state.alarms[0].endswith(
        "something odd"
    )
    a = d.state.alarm_log.recent(1)[0]
    assert (a.kind, a.system_id, a.active) == ("operator_override", 1, True)
    assert d.state.alarm_log.recent(2)[0].kind == "other"


# --- the live view in a real terminal ------------------------------------------------------------

HEADER = re.compile(r"\bid\s+role\s+mode\s+armed\b")
LOG_LINE = re.compile(r"^\s*(\d\d:\d\d:\d\d\s+)?(INFO|WARNING|ERROR)\s")


def _wait(pred, timeout_s: float, step_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    return pred()


def test_render_colours_lost_negative_margin_and_alarms_and_fits_100_columns():
    from rich.console import Console

    from fgwp_mav.service.view import render

    doc = {
        "plan": {
            "status": "optimal",
            "tx_power_dbm": 12.0,
            "fgw_target_enu_m": [1.0, 2.0, 10.0],
            "age_s": 0.4,
        },
        "counters": {"plans": 9, "dispatches": 2, "errors": 0},
        "last_decision": {"reason": "demand changed", "why": "power 10 -> 12", "action": "move"},
        "alarms": [
            {
                "t": 2.0,
                "kind": "fap_lost",
                "text": "FAP (system 3) lost",
                "system_id": 3,
                "active": True,
            }
        ],
        "active_alarms": [
            {
                "t": 2.0,
                "kind": "fap_lost",
                "text": "FAP (system 3) lost",
                "system_id": 3,
                "active": True,
            }
        ],
        "vehicles": [
            {
                "system_id": 1,
                "role": "fgw",
                "alive": True,
                "mode": "OFFBOARD",
                "armed": True,
                "position_enu_m": [1.0, 2.0, 10.0],
                "demand_mbps": None,
                "tx_power_set_dbm": 12.0,
                "tx_power_confirmed_dbm": 12.0,
                "margin_db": None,
                "mcs": None,
                "loss_10s": 0.0,
                "last_heard_s": 0.1,
                "battery_pct": 76.0,
            },
            {
                "system_id": 2,
                "role": "fap",
                "alive": True,
                "mode": "AUTO.LOITER",
                "armed": True,
                "position_enu_m": [-5.0, -4.0, 8.0],
                "demand_mbps": 40.0,
                "tx_power_set_dbm": 12.0,
                "tx_power_confirmed_dbm": 10.0,
                "margin_db": -1.5,
                "mcs": 4,
                "loss_10s": 0.12,
                "last_heard_s": 0.2,
            },
            {
                "system_id": 3,
                "role": "fap",
                "alive": False,
                "mode": "lost",
                "armed": True,
                "position_enu_m": [5.0, 4.0, 8.0],
                "demand_mbps": 30.0,
                "demand_stale": True,
                "tx_power_set_dbm": None,
                "tx_power_confirmed_dbm": 10.0,
                "margin_db": None,
                "mcs": None,
                "loss_10s": None,
                "last_heard_s": 4.2,
            },
        ],
    }
    con = Console(width=100, record=True, force_terminal=True, color_system="truecolor")
    con.print(render(doc))
    text = con.export_text(clear=False)
    assert all(len(line) <= 100 for line in text.splitlines())
    assert "demand changed" in text and "move" in text and "power 10 -> 12" in text
    assert "LOST" in text and "FAP (system 3) lost" in text and "-1.5" in text and "12%" in text
    ansi = con.export_text(styles=True)
    assert re.search(r"\x1b\[[0-9;]*31m[^\x1b]*-1\.5", ansi) or re.search(
        r"\x1b\[1;31m-1\.5", ansi
    ), "negative margin not red"
    assert re.search(r"\x1b\[[0-9;]*41m[^\x1b]*ALARM fap_lost", ansi), "active alarm not on red"
    assert re.search(r"\x1b\[[0-9;]*31m[^\x1b]*LOST", ansi), "lost vehicle not red"


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux: sudo apt-get install -y tmux")
def test_live_view_in_tmux_keeps_log_lines_above_the_table(tmp_path):
    port = free_udp_port()
    sim = start(
        "sim", "--config", str(sim_toml(tmp_path, port, speed=2.0)), "--status-period-s", "5"
    )
    svc = service_toml(tmp_path, port)
    session = f"fgwp-view-{os.getpid()}"
    env = f"PYTHONPATH={os.environ.get('PYTHONPATH', ROOT)}"
    cmd = (
        f"cd {ROOT} && env -u COLUMNS -u LINES {env} {sys.executable} -m fgwp_mav.cli daemon "
        f"--config {svc}; sleep 30"
    )
    tmux = ["tmux", "-L", session]  # a tmux server of our own
    subprocess.run(
        [*tmux, "new-session", "-d", "-s", session, "-x", "100", "-y", "45", cmd], check=True
    )
    screen = ""
    try:

        def shot() -> str:
            return subprocess.run(
                [*tmux, "capture-pane", "-p", "-t", session], capture_output=True, text=True
            ).stdout

        def ready() -> str | None:
            s = shot()
            dispatched = "dispatched" in s  # an INFO line logged while the table is live
            rows = all(re.search(rf"^\s*{n}\s+(FGW|FAP)\b", s, re.M) for n in (1, 2, 3, 4))
            return s if dispatched and rows else None

        screen = _wait(ready, 60.0) or shot()
        assert ready() or "dispatched" in screen, screen
        lines = screen.splitlines()
        heads = [i for i, line in enumerate(lines) if HEADER.search(line)]
        assert len(heads) == 1, f"the table header once, not {len(heads)} times:\n{screen}"
        logs = [i for i, line in enumerate(lines) if LOG_LINE.search(line) or "dispatched" in line]
        assert logs and max(logs) < heads[0], f"a log line inside the table:\n{screen}"
        for line in lines[heads[0] + 1 :]:
            assert not LOG_LINE.search(line), f"a log line inside the table:\n{screen}"
        assert "last decision:" in screen and "plan " in screen
        assert all(len(line) <= 100 for line in lines)
        assert "Traceback" not in screen
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)
        sock = os.path.join(os.environ.get("TMUX_TMPDIR", "/tmp"), f"tmux-{os.getuid()}", session)
        if os.path.exists(sock):
            os.unlink(sock)  # our server's socket, left behind by kill-server
        stop(sim, signal.SIGINT)
        (tmp_path / "screen.txt").write_text(screen)


def test_terminal_gone_no_traceback_the_daemon_carries_on_and_stops_cleanly(tmp_path):
    """The SSH drop: the pty's far end closes (EIO on stdout). The view stops, the log goes back to
    stderr (a file here), planning goes on, SIGTERM still stops it cleanly."""
    port = free_udp_port()
    log = tmp_path / "decisions.jsonl"
    sim = start(
        "sim", "--config", str(sim_toml(tmp_path, port, speed=2.0)), "--status-period-s", "5"
    )
    svc = service_toml(tmp_path, port, log=log)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 100, 0, 0))
    err = open(tmp_path / "stderr.txt", "w")
    daemon = subprocess.Popen(
        [sys.executable, "-m", "fgwp_mav.cli", "daemon", "--config", str(svc)],
        stdin=slave,
        stdout=slave,
        stderr=err,
        cwd=ROOT,
        start_new_session=True,
    )
    os.close(slave)
    seen = bytearray()
    closed = threading.Event()

    def drain() -> None:  # the terminal: read everything until it is hung up
        while not closed.is_set():
            try:
                chunk = os.read(master, 65536)
            except OSError:
                return
            if not chunk:
                return
            seen.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        assert _wait(
            lambda: b"loss 10s" in seen and log.exists() and log.stat().st_size > 0, 40.0
        ), bytes(seen[-2000:])
        closed.set()
        os.close(master)  # the terminal goes away
        lines_then = len(log.read_text().splitlines())
        assert _wait(lambda: "terminal gone" in (tmp_path / "stderr.txt").read_text(), 20.0)
        assert _wait(lambda: len(log.read_text().splitlines()) > lines_then + 2, 20.0), (
            "planning stopped"
        )
        assert daemon.poll() is None
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(20) == 0
        text = (tmp_path / "stderr.txt").read_text()
        assert "Traceback" not in text and "Logging error" not in text, text[-3000:]
        assert "shutdown: FGW hold" in text  # the log carried on, to stderr, through the shutdown
    finally:
        if daemon.poll() is None:
            daemon.kill()
        err.close()
        stop(sim, signal.SIGINT)
