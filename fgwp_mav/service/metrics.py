"""Prometheus metrics of the daemon (``[metrics] listen``): a ``prometheus_client`` collector that
reads the daemon's state at scrape time, served by aiohttp on the event loop (the state is only
ever read from the loop's thread).

The names of the former hand-written exposition are kept (``fgwp_plans_total``,
``fgwp_dispatches_total``, ``fgwp_solve_seconds``, ``fgwp_plan_age_seconds``,
``fgwp_dispatch_power_dbm``, ``fgwp_vehicle_alive``, ``fgwp_vehicle_loss_ratio`` (lifetime),
``fgwp_vehicle_last_seen_seconds``, ``fgwp_param_retries_total``, ``fgwp_link_dropped_total``);
added: ``fgwp_vehicle_loss_ratio_10s``, ``fgwp_fap_margin_db``, ``fgwp_vehicle_tx_power_dbm``,
``fgwp_alarms_total``, ``fgwp_alarms_active``, ``fgwp_errors_total``,
``fgwp_input_invalid_total`` (values heard from the fleet that were not valid, by message and
field: the registry's and the parameter client's; dropped, or for a status text logged escaped)
``fgwp_web_rejected_total`` (requests of the operator's page refused, by reason) and
``fgwp_fap_excluded`` (each FAP left out of the last plan, by why: an implausible position, a
stale demand, ...).
``configs/grafana-fgwp-mav.json`` is a dashboard for them.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from .observe import Observer

if TYPE_CHECKING:
    from .daemon import Daemon

log = logging.getLogger("fgwp_mav.metrics")

METRIC_NAMES = (  # every family DaemonCollector can export (the Grafana dashboard uses only these)
    "fgwp_plans_total",
    "fgwp_dispatches_total",
    "fgwp_errors_total",
    "fgwp_solve_seconds",
    "fgwp_plan_age_seconds",
    "fgwp_dispatch_power_dbm",
    "fgwp_fap_margin_db",
    "fgwp_alarms_total",
    "fgwp_alarms_active",
    "fgwp_vehicle_alive",
    "fgwp_vehicle_loss_ratio",
    "fgwp_vehicle_loss_ratio_10s",
    "fgwp_vehicle_last_seen_seconds",
    "fgwp_vehicle_tx_power_dbm",
    "fgwp_param_retries_total",
    "fgwp_link_dropped_total",
    "fgwp_input_invalid_total",
    "fgwp_web_rejected_total",
    "fgwp_fap_excluded",
    # the decision log and planning errors (service/decision_log.py, service/backoff.py)
    "fgwp_decision_log_errors_total",
    "fgwp_decision_log_dropped_total",
    "fgwp_decision_log_held_lines",
    "fgwp_planning_errors_total",
    # the operator-override latch (service/safety.py)
    "fgwp_operator_override",
    "fgwp_operator_overrides_total",
    "fgwp_offboard_crossings_total",
    "fgwp_setpoints_refused_total",
    # the preflight (service/preflight.py)
    "fgwp_failsafe_audit_ok",
    "fgwp_failsafe_finding",
    "fgwp_fence_ok",
    "fgwp_fence_contains_venue",
    "fgwp_fgw_flight_blocked",
    "fgwp_gcs_id_conflicts",
    "fgwp_vehicle_battery_pct",
    "fgwp_vehicle_battery_volts",
    "fgwp_vehicle_gps_fix",
    "fgwp_vehicle_satellites",
    "fgwp_vehicle_sensors_healthy",
    # per link (fleet/link_metrics.py)
    "fgwp_link_frames_total",
    "fgwp_link_rx_bytes_total",
    "fgwp_link_tx_frames_total",
    "fgwp_link_tx_bytes_total",
    "fgwp_link_errors_total",
    "fgwp_link_reconnects_total",
    "fgwp_link_tx_dropped_total",
    "fgwp_link_duplicates_total",
    "fgwp_link_up",
    "fgwp_link_events_total",
    # the tlog recorder (fleet/tlog.py)
    "fgwp_tlog_records_total",
    "fgwp_tlog_bytes_total",
    "fgwp_tlog_dropped_total",
    "fgwp_tlog_errors_total",
    "fgwp_tlog_recording",
)


class DaemonCollector(Collector):
    """Every metric, computed from the daemon (and the observer's loss window) when scraped."""

    def __init__(self, d: Daemon, obs: Observer | None = None):
        self.d = d
        self.obs = obs

    def collect(self) -> Iterator[Metric]:
        d, st = self.d, self.d.state
        yield CounterMetricFamily("fgwp_plans_total", "plans computed", value=st.plans)
        yield CounterMetricFamily("fgwp_dispatches_total", "plans dispatched", value=st.dispatches)
        yield CounterMetricFamily(
            "fgwp_errors_total", "planning/dispatch failures", value=st.errors
        )
        if st.solve_ms:
            yield GaugeMetricFamily(
                "fgwp_solve_seconds", "the last F-GWP solve time", value=st.solve_ms[-1] / 1e3
            )
        if st.last_plan_s is not None:
            yield GaugeMetricFamily(
                "fgwp_plan_age_seconds", "since the last plan", value=d.clock() - st.last_plan_s
            )
        p = st.last_plan
        if p is not None and p.tx_power_dbm is not None:
            yield GaugeMetricFamily(
                "fgwp_dispatch_power_dbm", "the last plan's common TX power", value=p.tx_power_dbm
            )
        if p is not None and p.placement is not None:
            m = GaugeMetricFamily(
                "fgwp_fap_margin_db", "each FAP's link margin in the last plan", labels=["system"]
            )
            for f in p.placement.faps:
                m.add_metric([f.id.removeprefix("fap")], f.dispatch_margin_db)
            yield m
        if p is not None:
            from .planner import reason_class

            ex = GaugeMetricFamily(
                "fgwp_fap_excluded",
                "FAPs left out of the last plan (1), by why (an implausible position, a stale "
                "demand, ...)",
                labels=["system", "reason"],
            )
            for s, why in sorted(p.excluded.items()):
                ex.add_metric([str(s), reason_class(why)], 1)
            yield ex
        alarms = st.alarm_log
        total = CounterMetricFamily("fgwp_alarms_total", "alarms raised, by kind", labels=["kind"])
        for kind, n in sorted(alarms.counts.items()):
            total.add_metric([kind], n)
        yield total
        if self.obs is not None:
            web = CounterMetricFamily(
                "fgwp_web_rejected_total",
                "requests of the operator's page refused, by reason",
                labels=["reason"],
            )
            for reason in ("web_unauthorized", "web_bad_request"):
                web.add_metric([reason.removeprefix("web_")], self.obs.counters[reason])
            yield web
        active = GaugeMetricFamily(
            "fgwp_alarms_active", "alarm states raised and not cleared", labels=["kind"]
        )
        by_kind: dict[str, int] = {}
        for a in alarms.active():
            by_kind[a.kind] = by_kind.get(a.kind, 0) + 1
        for kind, n in sorted(by_kind.items()):
            active.add_metric([kind], n)
        yield active
        if d.fleet is None:
            return
        alive = GaugeMetricFamily(
            "fgwp_vehicle_alive", "heartbeat within the timeout", labels=["system"]
        )
        loss = GaugeMetricFamily(
            "fgwp_vehicle_loss_ratio", "lost / (received + lost) since start", labels=["system"]
        )
        loss10 = GaugeMetricFamily(
            "fgwp_vehicle_loss_ratio_10s", "loss ratio over the last 10 s", labels=["system"]
        )
        seen = GaugeMetricFamily(
            "fgwp_vehicle_last_seen_seconds", "since the last frame", labels=["system"]
        )
        power = GaugeMetricFamily(
            "fgwp_vehicle_tx_power_dbm", "confirmed TX power", labels=["system"]
        )
        for s, v in sorted(d.fleet.registry.vehicles.items()):
            ls = d.fleet.vehicle_link_stats(s)
            alive.add_metric([str(s)], int(v.alive))
            loss.add_metric([str(s)], ls.loss_ratio)
            w = self.obs.loss_10s(s) if self.obs is not None else None
            if w is not None:
                loss10.add_metric([str(s)], w)
            if ls.last_seen_age_s is not None:
                seen.add_metric([str(s)], ls.last_seen_age_s)
            pw = d.dispatcher.power_dbm.get(s) if d.dispatcher is not None else None
            if pw is not None:
                power.add_metric([str(s)], pw)
        yield from (alive, loss, loss10, seen, power)
        c = d.fleet.params.counters
        yield CounterMetricFamily(
            "fgwp_param_retries_total", "PARAM_SET retries", value=c["set_retry"]
        )
        rejected = CounterMetricFamily(
            "fgwp_input_invalid_total",
            "values heard from the fleet that were not valid, by message and field",
            labels=["message", "field"],
        )
        for (msg, fld), n in sorted((d.fleet.registry.invalid + d.fleet.params.invalid).items()):
            rejected.add_metric([msg, fld], n)
        yield rejected
        dropped = CounterMetricFamily(
            "fgwp_link_dropped_total", "frames dropped, by reason", labels=["reason"]
        )
        from fleet.link_metrics import LINK_EVENTS, link_metrics_lines

        for k, n in sorted(d.fleet.link.counters.items()):
            if k not in ("datagrams", "messages", "sent", *LINK_EVENTS):
                dropped.add_metric([k], n)
        yield dropped
        yield from families_from_text(
            link_metrics_lines(d.fleet.link)
        )  # per link (fleet/link_metrics.py)
        # --- metrics of other modules: add them here, as families read from the daemon, or as their
        # Prometheus text lines through families_from_text ---
        dl = d.decisions  # the decision log's writer (service/decision_log.py)
        yield from families_from_text(
            [
                "# TYPE fgwp_decision_log_errors_total counter",
                f"fgwp_decision_log_errors_total {dl.errors}",
                "# TYPE fgwp_decision_log_dropped_total counter",
                f"fgwp_decision_log_dropped_total {dl.dropped}",
                "# TYPE fgwp_decision_log_held_lines gauge",
                f"fgwp_decision_log_held_lines {dl.held}",
                "# TYPE fgwp_planning_errors_total counter",
                f"fgwp_planning_errors_total {st.errors}",
            ]
        )
        safety = getattr(
            d, "safety", None
        )  # the operator-override latch and the setpoint rule (service/safety.py)
        if safety is not None:
            yield from families_from_text(
                [
                    "# TYPE fgwp_operator_override gauge",
                    f'fgwp_operator_override{{system="{d.cfg.fleet.gateway_id}"}} '
                    f"{int(safety.latched)}",
                    *[
                        # the other FGWs (multi_fgw)
                        f'fgwp_operator_override{{system="{sid}"}} {int(s.latched)}'
                        for sid, s in (
                            getattr(getattr(d, "multi", None), "safeties", None) or {}
                        ).items()
                        if s is not safety
                    ],
                    "# TYPE fgwp_operator_overrides_total counter",
                    f"fgwp_operator_overrides_total {safety.latch.times}",
                    # our offboard command landed after the pilot's switch (every FGW's latch)
                    "# TYPE fgwp_offboard_crossings_total counter",
                    "fgwp_offboard_crossings_total "
                    + str(
                        safety.latch.crossings
                        + sum(
                            s.latch.crossings
                            for s in (
                                getattr(getattr(d, "multi", None), "safeties", None) or {}
                            ).values()
                            if s is not safety
                        )
                    ),
                    "# TYPE fgwp_setpoints_refused_total counter",
                    f"fgwp_setpoints_refused_total {safety.counters['setpoint_refused']}",
                ]
            )
        pre = getattr(
            d, "preflight", None
        )  # the failsafe audit, fence and flight gate (service/preflight.py)
        if pre is not None:
            merged: dict[str, Metric] = {}  # several FGWs: one family per metric, a sample per FGW
            more = getattr(getattr(d, "multi", None), "preflights", None) or {}
            for p in [pre, *more.values()]:
                for fam in families_from_text(p.metrics_lines()):
                    if fam.name in merged:
                        merged[fam.name].samples.extend(fam.samples)
                    else:
                        merged[fam.name] = fam
            yield from merged.values()
        tlog = getattr(
            d, "tlog", None
        )  # the tlog recorder (fleet/tlog.py), where the daemon has one
        if tlog is not None:
            from fleet.tlog import metrics_lines

            yield from families_from_text(metrics_lines(tlog))


def families_from_text(lines: list[str]) -> Iterator[Metric]:
    """Metric families from Prometheus text-exposition lines (a module that writes its own)."""
    from prometheus_client.parser import text_string_to_metric_families

    yield from text_string_to_metric_families("\n".join(lines) + "\n")


def registry_for(d: Daemon, obs: Observer | None = None) -> CollectorRegistry:
    reg = CollectorRegistry(auto_describe=False)
    reg.register(DaemonCollector(d, obs))
    return reg


def metrics_text(d: Daemon, obs: Observer | None = None) -> str:
    """The Prometheus text exposition of the daemon now."""
    return generate_latest(registry_for(d, obs)).decode()


async def serve_metrics(d: Daemon, host: str, port: int, obs: Observer | None = None) -> None:
    """``GET /metrics`` (and ``/``) on host:port until cancelled."""
    from aiohttp import web

    reg = registry_for(d, obs)

    async def handle(_r: web.Request) -> web.Response:
        return web.Response(
            body=generate_latest(reg), headers={"Content-Type": CONTENT_TYPE_LATEST}
        )

    app = web.Application()
    app.router.add_get("/metrics", handle)
    app.router.add_get("/", handle)
    runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0)
    await runner.setup()
    try:
        try:
            await web.TCPSite(runner, host, port).start()
        except OSError as e:
            log.error("metrics.listen %s:%d: cannot listen: %s", host, port, e.strerror or e)
            d._alarm(
                f"metrics not served: metrics.listen {host}:{port}: {e.strerror or e}", "other"
            )
            return
        log.info("metrics on http://%s:%d/metrics", host, port)
        await asyncio.Event().wait()
    finally:
        await runner.cleanup()
