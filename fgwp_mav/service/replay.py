"""Replay a recorded run: the fleet traffic of a ``.tlog`` through the registry and the planner,
offline (nothing is sent anywhere), beside the decisions the run's decision log recorded.

* **Whose frames.** A tlog has no direction bit: frames whose source is our own
  ``[mavlink] system_id`` / ``component_id`` are the daemon's (heartbeats, setpoints, PARAM_SETs)
  and are skipped; every other frame is fed, with its recorded timestamp, through a
  :class:`fleet.link.MavLink` (the same decoding and filters as live) into a
  :class:`fleet.registry.Registry` whose clock is the replay clock.
* **When to plan.** With a decision log, at each recorded decision's instant: the daemon takes its
  snapshot, plans (``plan_ms``) and stamps the entry (``t``, wall clock) without handing the event
  loop back, so the snapshot saw exactly the frames received before ``t - plan_ms``; replay feeds
  those, takes the snapshot at that instant and plans. Without one, it plans as the daemon's loop
  would: every ``planner.period_s`` and at once on a significant change (checked every 0.1 s).
* **Compared**: the FAP set, the status, the dispatched and the required power (to 1e-6 dB) and
  the FGW target (to 1 mm); the replayed snapshot's positions against the recorded ones, to tell a
  changed input from a changed decision.
* **Signed fleets**: with ``signing_key_file`` the signatures are checked as live (against the
  replay clock), so frames the daemon rejected (e.g. an injector's) are rejected again. Frames the
  live link dropped for flooding are replayed (replay has no per-address rate limit: the tlog keeps
  no addresses).

The decision log is read by :func:`read_recorded_decisions` alone (today's one-line-per-plan
format), so another format needs only that function changed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.link import LinkConfig, MavLink
from fleet.registry import Registry, VehicleSnapshot
from fleet.signing import SigningKey, SigningKeyError, Verifier, timestamp_now
from fleet.tlog import MAVLINK1_MAGIC, MAVLINK2_MAGIC, read_records

from .calm import calm_plan
from .config import ServiceConfig
from .multi_calm import replay_dispatch_multi
from .planner import Fix, Plan, next_fixes, origin_of, plan, significant_change
from .radio_limits import max_demand_mbps

POWER_TOLERANCE_DB = 1e-6
POSITION_TOLERANCE_M = 1e-3
LOOP_CHECK_S = 0.1  # the daemon's planner loop wakes at least this often
REPLAY_ADDRESS = ("tlog", 0)  # the tlog keeps no addresses: every frame comes from here


class ReplayError(ValueError):
    """A tlog or decision log that cannot be replayed (the message names the file and the place)."""


# --- the recorded decisions (the one place that knows the decision log's format) ---------------


@dataclass(frozen=True)
class RecordedDecision:
    """What the comparison needs of one decision-log entry."""

    t_s: float  # the entry's wall-clock stamp (after planning)
    snapshot_s: float  # when its snapshot was taken: t - plan_ms
    reason: str
    action: str
    status: str
    faps: list[int]
    tx_power_dbm: float | None
    required_tx_power_dbm: float | None
    fgw_target_enu_m: tuple[float, float, float] | None
    snapshot: dict[int, dict[str, Any]]


def read_recorded_decisions(path: str | Path) -> list[RecordedDecision]:
    """A run's decision log (full and delta lines, rotated files first:
    :func:`decision_log.read_decisions`), in plan order (entries of a dispatch are written when it
    ends, so the file is not)."""
    from .decision_log import read_decisions

    out = []
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    try:
        entries = list(read_decisions(p, rotated=True))
    except OSError as e:
        raise ReplayError(f"{p}: {e.strerror or e}") from None
    for n, entry in enumerate(entries, 1):
        try:
            tgt = entry.get("fgw_target_enu_m")
            out.append(
                RecordedDecision(
                    t_s=float(entry["t"]),
                    snapshot_s=float(entry["t"]) - float(entry.get("plan_ms", 0.0)) / 1e3,
                    reason=str(entry.get("reason", "")),
                    action=str(entry.get("action", "")),
                    status=str(entry["status"]),
                    faps=[int(x) for x in entry["faps"]],
                    tx_power_dbm=_num(entry.get("tx_power_dbm")),
                    required_tx_power_dbm=_num(entry.get("required_tx_power_dbm")),
                    fgw_target_enu_m=tuple(float(x) for x in tgt) if tgt is not None else None,  # type: ignore[arg-type]
                    snapshot={int(k): v for k, v in (entry.get("snapshot") or {}).items()},
                )
            )
        except (ValueError, KeyError, TypeError) as err:
            raise ReplayError(f"{p} entry {n}: not a decision-log entry ({err!r})") from None
    if not out and p.stat().st_size > 0:
        raise ReplayError(f"{p}: not a decision log (no entry could be read)")
    out.sort(key=lambda d: d.snapshot_s)
    return out


def _num(x: Any) -> float | None:
    return None if x is None else float(x)


# --- the comparison ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Comparison:
    """A replayed plan against the recorded one."""

    matches: bool  # same FAPs and status, powers within 1e-6 dB, target within 1 mm
    differences: list[str]
    power_diff_db: float | None
    position_diff_m: float | None
    snapshot_differences: list[str]  # inputs that differ (positions beyond 1 mm, liveness, demand)


def compare(p: Plan, snap: dict[int, VehicleSnapshot], rec: RecordedDecision) -> Comparison:
    """Compare a replayed plan (and the snapshot it came from) with a recorded decision."""
    diffs: list[str] = []
    faps = [f.system_id for f in p.faps]
    if sorted(faps) != sorted(rec.faps):
        diffs.append(f"FAPs {faps} vs recorded {rec.faps}")
    if p.status != rec.status:
        diffs.append(f"status {p.status} vs recorded {rec.status}")
    dp = _diff(p.tx_power_dbm, rec.tx_power_dbm)
    if dp is None or dp > POWER_TOLERANCE_DB:
        diffs.append(f"power {p.tx_power_dbm} vs recorded {rec.tx_power_dbm} dBm")
    req = p.placement.required_tx_power_dbm if p.placement else None
    dr = _diff(req, rec.required_tx_power_dbm)
    if dr is None or dr > POWER_TOLERANCE_DB:
        diffs.append(f"required power {req} vs recorded {rec.required_tx_power_dbm} dBm")
    if (p.fgw_target_enu_m is None) != (rec.fgw_target_enu_m is None):
        dx: float | None = math.inf
    elif p.fgw_target_enu_m is None or rec.fgw_target_enu_m is None:
        dx = None
    else:
        dx = math.dist(p.fgw_target_enu_m, rec.fgw_target_enu_m)
    if dx is not None and dx > POSITION_TOLERANCE_M:
        diffs.append(
            f"FGW target {_fmt_pos(p.fgw_target_enu_m)} vs recorded "
            f"{_fmt_pos(rec.fgw_target_enu_m)} ({dx:.3f} m apart)"
        )
    return Comparison(
        not diffs,
        diffs,
        _diff(p.tx_power_dbm, rec.tx_power_dbm),
        dx,
        snapshot_differences(snap, rec),
    )


def snapshot_differences(snap: dict[int, VehicleSnapshot], rec: RecordedDecision) -> list[str]:
    out = []
    for s in sorted(set(snap) | set(rec.snapshot)):
        v, r = snap.get(s), rec.snapshot.get(s)
        if v is None or r is None:
            out.append(f"system {s} {'only recorded' if v is None else 'only replayed'}")
            continue
        if bool(r.get("alive")) != v.alive:
            out.append(f"system {s} alive {v.alive} vs recorded {r.get('alive')}")
        rp = r.get("position")
        if (rp is None) != (v.position_enu_m is None) or (
            rp is not None
            and v.position_enu_m is not None
            and math.dist(rp, v.position_enu_m) > POSITION_TOLERANCE_M
        ):
            out.append(
                f"system {s} position {_fmt_pos(v.position_enu_m)} vs recorded {_fmt_pos(rp)}"
            )
        if r.get("demand_mbps") != v.demand_mbps:
            out.append(
                f"system {s} demand {v.demand_mbps} vs recorded {r.get('demand_mbps')} Mbit/s"
            )
    return out


def _diff(a: float | None, b: float | None) -> float | None:
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return None
    return abs(a - b)


def _fmt_pos(p: Any) -> str:
    return "-" if p is None else "({:.3f}, {:.3f}, {:.3f})".format(*p)


# --- the replay --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayedPlan:
    at_s: float  # UNIX time of the snapshot
    reason: str
    plan: Plan
    snapshot: dict[int, VehicleSnapshot]
    recorded: RecordedDecision | None
    comparison: Comparison | None


@dataclass
class ReplayResult:
    plans: list[ReplayedPlan] = field(default_factory=list)
    frames_fed: int = 0
    own_frames: int = 0
    first_s: float | None = None
    last_s: float | None = None
    decisions_outside: int = 0  # recorded decisions outside the tlog's time span (other runs)
    cut_records: int = 0  # tlog records cut short at a file's end (a crash mid-write): ignored
    link_counters: dict[str, int] = field(default_factory=dict)

    @property
    def compared(self) -> int:
        return sum(1 for p in self.plans if p.comparison is not None)

    @property
    def matching(self) -> int:
        return sum(1 for p in self.plans if p.comparison is not None and p.comparison.matches)


def tlog_records(
    paths: Iterable[str | Path], on_cut: Callable[[int, int], None] | None = None
) -> Iterator[tuple[float, bytes]]:
    """``(t_s, frame)`` of each tlog in turn (rotated files of one run: give them in order); a
    file's last record cut short: ``on_cut(byte, bytes left)`` (:func:`fleet.tlog.read_records`)."""
    for path in paths:
        try:
            for us, frame in read_records(path, on_cut):
                yield us / 1e6, frame
        except OSError as e:
            raise ReplayError(f"{path}: {e.strerror or e}") from None
        except ValueError as e:
            raise ReplayError(str(e)) from None


