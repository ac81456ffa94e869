"""The dry run (``[dispatch] dry_run = true``, ``daemon --dry-run``, ``dispatch --dry-run``):
against the simulated fleet over real UDP on loopback, what the vehicles themselves received
(each sim vehicle counts every message it hears, ``endpoint.received``) holds no
SET_POSITION_TARGET_*, PARAM_SET, COMMAND_LONG / COMMAND_INT or mission upload; the FGW did not
move, no WIFI_TXPWR changed, and the decision log, ``/api/status`` and ``dispatch --json`` say
what it would do.

Two layers are checked apart: the fleet link's read-only send path (every command the fleet API
can send is refused there and counted), and the service, which does not even try (the link's
refused counter stays 0 through a whole dry run)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import sys
import textwrap

import aiohttp
import numpy as np
import pytest
from aio import free_udp_port, run, until
from helpers import ORIGIN, ROOT
from pymavlink.dialects.v20 import common as mavlink2
from test_service import fap_specs
from test_web import base, served

from fgwp_mav.service.config import ConfigError, ServiceConfig, load_config, with_dry_run
from fgwp_mav.service.decision_log import read_decisions
from fgwp_mav.service.preflight import venue_fence_items
from fleet import Fleet, FleetConfig, LinkConfig
from fleet import codec as mavcodec
from fleet.frames import EnuPoint, enu_to_geodetic
from fleet.link import READ_ONLY_MSG_IDS, read_only_refuses
from fleet.modes import Flavour, set_mode_params
from fleet.transport import parse_link_url
from sim.fleet import SimFleet
from sim.vehicle import VehicleSpec

# what a vehicle must never receive in a dry run: every message that changes it
COMMANDS = (
    "SET_POSITION_TARGET_GLOBAL_INT",
    "SET_POSITION_TARGET_LOCAL_NED",
    "PARAM_SET",
    "COMMAND_LONG",
    "COMMAND_INT",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_CLEAR_ALL",
    "SET_MODE",
)


def commands_received(sim: SimFleet) -> dict[int, dict[str, int]]:
    """Per vehicle, every message of :data:`COMMANDS` it received (empty: none)."""
    out = {}
    for v in sim.vehicles:
        got = {t: n for t, n in v.endpoint.received.items() if t in COMMANDS}
        if got:
            out[v.sysid] = got
    return out


def test_the_read_only_classifier_lets_reads_and_heartbeats_through_and_nothing_else():
    codec = mavcodec.new_codec(255, 190)

    def frame(msg) -> bytes:
        return bytes(mavcodec.pack(msg, codec))

    allowed = [
        codec.heartbeat_encode(6, 8, 0, 0, 4),
        codec.param_request_read_encode(1, 191, b"WIFI_TXPWR", -1),
        codec.param_request_list_encode(1, 1),
        codec.mission_request_list_encode(1, 1, mavlink2.MAV_MISSION_TYPE_FENCE),
        codec.mission_request_int_encode(1, 1, 0, mavlink2.MAV_MISSION_TYPE_FENCE),
        codec.mission_ack_encode(1, 1, 0, mavlink2.MAV_MISSION_TYPE_FENCE),
        codec.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 33, 0, 0, 0, 0, 0, 0),
    ]
    for m in allowed:
        assert read_only_refuses(frame(m)) is None, m.get_type()
    refused = {
        "PARAM_SET": codec.param_set_encode(1, 191, b"WIFI_TXPWR", 5.0, 9),
        "COMMAND_LONG MAV_CMD_DO_SET_MODE": codec.command_long_encode(
            1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0
        ),
        "COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM": codec.command_long_encode(
            1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0
        ),  # disarm: every parameter 0, trimmed from the frame
        "COMMAND_INT MAV_CMD_DO_REPOSITION": codec.command_int_encode(
            1, 1, 6, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, 411687000, -86790000, 110
        ),
        "SET_POSITION_TARGET_GLOBAL_INT": codec.set_position_target_global_int_encode(
            0, 1, 1, 6, 0, 1, 2, 3.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        "MISSION_COUNT": codec.mission_count_encode(1, 1, 4, mavlink2.MAV_MISSION_TYPE_FENCE),
        "MISSION_CLEAR_ALL": codec.mission_clear_all_encode(1, 1, 1),
        "SET_MODE": codec.set_mode_encode(1, 1, 6),
    }
    for why, m in refused.items():
        assert read_only_refuses(frame(m)) == why
    assert mavlink2.MAVLINK_MSG_ID_PARAM_SET not in READ_ONLY_MSG_IDS
    # MAVLink 1 framing is read as well (the id at its own offset): a PARAM_SET (id 23)
    assert read_only_refuses(b"\xfe\x05\x00\xff\xbe\x17" + bytes(7)) == "PARAM_SET"
    assert read_only_refuses(b"\xfe\x09\x00\xff\xbe\x00" + bytes(11)) is None  # HEARTBEAT


@contextlib.asynccontextmanager
async def read_only_fleet():
    cfg = FleetConfig(
        link=LinkConfig(listen=parse_link_url("udpin://127.0.0.1:0"), read_only=True),
        origin=ORIGIN,
        param_timeout_s=0.2,
        param_retries=0,
        command_timeout_s=0.2,
        command_retries=0,
        mode_timeout_s=0.5,
    )
    specs = [
        VehicleSpec(system_id=1, role="fgw", start_enu_m=(0.0, 0.0, 10.0)),
        VehicleSpec(system_id=2, role="fap", start_enu_m=(3.0, -2.0, 8.0)),
    ]
    async with Fleet.open(cfg) as fleet:
        sim = SimFleet(specs, gcs=[fleet.link.local_address], origin=ORIGIN, speed=2.0)
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            assert not await fleet.wait_for_vehicles({1, 2}, 10.0, need_position=True)
            yield fleet, sim
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()


def test_the_read_only_link_refuses_every_command_at_its_send_path_and_still_reads():
    """The seam: the fleet API asked for every kind of command; none reaches a vehicle, each is
    counted by name, and the reads (a parameter, the fence) are answered as usual."""

    async def main():
        async with read_only_fleet() as (fleet, sim):
            powers, fgw_at = sim.tx_powers_dbm(), sim.fgw.position_enu.copy()
            mode = sim.fgw.mode
            got = await fleet.params.get(2, 191, "WIFI_TXPWR")
            assert got.ok and got.value == pytest.approx(powers[2])
            res = await fleet.params.set(2, 191, "WIFI_TXPWR", powers[2] - 4.0)
            assert not res.ok
            await fleet.params.set_many([(1, 191), (2, 191)], "WIFI_TXPWR", powers[2] - 4.0)
            fleet.offboard.set_target(1, enu_to_geodetic(EnuPoint(4.0, 4.0, 15.0), ORIGIN))
            assert (await fleet.offboard.start(1)).ok is False
            await fleet.commands.command_long(
                1, 1, mavlink2.MAV_CMD_DO_SET_MODE, set_mode_params(Flavour.PX4, "hold")
            )
            await fleet.commands.command_int(
                1,
                1,
                mavlink2.MAV_CMD_DO_REPOSITION,
                [-1.0, 1.0, 0.0, float("nan")],
                x=411687000,
                y=-86790000,
                z=115.0,
                frame=mavlink2.MAV_FRAME_GLOBAL_INT,
            )
            cfg = ServiceConfig()
            up = await fleet.mission.upload(1, 1, venue_fence_items(cfg), timeout_s=0.3, retries=0)
            assert not up.ok
            fleet.offboard.stop(1)
            down = await fleet.mission.download(1, 1)  # a read: answered
            assert down.ok, down
            # a read answered after every refused frame: anything sent before it has arrived
            assert (await fleet.params.get(1, 191, "WIFI_TXPWR")).ok
            assert commands_received(sim) == {}
            assert sim.by_id[2].endpoint.received["PARAM_REQUEST_READ"] >= 1
            assert sim.fgw.endpoint.received["MISSION_REQUEST_LIST"] >= 1
            assert sim.tx_powers_dbm() == powers
            assert np.allclose(sim.fgw.position_enu, fgw_at, atol=0.05) and sim.fgw.mode == mode
            refused = fleet.link.refused
            for name in (
                "PARAM_SET",
                "SET_POSITION_TARGET_GLOBAL_INT",
                "COMMAND_LONG MAV_CMD_DO_SET_MODE",
                "COMMAND_INT MAV_CMD_DO_REPOSITION",
                "MISSION_COUNT",
            ):
                assert refused[name] >= 1, (name, refused)
            assert fleet.link.counters["read_only_refused"] == sum(refused.values())

    run(main(), 60)


def _decisions(path) -> list[dict]:
    return list(read_decisions(path)) if path.exists() else []


def test_daemon_dry_run_plans_reads_and_shows_but_sends_no_command(tmp_path):
    """The daemon with ``dry_run`` (and ``fence = "upload"``, which a dry run only checks) against
    the sim: plans are logged and served as "dry run: would fly ...", the FGW stays, no power
    changes, no vehicle received a command, and the service never even tried one."""
    log = tmp_path / "decisions.jsonl"

    async def main():
        async with served(
            3,
            dispatch={"dry_run": True},
            safety={"fence": "upload"},
            log={"decision_log": str(log)},
        ) as (d, sim, srv):
            powers, fgw_at = sim.tx_powers_dbm(), sim.fgw.position_enu.copy()
            mode = sim.fgw.mode
            assert await until(lambda: bool(d.state.would), 20.0), d.state
            # a few plans more (the hysteresis of the dry run: what it would have sent)
            plans = d.state.plans
            assert await until(lambda: d.state.plans >= plans + 3, 20.0)
            async with aiohttp.ClientSession() as s:
                async with s.get(base(srv) + "/api/status") as r:
                    st = await r.json()
            assert d.preflight is not None and d.preflight.prepared.is_set()
            assert d.preflight.fence is not None and d.preflight.fence.mode == "check"
            # what the vehicles received: reads and heartbeats only
            assert commands_received(sim) == {}
            assert sim.fgw.endpoint.received["MISSION_REQUEST_LIST"] >= 1  # the fence download
            assert sim.tx_powers_dbm() == powers
            assert np.allclose(sim.fgw.position_enu, fgw_at, atol=0.05) and sim.fgw.mode == mode
            assert d.fleet is not None and d.fleet.link.counters["read_only_refused"] == 0
            assert d.dispatcher is not None and d.dispatcher.target_enu is None
            # the pilot takes the FGW and flies it away: the power follows the FGW's position,
            # which a dry run only says (set_power sends nothing, waits for no echo)
            fgw_pilot = sim.fgw.pilot_take_over("POSCTL", (6.0, 6.0, 24.0))
            assert fgw_pilot == 0 and await until(lambda: d.safety.latched, 10.0)
            assert await until(
                lambda: any(
                    str(e.get("action", "")).startswith("operator override: power")
                    for e in d.decisions.ring
                ),
                20.0,
            ), [e.get("action") for e in d.decisions.ring]
            assert commands_received(sim) == {}
            assert sim.tx_powers_dbm() == powers
            assert d.fleet.link.counters["read_only_refused"] == 0
        assert commands_received(sim) == {}  # no hold at shutdown either
        assert d.fleet.link.counters["read_only_refused"] == 0
        follow = [
            e for e in d.decisions.ring if str(e.get("action", "")).startswith("operator override")
        ]
        return st, follow

    st, follow = run(main(), 90)
    assert {v for e in follow for v in e["confirmed"].values()} == {"dry_run"}
    p = st["plan"]
    assert st["dry_run"]["would"].startswith("dry run: would fly FGW 1 to (")
    assert f"set WIFI_TXPWR to {p['tx_power_dbm']:g} dBm on" in st["dry_run"]["would"]
    assert st["dry_run"]["refused_frames"] == 0
    dispatched = [e for e in _decisions(log) if "dry_run_would" in e]
    assert dispatched and all(e.get("dry_run") is True for e in _decisions(log))
    w = dispatched[-1]["dry_run_would"]
    assert w["text"].startswith("dry run: would fly FGW 1 to (")
    assert w["fgw_targets_enu_m"]["1"] == pytest.approx(dispatched[-1]["fgw_target_enu_m"])
    assert w["tx_power_dbm"] == dispatched[-1]["tx_power_dbm"]
    assert dispatched[-1]["confirmed"] == {}  # nothing was sent, nothing waited for
    assert any(e["action"] == "unchanged (hysteresis)" for e in _decisions(log))


def _service_toml(tmp_path, port: int) -> str:
    p = tmp_path / "service.toml"
    p.write_text(
        textwrap.dedent(f"""
        [mavlink]
        listen = "udpin:127.0.0.1:{port}"
        [fleet]
        gateway = 1
        access_points = [2, 3, 4]
        [log]
        decision_log = "{tmp_path / "decisions.jsonl"}"
    """)
    )
    return str(p)


def test_dispatch_dry_run_prints_the_plan_as_json_and_sends_no_command(tmp_path):
    """``fgwp-mav dispatch --dry-run --json`` as a real process against the sim: exit 0, the plan
    with ``"dry_run": true`` and what it would do; the vehicles received no command."""
    port = free_udp_port()
    config = _service_toml(tmp_path, port)

    async def main():
        sim = SimFleet(fap_specs(3, seed=5), gcs=[("127.0.0.1", port)], origin=ORIGIN, speed=2.0)
        await sim.start()
        task = asyncio.create_task(sim.run())
        try:
            powers, fgw_at = sim.tx_powers_dbm(), sim.fgw.position_enu.copy()
            proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "fgwp_mav.cli",
                "dispatch",
                "--config",
                config,
                "--dry-run",
                "--json",
                "--timeout",
                "15",
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                cwd=ROOT,
            )
            out, err = await proc.communicate()
            assert commands_received(sim) == {}
            assert sim.tx_powers_dbm() == powers
            assert np.allclose(sim.fgw.position_enu, fgw_at, atol=0.05)
            return proc.returncode, out.decode(), err.decode()
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sim.close()

    code, out, err = run(main(), 90)
    doc = json.loads(out)
    assert code == doc["exit_code"] == (0 if doc["status"] == "optimal" else 2), err
    assert doc["dry_run"] is True
    assert doc["reason"].startswith("dry run: would fly FGW 1 to (")
    assert doc["dry_run_would"]["text"] == doc["reason"].split("; plan ")[0]
    assert doc["dry_run_would"]["fgw_targets_enu_m"]["1"] == pytest.approx(doc["fgw_target_enu_m"])
    assert doc["fgw"]["hand_over"] == "none (dry run)"
    assert doc["confirmed"] == {} and doc["mode"] is None
    assert math.isclose(doc["dry_run_would"]["tx_power_dbm"], doc["tx_power_dbm"])


def test_dry_run_refuses_the_mavsdk_backend_in_one_line(tmp_path):
    from fleet.optional import mavsdk_installed

    if not mavsdk_installed():
        pytest.skip("needs the [mavsdk] extra")
    with pytest.raises(Exception, match=r'dispatch.dry_run: not with fleet.fgw_backend = "mavsdk"'):
        ServiceConfig.model_validate(
            {"dispatch": {"dry_run": True}, "fleet": {"fgw_backend": "mavsdk"}}
        )
    p = tmp_path / "s.toml"
    p.write_text('[fleet]\nfgw_backend = "mavsdk"\n')
    cfg = load_config(p, environ={})
    with pytest.raises(ConfigError, match="mavsdk"):
        with_dry_run(cfg)
    assert with_dry_run(load_config(None, environ={})).dispatch.dry_run


def test_daemon_dry_run_with_two_fgws_names_both_and_sends_no_command():
    """Two FGWs (PX4 and ArduPilot): the would-line names both targets and the common power; no
    vehicle received a command, neither FGW moved, no power changed, nothing was even tried."""
    from test_multi_dispatch import mixed_fleet
    from test_multi_fgw import cfg_for

    from fgwp_mav.service.harness import daemon_against_sim

    cfg = cfg_for([2, 3, 4, 5], dispatch={"dry_run": True})

    async def main():
        def make_sim(gcs):
            return SimFleet(mixed_fleet(), gcs=[gcs], origin=ORIGIN, speed=2.0)

        async with daemon_against_sim(cfg, make_sim) as (d, sim, _task):
            powers = sim.tx_powers_dbm()
            at = {s: sim.by_id[s].position_enu.copy() for s in (1, 8)}
            assert await until(lambda: bool(d.state.would), 20.0), d.state
            plans = d.state.plans
            assert await until(lambda: d.state.plans >= plans + 3, 20.0)
            would = d.state.would
            assert commands_received(sim) == {}
            assert sim.tx_powers_dbm() == powers
            for s in (1, 8):
                assert np.allclose(sim.by_id[s].position_enu, at[s], atol=0.05)
            assert d.fleet is not None and d.fleet.link.counters["read_only_refused"] == 0
            last = [e for e in d.decisions.ring if "dry_run_would" in e][-1]
        assert commands_received(sim) == {}
        return would, last

    would, last = run(main(), 90)
    assert would.startswith("dry run: would fly FGW 1 to (") and ", FGW 8 to (" in would
    assert set(last["dry_run_would"]["fgw_targets_enu_m"]) == {"1", "8"}
    assert last["dry_run"] is True and last["confirmed"] == {}
