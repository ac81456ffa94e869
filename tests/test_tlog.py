"""tlog recording (fleet/tlog.py) and replay (fgwp_mav/service/replay.py).

The files are read back with pymavlink's own tlog reader (``mavutil.mavlink_connection``), not with
ours; the replayed plans are compared with the decision log the live daemon wrote."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

from aio import free_udp_port, run, until
from helpers import ORIGIN
from pymavlink.dialects.v20 import common as mavlink2
from test_service import daemon_and_sim, fap_specs, service_cfg

from fgwp_mav.service.metrics import metrics_text
from fleet.codec import import_mavutil
from fleet.tlog import (
    TlogConfig,
    TlogRecorder,
    encode_records,
    file_name,
    metrics_lines,
    read_records,
    split_frames,
)

mavutil = import_mavutil()

ROOT = Path(__file__).resolve().parents[1]
GCS_SYSTEM, GCS_COMPONENT = 255, 190


def read_with_pymavlink(path: Path) -> list[Any]:
    """Every message pymavlink's tlog reader finds in ``path`` (BAD_DATA included)."""
    mlog = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        out.append(m)
    mlog.close()
    return out


def frame(seq: int, sysid: int = 2, compid: int = 1, signed: bool = False) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = bytes(32)
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 1
    return bytes(
        mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4).pack(
            mav
        )
    )


# --- pure parts ----------------------------------------------------------------------------------


def test_split_frames_keeps_whole_frames_and_counts_junk():
    a, b, s = frame(1), frame(2, 3), frame(3, signed=True)
    assert split_frames(a) == ([a], 0)
    assert split_frames(a + s + b) == ([a, s, b], 0)
    assert split_frames(b"\x00\x01" + a + b[:5]) == ([a], 7)  # junk before, a frame cut short after
    assert split_frames(b"") == ([], 0)


def test_records_never_go_backwards_and_names_sort_by_time():
    blob, n, last = encode_records([(10.0, b"\xfd"), (9.5, b"\xfd"), (11.0, b"\xfd")])
    stamps = [int.from_bytes(blob[i : i + 8], "big") for i in (0, 9, 18)]
    assert n == 3 and stamps == [10_000_000, 10_000_000, 11_000_000] and last == 11_000_000
    assert file_name(1_797_337_800.0) == "2026-12-15T12-30-00Z.tlog"
    assert sorted([file_name(100.0), file_name(3600.0 * 24 * 400)]) == [
        file_name(100.0),
        file_name(3600.0 * 24 * 400),
    ]


# --- the recorder on its own ---------------------------------------------------------------------


def test_recorder_rotates_keeps_n_files_and_counts(tmp_path):
    cfg = TlogConfig(tmp_path / "t", max_mb=0.002, keep=3, min_free_mb=0)
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "notes.txt").write_text("not ours")  # never deleted
    rec = TlogRecorder(cfg)
    t0 = 1_797_337_800.0
    for i in range(300):  # 300 x (8 + 21) bytes = 8.7 kB: 5 files of <= 2 kB (68 records each)
        rec.observe("rx", frame(i % 256), t0 + i)
    rec.start()
    rec.stop()  # one batch, cut into files at record boundaries
    files = sorted(p for p in (tmp_path / "t").iterdir() if p.suffix == ".tlog")
    assert len(files) == 3 and (tmp_path / "t" / "notes.txt").exists()
    assert rec.counters["files"] == 5 and rec.counters["files_deleted"] == 2
    assert all(1900 < p.stat().st_size <= 2000 for p in files[:-1])
    assert rec.counters["records"] == 300 and rec.counters["bytes"] == 300 * 29
    stamps = [m._timestamp for p in files for m in read_with_pymavlink(p)]
    assert stamps == [
        t0 + i for i in range(300 - len(stamps), 300)
    ]  # the newest, in order, none lost
    assert files[0].name == file_name(stamps[0])  # each file named by its first record
    text = "\n".join(metrics_lines(rec))
    assert (
        "fgwp_tlog_records_total 300" in text
        and 'fgwp_tlog_dropped_total{reason="queue_full"} 0' in text
    )