def frame_source(frame: bytes) -> tuple[int, int]:
    """(system, component) of a raw MAVLink 1/2 frame."""
    if frame[0] == MAVLINK2_MAGIC:
        return frame[5], frame[6]
    if frame[0] == MAVLINK1_MAGIC:
        return frame[3], frame[4]
    return 0, 0


class _ReplayClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


RUN_START_SLACK_S = (
    1.0  # the daemon plans as soon as its link is open: maybe before the first frame arrives
)


def would_dispatch(cfg: ServiceConfig, p: Plan, target_enu_m: Any, power_dbm: float | None) -> bool:
    """Would the daemon's dispatcher send plan ``p``, given where it last sent the FGW and at what
    power (:meth:`Dispatcher.reason_to_dispatch` without the vehicles' confirmations)?"""
    if p.tx_power_dbm is None or p.fgw_target_enu_m is None:
        return False
    if target_enu_m is None or power_dbm is None:
        return True
    t = cfg.planner
    return abs(p.tx_power_dbm - power_dbm) >= max(t.power_threshold_db, 1e-9) or math.dist(
        target_enu_m, p.fgw_target_enu_m
    ) >= max(t.move_threshold_m, 1e-9)


def replay(
    cfg: ServiceConfig,
    tlogs: Iterable[str | Path],
    decisions: list[RecordedDecision] | None = None,
    *,
    method: str = "exact",
    speed: float | None = None,
    on_plan: Callable[[ReplayedPlan], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayResult:
    """Replay ``tlogs`` under ``cfg``; plan at the ``decisions``' instants (None: on the daemon's
    own schedule). ``speed``: recorded seconds per real second (None: as fast as possible)."""
    clock = _ReplayClock()
    m, f = cfg.mavlink, cfg.fleet
    link = MavLink(
        LinkConfig(
            system_id=m.system_id,
            component_id=m.component_id,
            allowed_systems=f.allowed_systems,
            max_datagrams_per_s_per_peer=1e12,
        ),
        clock=clock,
    )
    if m.signing_key_file:  # a signed fleet: check signatures as live, "now" being the replay clock
        try:
            key = SigningKey.from_file(m.signing_key_file)
        except SigningKeyError as e:
            raise ReplayError(f"mavlink.signing_key_file: {e}") from None
        link._verifier = Verifier(
            key, lambda: timestamp_now(clock)
        )  # the link's own one reads the wall clock
    registry = Registry(
        origin_of(cfg),
        heartbeat_timeout_s=f.heartbeat_timeout_s,
        demand_stale_s=f.demand_stale_s,
        clock=clock,
        max_demand_mbps=max_demand_mbps(cfg),  # as the daemon's: the same demands dropped
    )
    registry.attach(link)
    res = ReplayResult()
    ours = (m.system_id, m.component_id)
    pending = list(decisions or [])
    i = 0
    last: Plan | None = None
    next_check_s: float | None = None
    next_period_s = -math.inf
    wall0 = time.monotonic()

    sent: dict[str, Any] = {
        "target": None,
        "power": None,
    }  # what the daemon's dispatcher would hold
    fixes: list[dict[int, Fix]] = [
        {}
    ]  # each FAP's last plausible fix (the jump gate), as the daemon keeps it

    def plan_at(at_s: float, reason: str, rec: RecordedDecision | None) -> None:
        nonlocal last
        clock.now_s = at_s
        snap = registry.snapshot(at_s)
        p = plan(
            cfg, snap, last, method, fixes[0], at_s
        )  # the previous plan (MCS hysteresis) and fixes, as the daemon
        fixes[0] = next_fixes(fixes[0], p, snap, at_s)
        p, _ = calm_plan(cfg, p, sent["target"])  # calm flight, from where the FGW was last sent
        if len(cfg.fleet.gateways) > 1:  # several FGWs: their calm rule and dispatch rule
            p, _ = replay_dispatch_multi(cfg, p, sent)
        elif would_dispatch(cfg, p, sent["target"], sent["power"]):
            sent["target"], sent["power"] = p.fgw_target_enu_m, p.tx_power_dbm
        last = p
        rp = ReplayedPlan(
            at_s, reason, p, snap, rec, compare(p, snap, rec) if rec is not None else None
        )
        res.plans.append(rp)
        if on_plan is not None:
            on_plan(rp)

    def advance_to(
        t_s: float,
    ) -> None:  # plan at every instant up to t_s (frames at t_s come after)
        nonlocal i, next_check_s, next_period_s
        if decisions is not None:
            while i < len(pending) and pending[i].snapshot_s <= t_s:
                d = pending[i]
                i += 1
                if res.first_s is not None and d.snapshot_s >= res.first_s - RUN_START_SLACK_S:
                    plan_at(
                        d.snapshot_s, d.reason, d
                    )  # (a plan made before the first frame: nothing heard yet)
                else:
                    res.decisions_outside += 1
            return
        assert next_check_s is not None
        while next_check_s <= t_s:
            c = next_check_s
            next_check_s += LOOP_CHECK_S
            clock.now_s = c
            why = significant_change(cfg, last, registry.snapshot(c), fixes[0], c)
            if why is None and c < next_period_s:
                continue
            next_period_s = c + cfg.planner.period_s
            plan_at(c, why or "period", None)

    def cut(_at: int, _left: int) -> None:
        res.cut_records += 1

    for t_s, frame in tlog_records(tlogs, cut):
        if res.first_s is None:
            res.first_s = t_s
            next_check_s = t_s
        res.last_s = t_s
        if speed is not None:
            ahead_s = (t_s - res.first_s) / speed - (time.monotonic() - wall0)
            if ahead_s > 0.005:
                sleep(ahead_s)
        advance_to(t_s)
        if frame_source(frame) == ours:
            res.own_frames += 1
            continue
        clock.now_s = t_s
        link.datagram_received(frame, REPLAY_ADDRESS)
        res.frames_fed += 1
    if decisions is not None:
        res.decisions_outside += len(pending) - i  # after the tlog's end: another run's
    res.link_counters = dict(link.counters)
    return res


# --- output ------------------------------------------------------------------------------------


def plan_json(rp: ReplayedPlan) -> dict[str, Any]:
    """One replayed plan (beside the recorded one) as plain JSON data."""
    p = rp.plan
    out: dict[str, Any] = {
        "t": rp.at_s,
        "reason": rp.reason,
        "replayed": {
            "faps": [f.system_id for f in p.faps],
            "status": p.status,
            "tx_power_dbm": p.tx_power_dbm,
            "required_tx_power_dbm": p.placement.required_tx_power_dbm if p.placement else None,
            "fgw_target_enu_m": p.fgw_target_enu_m,
            "method": p.placement.method if p.placement else None,
            "excluded": {str(k): v for k, v in p.excluded.items()},
        },
    }
    if rp.recorded is not None and rp.comparison is not None:
        r, c = rp.recorded, rp.comparison
        out["recorded"] = {
            "faps": r.faps,
            "status": r.status,
            "tx_power_dbm": r.tx_power_dbm,
            "required_tx_power_dbm": r.required_tx_power_dbm,
            "fgw_target_enu_m": r.fgw_target_enu_m,
            "action": r.action,
        }
        out["match"] = c.matches
        out["differences"] = c.differences
        out["snapshot_differences"] = c.snapshot_differences
    return out


def plan_line(rp: ReplayedPlan) -> str:
    """One replayed plan as a line of text (and what differs from the recorded one)."""
    p = rp.plan
    stamp = time.strftime("%H:%M:%S", time.gmtime(rp.at_s)) + f".{int(rp.at_s * 1000) % 1000:03d}Z"
    faps = ",".join(str(f.system_id) for f in p.faps) or "-"
    pw = "-" if p.tx_power_dbm is None else f"{p.tx_power_dbm:g} dBm"
    line = (
        f"{stamp} {rp.reason[:22]:<22} FAPs {faps:<12} {p.status:<24} {pw:>8} -> "
        f"{_fmt_pos(p.fgw_target_enu_m)}"
    )
    c = rp.comparison
    if c is not None:
        line += "  | recorded: same" if c.matches else "  | DIFFERS: " + "; ".join(c.differences)
        if c.snapshot_differences:
            line += "  [inputs: " + "; ".join(c.snapshot_differences[:3]) + "]"
    return line


def summary_json(res: ReplayResult, method: str) -> dict[str, Any]:
    return {
        "plans": len(res.plans),
        "compared": res.compared,
        "matching": res.matching,
        "differing": res.compared - res.matching,
        "frames_fed": res.frames_fed,
        "own_frames": res.own_frames,
        "first_t": res.first_s,
        "last_t": res.last_s,
        "decisions_outside_tlog": res.decisions_outside,
        "cut_records": res.cut_records,
        "method": method,
        "link": res.link_counters,
    }


def summary_line(res: ReplayResult, method: str) -> str:
    span = (res.last_s - res.first_s) if res.first_s is not None and res.last_s is not None else 0.0
    text = (
        f"replayed {span:.1f} s: {res.frames_fed} fleet frames ({res.own_frames} of ours skipped), "
        f"{len(res.plans)} plans ({method})"
    )
    if res.compared:
        text += (
            f"; {res.matching} of {res.compared} as recorded, {res.compared - res.matching} differ"
        )
    if res.cut_records:
        text += f"; {res.cut_records} tlog record(s) cut short at a file's end ignored"
    if res.decisions_outside:
        text += (
            f"; {res.decisions_outside} recorded decisions outside this tlog (other runs) ignored"
        )
    return text
