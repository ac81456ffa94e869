"""The daemon's tlog: a :class:`fleet.tlog.TlogRecorder` built from ``[log]`` and attached to the
fleet link (kept out of daemon.py so that file only gains two calls)."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from pathlib import Path

from fleet.fleet import Fleet
from fleet.tlog import TlogConfig, TlogRecorder

from .config import ServiceConfig

log = logging.getLogger("fgwp_mav.tlog")


def tlog_config(cfg: ServiceConfig) -> TlogConfig | None:
    """The recorder's settings from ``[log]``; None when ``tlog_dir`` is not set."""
    lg = cfg.log
    if not lg.tlog_dir:
        return None
    return TlogConfig(
        dir=Path(lg.tlog_dir),
        max_mb=lg.tlog_max_mb,
        keep=lg.tlog_keep,
        min_free_mb=lg.tlog_min_free_mb,
        mode=lg.tlog_mode,
    )


def start_tlog(cfg: ServiceConfig, fleet: Fleet, alarm: Callable[..., None]) -> TlogRecorder | None:
    """Start recording ``fleet``'s link (call on the event loop). The writer thread's alarms are
    handed to ``alarm`` on this loop."""
    tc = tlog_config(cfg)
    if tc is None:
        return None
    loop = asyncio.get_running_loop()

    def alarm_on_loop(text: str) -> None:
        loop.call_soon_threadsafe(lambda: alarm(f"tlog: {text}", kind="tlog"))

    rec = TlogRecorder(tc, alarm=alarm_on_loop)
    rec.attach(fleet.link, fleet.registry)
    rec.start()
    log.info(
        "tlog: recording %s into %s (%s)",
        "every frame" if tc.mode == "always" else "while armed",
        tc.dir,
        f"{tc.max_mb:g} MB files, {tc.keep} kept, stop below {tc.min_free_mb:g} MB free",
    )
    return rec