def test_recorder_stops_below_min_free_with_an_alarm_and_resumes(tmp_path):
    free = {"bytes": 10_000_000_000}
    alarms: list[str] = []
    cfg = TlogConfig(tmp_path, min_free_mb=500, flush_period_s=0.02)
    rec = TlogRecorder(cfg, alarm=alarms.append, free_bytes_fn=lambda p: free["bytes"]).start()
    t0 = time.time()

    def feed(first: int, n: int) -> None:
        for i in range(first, first + n):
            rec.observe("rx", frame(i), t0 + i * 1e-3)

    feed(0, 10)
    assert run(until(lambda: rec.counters["records"] == 10, 5.0), 10)
    free["bytes"] = 400_000_000  # below 500 MB
    feed(10, 10)
    assert run(until(lambda: rec.counters["dropped_low_disk"] == 10, 5.0), 10)
    assert not rec.recording and any(
        "recording stopped" in a and "tlog_min_free_mb" in a for a in alarms
    )
    free["bytes"] = 900_000_000
    feed(20, 10)
    assert run(until(lambda: rec.counters["records"] == 20, 5.0), 10)
    rec.stop()
    assert rec.recording and any("resumed" in a for a in alarms)
    seqs = [m.get_seq() for m in read_with_pymavlink(rec.current_path)]
    assert seqs == list(range(10)) + list(range(20, 30))


def test_a_full_queue_drops_and_counts_never_blocks(tmp_path):
    rec = TlogRecorder(
        TlogConfig(tmp_path, min_free_mb=0, queue_max_frames=50)
    )  # writer not started
    t = time.perf_counter()
    for i in range(1000):
        rec.observe("rx", frame(i % 256), 1.0)
    assert time.perf_counter() - t < 0.5
    assert rec.counters["dropped_queue_full"] == 950
    rec.start()
    rec.stop()
    assert rec.counters["records"] == 50


def test_while_armed_records_only_flights_one_file_each(tmp_path):
    rec = TlogRecorder(
        TlogConfig(tmp_path, min_free_mb=0, mode="while_armed", flush_period_s=0.02)
    ).start()
    t0 = 1_797_337_800.0
    rec.observe("rx", frame(-1 % 256), t0 - 1)  # nobody armed: not recorded
    rec.observe("rx", frame(0), t0)  # (the arming heartbeat)
    rec.on_heartbeat(2, True)
    rec.observe("rx", frame(1), t0 + 1)
    rec.on_heartbeat(3, True)
    rec.on_heartbeat(2, False)  # 3 still armed
    rec.observe("rx", frame(2), t0 + 2)
    rec.on_heartbeat(3, False)  # all disarmed: the flight's file ends
    rec.observe("rx", frame(3), t0 + 3)  # (the next arming heartbeat)
    rec.on_heartbeat(2, True)
    rec.observe("rx", frame(4), t0 + 5)
    rec.stop()
    files = sorted(tmp_path.glob("*.tlog"))
    # each flight from the datagram that armed (the last one seen before the gate opened) on
    assert [[m.get_seq() for m in read_with_pymavlink(p)] for p in files] == [[0, 1, 2], [3, 4]]


# --- the daemon records a sim run ----------------------------------------------------------------


def test_daemon_tlog_has_every_vehicle_and_our_setpoints_param_sets_and_heartbeats_in_order(
    tmp_path,
):
    faps = [2, 3, 4]

    async def main():
        cfg = service_cfg(
            faps,
            log={
                "tlog_dir": str(tmp_path / "tlogs"),
                "tlog_min_free_mb": 0,
                "decision_log": str(tmp_path / "decisions.jsonl"),
            },
        )
        async with daemon_and_sim(fap_specs(3, seed=5), cfg, speed=4.0) as (d, sim):
            assert await until(lambda: d.state.dispatches >= 1, 20.0), "no dispatch"
            assert await until(lambda: d.tlog.counters["records"] > 200, 5.0)
            text = metrics_text(d)
            assert "fgwp_tlog_records_total" in text and "fgwp_tlog_recording 1" in text
        return d

    d = run(main(), 60)
    files = list((tmp_path / "tlogs").glob("*.tlog"))
    assert len(files) == 1
    msgs = read_with_pymavlink(files[0])
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time()) < 120
    ours = [
        m for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == (GCS_SYSTEM, GCS_COMPONENT)
    ]
    kinds = {m.get_type() for m in ours}
    assert {"HEARTBEAT", "SET_POSITION_TARGET_GLOBAL_INT", "PARAM_SET"} <= kinds, kinds
    for s in [1, *faps]:
        types = {m.get_type() for m in msgs if m.get_srcSystem() == s}
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= types, (s, types)
    # every vehicle's own sequence numbers in order (nothing reordered by the writer)
    for s in [1, *faps]:
        seqs = [m.get_seq() for m in msgs if m.get_srcSystem() == s and m.get_srcComponent() == 1]
        back = sum(1 for a, b in pairwise(seqs) if (b - a) % 256 > 128)
        assert back == 0, (s, seqs[:20])
    # every frame a vehicle sent while recording is there (the link counted a few more after the
    # stop)
    for (s, c), comp in d.fleet.link.components.items():
        n = sum(1 for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == (s, c))
        assert 0 <= comp.packets - n <= 20, (s, c, comp.packets, n)
    assert d.tlog.counters["dropped_queue_full"] == 0 and d.tlog.counters["records"] == len(msgs)


