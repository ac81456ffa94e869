"""The operator's web page and JSON API against the daemon on the simulated fleet (real UDP and
real HTTP on loopback), and in a real browser: the system Chromium driven by selenium."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from fgwp_mav.service.config import ConfigError, load_config
from fgwp_mav.service.observe import Observer, window_loss
from fgwp_mav.service.web import WebServer, is_loopback
from aio import run, until
from test_service import daemon_and_sim, fap_specs, service_cfg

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
    assert window_loss(samples[:2], 12.0, 1000, 60) == pytest.approx(10 / 510)  # base: the sample at 5 s
    assert window_loss([], 1.0, 10, 0) is None
    assert window_loss([(0.0, 10, 0)], 0.5, 10, 0) is None  # nothing in the window


def test_status_api_decisions_since_read_only_and_token():
    async def main():
        async with served(3, token="s3cret-token") as (d, sim, srv):
            assert await until(lambda: d.state.dispatches >= 1, 20.0)
            auth = {"Authorization": "Bearer s3cret-token"}
            async with aiohttp.ClientSession() as http:
                for h, q in (({}, ""), ({"Authorization": "Bearer wrong"}, ""), ({}, "?token=nope")):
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
                assert fap["margin_db"] is not None and fap["mcs"] is not None and fap["position_geo"]["lat"] > 41
                assert fap["tx_power_confirmed_dbm"] == sim.tx_powers_dbm()[2]
                async with http.get(base(srv) + "/api/decisions", headers=auth) as r:
                    ds = (await r.json())["decisions"]
                assert ds and all("reason" in e and "action" in e and "snapshot" not in e for e in ds)
                async with http.get(base(srv) + f"/api/decisions?since={ds[-1]['t']}", headers=auth) as r:
                    assert all(e["t"] > ds[-1]["t"] for e in (await r.json())["decisions"])
                async with http.get(base(srv) + "/api/decisions?since=yesterday", headers=auth) as r:
                    assert r.status == 400 and "since" in (await r.json())["error"]
                for method in ("POST", "PUT", "DELETE", "PATCH"):
                    for path in ("/api/status", "/api/decisions", "/"):
                        async with http.request(method, base(srv) + path, headers=auth) as r:
                            assert r.status == 405, (method, path)
                # the live stream: a status within 1 s
                async with http.get(base(srv) + "/api/events", headers=auth) as r:
                    assert r.headers["Content-Type"].startswith("text/event-stream")
                    line = await asyncio.wait_for(r.content.readline(), 2.0)
                    assert json.loads(line.decode().removeprefix("data: "))["vehicles"]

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
    cfg.write_text('[mavlink]\nsigning_key_file = "fleet.key"\n')
    key.chmod(0o644)
    with pytest.raises(ConfigError, match="mavlink.signing_key_file.*world-readable"):
        load_config(cfg, environ={})
    key.chmod(0o640)
    assert load_config(cfg, environ={}).mavlink.signing_key_file == str(key)
