"""The operator's web page and JSON API against the daemon on the simulated fleet (real UDP and
real HTTP on loopback), and in a real browser: the system Chromium driven by selenium."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import aiohttp
import pytest
from aio import LoopStalls, free_tcp_port, run, until
from test_service import daemon_and_sim, fap_specs, service_cfg

from fgwp_mav.service.config import ConfigError, load_config
from fgwp_mav.service.observe import Observer, window_loss
from fgwp_mav.service.web import WebServer, is_loopback

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
INSTALL_HINT = "needs Debian's Chromium: sudo apt-get install -y chromium chromium-driver"


@contextlib.asynccontextmanager
async def served(n_faps: int = 3, token: str | None = None, speed: float = 4.0, **over: Any):
    specs = fap_specs(n_faps, seed=3)
    cfg = service_cfg([s.system_id for s in specs[1:]], planner={"period_s": 0.5}, **over)
    async with daemon_and_sim(specs, cfg, speed=speed) as (d, sim):
        obs = Observer(d, period_s=0.5)
        sampler = asyncio.create_task(obs.run())
        try:
            async with WebServer(d, obs, "127.0.0.1:0", token) as srv:
                yield d, sim, srv
        finally:
            sampler.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sampler


def base(srv: WebServer) -> str:
    return f"http://127.0.0.1:{srv.port}"


def test_window_loss_is_over_the_window_not_the_lifetime():
    # 50 lost early, none in the last 10 s: the window shows 0, the lifetime would show ~5 %
    samples = [(0.0, 0, 0), (5.0, 500, 50), (20.0, 2000, 50), (25.0, 2500, 50)]
    assert window_loss(samples, 30.0, 3000, 50) == 0.0
    assert window_loss(samples[:2], 12.0, 1000, 60) == pytest.approx(
        10 / 510
    )  # base: the sample at 5 s
    assert window_loss([], 1.0, 10, 0) is None
    assert window_loss([(0.0, 10, 0)], 0.5, 10, 0) is None  # nothing in the window


def test_status_api_decisions_since_read_only_and_token():
    async def main():
        async with served(3, token="s3cret-token") as (d, sim, srv):
            assert await until(lambda: d.state.dispatches >= 1, 20.0)
            auth = {"Authorization": "Bearer s3cret-token"}
            async with aiohttp.ClientSession() as http:
                for h, q in (
                    ({}, ""),
                    ({"Authorization": "Bearer wrong"}, ""),
                    ({}, "?token=nope"),
                ):
                    async with http.get(base(srv) + "/api/status" + q, headers=h) as r:
                        assert r.status == 401, (h, q)
                async with http.get(base(srv) + "/api/status?token=s3cret-token") as r:
                    assert r.status == 200
                async with http.get(base(srv) + "/api/status", headers=auth) as r:
                    assert r.status == 200
                    st = await r.json()
                roles = {v["system_id"]: v["role"] for v in st["vehicles"]}
                assert roles == {1: "fgw", 2: "fap", 3: "fap", 4: "fap"}
                assert st["plan"]["status"] and st["plan"]["tx_power_dbm"] is not None
                fap = next(v for v in st["vehicles"] if v["system_id"] == 2)
                assert (
                    fap["margin_db"] is not None
                    and fap["mcs"] is not None
                    and fap["position_geo"]["lat"] > 41
                )
                assert fap["tx_power_confirmed_dbm"] == sim.tx_powers_dbm()[2]
                async with http.get(base(srv) + "/api/decisions", headers=auth) as r:
                    ds = (await r.json())["decisions"]
                assert ds and all(
                    "reason" in e and "action" in e and "snapshot" not in e for e in ds
                )
                async with http.get(
                    base(srv) + f"/api/decisions?since={ds[-1]['t']}", headers=auth
                ) as r:
                    assert all(e["t"] > ds[-1]["t"] for e in (await r.json())["decisions"])
                async with http.get(
                    base(srv) + "/api/decisions?since=yesterday", headers=auth
                ) as r:
                    assert r.status == 400 and "since" in (await r.json())["error"]
                # by number, in the order written (a dispatch's entry comes after the plans made
                # meanwhile, with its own plan's older t): exactly the ones after seq N
                seqs = [e["seq"] for e in ds]
                n = seqs[len(seqs) // 2]
                async with http.get(base(srv) + f"/api/decisions?after_seq={n}", headers=auth) as r:
                    later = [e["seq"] for e in (await r.json())["decisions"]]
                assert later and later == sorted(later) and later[0] == n + 1, (n, later)
                for bad in ("-1", "two", "1.5"):
                    async with http.get(
                        base(srv) + f"/api/decisions?after_seq={bad}", headers=auth
                    ) as r:
                        assert r.status == 400 and "after_seq" in (await r.json())["error"], bad
                for method in ("POST", "PUT", "DELETE", "PATCH"):
                    for path in ("/api/status", "/api/decisions", "/"):
                        async with http.request(method, base(srv) + path, headers=auth) as r:
                            assert r.status == 405, (method, path)
                # the live stream: every status within 1 s, a new decision at once
                decided: dict[int, float] = {}
                d.decisions.listeners.append(
                    lambda e: decided.setdefault(e["seq"], time.monotonic())
                )
                delays, gaps, last_at = [], [], None
                async with http.get(base(srv) + "/api/events", headers=auth) as r:
                    assert r.headers["Content-Type"].startswith("text/event-stream")
                    t_end = time.monotonic() + 4.0
                    while time.monotonic() < t_end:
                        line = await asyncio.wait_for(r.content.readline(), 2.0)
                        if not line.startswith(b"data: "):
                            continue
                        now = time.monotonic()
                        gaps.append(now - last_at if last_at else 0.0)
                        last_at = now
                        doc = json.loads(line.decode().removeprefix("data: "))
                        assert doc["vehicles"]
                        seq = (doc["last_decision"] or {}).get("seq")
                        if seq in decided:
                            delays.append(now - decided.pop(seq))
                assert delays, "no decision seen on the stream"
                assert max(gaps) < 1.0 and max(delays) < 1.0, (max(gaps), max(delays))
                print(
                    f"SSE: {len(gaps)} events in 4 s, largest gap {max(gaps) * 1e3:.0f} ms, "
                    f"decision to event {min(delays) * 1e3:.1f} .. {max(delays) * 1e3:.1f} ms"
                )

    run(main(), 60)


def test_web_config_needs_a_token_off_loopback_and_a_private_token_file(tmp_path):
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    tok = tmp_path / "web.token"
    tok.write_text("abc\n")
    key = tmp_path / "fleet.key"
    key.write_text("00" * 32)
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[web]\nlisten = "0.0.0.0:8080"\n')
    with pytest.raises(ConfigError, match="web.*token_file"):
        load_config(cfg, environ={})
    cfg.write_text('[web]\nlisten = "0.0.0.0:8080"\ntoken_file = "web.token"\n')
    tok.chmod(0o644)
    with pytest.raises(ConfigError, match="world-readable") as e:
        load_config(cfg, environ={})
    assert "\n" not in str(e.value) and "web.token_file" in str(e.value)
    tok.chmod(0o600)
    assert load_config(cfg, environ={}).web.token_file == str(tok)
    tok.write_text(" \n")
    with pytest.raises(ConfigError, match="token_file.*empty"):
        load_config(cfg, environ={})
    cfg.write_text('[mavlink]\nsigning_key_file = "fleet.key"\n')
    key.chmod(0o644)
    with pytest.raises(ConfigError, match="mavlink.signing_key_file.*world-readable"):
        load_config(cfg, environ={})
    key.chmod(0o640)
    assert load_config(cfg, environ={}).mavlink.signing_key_file == str(key)


# --- in a real browser ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip(f"no {CHROMIUM} / {CHROMEDRIVER}: {INSTALL_HINT}")
    os.environ["SE_OFFLINE"] = "1"  # Selenium Manager must never download a browser or a driver
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for a in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=1400,1250",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium')}",
    ):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the console, for _page_report
    drv = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def _enu(drv, css: str) -> tuple[float, ...] | None:
    """The ``data-enu`` of the element ``css`` (None: none there), read in one script: the page
    redraws its SVG on every event, and an element found in one WebDriver call and read in the
    next may be gone by then (stale) on a loaded machine, which would read as "no marker"."""
    raw = drv.execute_script(
        "const e = document.querySelector(arguments[0]);"
        "return e ? e.getAttribute('data-enu') : null;",
        css,
    )
    return tuple(float(x) for x in raw.split(",")) if raw else None


def _text(drv, css: str) -> str:
    """The text of every element ``css``, joined by `` | ``, read in one script (see :func:`_enu`:
    the alarms and the decisions are redrawn on every event)."""
    return drv.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0]), e => e.innerText).join(' | ');",
        css,
    )


def _page_report(drv, d, sim, stalls: LoopStalls | None = None) -> str:
    """What a failed browser check needs: the sim's truth of the FGW, the daemon's last decisions
    and alarms, the page's connection state and the last status it rendered, its console."""
    fgw = sim.fgw
    lines = [
        f"sim truth: FGW at {tuple(round(float(x), 2) for x in fgw.position_enu)}, mode "
        f"{fgw.mode}, offboard-loss failsafes {fgw.offboard_lost}, late sim steps "
        f"{sim.stats.late_steps}"
    ]
    st = d.state
    seen = d.snapshot().get(d.cfg.fleet.gateway_id) if d.fleet is not None else None
    lines.append(
        f"daemon's telemetry: FGW at {seen.position_enu_m if seen is not None else None}, mode "
        f"{seen.mode if seen is not None else None}, offboard "
        f"{d.dispatcher.port.fgw_offboard() if d.dispatcher is not None else None}"
    )
    lines.append(
        f"daemon: plans={st.plans} dispatches={st.dispatches} errors={st.errors} "
        f"last_reason={st.last_reason!r} fgw_target="
        f"{st.last_plan.fgw_target_enu_m if st.last_plan is not None else None}"
    )
    ring = list(d.decisions.ring)
    acted = [e for e in ring[:-6] if not str(e.get("action", "")).startswith("unchanged")]
    for e in acted[:6] + ring[-6:]:  # the first that acted, and the last ones
        lines.append(
            "  decision "
            + json.dumps(
                {
                    k: e.get(k)
                    for k in ("seq", "t", "reason", "action", "status", "why", "mode", "arrived")
                    + ("sent_ms", "elapsed_ms", "detail", "fgw_target_enu_m", "tx_power_dbm")
                    if k in e
                },
                default=str,
            )
        )
    lines += [f"  alarm {a}" for a in st.alarms[-6:]]
    if stalls is not None:
        lines.append(stalls.summary())
    safety = d.safety
    lines.append(
        f"override latch: {safety.latch.reason or '-'} (pilot mode {safety.latch.pilot_mode})"
        if safety.latched
        else "override latch: open"
    )
    try:
        page = drv.execute_script(
            "return {updated: document.body.dataset.updated || null,"
            " now: Date.now() / 1000,"
            " conn: (document.getElementById('conn') || {}).textContent,"
            " fgw: (document.getElementById('top-fgw') || {getAttribute: () => null})"
            ".getAttribute('data-enu')};"
        )
        lines.append(f"page: {page}")
        lines += [f"  console {e['level']} {e['message'][:300]}" for e in drv.get_log("browser")]
    except Exception as e:  # the browser itself failed: say so, the rest is still worth reading
        lines.append(f"page: unreadable ({type(e).__name__}: {e})")
    return "\n".join(lines)


