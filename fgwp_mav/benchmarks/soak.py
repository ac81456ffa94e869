"""``fgwp-mav bench-soak``: the daemon (a real process) against the simulated fleet (in this
process, real MAVLink 2 over loopback UDP) for a while, under a fault schedule, measured from
outside.

Fault schedule (fractions of the run; each event's window is documented in docs/reliability.md):

====================  =========  ==================================================================
event                 at         what
====================  =========  ==================================================================
loss burst            0.12       30 % loss on every vehicle's link, both ways
FAP lost and back     0.22       the first FAP silent (crashed), then back where it was
daemon SIGKILL        0.38       ``kill -9``, restarted 2 s later from the same configuration
disk-full window      0.55       the decision log's filesystem (a small tmpfs) filled to the last
                                 byte
flood                 0.72       a second process: ~5 000 frames/s (garbage, foreign heartbeats,
                                 1e12 bit/s demands claiming a FAP's system id)
====================  =========  ==================================================================

What is measured: the daemon's RSS over time (``/proc/PID/status``), plans per second, the
decision log's completeness (lines read back whole vs plans counted by the daemon's metrics, lines
dropped as reported in the log itself), links below the SNR their demand needs (the simulator's
radio model, sampled at 5 Hz; must be 0 outside the start-up and each event's event-to-replan
window: from the event's start to ``replan_window_s`` after its end; the start-up window ends at the
first sample with a dispatch done and every link served, at most ``startup_window_s``), and the
alarms the daemon raised. JSON + a readable summary.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from fleet.frames import GeoPoint
from sim.demand import Constant
from sim.faults import FaultEvent
from sim.fleet import SimFleet
from sim.vehicle import VehicleSpec

from ..service.decision_log import read_decisions

ORIGIN = GeoPoint(41.1687, -8.6790, 100.0)
VENUE_MIN, VENUE_MAX = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)
SAMPLE_PERIOD_S = 0.2
SCRAPE_PERIOD_S = 1.0


@dataclass(frozen=True)
class SoakEvent:
    """One scheduled fault, in seconds from the start of the run."""

    name: str
    at_s: float
    duration_s: float


def fault_schedule(total_s: float) -> list[SoakEvent]:
    """The events of a run of ``total_s`` seconds (pure). Durations scale with the run, with a floor
    so that a short smoke run still sees each fault."""

    def d(frac: float, floor_s: float) -> float:
        return max(floor_s, frac * total_s)

    return [
        SoakEvent("loss burst", 0.12 * total_s, d(0.04, 3.0)),
        SoakEvent("FAP lost and back", 0.22 * total_s, d(0.06, 4.0)),
        SoakEvent("daemon SIGKILL and restart", 0.38 * total_s, 2.0),
        SoakEvent("disk-full window", 0.55 * total_s, d(0.08, 4.0)),
        SoakEvent("flood from a second process", 0.72 * total_s, d(0.06, 3.0)),
    ]


def fap_specs(n: int, seed: int) -> list[VehicleSpec]:
    """The FGW at the venue's centre and ``n`` hovering FAPs at random places in the venue, with
    demands a fair share of the channel can carry."""
    rng = np.random.default_rng(seed)
    out = [VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 15.0))]
    top_mbps = 780.0 * 0.4 / max(n, 1)  # well inside the fair share at MCS 4-5
    for s in range(2, n + 2):
        pos = cast(
            tuple[float, float, float], tuple(float(x) for x in rng.uniform(VENUE_MIN, VENUE_MAX))
        )
        out.append(
            VehicleSpec(
                s, start_enu_m=pos, demand=Constant(float(rng.uniform(0.3, 1.0)) * top_mbps)
            )
        )
    return out


def _free_port(kind: socket.SocketKind) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


async def _scrape(port: int) -> dict[str, float]:
    """The daemon's Prometheus text, the unlabelled samples (empty when it does not answer)."""
    try:
        r, w = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 1.0)
        w.write(b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        await w.drain()
        body = await asyncio.wait_for(r.read(), 2.0)
        w.close()
    except (TimeoutError, OSError):
        return {}
    out = {}
    for line in body.decode(errors="replace").split("\r\n\r\n", 1)[-1].splitlines():
        parts = line.split()
        if len(parts) == 2 and not line.startswith("#") and "{" not in parts[0]:
            with contextlib.suppress(ValueError):
                out[parts[0]] = float(parts[1])
    return out


FLOOD = textwrap.dedent("""
    import os, random, socket, sys, time
    from pymavlink.dialects.v20 import common as m  # MAVLink 2 by this import alone
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    rate, victim = float(sys.argv[3]), int(sys.argv[4])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(7)
    codecs = {i: m.MAVLink(None, i, 1) for i in range(200, 216)}
    spoof = m.MAVLink(None, victim, 191)
    sent, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        for _ in range(50):
            k = sent % 4
            if k == 0:
                c = codecs[200 + sent % 16]
                data = c.heartbeat_encode(2, 12, 0, 0, 4).pack(c)
            elif k == 1:
                data = spoof.named_value_float_encode(0, b"DEM_MBPS", 1e12).pack(spoof)
            elif k == 2:
                data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 280)))
            else:
                c = codecs[200 + sent % 16]
                # truncated
                data = c.heartbeat_encode(2, 12, 0, 0, 4).pack(c)[: rng.randrange(1, 20)]
            s.sendto(data, ("127.0.0.1", port))
            sent += 1
        time.sleep(max(0.0, sent / rate - (time.monotonic() - t0)))
    print(sent)
""")


@dataclass
class Windows:
    """Time intervals (s from the start) in which links below their SNR are expected."""

    spans: list[tuple[str, float, float]] = field(default_factory=list)

    def which(self, t: float) -> str | None:
        for name, a, b in self.spans:
            if a <= t <= b:
                return name
        return None


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
            capture_output=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _fill(path: Path) -> Path:
    filler = path / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for chunk in (1 << 20, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * chunk)
    finally:
        os.close(fd)
    return filler


def _service_toml(path: Path, *, port: int, metrics_port: int, faps: int, log: Path) -> Path:
    path.write_text(
        textwrap.dedent(f"""
        [mavlink]
        listen = "udpin:127.0.0.1:{port}"
        [fleet]
        gateway = 1
        access_points = {list(range(2, faps + 2))}
        [planner]
        period_s = 1.0
        [log]
        decision_log = "{log}"
        decision_log_max_mb = 4.0
        decision_log_keep = 50
        [metrics]
        listen = "127.0.0.1:{metrics_port}"
    """)
    )
    return path


async def run_soak(
    faps: int,
    seconds: float,
    out_dir: Path,
    *,
    seed: int = 1,
    replan_window_s: float = 15.0,
    startup_window_s: float = 60.0,
    progress: bool = False,
) -> dict[str, Any]:
    """One soak run; the result (also what :func:`write` stores)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    logfs = out_dir / "logfs"
    tmpfs = _mount_tmpfs(logfs, "64m")
    log_path = logfs / "decisions.jsonl"
    for old in logfs.glob("decisions.jsonl*"):
        old.unlink()
    port, metrics_port = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    toml = _service_toml(
        out_dir / "soak-service.toml", port=port, metrics_port=metrics_port, faps=faps, log=log_path
    )
    stderr_path = out_dir / "daemon-stderr.log"
    stderr_f = open(stderr_path, "w")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start_daemon() -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "fgwp_mav.cli", "daemon", "--no-live", "--config", str(toml)],
            stdout=subprocess.DEVNULL,
            stderr=stderr_f,
            env=env,
        )

    schedule = fault_schedule(seconds)
    windows = Windows(
        [("start-up", 0.0, startup_window_s)]
        + [(e.name, e.at_s, e.at_s + e.duration_s + replan_window_s) for e in schedule]
    )
    sim = SimFleet(
        fap_specs(faps, seed), gcs=[("127.0.0.1", port)], origin=ORIGIN, speed=1.0, seed=seed
    )
    await sim.start()
    sim_task = asyncio.create_task(sim.run(), name="sim")
    daemon = start_daemon()
    runs: list[dict[str, Any]] = [
        {"pid": daemon.pid, "started_s": 0.0, "plans": 0.0, "rss_mib": []}
    ]
    t0 = time.monotonic()
    samples = unserved_outside = 0
    unserved_inside: dict[str, int] = {}
    worst_outside: list[dict[str, Any]] = []
    events_done: list[dict[str, Any]] = []
    last_metrics: dict[str, float] = {}
    flood: subprocess.Popen | None = None
    flood_sent: int | None = None
    filler: Path | None = None
    next_scrape = 0.0
    pending = list(schedule)
    active_end: dict[str, float] = {}
    startup_open = True
    try:
        while (now := time.monotonic() - t0) < seconds:
            # the schedule
            while pending and pending[0].at_s <= now:
                e = pending.pop(0)
                info: dict[str, Any] = {**asdict(e), "started_s": round(now, 2)}
                if e.name == "loss burst":
                    for v in sim.vehicles:
                        sim.events.append(
                            FaultEvent(
                                sim.clock.now(), v.sysid, "link", e.duration_s, {"loss": 0.3}
                            )
                        )
                elif e.name == "FAP lost and back":
                    sim.events.append(FaultEvent(sim.clock.now(), 2, "crash", e.duration_s))
                elif e.name == "daemon SIGKILL and restart":
                    daemon.send_signal(signal.SIGKILL)
                    await asyncio.to_thread(daemon.wait, 10)
                    runs[-1]["plans"] = last_metrics.get("fgwp_plans_total", 0.0)
                    runs[-1]["exit"] = daemon.returncode
                    await asyncio.sleep(e.duration_s)
                    daemon = start_daemon()
                    last_metrics = {}
                    runs.append(
                        {
                            "pid": daemon.pid,
                            "started_s": round(time.monotonic() - t0, 2),
                            "plans": 0.0,
                            "rss_mib": [],
                        }
                    )
                elif e.name == "disk-full window":
                    if tmpfs:
                        filler = await asyncio.to_thread(_fill, logfs)
                        active_end[e.name] = now + e.duration_s
                    else:
                        info["skipped"] = (
                            "no tmpfs could be mounted (needs root): disk-full window not run"
                        )
                elif e.name == "flood from a second process":
                    flood = subprocess.Popen(
                        [sys.executable, "-c", FLOOD, str(port), str(e.duration_s), "5000", "3"],
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                events_done.append(info)
                if progress:
                    print(f"[{now:7.1f} s] {e.name}", file=sys.stderr)
            if filler is not None and now >= active_end.get("disk-full window", 0.0):
                filler.unlink()
                filler = None
            # the truth: every alive FAP's link against what its demand needs
            links = sim.links()
            bad = [ls for ls in links if not ls.served]
            samples += 1
            if startup_open and (
                (not bad and last_metrics.get("fgwp_dispatches_total", 0) >= 1)
                or now >= startup_window_s
            ):
                startup_open = (
                    False  # the start-up window ends at the first plan flown with every link served
                )
                windows.spans[0] = ("start-up", 0.0, now)
            if bad:
                w = windows.which(now)
                if w is None:
                    unserved_outside += 1
                    if len(worst_outside) < 20:
                        worst_outside.append(
                            {
                                "t_s": round(now, 2),
                                "faps": [ls.fap_id for ls in bad][:10],
                                "worst_margin_db": round(min(ls.margin_db for ls in bad), 2),
                            }
                        )
                else:
                    unserved_inside[w] = unserved_inside.get(w, 0) + 1
            if now >= next_scrape:
                next_scrape = now + SCRAPE_PERIOD_S
                m = await _scrape(metrics_port)
                if m:
                    last_metrics = m
                    runs[-1]["plans"] = m.get("fgwp_plans_total", runs[-1]["plans"])
                rss = _rss_mib(daemon.pid)
                if rss is not None:
                    runs[-1]["rss_mib"].append((round(now, 1), round(rss, 1)))
            await asyncio.sleep(SAMPLE_PERIOD_S)
        final = await _scrape(metrics_port)
        if final:
            last_metrics = final
            runs[-1]["plans"] = final.get("fgwp_plans_total", runs[-1]["plans"])
        daemon.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(asyncio.to_thread(daemon.wait), 30.0)
        except TimeoutError:
            daemon.kill()
            await asyncio.to_thread(daemon.wait)
        runs[-1]["exit"] = daemon.returncode
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        if flood is not None:
            with contextlib.suppress(subprocess.TimeoutExpired, ValueError):
                flood_sent = int((flood.communicate(timeout=30)[0] or "0").strip() or 0)
            if flood.poll() is None:
                flood.kill()
                flood.wait()
        if filler is not None:
            with contextlib.suppress(OSError):
                filler.unlink()
        sim_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sim_task
        sim.close()
        stderr_f.close()
    duration_s = time.monotonic() - t0
    result = _summarise(
        faps,
        seconds,
        duration_s,
        schedule,
        events_done,
        windows,
        runs,
        last_metrics,
        log_path,
        stderr_path,
        samples,
        unserved_outside,
        unserved_inside,
        worst_outside,
        tmpfs,
        replan_window_s,
        flood_sent,
    )
    if tmpfs:
        # keep the decision log next to the report, then give the tmpfs back
        kept = out_dir / "decisions"
        kept.mkdir(exist_ok=True)
        for f in logfs.glob("decisions.jsonl*"):
            (kept / f.name).write_bytes(f.read_bytes())
        subprocess.run(["umount", "-l", str(logfs)], check=False, capture_output=True)
    return result


def _summarise(
    faps: int,
    seconds: float,
    duration_s: float,
    schedule: list[SoakEvent],
    events: list[dict[str, Any]],
    windows: Windows,
    runs: list[dict[str, Any]],
    metrics: dict[str, float],
    log_path: Path,
    stderr_path: Path,
    samples: int,
    unserved_outside: int,
    unserved_inside: dict[str, int],
    worst_outside: list[dict[str, Any]],
    tmpfs: bool,
    replan_window_s: float,
    flood_sent: int | None,
) -> dict[str, Any]:
    entries = list(read_decisions(log_path, rotated=True))
    raw_lines = torn = 0
    for f in sorted(log_path.parent.glob(log_path.name + "*")):
        if f.name != log_path.name and not f.suffix[1:].isdigit():
            continue
        data = f.read_bytes()
        if data and not data.endswith(b"\n"):
            torn += 1
        for line in data.splitlines():
            raw_lines += 1
            try:
                json.loads(line)
            except ValueError:
                torn += 1
    dropped = sum(int(e.get("dropped_before", 0)) for e in entries)
    plans = sum(r["plans"] for r in runs)
    stderr = stderr_path.read_text(errors="replace")
    alarms = [re.sub(r"^.*ALARM ", "", line) for line in stderr.splitlines() if "ALARM " in line]
    kinds: dict[str, int] = {}
    for a in alarms:
        k = re.sub(r"[0-9.]+", "N", re.sub(r"/\S+", "<path>", a))[:110]
        kinds[k] = kinds.get(k, 0) + 1
    all_rss = [r for run in runs for r in run["rss_mib"]]
    rss_vals = [v for _, v in all_rss]
    sizes = [f.stat().st_size for f in log_path.parent.glob(log_path.name + "*")]
    return {
        "faps": faps,
        "seconds_asked": seconds,
        "seconds": round(duration_s, 1),
        "events": events,
        "windows": [
            {"name": n, "from_s": round(a, 1), "to_s": round(b, 1)} for n, a, b in windows.spans
        ],
        "replan_window_s": replan_window_s,
        "links": {
            "samples": samples,
            "below_snr_outside_windows": unserved_outside,
            "below_snr_inside_windows": unserved_inside,
            "first_outside": worst_outside,
        },
        "plans": {
            "counted_by_daemon": plans,
            "per_s": round(plans / duration_s, 3) if duration_s else 0.0,
        },
        "decision_log": {
            "lines": raw_lines,
            "entries_rebuilt": len(entries),
            "dropped_reported": dropped,
            "torn_or_unparsable": torn,
            "completeness": round((len(entries) + dropped) / plans, 4) if plans else None,
            "files": len(sizes),
            "bytes": sum(sizes),
            "bytes_per_line": round(sum(sizes) / raw_lines) if raw_lines else None,
            "on_tmpfs": tmpfs,
        },
        "daemon": {
            "runs": [
                {
                    "pid": r["pid"],
                    "started_s": r["started_s"],
                    "plans": r["plans"],
                    "exit": r.get("exit"),
                    "rss_mib_first": r["rss_mib"][0][1] if r["rss_mib"] else None,
                    "rss_mib_max": max((v for _, v in r["rss_mib"]), default=None),
                    "rss_mib_last": r["rss_mib"][-1][1] if r["rss_mib"] else None,
                }
                for r in runs
            ],
            "rss_mib": all_rss,
            "rss_mib_max": max(rss_vals, default=None),
            "final_exit": runs[-1].get("exit"),
            "hold_confirmed_at_exit": "shutdown: FGW hold confirmed"
            in "\n".join(stderr.splitlines()[-40:]),
            "tracebacks": stderr.count("Traceback"),
            "stderr_lines": len(stderr.splitlines()),
            "metrics_at_end": {
                k: v
                for k, v in metrics.items()
                if k.startswith(("fgwp_decision_log", "fgwp_planning"))
            },
        },
        "alarms": {"total": len(alarms), "kinds": kinds},
        "flood_frames_sent": flood_sent,
    }


def markdown(res: dict[str, Any]) -> str:
    """The readable summary."""
    lk, dl, dm, pl = res["links"], res["decision_log"], res["daemon"], res["plans"]
    lines = [
        f"# fgwp-mav bench-soak: {res['faps']} FAPs, {res['seconds']:.0f} s",
        "",
        "| event | at s | for s | note |",
        "|---|---:|---:|---|",
    ]
    for e in res["events"]:
        lines.append(
            f"| {e['name']} | {e['started_s']:.1f} | {e['duration_s']:.1f} | "
            f"{e.get('skipped', '')} |"
        )
    rss = [r for r in dm["runs"]]
    lines += [
        "",
        "- links below their SNR outside the documented windows: "
        f"**{lk['below_snr_outside_windows']}** of {lk['samples']} samples (5 Hz); inside: "
        f"{lk['below_snr_inside_windows'] or 'none'}",
        f"- plans: {pl['counted_by_daemon']:.0f} ({pl['per_s']:.3f}/s)",
        f"- decision log: {dl['entries_rebuilt']} entries rebuilt from {dl['lines']} lines in "
        f"{dl['files']} file(s), {dl['bytes_per_line']} B/line, {dl['dropped_reported']} dropped "
        f"(said in the log), {dl['torn_or_unparsable']} torn; completeness {dl['completeness']}",
        "- daemon RSS MiB (first / max / last) per run: "
        + "; ".join(
            f"{r['rss_mib_first']} / {r['rss_mib_max']} / {r['rss_mib_last']}" for r in rss
        ),
        f"- exit codes: {[r['exit'] for r in dm['runs']]} (the first SIGKILLed); hold confirmed at "
        f"exit: {dm['hold_confirmed_at_exit']}; tracebacks in the daemon's stderr: "
        f"{dm['tracebacks']}; stderr lines: {dm['stderr_lines']}",
        f"- alarms: {res['alarms']['total']}",
    ]
    for k, n in sorted(res["alarms"]["kinds"].items(), key=lambda kv: -kv[1])[:12]:
        lines.append(f"  - {n} x {k}")
    if res.get("flood_frames_sent") is not None:
        lines.append(f"- flood: {res['flood_frames_sent']} frames sent by the second process")
    return "\n".join(lines) + "\n"


def write(res: dict[str, Any], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j, m = out_dir / "bench-soak.json", out_dir / "bench-soak.md"
    j.write_text(json.dumps(res, indent=1, default=str))
    m.write_text(markdown(res))
    return [j, m]
