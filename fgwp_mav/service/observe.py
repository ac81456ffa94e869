"""What the operator's views read: one JSON-ready status of the daemon, the link loss over the last
seconds (not a lifetime total), short time series, the FGW's recent path, and the last decisions.

:class:`Observer` samples the daemon once a second (cumulative packets / lost per vehicle from
``fleet.vehicle_link_stats``, the power, the plan time, every FAP's margin) and tells whoever waits
(:meth:`Observer.wait_change`) when something changed: a sample or a decision. :func:`status` builds
the document ``GET /api/status`` serves and the terminal view draws.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from fleet.frames import EnuPoint, enu_to_geodetic

if TYPE_CHECKING:
    from .daemon import Daemon

LOSS_WINDOW_S = 10.0
SAMPLE_PERIOD_S = 1.0
HISTORY_POINTS = 300  # five minutes at one sample a second
PATH_POINTS = 120
SEPARATION_BINDS_M = 0.05  # the FGW target this close to the separation radius: the circle binds


def window_loss(
    samples: Iterable[tuple[float, int, int]],
    now_s: float,
    packets: int,
    lost: int,
    window_s: float = LOSS_WINDOW_S,
) -> float | None:
    """The loss ratio over the last ``window_s``: ``samples`` are (t, cumulative packets, cumulative
    lost), oldest first; the base is the oldest one inside the window (else the newest one).
    None when nothing arrived or was lost in the window, or no sample is old enough to compare."""
    base = None
    for t, p, lo in samples:
        base = (p, lo)
        if now_s - t <= window_s + 1e-9:
            break
    if base is None:
        return None
    dp, dl = packets - base[0], lost - base[1]
    if dp < 0 or dl < 0 or dp + dl == 0:  # a counter reset (a new component) or silence
        return None
    return dl / (dp + dl)


def finite_or_none(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None, recursively (JSON has no NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    return x


class RecentDecisions:
    """The decision log with an in-memory ring of its last entries (without the snapshot each
    carries). Everything else is the wrapped log's (``close``, ``lines``, ``path``...)."""

    def __init__(self, inner: Any, size: int = 200):
        self._inner = inner
        self.ring: deque[dict[str, Any]] = deque(maxlen=size)
        self.seq = 0
        self.listeners: list[Callable[[dict[str, Any]], None]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def remember(self, entry: dict[str, Any]) -> dict[str, Any]:
        self.seq += 1
        short = {k: v for k, v in entry.items() if k != "snapshot"}
        short["seq"] = self.seq
        self.ring.append(short)
        for f in self.listeners:
            f(short)
        return short

    async def write(self, entry: dict[str, Any]) -> None:
        self.remember(entry)
        await self._inner.write(entry)

    def since(self, t: float | None = None, limit: int = 100) -> list[dict[str, Any]]:
        """The entries after wall-clock time ``t`` (all kept with None), newest last. An entry's
        ``t`` is when its plan was made, and a dispatch's entry is written when the dispatch ends,
        after the entries of the plans made meanwhile: to follow the log, use :meth:`after`."""
        out = [e for e in self.ring if t is None or float(e.get("t", 0.0)) > t]
        return out[-limit:]

    def after(self, seq: int, limit: int = 100) -> list[dict[str, Any]]:
        """The entries written after the one numbered ``seq`` (in the order written), newest
        last: what a reader that has seen up to ``seq`` has not seen."""
        out = [e for e in self.ring if int(e["seq"]) > seq]
        return out[-limit:]


class Observer:
    """Samples the daemon for the views (start :meth:`run` as a task)."""

    def __init__(
        self,
        d: Daemon,
        period_s: float = SAMPLE_PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.d = d
        self.period_s = period_s
        self.clock = clock
        self.loss_samples: dict[int, deque[tuple[float, int, int]]] = {}
        self.history: deque[dict[str, Any]] = deque(maxlen=HISTORY_POINTS)
        self.fgw_path: deque[tuple[float, float, float]] = deque(maxlen=PATH_POINTS)
        self.counters: Counter[str] = Counter()
        self._changed = asyncio.Event()
        decisions = getattr(d, "decisions", None)
        if isinstance(decisions, RecentDecisions):
            decisions.listeners.append(lambda _e: self.changed())

    def changed(self) -> None:
        """Wake every waiter of :meth:`wait_change`."""
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait_change(self, timeout_s: float) -> bool:
        """Until the next sample or decision, at most ``timeout_s``; False on the timeout."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._changed.wait()
            return True
        except TimeoutError:
            return False

    def loss_10s(self, system_id: int) -> float | None:
        """The loss ratio of ``system_id`` over the last :data:`LOSS_WINDOW_S`."""
        fl = self.d.fleet
        if fl is None:
            return None
        ls = fl.vehicle_link_stats(system_id)
        return window_loss(self.loss_samples.get(system_id, ()), self.clock(), ls.packets, ls.lost)

    def sample(self) -> None:
        """One sample (what :meth:`run` does once a period)."""
        d, now = self.d, self.clock()
        if d.fleet is not None:
            for s in list(d.fleet.registry.vehicles):
                ls = d.fleet.vehicle_link_stats(s)
                q = self.loss_samples.setdefault(
                    s, deque(maxlen=int(LOSS_WINDOW_S / self.period_s) + 3)
                )
                q.append((now, ls.packets, ls.lost))
            v = d.fleet.registry.snapshot().get(d.cfg.fleet.gateway_id)
            if v is not None and v.position_enu_m is not None:
                if not self.fgw_path or math.dist(self.fgw_path[-1], v.position_enu_m) > 0.05:
                    self.fgw_path.append(tuple(round(x, 2) for x in v.position_enu_m))  # type: ignore[arg-type]
        st, p = d.state, d.state.last_plan
        point: dict[str, Any] = {
            "t": round(time.time(), 1),
            "power_dbm": p.tx_power_dbm if p else None,
            "plan_ms": round(st.solve_ms[-1], 2) if st.solve_ms else None,
        }
        if p is not None and p.placement is not None:
            point["margins_db"] = {
                f.id.removeprefix("fap"): round(f.dispatch_margin_db, 2) for f in p.placement.faps
            }
        self.history.append(finite_or_none(point))
        self.changed()

    async def run(self) -> None:
        while True:
            self.sample()
            await asyncio.sleep(self.period_s)


def _geo(d: Daemon, enu: tuple[float, float, float] | None) -> dict[str, float] | None:
    if enu is None or d.fleet is None:
        return None
    g = enu_to_geodetic(EnuPoint(*enu), d.fleet.registry.origin)
    return {
        "lat": round(g.lat_deg, 7),
        "lon": round(g.lon_deg, 7),
        "alt_amsl_m": round(g.alt_amsl_m, 2),
    }


EXTRA_FIELDS = ("battery_pct", "battery_v", "gps_fix", "satellites", "sensors_healthy", "landed")


def status(d: Daemon, obs: Observer | None = None) -> dict[str, Any]:
    """Everything the views show, as JSON-ready data (``GET /api/status``)."""
    cfg, st = d.cfg, d.state
    snap = d.snapshot() if d.fleet is not None else {}
    p = st.last_plan
    fgw_id = cfg.fleet.gateway_id
    placed = (
        {f.id: f for f in p.placement.faps} if p is not None and p.placement is not None else {}
    )
    planned = {f.system_id for f in p.faps} if p is not None else set()
    set_power = p.tx_power_dbm if p is not None else None
    disp = d.dispatcher
    vehicles = []
    for s, v in sorted(snap.items()):
        fap = placed.get(f"fap{s}")
        ls = d.fleet.vehicle_link_stats(s) if d.fleet is not None else None
        row: dict[str, Any] = {
            "system_id": s,
            "role": "fgw" if s in cfg.fleet.gateways else "fap",
            "alive": v.alive,
            "mode": v.mode if v.alive else "lost",
            "armed": v.armed,
            "position_enu_m": v.position_enu_m,
            "position_geo": _geo(d, v.position_enu_m),
            "position_age_s": v.position_age_s,
            "target_enu_m": v.target_enu_m,
            "demand_mbps": v.demand_mbps,
            "demand_stale": v.demand_stale,
            "tx_power_set_dbm": set_power if (s in cfg.fleet.gateways or s in planned) else None,
            "tx_power_confirmed_dbm": disp.power_dbm.get(s) if disp is not None else None,
            "margin_db": fap.dispatch_margin_db if fap is not None else None,
            "mcs": fap.mcs if fap is not None else None,
            "loss_10s": obs.loss_10s(s) if obs is not None else None,
            "last_heard_s": ls.last_seen_age_s if ls is not None else None,
            "excluded": (p.excluded.get(s) if p is not None else None),
        }
        for name in EXTRA_FIELDS:
            row[name] = getattr(v, name, None)
        vehicles.append(row)
    plan: dict[str, Any] | None = None
    if p is not None:
        tgt = p.fgw_target_enu_m
        binding = [
            f.system_id
            for f in p.faps
            if tgt is not None
            and math.dist(tgt, f.position_enu_m)
            <= cfg.planner.min_separation_m + SEPARATION_BINDS_M
        ]
        plan = {
            "status": p.status,
            "tx_power_dbm": p.tx_power_dbm,
            "fgw_target_enu_m": tgt,
            "fgw_target_geo": _geo(d, tgt),
            "age_s": d.clock() - (st.last_plan_s or 0.0),
            "solve_ms": p.solve_time_s * 1e3,
            "faps": sorted(planned),
            "excluded": {str(k): v for k, v in p.excluded.items()},
            "underserved": p.placement.underserved if p.placement else [],
            "notes": p.notes,
            "separation_binds": binding,
        }
    last = (
        d.decisions.ring[-1]
        if isinstance(d.decisions, RecentDecisions) and d.decisions.ring
        else None
    )
    doc = {
        "t": time.time(),
        "venue": {
            "min": cfg.venue.min,
            "max": cfg.venue.max,
            "origin": cfg.venue.origin.model_dump(),
        },
        "min_separation_m": cfg.planner.min_separation_m,
        "gateway": fgw_id,  # the first FGW; "gateways": all of them (several flown together)
        "gateways": list(cfg.fleet.gateways),
        "vehicles": vehicles,
        "fgw": {
            "target_enu_m": disp.target_enu if disp is not None else None,
            "path_enu_m": list(obs.fgw_path) if obs is not None else [],
        },
        "plan": plan,
        "counters": {"plans": st.plans, "dispatches": st.dispatches, "errors": st.errors},
        "last_decision": last,
        "alarms": [a.as_dict() for a in reversed(st.alarm_log.recent(20))],
        "active_alarms": [a.as_dict() for a in st.alarm_log.active()],
        "history": list(obs.history) if obs is not None else [],
        "stopping": st.stopping,
    }
    if cfg.dispatch.dry_run:  # the views' DRY RUN banner: what it would do, and what was refused
        link = d.fleet.link if d.fleet is not None else None
        doc["dry_run"] = {
            "would": getattr(st, "would", ""),
            "refused_frames": int(link.counters["read_only_refused"]) if link is not None else 0,
        }
    safety = getattr(d, "safety", None)
    if safety is not None:
        doc["override"] = (
            {
                "latched": True,
                "pilot_mode": safety.latch.pilot_mode,
                "reason": safety.latch.reason,
                "text": safety.alarm_text(),
            }
            if safety.latched
            else {"latched": False}
        )
    pre = getattr(
        d, "preflight", None
    )  # the failsafe audit, the fence and the flight gate (service/preflight.py)
    if pre is not None:
        doc["preflight"] = {"summary": pre.summary(), **pre.to_json()}
    return finite_or_none(doc)