def test_sigkill_of_a_real_daemon_leaves_a_readable_tlog_missing_at_most_a_second(tmp_path):
    from helpers import start, stop
    from test_service_processes import service_toml, sim_toml

    port = free_udp_port()
    tdir = tmp_path / "tlogs"
    svc = service_toml(tmp_path, port)
    svc.write_text(
        svc.read_text() + f'tlog_dir = "{tdir}"\ntlog_min_free_mb = 0\n'
    )  # [log] is the last table
    sim = start(
        "sim", "--config", str(sim_toml(tmp_path, port, speed=1.0)), "--status-period-s", "5"
    )
    daemon = start("daemon", "--config", str(svc), "--no-live")

    def span_s() -> float:
        files = list(tdir.glob("*.tlog")) if tdir.exists() else []
        recs = list(read_records(files[0])) if files else []
        return (recs[-1][0] - recs[0][0]) / 1e6 if len(recs) > 1 else 0.0

    try:
        assert (
            run(until(lambda: span_s() >= 3.0 or daemon.poll() is not None, 30.0, 0.2), 40)
            and daemon.poll() is None
        )
        killed_at = time.time()
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(10)
    finally:
        stop(daemon)
        stop(sim, signal.SIGINT)
    [path] = tdir.glob("*.tlog")
    recs = list(read_records(path))
    assert sum(8 + len(f) for _, f in recs) == path.stat().st_size  # whole records only
    msgs = read_with_pymavlink(path)
    assert len(msgs) == len(recs) and not [m for m in msgs if m.get_type() == "BAD_DATA"]
    lost_s = killed_at - msgs[-1]._timestamp
    print(f"tlog lost at SIGKILL: {lost_s:.3f} s")
    assert -0.1 < lost_s <= 1.0, f"the last record is {lost_s:.2f} s before the SIGKILL"
    assert {m.get_srcSystem() for m in msgs} >= {1, 2, 3, 4, GCS_SYSTEM}


# --- replay ------------------------------------------------------------------------------------


def _toml(tmp: Path, name: str, tdir: Path, log: Path, *, p_max_dbm: float = 20.0) -> Path:
    p = tmp / name
    p.write_text(f"""
[mavlink]
listen = "udpin:127.0.0.1:0"
[fleet]
access_points = [2, 3, 4, 5]
[planner]
period_s = 0.5
[radio]
p_max_dbm = {p_max_dbm}
[log]
decision_log = "{log}"
tlog_dir = "{tdir}"
tlog_min_free_mb = 0
""")
    return p