async def poll(pred, timeout_s: float) -> bool:
    """Until ``pred()`` (a selenium read: blocking, so off the event loop) is true, at most
    ``timeout_s``; its last value."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while asyncio.get_running_loop().time() < deadline:
        if await asyncio.to_thread(pred):
            return True
        await asyncio.sleep(0.1)
    return await asyncio.to_thread(pred)


@pytest.mark.browser
def test_page_in_chromium_shows_the_fleet_moves_the_fgw_and_raises_alarms(browser, tmp_path):
    from sim.faults import FaultEvent

    drv = browser

    async def main():
        stalls = LoopStalls()
        watch = asyncio.create_task(stalls.run())
        try:
            await flown(stalls)
        finally:
            watch.cancel()
            print(stalls.summary())

    async def flown(stalls: LoopStalls):
        specs = fap_specs(4, seed=3)
        # FAP 2's own algorithm moves it across the venue when the test says so (below), once the
        # page shows the FGW at its first target: however long the page took to load, the FGW
        # then moves while the page is watched (at a fixed time it might have moved before)
        specs[1].moves = [(1e9, (6.5, 6.5, 22.0))]
        events = [FaultEvent(30.0, 5, "crash", 0.0)]  # FAP 5 lost for good
        # 25 Hz real = 6.25 Hz at the sim's speed 4: PX4 takes OFFBOARD only after setpoints at
        # > 2 Hz *simulated* (at least 3 in its last second). The default 10 Hz is 2.5 Hz there:
        # 2 or 3 in a second by the phase of the request against the stream, and the planner's
        # 0.5 s grid and the stream's 0.1 s one keep that phase for the whole run: a run whose
        # phase was wrong had every offboard request refused, and the FGW never left its start
        # (the CI failure; 3 runs in 14 here, whatever the load)
        cfg = service_cfg(
            [2, 3, 4, 5], fleet={"heartbeat_timeout_s": 1.0, "setpoint_rate_hz": 25.0}
        )
        async with daemon_and_sim(specs, cfg, speed=4.0, events=events) as (d, sim):
            obs = Observer(d, period_s=0.5)
            sampler = asyncio.create_task(obs.run())

            def report() -> str:
                return _page_report(drv, d, sim, stalls)

            async with WebServer(d, obs, "127.0.0.1:0", token="browser-token") as srv:
                await asyncio.to_thread(drv.get, base(srv) + "/?token=wrong")
                assert "unauthorized" in await asyncio.to_thread(lambda: drv.page_source)
                await asyncio.to_thread(drv.get, srv.url)
                ids = [
                    "#top-fap-2",
                    "#top-fap-3",
                    "#top-fap-4",
                    "#top-fap-5",
                    "#top-fgw",
                    "#side-fgw",
                ]
                assert await poll(lambda: all(_enu(drv, i) for i in ids), 30.0), (
                    drv.page_source[:2000] + "\n" + report()
                )

                def truth_xy() -> tuple[float, float]:
                    return float(sim.fgw.position_enu[0]), float(sim.fgw.position_enu[1])

                def shows_truth(tol_m: float) -> bool:  # the marker where the sim has the FGW
                    e = _enu(drv, "#top-fgw")
                    return e is not None and math.dist(e[:2], truth_xy()) < tol_m

                # to its first target: the sim's FGW there, and the marker with it
                start_xy = tuple(specs[0].start_enu_m[:2])
                assert await poll(
                    lambda: (
                        (tgt := d.dispatcher.target_enu) is not None
                        and math.dist(tgt[:2], start_xy) > 1.0
                        and math.dist(truth_xy(), tgt[:2]) < 0.2
                        and shows_truth(0.5)
                    ),
                    40.0,
                ), f"first target: marker {_enu(drv, '#top-fgw')}\n{report()}"
                before = _enu(drv, "#top-fgw")
                # ... and again when the FAP's move re-plans it: the marker follows
                sim.by_id[2].spec.moves[0] = (0.0, sim.by_id[2].spec.moves[0][1])  # due now
                assert await poll(
                    lambda: (
                        (e := _enu(drv, "#top-fgw")) is not None
                        and math.dist(e[:2], before[:2]) > 1.0
                        and shows_truth(2.0)
                    ),
                    40.0,
                ), f"marker {before} -> {_enu(drv, '#top-fgw')}\n{report()}"
                # the lost FAP: an alarm at the top, 'lost' in its row (not its last mode)
                assert await poll(
                    lambda: "FAP (system 5) lost" in _text(drv, "#alarms .alarm.fap_lost"), 40.0
                )
                assert await poll(lambda: "lost" in _text(drv, "#row-5"), 10.0)
                # the operator override (the real latch is i11a's; here raised as the daemon would)
                d._alarm(
                    "FGW (system 1): the pilot switched to POSCTL; the service holds off",
                    kind="operator_override",
                    system_id=1,
                    active=True,
                )
                assert await poll(
                    lambda: (
                        "pilot switched" in _text(drv, "#alarms .alarm.operator_override.active")
                    ),
                    10.0,
                )
                assert await poll(lambda: _text(drv, "#decisions tbody tr") != "", 10.0)
                assert await poll(lambda: "dBm" in _text(drv, "#plan-line"), 5.0)
                shot = Path(os.environ.get("FGWP_SCREENSHOT_DIR", tmp_path)) / "web.png"
                shot.parent.mkdir(parents=True, exist_ok=True)
                assert await asyncio.to_thread(drv.save_screenshot, str(shot))
                assert shot.stat().st_size > 10_000
            sampler.cancel()

    run(main(), 150)


class StallingObserver(Observer):
    """An Observer whose change never comes while ``stalled``: every /api/events stream then sends
    its first status and stays open without another (a stalled stream, as a hung handler or a
    buffering proxy would leave it). Counts the streams that stalled."""

    stalled = True
    streams_stalled = 0

    async def wait_change(self, timeout_s: float) -> bool:
        if self.stalled:
            self.streams_stalled += 1
            await asyncio.Event().wait()  # until the server closes the stream
        return await super().wait_change(timeout_s)


def _page_state(drv) -> dict[str, Any]:
    return drv.execute_script(
        "const b = document.body.dataset, c = document.getElementById('conn');"
        "return {updated: b.updated || null, stale: b.stale || null,"
        " reconnects: b.reconnects || null, conn: c.textContent, cls: c.className};"
    )


@pytest.mark.browser
def test_page_says_stale_and_reconnects_when_the_event_stream_stalls(browser):
    drv = browser

    async def main():
        specs = fap_specs(2, seed=3)
        async with daemon_and_sim(specs, service_cfg([2, 3])) as (d, sim):
            obs = StallingObserver(d, period_s=0.5)
            sampler = asyncio.create_task(obs.run())
            try:
                async with WebServer(d, obs, "127.0.0.1:0") as srv:
                    await asyncio.to_thread(drv.get, srv.url)
                    state: dict[str, Any] = {}

                    def page(pred) -> bool:
                        state.update(_page_state(drv))
                        return pred(state)

                    # the first status of the stream is drawn, then nothing more comes
                    assert await poll(lambda: page(lambda p: p["updated"] is not None), 30.0), state
                    first = state["updated"]
                    assert state["conn"] == "live" and state["stale"] is None, state
                    # every text the connection badge shows from now on (the "stale" one lasts
                    # only until the new stream's first event: too short to be polled for)
                    await asyncio.to_thread(
                        drv.execute_script,
                        "const c = document.getElementById('conn'); window.connSeen = [];"
                        "new MutationObserver(() => window.connSeen.push(c.textContent))"
                        ".observe(c, {childList: true, characterData: true, subtree: true});",
                    )
                    # no event for STALE_AFTER_S (5 s): the page says so, opens a new stream and
                    # draws its first status
                    assert await poll(
                        lambda: page(
                            lambda p: (
                                p["reconnects"] is not None
                                and p["updated"] != first
                                and p["stale"] is None
                            )
                        ),
                        30.0,
                    ), (state, first)
                    seen = await asyncio.to_thread(drv.execute_script, "return window.connSeen;")
                    stale = [t for t in seen if t.startswith("stale: no update for")]
                    assert stale and int(stale[0].split()[4]) >= 5, seen
                    assert "live" in seen[seen.index(stale[0]) :], seen  # the new stream's status
                    assert obs.streams_stalled >= 2, (obs.streams_stalled, state)
                    # the stream flows again (the next new stream): live, and over more than
                    # STALE_AFTER_S of the daemon's statuses, not stale again, no new stream
                    obs.stalled = False
                    per_stream: dict[Any, set[str]] = {}

                    def flowing(p: dict[str, Any]) -> bool:  # a stalled stream draws one status
                        if p["stale"] is not None:
                            return False
                        per_stream.setdefault(p["reconnects"], set()).add(p["updated"])
                        return len(per_stream[p["reconnects"]]) >= 3

                    assert await poll(lambda: page(flowing), 30.0), (state, per_stream)
                    n = obs.streams_stalled
                    reconnects, flowing_t = state["reconnects"], float(state["updated"])
                    await asyncio.to_thread(drv.execute_script, "window.connSeen = [];")
                    calm: list[dict[str, Any]] = []

                    def calm_for_7_s(p: dict[str, Any]) -> bool:
                        calm.append(dict(p))
                        return float(p["updated"]) - flowing_t > 7.0

                    assert await poll(lambda: page(calm_for_7_s), 30.0), state
                    assert all(
                        p["conn"] == "live" and p["stale"] is None and p["reconnects"] == reconnects
                        for p in calm
                    ), calm
                    assert obs.streams_stalled == n, (obs.streams_stalled, n)
                    seen = await asyncio.to_thread(drv.execute_script, "return window.connSeen;")
                    assert seen and set(seen) == {"live"}, seen
            finally:
                sampler.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sampler

    run(main(), 120)


@pytest.mark.browser
def test_page_says_when_a_dispatch_was_refused_offboard_and_nothing_flew(browser, monkeypatch):
    from fgwp_mav.service import safety
    from fleet.offboard import ModeResult, ModeStatus

    drv = browser

    async def refused(self) -> ModeResult:  # the vehicle refuses every switch to offboard
        return ModeResult(
            ModeStatus.REJECTED, 1, "offboard", 0.0, detail="DO_SET_MODE temporarily_rejected"
        )

    monkeypatch.setattr(safety.SafePort, "start_offboard", refused)

    async def main():
        specs = fap_specs(2, seed=3)
        cfg = service_cfg([2, 3])
        async with daemon_and_sim(specs, cfg, speed=4.0) as (d, sim):
            obs = Observer(d, period_s=0.5)
            sampler = asyncio.create_task(obs.run())
            try:
                async with WebServer(d, obs, "127.0.0.1:0") as srv:
                    await asyncio.to_thread(drv.get, srv.url)
                    assert await until(
                        lambda: any(e.get("mode") == "rejected" for e in d.decisions.ring), 30.0
                    ), list(d.decisions.ring)[-3:]
                    assert sim.fgw.mode != "OFFBOARD"
                    # the refused dispatch's row says that nothing flew (not just what was planned)
                    refused = "offboard rejected: the FGW was not flown"
                    assert await poll(
                        lambda: refused in _text(drv, "#decisions tbody tr.refused"), 20.0
                    ), (
                        await asyncio.to_thread(_text, drv, "#decisions tbody tr.refused"),
                        await asyncio.to_thread(_text, drv, "#decisions tbody tr"),
                    )
                    # a row of a plan within the hysteresis is no refusal
                    plain = await asyncio.to_thread(_text, drv, "#decisions tbody tr:not(.refused)")
                    assert "not flown" not in plain, plain
            finally:
                sampler.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sampler

    run(main(), 90)


def test_metrics_keep_their_names_and_values_and_add_loss_margins_alarms():
    from prometheus_client.parser import text_string_to_metric_families

    from fgwp_mav.service.metrics import METRIC_NAMES, serve_metrics

    async def main():
        async with served(3) as (d, sim, srv):
            assert await until(lambda: d.state.dispatches >= 1, 20.0)
            d._alarm("FGW (system 1): the pilot switched to POSCTL", "operator_override", 1, True)
            port = free_tcp_port()
            obs = Observer(d, period_s=0.2)
            obs.sample()
            assert await until(lambda: d.fleet.vehicle_link_stats(2).packets > 0, 5.0)
            await asyncio.sleep(0.3)
            task = asyncio.create_task(serve_metrics(d, "127.0.0.1", port, obs))
            try:
                async with aiohttp.ClientSession() as http:
                    text = ""

                    async def scrape() -> bool:
                        nonlocal text
                        with contextlib.suppress(aiohttp.ClientError):
                            async with http.get(f"http://127.0.0.1:{port}/metrics") as r:
                                text = await r.text()
                                return r.status == 200
                        return False

                    for _ in range(50):
                        if await scrape():
                            break
                        await asyncio.sleep(0.1)
                    async with http.post(f"http://127.0.0.1:{port}/metrics") as r:
                        assert r.status == 405
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            samples = {
                (s.name, tuple(sorted(s.labels.items()))): s.value
                for fam in text_string_to_metric_families(text)
                for s in fam.samples
            }
            names = {n for n, _ in samples}
            # nothing dropped on a clean link, no invalid value or FAP left out in a good fleet;
            # no tlog recorder configured; no audit finding on a good FGW
            not_here = {
                "fgwp_link_dropped_total",
                "fgwp_input_invalid_total",
                "fgwp_fap_excluded",
                "fgwp_failsafe_finding",
            } | {n for n in METRIC_NAMES if n.startswith("fgwp_tlog_")}
            for name in set(METRIC_NAMES) - not_here:
                assert name in names, (name, sorted(names))
            assert samples[("fgwp_vehicle_loss_ratio_10s", (("system", "2"),))] == 0.0
            assert names <= set(METRIC_NAMES), names - set(METRIC_NAMES)  # the list is complete
            assert samples[("fgwp_plans_total", ())] >= 1
            assert samples[("fgwp_dispatch_power_dbm", ())] == d.state.last_plan.tx_power_dbm
            assert samples[("fgwp_vehicle_alive", (("system", "2"),))] == 1
            assert (
                samples[("fgwp_vehicle_tx_power_dbm", (("system", "3"),))] == sim.tx_powers_dbm()[3]
            )
            assert samples[("fgwp_alarms_active", (("kind", "operator_override"),))] == 1
            assert samples[("fgwp_alarms_total", (("kind", "operator_override"),))] == 1

    run(main(), 60)


def test_web_port_in_use_is_an_error_line_and_an_alarm_not_a_crash(caplog):
    import socket

    from fgwp_mav.service.web import serve_web

    async def main():
        async with served(3) as (d, sim, srv):
            with socket.socket() as busy:
                busy.bind(("127.0.0.1", 0))
                busy.listen()
                port = busy.getsockname()[1]
                await asyncio.wait_for(
                    serve_web(d, Observer(d), f"127.0.0.1:{port}"), 10.0
                )  # returns
            assert any("web page not served" in a for a in d.state.alarms)

    run(main(), 60)
    assert any("cannot listen" in r.getMessage() for r in caplog.records)


def test_demo_prints_the_page_url_and_serves_it_while_it_runs(tmp_path):
    import re
    import subprocess
    import sys
    import time
    import urllib.request

    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fgwp_mav.cli",
            "demo",
            "--duration-s",
            "4",  # the page is read in the first seconds (the vehicles are heard within one)
            "--speed",
            "3",
            "--out",
            str(tmp_path),
            "--web",
            "127.0.0.1:0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        line = ""
        for line in p.stdout:  # the URL comes first, before the summary
            if "operator's page" in line:
                break
        m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        assert m, line
        deadline = time.monotonic() + 8.0
        vehicles = []
        while time.monotonic() < deadline and len(vehicles) < 6:
            with urllib.request.urlopen(m.group(1) + "api/status", timeout=5) as r:
                vehicles = json.loads(r.read())["vehicles"]
        assert len(vehicles) == 6, vehicles
        with urllib.request.urlopen(m.group(1), timeout=5) as r:
            assert b"fgwp-mav" in r.read()
        out, err = p.communicate(timeout=60)
        assert p.returncode in (0, 2), err[-2000:]
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


def test_grafana_dashboard_uses_only_exported_metrics():
    import re

    from fgwp_mav.service.metrics import METRIC_NAMES

    dash = json.loads((ROOT / "configs" / "grafana-fgwp-mav.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    used = {m for e in exprs for m in re.findall(r"\bfgwp_[a-z0-9_]+", e)}
    assert used and used <= set(METRIC_NAMES), used - set(METRIC_NAMES)
    titles = " ".join(p["title"].lower() for p in dash["panels"])
    for what in ("power", "margin", "plan time", "loss", "alarms"):
        assert what in titles, what


def test_metric_lines_of_other_modules_are_carried_over():
    from prometheus_client import CollectorRegistry, generate_latest
    from prometheus_client.registry import Collector

    from fgwp_mav.service.metrics import families_from_text

    lines = [
        "# TYPE fgwp_tlog_records_total counter",
        "fgwp_tlog_records_total 42",
        "# TYPE fgwp_tlog_dropped_total counter",
        'fgwp_tlog_dropped_total{reason="low_disk"} 3',
        "# TYPE fgwp_tlog_recording gauge",
        "fgwp_tlog_recording 1",
    ]

    class Lines(Collector):
        def collect(self):
            yield from families_from_text(lines)

    reg = CollectorRegistry()
    reg.register(Lines())
    text = generate_latest(reg).decode()
    for line in lines[1::2]:
        assert line in text, text
