"""The terminal view (``fgwp-mav daemon --live``): the plan, the last decision, the alarms and a
table of every vehicle, with the daemon's log lines above it.

While the view is live every log record goes through rich's console (a :class:`RichHandler` on
the ``Live`` console), so a log line never overwrites the table. When the terminal goes away (an
SSH drop: EIO or a broken pipe on stdout) the view stops without a traceback, the original log
handlers come back, and the daemon carries on (SIGHUP itself is the daemon's signal handling).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
from typing import TYPE_CHECKING, Any

from rich import box
from rich.console import Console, Group
from rich.logging import RichHandler
from rich.table import Table
from rich.text import Text

from .observe import Observer, status

if TYPE_CHECKING:
    from .daemon import Daemon

log = logging.getLogger("fgwp_mav.view")

TERMINAL_ERRORS = (BrokenPipeError, ConnectionResetError, OSError)


def _f(x: float | None, fmt: str, none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def render(doc: dict[str, Any]) -> Group:
    """The view of one :func:`observe.status` document: plan line, last decision, alarms, table."""
    p, c = doc.get("plan"), doc["counters"]
    head = Text("fgwp-mav ", style="bold")
    if p is not None:
        tgt = p.get("fgw_target_enu_m")
        head.append(f"plan {p['status']} {_f(p.get('tx_power_dbm'), 'g')} dBm")
        if tgt:
            head.append(" -> ({:.1f}, {:.1f}, {:.1f})".format(*tgt))
        head.append(f" | age {_f(p.get('age_s'), '.1f')} s")
    else:
        head.append("no plan yet")
    head.append(f" | plans {c['plans']} dispatches {c['dispatches']}")
    if c.get("errors"):
        head.append(f" errors {c['errors']}", style="bold red")
    last = doc.get("last_decision")
    dec = Text("last decision: ", style="dim")
    if last:
        dec.append(str(last.get("reason", "-")), style="cyan")
        if last.get("why"):
            dec.append(f" ({last['why']})", style="cyan")
        dec.append(" -> ")
        dec.append(str(last.get("action", "-")), style="bold")
    else:
        dec.append("-")
    lines: list[Any] = [head, dec]
    dry = doc.get("dry_run")
    if dry:
        lines.append(
            Text(
                "DRY RUN: nothing is sent to the fleet; "
                + (dry.get("would") or "no plan dispatched yet")
                + (
                    f" (refused frames: {dry['refused_frames']})"
                    if dry.get("refused_frames")
                    else ""
                ),
                style="bold black on yellow",
            )
        )
    ov = doc.get("override")
    if ov and ov.get("latched"):
        lines.append(
            Text(
                f"OPERATOR OVERRIDE (FGW in {ov['pilot_mode']}): no mode command, power "
                "follows the FGW",
                style="bold white on red",
            )
        )
    pre = doc.get("preflight")
    if pre:
        lines.append(Text(pre["summary"], style="bold red" if pre.get("blocked") else "dim"))
    active = {(a["kind"], a["system_id"], a["t"]) for a in doc.get("active_alarms", [])}
    for a in list(reversed(doc.get("alarms", [])[:3])):
        is_active = (a["kind"], a["system_id"], a["t"]) in active
        style = (
            "bold white on red"
            if is_active
            else ("green" if a.get("active") is False else "yellow")
        )
        lines.append(Text(f"ALARM {a['kind']}: {a['text']}", style=style))
    t = Table(
        box=box.SIMPLE_HEAD, padding=(0, 1), pad_edge=False, collapse_padding=True, show_edge=False
    )
    for col in (
        "id",
        "role",
        "mode",
        "armed",
        "batt",
        "ENU m",
        "Mbit/s",
        "TX set/ok",
        "margin",
        "MCS",
        "loss 10s",
        "heard",
    ):
        t.add_column(col, justify="right", no_wrap=True)
    for v in doc["vehicles"]:
        lost = not v["alive"]
        pos = v.get("position_enu_m")
        margin = v.get("margin_db")
        bat = v.get("battery_pct")
        loss = v.get("loss_10s")
        t.add_row(
            str(v["system_id"]),
            v["role"].upper(),
            Text("LOST", style="bold red") if lost else Text(str(v["mode"])),
            "yes" if v["armed"] else "no",
            "-" if bat is None else Text(f"{bat:.0f}%", style="red" if bat < 25 else ""),
            "-" if pos is None else "{:.1f},{:.1f},{:.1f}".format(*pos),
            "-"
            if v.get("demand_mbps") is None
            else f"{v['demand_mbps']:.1f}" + ("*" if v.get("demand_stale") else ""),
            f"{_f(v.get('tx_power_set_dbm'), 'g')}/{_f(v.get('tx_power_confirmed_dbm'), 'g')}",
            "-"
            if margin is None
            else Text(f"{margin:+.1f}", style="bold red" if margin < 0 else "green"),
            _f(v.get("mcs"), "d"),
            "-" if loss is None else Text(f"{loss:.0%}", style="red" if loss >= 0.05 else ""),
            _f(v.get("last_heard_s"), ".1f"),
            style="red" if lost else None,
        )
    lines.append(t)
    return Group(*lines)


def status_table(d: Daemon, obs: Observer | None = None) -> Group:
    """The view of daemon ``d`` now."""
    return render(status(d, obs))


class _LiveLogHandler(RichHandler):
    """Log records above the live table; a dead terminal stops the view instead of a traceback."""

    def __init__(self, view: LiveView, console: Console):
        super().__init__(
            console=console,
            show_path=False,
            markup=False,
            rich_tracebacks=False,
            log_time_format="%H:%M:%S",
        )
        self.view = view

    def handleError(self, record: logging.LogRecord) -> None:
        if isinstance(sys.exc_info()[1], TERMINAL_ERRORS):
            self.view.terminal_gone()
        else:
            super().handleError(record)


class LiveView:
    """The live view of daemon ``d``; :meth:`run` until cancelled or the terminal goes away."""

    def __init__(
        self,
        d: Daemon,
        obs: Observer | None = None,
        console: Console | None = None,
        period_s: float = 0.5,
    ):
        self.d, self.obs, self.period_s = d, obs, period_s
        self.console = console or Console(file=sys.stdout)
        self.gone = False
        self._saved: list[logging.Handler] = []
        self._live: Any = None

    def _route_logs(self, handler: logging.Handler) -> None:
        root = logging.getLogger()
        self._saved = list(root.handlers)
        level = min((h.level for h in self._saved), default=logging.NOTSET)
        fmt = next((h.formatter for h in self._saved if h.formatter), None)
        handler.setLevel(level)
        if (
            fmt is not None and fmt._fmt and "%(asctime)s" not in fmt._fmt
        ):  # a JSON format stays one
            handler.setFormatter(fmt)
        for h in self._saved:
            root.removeHandler(h)
        root.addHandler(handler)

    def _restore_logs(self) -> None:
        root = logging.getLogger()
        for h in list(root.handlers):
            if isinstance(h, _LiveLogHandler):
                root.removeHandler(h)
        for h in self._saved:
            if h not in root.handlers:
                root.addHandler(h)
        self._saved = []

    def terminal_gone(self) -> None:
        """The terminal went away: stop drawing, give the log back to its own handlers."""
        if self.gone:
            return
        self.gone = True
        self._restore_logs()
        if self._live is not None:
            self._live._started = False  # never touch the dead terminal again (no final render)
            with contextlib.suppress(Exception):
                self._live._disable_redirect_io()
        log.warning("terminal gone: live view stopped, the daemon carries on")

    async def run(self) -> None:
        from rich.live import Live

        live = Live(
            status_table(self.d, self.obs),
            console=self.console,
            auto_refresh=False,
            transient=False,
            redirect_stdout=True,
            redirect_stderr=True,
        )
        self._live = live
        try:
            live.start(refresh=True)
        except TERMINAL_ERRORS:
            self.terminal_gone()
            return
        self._route_logs(_LiveLogHandler(self, live.console))
        try:
            while not self.gone:
                if self.obs is not None:
                    await self.obs.wait_change(self.period_s)
                else:
                    await asyncio.sleep(self.period_s)
                try:
                    live.update(status_table(self.d, self.obs), refresh=True)
                except TERMINAL_ERRORS:
                    self.terminal_gone()
        finally:
            if not self.gone:
                self._restore_logs()
                try:
                    live.stop()
                except TERMINAL_ERRORS:
                    self.gone = True


async def status_view(d: Daemon, obs: Observer | None = None, period_s: float = 0.5) -> None:
    """Run the live view of ``d`` in this terminal until cancelled."""
    await LiveView(d, obs, period_s=period_s).run()