def test_replay_of_a_recorded_sim_run_matches_its_decision_log_and_not_with_another_config(
    tmp_path,
):
    from fgwp_mav.service.config import load_config
    from fgwp_mav.service.replay import read_recorded_decisions, replay
    from sim.demand import Piecewise

    tdir, log = tmp_path / "tlogs", tmp_path / "decisions.jsonl"
    cfg_path = _toml(tmp_path, "service.toml", tdir, log)
    cfg = load_config(cfg_path, environ={})
    specs = fap_specs(4, seed=3, demands={3: Piecewise([(0.0, 20.0), (12.0, 140.0)])})
    specs[4].moves = [(20.0, (5.0, 5.0, 18.0))]  # FAP 5's own algorithm moves it

    async def main():
        async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
            assert await until(lambda: sim.clock.now() > 30.0, 20.0)
            assert await until(lambda: d.state.dispatches >= 2, 10.0)

    run(main(), 60)
    [tlog] = tdir.glob("*.tlog")
    recorded = read_recorded_decisions(log)
    assert (
        len(recorded) >= 10 and len({d.tx_power_dbm for d in recorded}) >= 2
    )  # the demand rise shows

    res = replay(cfg, [tlog], recorded)
    assert res.compared == len(recorded) and res.decisions_outside == 0
    bad = [
        (p.reason, p.comparison.differences, p.comparison.snapshot_differences)
        for p in res.plans
        if not p.comparison.matches
    ]
    assert not bad, bad[:3]
    assert all(not p.comparison.snapshot_differences for p in res.plans)
    assert res.own_frames > 0 and res.frames_fed > 0 and res.link_counters.get("own_echo", 0) == 0

    # another config: p_max below what the run needed at its peak -> other powers (and positions)
    peak = max(d.required_tx_power_dbm for d in recorded if d.required_tx_power_dbm is not None)
    other = load_config(
        _toml(tmp_path, "other.toml", tdir, log, p_max_dbm=max(0.0, math.floor(peak) - 2)),
        environ={},
    )
    res2 = replay(other, [tlog], recorded)
    assert res2.compared == len(recorded) and 0 < res2.matching < res2.compared
    assert any("power" in "".join(p.comparison.differences) for p in res2.plans)
    # another min_separation: the same inputs, the plans differ somewhere (a FAP the FGW sat next
    # to)
    sep = load_config(cfg_path, environ={"FGWP_PLANNER__MIN_SEPARATION_M": "6.0"})
    res3 = replay(sep, [tlog], recorded)
    assert res3.matching < res3.compared
    assert all(
        not p.comparison.snapshot_differences for p in res3.plans
    )  # only the decisions changed

    # without the decision log: the daemon's own schedule (period and significant changes)
    own = replay(cfg, [tlog])
    assert own.compared == 0 and abs(len(own.plans) - len(recorded)) <= max(3, len(recorded) // 4)
    reasons = {p.reason for p in own.plans}
    assert (
        "first plan" in reasons
        and "period" in reasons
        and {"FAP 5 moved", "demand of 3 changed"} & reasons
    )
    last = own.plans[-1].plan
    assert sorted(f.system_id for f in last.faps) == sorted(recorded[-1].faps)
    assert last.tx_power_dbm == recorded[-1].tx_power_dbm

    # the command: --fast --json, exit 0 when all as recorded, 6 when some differ; nothing sent
    def cli(cfg_file: Path, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "fgwp_mav.cli",
                "replay",
                str(tlog),
                "--config",
                str(cfg_file),
                "--decisions",
                str(log),
                "--fast",
                *extra,
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )

    done = cli(cfg_path, "--json")
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert rows[-1]["summary"]["matching"] == len(recorded) and all(r["match"] for r in rows[:-1])
    differ = cli(tmp_path / "other.toml")
    assert (
        differ.returncode == 6
        and "DIFFERS" in differ.stdout
        and "differ" in differ.stdout.splitlines()[-1]
    )


def test_replay_of_a_signed_fleet_checks_signatures_on_the_replay_clock(tmp_path):
    from fgwp_mav.service.config import ServiceConfig
    from fgwp_mav.service.replay import replay
    from fleet.signing import timestamp_now

    key = bytes(range(32))
    (tmp_path / "fleet.key").write_text(key.hex())
    t0 = time.time() - 7200.0  # two hours ago: a live verifier would call every stream stale
    signed = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    signed.signing.secret_key, signed.signing.sign_outgoing = key, True
    signed.signing.timestamp = timestamp_now(lambda: t0)
    injector = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)  # no key
    items = []
    for i in range(10):
        codec = signed if i % 2 == 0 else injector
        items.append((t0 + i * 0.1, bytes(codec.heartbeat_encode(2, 12, 0, 0, 4).pack(codec))))
    blob, _, _ = encode_records(items)
    (tmp_path / "run.tlog").write_bytes(blob)
    cfg = {"fleet": {"access_points": [2, 3]}, "log": {"decision_log": None}}
    res = replay(
        ServiceConfig.model_validate(
            {**cfg, "mavlink": {"signing_key_file": str(tmp_path / "fleet.key")}}
        ),
        [tmp_path / "run.tlog"],
    )
    assert res.link_counters.get("unsigned") == 5 and res.link_counters.get("messages") == 5
    assert not res.link_counters.get("replayed") and not res.link_counters.get("bad_signature")
    keyless = replay(ServiceConfig.model_validate(cfg), [tmp_path / "run.tlog"])
    assert keyless.link_counters.get("messages") == 10  # without the key nothing is checked


