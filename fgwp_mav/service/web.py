"""The operator's web page and its read-only JSON API (aiohttp), on ``[web] listen``.

* ``GET /`` the page (static files shipped in the package: plain JS and SVG, no build step);
* ``GET /api/status`` everything the page shows (:func:`observe.status`);
* ``GET /api/decisions?since=UNIX_S`` the last decisions (reason, action, result), newest last;
  ``?after_seq=N`` the ones written after number ``N`` (what the page follows: a dispatch's
  entry is written when it ends, after those of the plans made meanwhile, with an older ``t``);
* ``GET /api/events`` the status as server-sent events: at once on a plan or a sample (once a
  second), and at least every 0.5 s (:data:`SSE_MAX_GAP_S`; the page, static/app.js, calls a
  stream without an event for 5 s stale, says so, and opens a new one).

Nothing here changes anything: every other method is 405. With a token (required when ``listen``
is not loopback) the page and every API request need ``Authorization: Bearer TOKEN`` or
``?token=TOKEN``, else 401 (the shipped JS and CSS under ``/static/`` hold no data and need none).
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import math
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import TYPE_CHECKING, Any

from aiohttp import web

from fleet.ratelimit import RateLimitedLog

from ..types import parse_host_port
from .observe import Observer, RecentDecisions, finite_or_none, status

if TYPE_CHECKING:
    from .daemon import Daemon

log = logging.getLogger("fgwp_mav.web")

STATIC_FILES = {"app.js": "text/javascript", "style.css": "text/css", "index.html": "text/html"}
SSE_MAX_GAP_S = 0.5


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def split_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); port 0 (any free port) is allowed here (``demo --web``)."""
    return parse_host_port(listen, allow_port_0=True)


def _static(name: str) -> bytes:
    return resources.files("fgwp_mav.service").joinpath("static", name).read_bytes()


def _dumps(doc: Any) -> str:
    return json.dumps(finite_or_none(doc), default=str, allow_nan=False, separators=(",", ":"))


def make_app(d: Daemon, obs: Observer, token: str | None = None) -> web.Application:
    """The aiohttp application for daemon ``d`` (``token``: required on every request)."""
    bad_request_log = RateLimitedLog(log, 10.0)  # a bad request: one line per client and field

    @web.middleware
    async def auth(
        request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        if token is not None and not request.path.startswith(
            "/static/"
        ):  # the shipped JS/CSS hold no data
            got = request.query.get("token")
            h = request.headers.get("Authorization", "")
            if h.startswith("Bearer "):
                got = h[len("Bearer ") :].strip()
            if got is None or not hmac.compare_digest(got.encode(), token.encode()):
                obs.counters["web_unauthorized"] += 1
                return web.json_response(
                    {"error": "unauthorized: a bearer token or ?token= is required"},
                    status=401,
                    headers={"WWW-Authenticate": "Bearer"},
                )
        return await handler(request)

    async def page(_r: web.Request) -> web.Response:
        return web.Response(
            body=_static("index.html"),
            content_type="text/html",
            charset="utf-8",
            headers={"Cache-Control": "no-cache"},
        )

    async def static(r: web.Request) -> web.Response:
        name = r.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        return web.Response(body=_static(name), content_type=STATIC_FILES[name], charset="utf-8")

    async def api_status(_r: web.Request) -> web.Response:
        return web.Response(text=_dumps(status(d, obs)), content_type="application/json")

    def bad_query(r: web.Request, name: str, text: str, expected: str) -> web.Response:
        """A query parameter of /api/decisions that cannot be used: counted, logged (rate
        limited, per parameter and peer), 400 with the parameter, its value and what was
        expected."""
        obs.counters["web_bad_request"] += 1
        bad_request_log.warning(
            (name, r.remote),
            f"GET /api/decisions from %s: query parameter {name}=%r: expected {expected} (400)",
            r.remote,
            text[:80],
        )
        return web.json_response(
            {"error": f"{name}={text[:80]!r}: expected {expected}"}, status=400
        )

    async def api_decisions(r: web.Request) -> web.Response:
        since: float | None = None
        if "since" in r.query:
            text = r.query["since"]
            try:
                since = float(text)
            except ValueError:
                since = math.nan
            if not math.isfinite(since):  # "nan" and "inf" parse, and match nothing, silently
                return bad_query(r, "since", text, "finite unix seconds")
        after_seq: int | None = None
        if "after_seq" in r.query:
            text = r.query["after_seq"]
            try:
                after_seq = int(text)
            except ValueError:
                after_seq = -1
            if after_seq < 0:
                return bad_query(r, "after_seq", text, "a decision number, 0 or more")
        decisions = d.decisions
        if after_seq is not None and isinstance(decisions, RecentDecisions):
            entries = decisions.after(after_seq)
        else:
            ring = getattr(decisions, "since", None)
            entries = ring(since) if ring is not None else []
        return web.Response(text=_dumps({"decisions": entries}), content_type="application/json")

    async def events(r: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(
            headers={
                "Content-Type": "text/event-stream",
                "Cache-Control": "no-cache",
                "X-Accel-Buffering": "no",
            }
        )
        await resp.prepare(r)
        try:
            while True:
                await resp.write(f"data: {_dumps(status(d, obs))}\n\n".encode())
                await obs.wait_change(SSE_MAX_GAP_S)
        except (ConnectionResetError, ConnectionError):
            pass
        return resp

    app = web.Application(middlewares=[auth])
    app.router.add_get("/", page)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/status", api_status)
    app.router.add_get("/api/decisions", api_decisions)
    app.router.add_get("/api/events", events)
    return app


class WebServer:
    """The page on ``host:port`` for as long as it is open (``async with`` or start/close)."""

    def __init__(self, d: Daemon, obs: Observer, listen: str, token: str | None = None):
        self.host, self.port = split_listen(listen)
        self.token = token
        self._runner = web.AppRunner(make_app(d, obs, token), access_log=None, shutdown_timeout=1.0)
        self.url = ""

    async def start(self) -> str:
        """Listen; the page's URL (with ``?token=`` when a token is needed)."""
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        host, port = self._runner.addresses[0][:2]
        self.port = port
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{port}/" + (f"?token={self.token}" if self.token else "")
        return self.url

    async def close(self) -> None:
        await self._runner.cleanup()

    async def __aenter__(self) -> WebServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def serve_web(
    d: Daemon,
    obs: Observer,
    listen: str,
    token: str | None = None,
    on_url: Callable[[str], None] | None = None,
) -> None:
    """Serve until cancelled; the URL is logged (and given to ``on_url``) once listening. A port
    that cannot be opened is an error line and an alarm; the daemon flies on without its page."""
    srv = WebServer(d, obs, listen, token)
    try:
        await srv.start()
    except OSError as e:
        await srv.close()
        log.error("web.listen %s: cannot listen: %s", listen, e.strerror or e)
        d._alarm(f"web page not served: web.listen {listen}: {e.strerror or e}", "other")
        return
    try:
        log.info("operator's page: %s", srv.url)
        if on_url is not None:
            on_url(srv.url)
        await asyncio.Event().wait()
    finally:
        await srv.close()
