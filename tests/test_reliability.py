"""Reliability under faults and hostile input (issue 12): plausibility gates, rate-limited logs,
the decision log (rotation, full/delta lines, a really full disk), start-up errors as one line
(real processes), SIGHUP, the planning period on absolute deadlines, planning-error back-off."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import textwrap
import time
import urllib.request
from pathlib import Path

import pytest
from aio import free_udp_port, free_udp_port_block, run, until
from helpers import PY, ROOT, cli, start, stop
from test_service import ORIGIN, daemon_and_sim, fap_specs, service_cfg
from test_service_processes import observer, service_toml, sim_toml

from fgwp_mav.service.backoff import RepeatedFailure, backoff_delay_s
from fgwp_mav.service.config import ConfigError, load_config
from fgwp_mav.service.decision_log import DecisionLog, apply_diff, dict_diff, read_decisions
from fgwp_mav.service.planner import Fix, implausible_position, next_fixes, plan, select_faps
from fgwp_mav.service.radio_limits import max_demand_mbps
from fleet.modes import Flavour
from fleet.ratelimit import RateLimitedLog
from fleet.registry import Registry, VehicleSnapshot


def snap_of(s: int, pos=(0.0, 0.0, 10.0), demand=30.0, age_s=0.1, target=None) -> VehicleSnapshot:
    return VehicleSnapshot(
        s,
        Flavour.PX4,
        "AUTO.LOITER",
        True,
        True,
        pos,
        age_s,
        target,
        0.1 if target else None,
        demand,
        0.5,
        False,
    )


# --- part 2: plausibility ------------------------------------------------------------------------


def test_a_fap_far_from_the_venue_is_left_out_with_the_reason():
    cfg = service_cfg([2, 3, 4], planner={"max_distance_from_venue_m": 100.0})
    snap = {
        1: snap_of(1, demand=None),
        2: snap_of(2, (3.0, 0.0, 8.0)),
        3: snap_of(3, (-917e3, 5643e3, -3543e3)),  # what an unsigned spoofer sent
        4: snap_of(4, (0.0, 0.0, 9.0), target=(7.5 + 150.0, 0.0, 9.0)),
    }
    faps, excluded = select_faps(cfg, snap)
    assert [f.system_id for f in faps] == [2]
    assert excluded[3].startswith("implausible position:") and "from the venue" in excluded[3]
    assert excluded[4].startswith("target: implausible position: 150 m")
    p = plan(cfg, snap)
    assert p.excluded[3] == excluded[3] and [f.system_id for f in p.faps] == [2]
    # just inside the neighbourhood: planned
    near = {**snap, 3: snap_of(3, (7.5 + 99.0, 0.0, 10.0)), 4: snap_of(4, (0.0, 0.0, 9.0))}
    assert [f.system_id for f in select_faps(cfg, near)[0]] == [2, 3, 4]


def test_a_jump_faster_than_the_max_speed_is_left_out_until_it_is_possible():
    cfg = service_cfg([2], planner={"max_speed_m_s": 10.0})
    prev = {2: Fix((0.0, 0.0, 10.0), at_s=100.0)}
    # 40 m in 1 s at 10 m/s (+ 2 m of GPS slack): implausible
    assert "implausible jump: 40.0 m in 1.00 s" in implausible_position(
        cfg, (40.0, 0.0, 10.0), 101.0, prev[2]
    )
    faps, excluded = select_faps(
        cfg, {2: snap_of(2, (40.0, 0.0, 10.0), age_s=0.0)}, prev, now_s=101.0
    )
    assert faps == [] and excluded[2].startswith("implausible jump")
    # 11 m in 1 s: 10 m/s plus the slack: plausible
    assert select_faps(cfg, {2: snap_of(2, (11.0, 0.0, 10.0), age_s=0.0)}, prev, now_s=101.0)[0]
    # the same 40 m five seconds later is possible at 10 m/s: accepted, and becomes the reference
    snap = {2: snap_of(2, (40.0, 0.0, 10.0), age_s=0.5)}
    p = plan(cfg, snap, fixes=prev, now_s=105.5)
    assert [f.system_id for f in p.faps] == [2]
    fixes = next_fixes(prev, p, snap, 105.5)
    assert fixes[2] == Fix((40.0, 0.0, 10.0), 105.0)
    # without fixes (no history) only the distance gate applies
    assert select_faps(cfg, {2: snap_of(2, (40.0, 0.0, 10.0))})[0]


def test_a_demand_beyond_the_channel_capacity_is_dropped_and_counted(caplog):
    cfg = service_cfg([2], radio={"mcs_table": "vht80"}, planner={"max_demand_factor": 2.0})
    assert max_demand_mbps(cfg) == pytest.approx(2 * 390.0)
    t = [0.0]
    reg = Registry(ORIGIN, clock=lambda: t[0], max_demand_mbps=max_demand_mbps(cfg))

    class Demand:
        def __init__(self, value: float):
            self.name, self.value = b"DEM_MBPS", value

        def get_type(self):
            return "NAMED_VALUE_FLOAT"

        def get_srcSystem(self):
            return 2

        def get_srcComponent(self):
            return 191

    with caplog.at_level(logging.WARNING, "fleet.registry"):
        reg.on_message(Demand(120.0), ("127.0.0.1", 1), 0.0)
        for _ in range(50):  # a flood of implausible demands: counted, logged once
            reg.on_message(Demand(1e6), ("127.0.0.1", 1), 0.0)
        reg.on_message(Demand(float("nan")), ("127.0.0.1", 1), 0.0)
    assert reg.systems[2].demand_mbps.value == 120.0
    assert reg.counters["invalid_demand"] == 51
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "above max_demand_mbps (780:" in lines[0]
    t[0] = 11.0  # the next one after the period says how many were suppressed
    with caplog.at_level(logging.WARNING, "fleet.registry"):
        reg.on_message(Demand(1e12), ("127.0.0.1", 1), 11.0)
    assert "(50 similar suppressed" in caplog.records[-1].getMessage()


# --- part 3: logs that cannot drown the node -----------------------------------------------------


def test_rate_limited_log_counts_what_it_suppressed(caplog):
    t = [0.0]
    lim = RateLimitedLog(logging.getLogger("t.rl"), 5.0, clock=lambda: t[0], max_keys=3)
    with caplog.at_level(logging.INFO, "t.rl"):
        assert lim.info("a", "peer %s", "a")
        assert not any(lim.info("a", "peer %s", "a") for _ in range(9))
        assert lim.info("b", "peer %s", "b")  # another key is not held back
        t[0] = 5.0
        assert lim.info("a", "peer %s", "a")
        for k in "cdefg":  # a spoofer inventing keys cannot grow the table
            lim.info(k, "peer %s", k)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[:3] == ["peer a", "peer b", "peer a (9 similar suppressed in the last 5 s)"]
    assert lim.suppressed_total == 9 and len(lim._last_s) == 3


def test_repeated_failure_backs_off_exponentially_and_logs_the_traceback_once(caplog):
    assert [backoff_delay_s(n, 0.5, 4.0) for n in range(6)] == [0.0, 0.5, 1.0, 2.0, 4.0, 4.0]
    g = RepeatedFailure(
        logging.getLogger("t.bo"), "planning", base_s=0.5, cap_s=4.0, repeat_log_period_s=60.0
    )
    with caplog.at_level(logging.INFO, "t.bo"):
        assert g.failed(ValueError("bad table"), 0.0)
        assert not g.may_run(0.4) and g.may_run(0.5)
        assert not g.failed(ValueError("bad table"), 0.5)  # the same error: no new alarm
        assert g.retry_at_s == 1.5
        for _ in range(20):
            g.failed(ValueError("bad table"), 2.0)
        assert g.failed(KeyError("other"), 3.0)  # a different error is news again
        g.succeeded()
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 2 and g.total == 23 and g.may_run(3.0)
    assert len(caplog.records) <= 5 and "recovered after 23" in caplog.records[-1].getMessage()


def test_decision_log_delta_lines_rebuild_the_full_entries_and_rotate(tmp_path):
    path = tmp_path / "d.jsonl"
    dl = DecisionLog(path, max_bytes=40_000, keep=2, full_every=10)
    snapshot = {
        str(s): {
            "alive": True,
            "mode": "AUTO.LOITER",
            "position": [s, 0.0, 10.0],
            "demand_mbps": 10.0,
        }
        for s in range(2, 102)
    }
    written = []
    for i in range(120):
        snapshot["5"] = {**snapshot["5"], "position": [5.0, i * 0.01, 10.0]}  # one FAP moves
        if i == 50:
            del snapshot["7"]  # one is gone: a full line
        e = {
            "t": i,
            "reason": "period",
            "snapshot": json.loads(json.dumps(snapshot)),
            "faps": sorted(snapshot),
            "excluded": {"7": "lost"} if i >= 50 else {},
            "tx_power_dbm": 12.0,
        }
        written.append(e)
        dl.submit(e)
    assert dl.close() and dl.errors == 0 and dl.lines == 120
    assert dl.rotations >= 2 and not (tmp_path / "d.jsonl.3").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.jsonl", "d.jsonl.1", "d.jsonl.2"]
    kept = list(read_decisions(path, rotated=True))
    assert kept == written[-len(kept) :] and len(kept) < 120  # the oldest file was deleted
    raw = [
        json.loads(x)
        for f in ("d.jsonl.2", "d.jsonl.1", "d.jsonl")
        for x in (tmp_path / f).read_text().splitlines()
    ]
    full = [len(json.dumps(r)) for r in raw if r["kind"] == "full"]
    delta = [len(json.dumps(r)) for r in raw if r["kind"] == "delta"]
    assert delta and max(delta) < min(full) / 10  # a line's size follows what changed
    for f in ("d.jsonl.2", "d.jsonl.1", "d.jsonl"):  # every file starts with a full line
        assert json.loads((tmp_path / f).read_text().splitlines()[0])["kind"] == "full"
    old = {"a": 1, "b": {"c": [1, 2], "d": None}, "e": {}}
    new = {"a": 1, "b": {"c": [1, 3]}, "f": 2}
    assert apply_diff(old, dict_diff(old, new)) == new


def test_a_torn_tail_is_cut_at_open_and_skipped_by_the_reader(tmp_path):
    path = tmp_path / "d.jsonl"
    path.write_text(
        '{"kind":"full","seq":0,"t":1}\n{"kind":"delta","seq":1,"t":2,"delta":{}}\n{"kind":"fu'
    )
    assert [e["t"] for e in read_decisions(path)] == [1, 2]  # the torn line is not an entry
    dl = DecisionLog(path)
    dl.submit({"t": 3, "snapshot": {"2": {"alive": True}}})
    assert dl.close()
    lines = path.read_text().splitlines()
    assert (
        len(lines) == 3 and json.loads(lines[2])["kind"] == "full"
    )  # the torn bytes are gone; a new run starts full
    assert [e["t"] for e in read_decisions(path)] == [1, 2, 3]


def test_an_oserror_inside_the_taskgroup_becomes_one_startup_line():
    from fgwp_mav.service.startup import StartupError, one_line_startup_error

    eg = ExceptionGroup("tg", [OSError(98, "Address already in use")])
    one = one_line_startup_error(BaseExceptionGroup("outer", [eg, asyncio.CancelledError()]))
    assert isinstance(one, StartupError) and str(one) == "cannot start: Address already in use"
    assert (
        one_line_startup_error(ExceptionGroup("tg", [ValueError("a bug")])) is None
    )  # its traceback goes through
    assert one_line_startup_error(ExceptionGroup("tg", [OSError(1, "x"), OSError(2, "y")])) is None


@contextlib.contextmanager
def tiny_tmpfs(tmp_path: Path, size: str = "64k"):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(mnt: Path) -> Path:
    """Fill the filesystem to the last byte (ENOSPC for the next write)."""
    filler = mnt / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for chunk in (4096, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"x" * chunk)
    finally:
        os.close(fd)
    return filler


def test_decision_log_on_a_really_full_disk_holds_lines_never_tears_one_and_catches_up(tmp_path):
    with tiny_tmpfs(tmp_path) as mnt:
        alarms: list[str] = []
        path = mnt / "d.jsonl"
        dl = DecisionLog(
            path, buffer_lines=5, retry_s=0.05, full_every=1000, on_alarm=alarms.append
        )
        big = "y" * 3000
        dl.submit({"t": 0, "note": big})
        assert dl.wait_written(5.0) and dl.lines == 1
        filler = fill(mnt)
        for i in range(1, 9):
            dl.submit({"t": i, "note": big})
        deadline = time.monotonic() + 10
        while dl.errors < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert dl.errors >= 3 and dl.failing and dl.held >= 1
        # not a torn byte: the file ends with the first whole line
        assert path.read_bytes().endswith(b"\n") and len(path.read_text().splitlines()) == 1
        assert dl.dropped == 3  # 8 lines for a buffer of 5
        filler.unlink()  # space returns
        assert dl.wait_written(10.0)
        assert not dl.failing and dl.close() is False  # False: some were dropped (and said so)
        entries = list(read_decisions(path))
        assert [e["t"] for e in entries] == [
            0,
            1,
            5,
            6,
            7,
            8,
        ]  # in order; 2-4 dropped (the oldest held)
        assert entries[2]["dropped_before"] == 3
        assert alarms[0].startswith(f"decision log {path}: write failed: No space left on device")
        assert "writing again" in alarms[-1]


# --- part 5: start-up errors are one line (real processes) ----------------------------------------


def _daemon_startup_line(tmp_path: Path, name: str, toml: str) -> subprocess.Popen:
    f = tmp_path / f"{name}.toml"
    f.write_text(textwrap.dedent(toml))
    return subprocess.Popen(
        [PY, "-m", "fgwp_mav.cli", "daemon", "--no-live", "--config", str(f)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def test_startup_errors_are_one_line_naming_the_key_and_exit_1(tmp_path):
    udp_taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp_taken.bind(("127.0.0.1", 0))
    tcp_taken = socket.socket()
    tcp_taken.bind(("127.0.0.1", 0))
    tcp_taken.listen()
    free = free_udp_port()
    log = f'[log]\ndecision_log = "{tmp_path / "d.jsonl"}"\n'
    ok_listen = f'[mavlink]\nlisten = "udpin:127.0.0.1:{free}"\n'
    cases = {
        "metrics_nonsense": (
            ok_listen + log + '[metrics]\nlisten = "nonsense"\n',
            "metrics.listen",
            "HOST:PORT",
        ),
        "metrics_port": (
            ok_listen + log + '[metrics]\nlisten = "127.0.0.1:99999"\n',
            "metrics.listen",
            "99999",
        ),
        "metrics_host": (
            ok_listen + log + '[metrics]\nlisten = "no-such-host.invalid:9108"\n',
            "metrics.listen",
            "cannot resolve host",
        ),
        "metrics_in_use": (
            ok_listen + log + f'[metrics]\nlisten = "127.0.0.1:{tcp_taken.getsockname()[1]}"\n',
            "metrics.listen",
            "in use",
        ),
        "signing_key": (
            f'[mavlink]\nlisten = "udpin:127.0.0.1:{free}"\nsigning_key_file = "missing.key"\n'
            + log,
            "mavlink.signing_key_file",
            "missing.key",
        ),
        "listen_in_use": (
            f'[mavlink]\nlisten = "udpin:127.0.0.1:{udp_taken.getsockname()[1]}"\n' + log,
            "mavlink.listen",
            "in use",
        ),
        "mcs_table": (
            ok_listen + log + '[radio]\nmcs_table = "vht999"\n',
            "radio.mcs_table",
            "vht999",
        ),
        "log_dir": (
            ok_listen + f'[log]\ndecision_log = "{tmp_path / "nowhere" / "d.jsonl"}"\n',
            "log.decision_log",
            "does not exist",
        ),
    }
    try:
        procs = {k: _daemon_startup_line(tmp_path, k, toml) for k, (toml, _, _) in cases.items()}
        for k, p in procs.items():
            out, err = p.communicate(timeout=60)
            _, key, text = cases[k]
            lines = err.strip().splitlines()
            assert p.returncode == 1, (k, err[-2000:])
            assert len(lines) == 1 and "Traceback" not in err, (k, err[-2000:])
            assert key in lines[0] and text in lines[0], (k, lines[0])
    finally:
        udp_taken.close()
        tcp_taken.close()


def test_config_load_rejects_unknown_mcs_tables_and_bad_metrics_addresses(tmp_path):
    f = tmp_path / "c.toml"
    for body, key in (
        ('[radio]\nmcs_table = "vht999"\n', "radio.mcs_table"),
        ('[metrics]\nlisten = "host:0"\n', "metrics.listen"),
    ):
        f.write_text(body)
        with pytest.raises(ConfigError, match=key):
            load_config(f)
    f.write_text('[radio]\nmcs_table = "vht20"\n[metrics]\nlisten = "localhost:9108"\n')
    assert load_config(f).radio.mcs_table == "vht20"


# --- parts 4 and 6 in flight: a full disk, SIGHUP (real processes) --------------------------------


def test_daemon_on_dev_full_alarms_keeps_control_and_sighup_holds_then_exits_0(tmp_path):
    port, base = free_udp_port(), free_udp_port_block(4)  # the observer talks to B + id
    sim = start(
        "sim",
        "--config",
        str(sim_toml(tmp_path, port, base_port=base, speed=2.0)),
        "--status-period-s",
        "5",
    )
    svc = service_toml(tmp_path, port, log=Path("/dev/full"))
    metrics_port = free_udp_port()
    svc.write_text(svc.read_text() + f'\n[metrics]\nlisten = "127.0.0.1:{metrics_port}"\n')
    daemon = start("daemon", "--config", str(svc), "--no-live")

    def metrics() -> str:
        try:
            return (
                urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=2)
                .read()
                .decode()
            )
        except OSError:
            return ""

    def counter(text: str, name: str) -> float:
        for line in text.splitlines():
            if line.startswith(name + " "):
                return float(line.split()[1])
        return -1.0

    async def main():
        async with await observer(base, 4) as obs:
            assert not await obs.wait_for_vehicles([1, 2, 3, 4], 15.0, need_position=True)
            # control goes on with the log failing: the FGW is flown (offboard) and dispatches count
            assert await until(lambda: obs.registry.vehicle(1).mode == "OFFBOARD", 20.0)
            assert await until(
                lambda: counter(metrics(), "fgwp_dispatches_total") >= 1, 20.0, step_s=0.3
            )
            text = metrics()
            assert counter(text, "fgwp_decision_log_errors_total") >= 1, text
            assert counter(text, "fgwp_planning_errors_total") == 0, (
                text
            )  # the disk is not a planning error
            daemon.send_signal(signal.SIGHUP)  # an SSH session dropping
            assert await until(lambda: obs.registry.vehicle(1).mode == "AUTO.LOITER", 10.0)  # held

    try:
        run(main(), 90)
        out, err = stop(daemon)
        assert daemon.returncode == 0, err[-3000:]
        assert "write failed: No space left on device" in err and "Traceback" not in err
        assert "shutdown: FGW hold confirmed" in err, err[-3000:]
    finally:
        stop(daemon)
        stop(sim, signal.SIGINT)


# --- part 6: the planning period on absolute deadlines; part 3: planning errors back off ----------


def test_n_plans_take_n_periods(tmp_path):
    log = tmp_path / "d.jsonl"

    async def main():
        cfg = service_cfg([2, 3, 4], planner={"period_s": 0.25}, log={"decision_log": str(log)})
        async with daemon_and_sim(fap_specs(3, seed=3), cfg) as (d, sim):
            assert await until(lambda: d.state.dispatches >= 1, 15.0)
            await asyncio.sleep(4.0)

    run(main(), 60)
    t = [e["t"] for e in read_decisions(log) if e["reason"] == "period"]
    assert len(t) >= 12
    t = t[-12:]
    mean = (t[-1] - t[0]) / (len(t) - 1)
    assert abs(mean - 0.25) < 0.25 * 0.02, (
        mean,
        t,
    )  # within 2 % (it drifted 3.8 % on relative sleeps)


def test_a_repeating_planning_error_is_logged_once_and_backs_off(monkeypatch, caplog):
    import fgwp_mav.service.daemon as daemon_mod

    calls = []

    def broken(*a, **kw):
        calls.append(time.monotonic())
        raise ValueError("bad MCS table")

    async def main():
        cfg = service_cfg([2, 3], planner={"period_s": 0.1})
        async with daemon_and_sim(fap_specs(2, seed=5), cfg) as (d, sim):
            assert await until(lambda: d.state.plans >= 1, 10.0)
            monkeypatch.setattr(daemon_mod, "plan", broken)
            d._wake.set()
            t0 = time.monotonic()
            assert await until(lambda: len(calls) >= 4, 10.0)
            await asyncio.sleep(max(0.0, 2.0 - (time.monotonic() - t0)))
            n = len(calls)
            alarms = [a for a in d.state.alarms if "planning failed" in a]
            monkeypatch.setattr(daemon_mod, "plan", plan)
            assert await until(lambda: d.planning.in_a_row == 0, 10.0)
            return n, alarms

    with caplog.at_level(logging.INFO, "fgwp_mav.daemon"):
        n, alarms = run(main(), 60)
    # at 0.1 s x 2 ** k (capped at 30 s): 0, 0.1, 0.3, 0.7, 1.5 s ... about 5 tries in 2 s, not 20
    assert 4 <= n <= 8, n
    assert len(alarms) == 1
    tracebacks = [r for r in caplog.records if r.exc_info and "planning failed" in r.getMessage()]
    assert len(tracebacks) == 1
    assert any("planning recovered after" in r.getMessage() for r in caplog.records)


# --- part 7: the soak, as a real process (a short smoke run; docs/results-soak.md has a long one)


@pytest.mark.slow
def test_bench_soak_smoke_run_holds_every_check(tmp_path):
    # 30 s: the shortest run whose faults stay apart (the loss burst's 3 s floor ends at
    # 0.12 T + 3, the FAP's loss starts at 0.22 T: T >= 30), checked below
    r = cli("bench-soak", "--faps", "100", "--seconds", "30", "--out", str(tmp_path), timeout_s=240)
    res = json.loads((tmp_path / "bench-soak.json").read_text())
    assert r.returncode == 0, (r.stderr[-3000:], res["links"])
    assert [e["name"] for e in res["events"]] == [
        "loss burst",
        "FAP lost and back",
        "daemon SIGKILL and restart",
        "disk-full window",
        "flood from a second process",
    ]
    from itertools import pairwise

    ev = res["events"]  # each fault over before the next begins
    assert all(a["at_s"] + a["duration_s"] <= b["at_s"] for a, b in pairwise(ev)), ev
    assert res["links"]["below_snr_outside_windows"] == 0 and res["links"]["samples"] > 100
    dm, dl = res["daemon"], res["decision_log"]
    assert (
        [run["exit"] for run in dm["runs"]] == [-9, 0]
        and dm["hold_confirmed_at_exit"]
        and dm["tracebacks"] == 0
    )
    assert (
        dl["torn_or_unparsable"] == 0 and dl["completeness"] >= 0.95 and dl["entries_rebuilt"] >= 20
    )
    at_end = res["daemon"]["metrics_at_end"]
    if res["decision_log"]["on_tmpfs"] and at_end.get("fgwp_decision_log_errors_total", 0) > 0:
        # the disk really refused lines for a while: an alarm of its own, and planning never failed
        # for it
        assert any("write failed: No space left on device" in k for k in res["alarms"]["kinds"]), (
            res["alarms"]
        )
        assert at_end.get("fgwp_planning_errors_total") == 0
    assert res["flood_frames_sent"] > 5000 and dm["rss_mib_max"] < 400
    assert "fgwp-mav bench-soak: 100 FAPs" in r.stdout