def test_replay_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    from fgwp_mav.cli import main

    (tmp_path / "junk.tlog").write_bytes(b"\x00" * 8 + b"not mavlink")
    (tmp_path / "d.jsonl").write_text('{"t": 1.0}\n')
    blob, _, _ = encode_records([(1.0, frame(0))])
    (tmp_path / "ok.tlog").write_bytes(blob)
    cases = [
        ([str(tmp_path / "missing.tlog")], "missing.tlog"),
        ([str(tmp_path / "junk.tlog")], "no MAVLink frame at byte 8"),
        ([str(tmp_path / "ok.tlog"), "--decisions", str(tmp_path / "d.jsonl")], "d.jsonl entry 1"),
        ([str(tmp_path / "ok.tlog"), "--speed", "0"], "--speed"),
    ]
    for argv, needle in cases:
        assert main(["replay", *argv]) == 1, argv
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert main(["replay", str(tmp_path / "ok.tlog"), "--fast"]) == 0
    assert "replayed 0.0 s: 1 fleet frames" in capsys.readouterr().out


def test_while_armed_follows_the_registrys_armed_state_through_the_link(tmp_path):
    from fleet.link import LinkConfig, MavLink
    from fleet.registry import Registry

    link = MavLink(LinkConfig())
    registry = Registry(ORIGIN)
    registry.attach(link)
    rec = TlogRecorder(TlogConfig(tmp_path, min_free_mb=0, mode="while_armed", flush_period_s=0.02))
    rec.attach(link, registry)
    rec.start()
    codecs = {
        (s, c): mavlink2.MAVLink(None, srcSystem=s, srcComponent=c)
        for s in (2, 3)
        for c in (1, 191)
    }

    def hb(s: int, armed: bool, comp: int = 1) -> None:
        c = codecs[(s, comp)]
        autopilot = mavlink2.MAV_AUTOPILOT_PX4 if comp == 1 else mavlink2.MAV_AUTOPILOT_INVALID
        mode = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        link.datagram_received(
            bytes(c.heartbeat_encode(2, autopilot, mode, 0, 4).pack(c)), ("127.0.0.1", 14000 + s)
        )

    hb(2, False)
    hb(3, False)
    assert not rec.gate_open
    hb(2, True)
    assert rec.gate_open
    hb(2, True, comp=191)  # a companion computer's heartbeat says nothing about arming
    hb(3, False)
    hb(2, False)
    assert not rec.gate_open
    rec.stop()
    assert link.raw_observers == []
    [path] = tmp_path.glob("*.tlog")
    got = [
        (m.get_srcSystem(), m.get_srcComponent(), m.base_mode) for m in read_with_pymavlink(path)
    ]
    armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert got == [
        (2, 1, armed),
        (2, 191, armed),
        (3, 1, 0),
        (2, 1, 0),
    ]  # from the arming heartbeat on


def test_a_write_error_is_counted_alarmed_and_retried_with_a_new_file(tmp_path):
    blocker = tmp_path / "tlogs"
    blocker.write_text("a file where the directory should be")
    alarms: list[str] = []
    rec = TlogRecorder(
        TlogConfig(blocker, min_free_mb=0, flush_period_s=0.02), alarm=alarms.append
    ).start()
    t0 = time.time()
    for i in range(5):
        rec.observe("rx", frame(i), t0 + i * 1e-3)
    assert run(until(lambda: rec.counters["dropped_error"] == 5, 5.0), 10)
    assert rec.counters["errors"] >= 1 and any(
        "cannot write" in a and str(blocker) in a for a in alarms
    )
    blocker.unlink()  # the operator fixes it: the next batch goes to a new file
    for i in range(5, 8):
        rec.observe("rx", frame(i), t0 + i * 1e-3)
    assert run(until(lambda: rec.counters["records"] == 3, 5.0), 10)
    rec.stop()
    assert any("writing again" in a for a in alarms)
    assert [m.get_seq() for m in read_with_pymavlink(rec.current_path)] == [5, 6, 7]
