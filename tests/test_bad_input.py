"""Bad input never crashes the service and never loses data: the real daemon against the simulated
fleet (an FGW and two FAPs) over real UDP on loopback, and hostile frames from a second socket
framed by pymavlink with a valid CRC (tests/injector.py). Each class of bad input must leave the
daemon running and planning (a later good report is still used), give a log line naming the
message and field, the system and the address it came from, and move a Prometheus counter.

One daemon serves the whole module (it runs on its own event loop in a thread); every test injects
its own FAP (its own system id), so that one test's vehicle cannot stand in another's way."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from aio import until
from helpers import ORIGIN, prom
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from injector import TX_COMPONENT, InjectedFap
from pymavlink.dialects.v20 import common as mavlink2
from test_service import fap_specs, real_time_offboard_loss, service_cfg

from fgwp_mav.service.harness import daemon_against_sim
from fgwp_mav.service.metrics import metrics_text
from fgwp_mav.service.observe import Observer
from fgwp_mav.service.web import WebServer
from fleet.registry import Registry
from sim.fleet import SimFleet

INJECTED = list(range(9, 17))  # FAP system ids the tests inject (the sim flies 1, 2 and 3)
UNKNOWN_SYSTEM = 77  # in no list of the configuration
GOOD_ENU_M = (3.0, 3.0, 10.0)
SPEED = 2.0


class LiveDaemon:
    """The daemon, the sim and the operator's page on an event loop in a background thread."""

    def __init__(self) -> None:
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.thread = threading.Thread(target=self._thread, name="live-daemon", daemon=True)

    def _thread(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # the test sees it through ready
            self.error = e
            self.ready.set()

    async def _main(self) -> None:
        cfg = service_cfg([2, 3, *INJECTED], planner={"period_s": 0.3})
        self.cfg = cfg

        def make_sim(gcs: tuple[str, int]) -> SimFleet:
            sim = SimFleet(fap_specs(2), gcs=[gcs], origin=ORIGIN, speed=SPEED)
            real_time_offboard_loss(sim, SPEED)
            return sim

        async with daemon_against_sim(cfg, make_sim) as (d, sim, task):
            self.d, self.sim, self.task = d, sim, task
            self.obs = Observer(d, period_s=0.5)
            obs_task = asyncio.create_task(self.obs.run())
            async with WebServer(d, self.obs, "127.0.0.1:0") as srv:
                self.web_url = srv.url
                self.loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
                self.ready.set()
                await self._stop.wait()
            obs_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await obs_task

    def call(self, fn: Callable[[], Awaitable[Any]], timeout_s: float = 60.0) -> Any:
        """Run the coroutine ``fn()`` on the daemon's loop; its result."""
        assert self.loop is not None
        return asyncio.run_coroutine_threadsafe(fn(), self.loop).result(timeout_s)  # type: ignore[arg-type]

    def close(self) -> None:
        if self.loop is not None and self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(30)

    # --- what every test asserts ---
    def metrics(self) -> dict[str, float]:
        """The Prometheus exposition, scraped on the daemon's loop (it reads the state there)."""

        async def scrape() -> str:
            return metrics_text(self.d, self.obs)

        return prom(self.call(scrape))

    def assert_running(self) -> None:
        """The daemon task is alive, its planner loop (a beat every 0.1 s) beat within the last
        5 s (a loaded machine), and nothing heard over the air raised in a handler or a
        listener."""
        d = self.d
        assert not self.task.done(), self.task
        assert d.state.planner_beat_s is not None and time.monotonic() - d.state.planner_beat_s < 5
        assert d.fleet is not None
        assert d.fleet.link.counters["handler_error"] == 0
        assert d.fleet.registry.counters["listener_error"] == 0
        assert d.state.errors == 0


@pytest.fixture(scope="module")
def live():
    ld = LiveDaemon()
    ld.thread.start()
    assert ld.ready.wait(30), "the daemon did not start"
    if ld.error is not None:
        raise ld.error
    yield ld
    ld.close()


def planned(ld: LiveDaemon, sid: int) -> Any:
    """FAP ``sid`` in the daemon's last plan (None: not planned)."""
    p = ld.d.state.last_plan
    return next((f for f in p.faps if f.system_id == sid), None) if p else None


async def fap_up(ld: LiveDaemon, sid: int, demand_mbps: float = 30.0) -> InjectedFap:
    """An injected FAP ``sid``, planned with ``demand_mbps``."""
    assert ld.d.fleet is not None
    fap = await InjectedFap.open(sid, ld.d.fleet.link.local_address)
    fap.start(ORIGIN, GOOD_ENU_M, demand_mbps)
    assert await until(lambda: (f := planned(ld, sid)) and f.demand_mbps == demand_mbps, 10.0), (
        ld.d.state.last_plan
    )
    return fap


async def settled(ld: LiveDaemon, n_sent: int, before: int) -> None:
    """Wait until the link has taken ``n_sent`` more datagrams than ``before`` (in or dropped)."""
    assert ld.d.fleet is not None
    c = ld.d.fleet.link.counters
    assert await until(lambda: c["datagrams"] + c["flood"] >= before + n_sent, 5.0)


def datagrams(ld: LiveDaemon) -> int:
    assert ld.d.fleet is not None
    c = ld.d.fleet.link.counters
    return c["datagrams"] + c["flood"]


def logged(caplog: pytest.LogCaptureFixture, *parts: str) -> list[str]:
    """The log lines holding every one of ``parts``."""
    return [r.getMessage() for r in caplog.records if all(p in r.getMessage() for p in parts)]


def invalid(metrics: dict[str, float], message: str, field: str) -> float:
    return metrics.get(f'fgwp_input_invalid_total{{field="{field}",message="{message}"}}', 0.0)


# --- one class of bad input per test -------------------------------------------------------------


def test_position_beyond_the_earth_is_dropped_named_counted_and_a_good_one_used(live, caplog):
    sid = INJECTED[0]
    caplog.set_level(logging.WARNING)
    before = live.metrics()

    async def body():
        fap = await fap_up(live, sid)
        n0 = datagrams(live)
        hostile = [  # lat = lon = alt = INT32_MAX, and lat/lon sane with alt or home insane
            (0x7FFFFFFF, 0x7FFFFFFF, 0x7FFFFFFF, 0),
            (411687000, -86790000, -0x80000000, 0),
            (411687000, -86790000, 110_000, 0x7FFFFFFF),
        ]
        for lat, lon, alt, rel in hostile:
            fap.send(
                mavlink2.MAVLink_global_position_int_message(0, lat, lon, alt, rel, 0, 0, 0, 0)
            )
        await settled(live, len(hostile), n0)
        v = live.d.fleet.registry.systems[sid]
        assert v.home_amsl_m is not None and abs(v.home_amsl_m - ORIGIN.alt_amsl_m) < 1.0
        fap.enu_m = (-4.0, 2.0, 14.0)  # a good report afterwards: used
        ok = await until(
            lambda: (f := planned(live, sid)) and math.dist(f.position_enu_m, fap.enu_m) < 0.5,
            10.0,
        )
        assert ok, planned(live, sid)
        live.assert_running()
        return fap.address

    addr = live.call(body)
    where = f"{addr[0]}:{addr[1]}"
    assert logged(caplog, "GLOBAL_POSITION_INT.lat", f"system {sid}", where, "out of [-90, 90]")
    assert logged(caplog, "GLOBAL_POSITION_INT.alt", f"system {sid}", where)
    assert logged(caplog, "GLOBAL_POSITION_INT.relative_alt", f"system {sid}", where, "home")
    after = live.metrics()
    for fld in ("lat", "alt", "relative_alt"):
        assert (
            invalid(after, "GLOBAL_POSITION_INT", fld)
            >= invalid(before, "GLOBAL_POSITION_INT", fld) + 1
        ), fld


def test_nan_negative_and_huge_demands_are_dropped_named_counted_and_a_good_one_used(live, caplog):
    sid = INJECTED[1]
    caplog.set_level(logging.WARNING)
    before = invalid(live.metrics(), "NAMED_VALUE_FLOAT", "value")

    async def body():
        fap = await fap_up(live, sid, 30.0)
        fap.demand_mbps = None  # only the hostile ones for now
        n0 = datagrams(live)
        for bad in (math.nan, -1.0, math.inf, -math.inf):  # 1e300 is inf as a float32
            fap.demand(bad)
        fap.demand(3.0e38)  # finite, and far above the channel's capacity
        await settled(live, 5, n0)
        assert planned(live, sid).demand_mbps == 30.0  # the last good one stands
        fap.demand_mbps = 41.0
        assert await until(lambda: (f := planned(live, sid)) and f.demand_mbps == 41.0, 10.0)
        live.assert_running()
        return fap.address

    addr = live.call(body)
    lines = logged(caplog, "NAMED_VALUE_FLOAT.value", f"system {sid}", f"{addr[0]}:{addr[1]}")
    assert lines and "DEM_MBPS = nan" in lines[0], lines  # one line: the rest rate-limited
    assert invalid(live.metrics(), "NAMED_VALUE_FLOAT", "value") == before + 5


def test_a_nan_tx_power_from_a_vehicle_is_no_power_and_the_uav_is_still_raised(live, caplog):
    """Safety: a NaN taken as the power a UAV holds compares as neither below nor above any power,
    so the raise phase would skip it for good. It must stay unknown until a real value comes."""
    sid = INJECTED[2]
    caplog.set_level(logging.WARNING)
    before = invalid(live.metrics(), "PARAM_VALUE", "param_value")

    async def body():
        d = live.d
        assert d.fleet is not None
        fap = await InjectedFap.open(sid, d.fleet.link.local_address)
        fap.param_value = math.nan  # every PARAM_SET and read answered with NaN
        fap.start(ORIGIN, GOOD_ENU_M, 30.0)
        # NaN is no answer: the service keeps asking (taken as the power it would stop for good)
        assert await until(lambda: fap.param_requests >= 3, 15.0), (
            f"{fap.param_requests} request(s), then silence: the UAV's power is taken as "
            f"{d.dispatcher.power_dbm.get(sid)!r}"
        )
        assert await until(lambda: d.fleet.params.counters["invalid_value"] >= 3, 5.0)
        held = d.dispatcher.power_dbm.get(sid)
        assert held is None or math.isfinite(held), held
        fap.param_value = None  # the vehicle answers with what it holds from now on
        ok = await until(
            lambda: (
                (p := d.state.last_plan) is not None
                and planned(live, sid) is not None
                and d.dispatcher.power_dbm.get(sid) == p.tx_power_dbm == fap.power_dbm
            ),
            20.0,
        )
        assert ok, (d.dispatcher.power_dbm, fap.power_dbm, d.state.last_plan)
        live.assert_running()
        return fap.address

    addr = live.call(body)
    assert logged(
        caplog,
        "PARAM_VALUE.param_value",
        f"system {sid} component {TX_COMPONENT}",
        f"{addr[0]}:{addr[1]}",
        "nan",
    )
    assert invalid(live.metrics(), "PARAM_VALUE", "param_value") >= before + 3


def test_an_unknown_system_and_a_fap_claiming_the_fgw_id_are_dropped_named_and_counted(
    live, caplog
):
    sid = INJECTED[3]
    caplog.set_level(logging.WARNING)
    before = live.metrics()

    async def body():
        d = live.d
        fap = await fap_up(live, sid)
        stranger = await InjectedFap.open(UNKNOWN_SYSTEM, d.fleet.link.local_address)
        impostor = await InjectedFap.open(1, d.fleet.link.local_address)  # the FGW's id
        fgw_before = d.fleet.registry.systems[1].position.value.geo
        n0 = datagrams(live)
        for who in (stranger, impostor):
            who.heartbeat()
            who.position(ORIGIN, (500.0, 500.0, 300.0))  # far away: must not move the FGW
        await settled(live, 4, n0)
        fgw = d.fleet.registry.systems[1].position.value.geo
        assert abs(fgw.lat_deg - fgw_before.lat_deg) < 1e-4, (fgw, fgw_before)
        assert UNKNOWN_SYSTEM not in d.fleet.registry.systems
        fap.demand_mbps = 44.0
        assert await until(lambda: (f := planned(live, sid)) and f.demand_mbps == 44.0, 10.0)
        live.assert_running()
        addrs = stranger.address, impostor.address
        stranger.close()
        impostor.close()
        return addrs

    (sa, ia) = live.call(body)
    assert logged(caplog, f"system {UNKNOWN_SYSTEM}", f"{sa[0]}:{sa[1]}", "not in the fleet")
    assert logged(caplog, "system 1 component 1", f"{ia!r}", "quarantined")
    after = live.metrics()
    for reason, n in (("unknown_system", 2), ("address_conflict", 2)):
        key = f'fgwp_link_dropped_total{{reason="{reason}"}}'
        assert after.get(key, 0) >= before.get(key, 0) + n, reason


def test_a_fap_reported_far_from_the_venue_is_left_out_said_and_shown_then_planned_again(
    live, caplog
):
    """A position that is a position (it passes the registry) but 5 km above the venue: the
    planner's gate leaves the FAP out; that must be a log line naming the FAP and why, and a
    metric, not only a field of the decision log."""
    sid = INJECTED[7]
    caplog.set_level(logging.INFO)
    gauge = f'fgwp_fap_excluded{{reason="implausible position",system="{sid}"}}'

    async def body():
        fap = await fap_up(live, sid)
        fap.enu_m = (0.0, 0.0, 5000.0)
        assert await until(
            lambda: "implausible position" in live.d.state.last_plan.excluded.get(sid, ""), 10.0
        )
        seen = prom(metrics_text(live.d, live.obs)).get(gauge)
        fap.enu_m = GOOD_ENU_M
        assert await until(lambda: planned(live, sid) is not None, 10.0)
        live.assert_running()
        return seen

    assert live.call(body) == 1.0
    assert gauge not in live.metrics()
    assert logged(
        caplog, f"FAP {sid} left out of the plan: implausible position", "m from the venue"
    )
    assert logged(caplog, f"FAP {sid} planned again (was: implausible position)")


def test_enum_values_out_of_range_are_not_believed_named_and_counted(live, caplog):
    sid = INJECTED[4]
    caplog.set_level(logging.WARNING)
    before = live.metrics()

    async def body():
        d = live.d
        fap = await fap_up(live, sid)
        fap.send(mavlink2.MAVLink_gps_raw_int_message(0, 3, 1, 1, 1, 1, 1, 1, 1, 12))
        n0 = datagrams(live)
        fap.send(mavlink2.MAVLink_extended_sys_state_message(0, 250))  # no MAV_LANDED_STATE
        fap.send(mavlink2.MAVLink_gps_raw_int_message(0, 250, 1, 1, 1, 1, 1, 1, 1, 12))
        fap.send(mavlink2.MAVLink_statustext_message(250, b"severity 250", 0, 0))
        fap.send(mavlink2.MAVLink_command_ack_message(0xFFFF, 250, 0, 0, 255, 190))
        fap.send(  # autopilot, type, mode and state out of their enums
            mavlink2.MAVLink_heartbeat_message(250, 250, 255, 0xFFFFFFFF, 250, 3)
        )
        await settled(live, 5, n0)
        v = d.fleet.registry.systems[sid]
        assert v.gps_fix == 3 and v.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
        fap.demand_mbps = 43.0
        assert await until(lambda: (f := planned(live, sid)) and f.demand_mbps == 43.0, 10.0)
        live.assert_running()
        return fap.address

    addr = live.call(body)
    where = f"{addr[0]}:{addr[1]}"
    assert logged(caplog, "EXTENDED_SYS_STATE.landed_state", f"system {sid}", where, "250")
    assert logged(caplog, "GPS_RAW_INT.fix_type", f"system {sid}", where, "250")
    assert logged(caplog, f"system {sid}", "heartbeat claims autopilot 250")  # an alarm
    after = live.metrics()
    for msg, fld in (
        ("EXTENDED_SYS_STATE", "landed_state"),
        ("GPS_RAW_INT", "fix_type"),
        ("STATUSTEXT", "severity"),
    ):
        assert invalid(after, msg, fld) >= invalid(before, msg, fld) + 1, (msg, fld)


def test_a_statustext_not_utf8_with_control_characters_is_one_escaped_line(live, caplog):
    sid = INJECTED[5]
    caplog.set_level(logging.INFO)
    before = invalid(live.metrics(), "STATUSTEXT", "text")

    async def body():
        fap = await fap_up(live, sid)
        n0 = datagrams(live)
        text = b"\xff\xfe bad \x1b[2J\nCRITICAL forged line"
        fap.send(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_CRITICAL, text, 0, 0))
        await settled(live, 1, n0)
        live.assert_running()
        return fap.address

    addr = live.call(body)
    lines = logged(caplog, f"system {sid}", f"{addr[0]}:{addr[1]}", "STATUSTEXT", "bad")
    assert len(lines) == 1, lines
    assert "\n" not in lines[0] and "\x1b" not in lines[0], lines
    assert "\\x1b[2J\\nCRITICAL forged line" in lines[0], lines
    assert invalid(live.metrics(), "STATUSTEXT", "text") == before + 1


def test_truncated_oversized_and_hostile_http_requests_are_refused_and_counted(live, caplog):
    caplog.set_level(logging.WARNING)
    before = live.metrics().get('fgwp_web_rejected_total{reason="bad_request"}', 0.0)
    base = live.web_url.rstrip("/")
    host, port = base.removeprefix("http://").split(":")

    def status_of(req: urllib.request.Request | str) -> int:
        try:
            with urllib.request.urlopen(req, timeout=5) as r:
                return r.status
        except urllib.error.HTTPError as e:
            return e.code

    for q in ("nan", "inf", "-inf", "1e999", "yesterday"):
        assert status_of(f"{base}/api/decisions?since={q}") == 400, q
    huge = urllib.request.Request(f"{base}/api/status", data=b"x" * (4 << 20), method="POST")
    assert status_of(huge) in (405, 413)
    with socket.create_connection((host, int(port)), timeout=5) as s:  # cut mid-header
        s.sendall(b"GET /api/status HTTP/1.1\r\nHost: x\r\nContent-Le")
    with socket.create_connection((host, int(port)), timeout=5) as s:  # a body cut short
        s.sendall(b"POST /api/status HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\nabc")
    with socket.create_connection((host, int(port)), timeout=5) as s:  # not HTTP at all
        s.sendall(bytes(range(256)) * 4)
        with contextlib.suppress(OSError):
            s.recv(1024)
    assert status_of(f"{base}/api/status") == 200  # and it still serves
    live.call(lambda: asyncio.sleep(0))
    live.assert_running()
    lines = logged(caplog, "GET /api/decisions from 127.0.0.1", "since='nan'", "finite")
    assert lines, [r.getMessage() for r in caplog.records]
    after = live.metrics().get('fgwp_web_rejected_total{reason="bad_request"}', 0.0)
    assert after == before + 5


# --- random field values in valid-CRC frames of every message the service reads -------------------

# the registry's own list (a message it starts reading is fuzzed too), then the protocols' replies
READ_MESSAGES = (
    *Registry.MESSAGE_TYPES,
    "PARAM_VALUE",
    "COMMAND_ACK",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
)
_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
NEAR_LAT_E7 = st.integers(round(ORIGIN.lat_deg * 1e7) - 2000, round(ORIGIN.lat_deg * 1e7) + 2000)
NEAR_LON_E7 = st.integers(round(ORIGIN.lon_deg * 1e7) - 2000, round(ORIGIN.lon_deg * 1e7) + 2000)


def _field(msg_cls: Any, name: str, ftype: str) -> st.SearchStrategy:
    n = msg_cls.array_lengths[msg_cls.ordered_fieldnames.index(name)]
    if ftype == "char":
        if name in ("name", "param_id"):  # the names the service acts on, or any bytes
            return st.one_of(st.sampled_from([b"DEM_MBPS", b"WIFI_TXPWR"]), st.binary(max_size=n))
        return st.binary(max_size=n)
    if ftype in ("float", "double"):
        one: st.SearchStrategy = st.floats(width=32 if ftype == "float" else 64)
    elif name in ("lat", "lat_int"):
        one = st.one_of(NEAR_LAT_E7, st.integers(*_INT_RANGES[ftype]))
    elif name in ("lon", "lon_int"):
        one = st.one_of(NEAR_LON_E7, st.integers(*_INT_RANGES[ftype]))
    else:
        one = st.integers(*_INT_RANGES[ftype])
    return st.lists(one, min_size=n, max_size=n) if n else one


def _message(type_name: str) -> st.SearchStrategy:
    cls = mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{type_name}")]
    fields = [_field(cls, n, t) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return st.tuples(*fields).map(lambda args: cls(*args))


FRAMES = st.lists(
    st.tuples(
        st.sampled_from(["fap", "fap", "fap", "stranger", "impostor"]),
        st.sampled_from([1, TX_COMPONENT]),
        st.one_of([_message(t) for t in READ_MESSAGES]),
    ),
    min_size=1,
    max_size=40,
)
FUZZED_FAP = INJECTED[6]


@pytest.fixture(scope="module")
def senders(live):
    async def open_all():
        addr = live.d.fleet.link.local_address
        fap = await fap_up(live, FUZZED_FAP)
        return {
            "fap": fap,
            "stranger": await InjectedFap.open(UNKNOWN_SYSTEM + 1, addr),
            "impostor": await InjectedFap.open(1, addr),
        }

    out = live.call(open_all)
    yield out
    for s in out.values():
        live.loop.call_soon_threadsafe(s.close)


def _counted(ld: LiveDaemon) -> float:
    m = ld.metrics()
    return sum(
        v
        for k, v in m.items()
        if k.startswith(
            ("fgwp_input_invalid_total", "fgwp_link_dropped_total", "fgwp_alarms_total")
        )
    )


@settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(frames=FRAMES)
def test_random_field_values_in_valid_frames_never_crash_and_are_counted(live, senders, frames):
    async def body():
        n0 = datagrams(live)
        for who, comp, msg in frames:
            senders[who].send(msg, comp)
        await settled(live, len(frames), n0)
        live.assert_running()

    live.call(body)


def test_after_the_random_frames_the_daemon_plans_with_a_good_report_and_counted_them(
    live, senders
):
    """After the hypothesis test (file order); run alone, it sends a batch of its own first."""
    fap = senders["fap"]
    counted0 = _counted(live)

    async def body():
        n0 = datagrams(live)
        m, big = mavlink2, 0x7FFFFFFF
        for bad in (
            m.MAVLink_global_position_int_message(0, big, big, big, big, 0, 0, 0, 0),
            m.MAVLink_named_value_float_message(0, b"DEM_MBPS", math.nan),
            m.MAVLink_extended_sys_state_message(0, 250),
            m.MAVLink_gps_raw_int_message(0, 250, 1, 1, 1, 1, 1, 1, 1, 12),
        ):
            fap.send(bad)
        await settled(live, 4, n0)
        fap.enu_m, fap.demand_mbps = (2.0, -3.0, 11.0), 47.0
        ok = await until(
            lambda: (
                (f := planned(live, FUZZED_FAP)) is not None
                and f.demand_mbps == 47.0
                and math.dist(f.position_enu_m, fap.enu_m) < 0.5
            ),
            15.0,
        )
        assert ok, (planned(live, FUZZED_FAP), live.d.state.last_plan.excluded)
        live.assert_running()

    live.call(body)
    assert _counted(live) >= counted0 + 4


FGW_FRAMES = st.lists(
    st.tuples(st.sampled_from([1, TX_COMPONENT]), st.one_of([_message(t) for t in READ_MESSAGES])),
    min_size=1,
    max_size=20,
)


@settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(frames=FGW_FRAMES)
def test_random_field_values_from_the_fgws_own_address_never_crash(live, frames):
    """The FGW's frames reach what only the FGW's do (the operator-override latch, the offboard
    mode confirmation, the preflight): random values sent from the sim's FGW socket itself (the
    last test of the daemon: a latched override or an identity conflict are what it may leave)."""

    async def body():
        n0 = datagrams(live)
        for comp, msg in frames:
            live.sim.fgw.endpoint.emit(comp, msg)
        await settled(live, len(frames), n0)
        live.assert_running()

    live.call(body)


def test_after_the_fgws_random_frames_its_good_telemetry_is_used_again(live):
    """After the hypothesis test above (file order): the sim's own telemetry of the FGW, still
    flowing, is what the registry holds again."""

    async def body():
        reg, fgw = live.d.fleet.registry, live.sim.fgw

        def near_truth() -> bool:
            v = reg.systems.get(1)
            return (
                v is not None
                and v.position is not None
                and math.dist(v.position.value.enu.as_tuple(), tuple(fgw.position_enu)) < 1.0
            )

        assert await until(near_truth, 10.0)
        assert await until(lambda: (v := reg.systems[1]).alive and v.home_amsl_m is not None, 10.0)
        live.assert_running()

    live.call(body)


# --- tlogs for `fgwp-mav replay` -----------------------------------------------------------------


def _flight_tlog(path: Any, demands: dict[float, float]) -> int:
    """A tlog of an FGW (1) and a FAP (2) hovering for 3 s, the FAP's demand ``demands[t]`` (else
    30 Mbit/s) every 0.2 s; the number of records."""
    from fleet.tlog import encode_records

    items = []
    for k in range(16):
        t_s = 1_800_000_000.0 + 0.2 * k
        for sid, enu in ((1, (0.0, 0.0, 12.0)), (2, GOOD_ENU_M)):
            fap = InjectedFap(sid, ("127.0.0.1", 0))
            out: list[bytes] = []
            fap.send = lambda msg, component=1, f=fap, o=out: o.append(  # type: ignore[method-assign]
                bytes(msg.pack(f.autopilot if component == 1 else f.wifi))
            )
            fap.heartbeat()
            fap.position(ORIGIN, enu)
            if sid == 2:
                fap.demand(demands.get(round(0.2 * k, 1), 30.0))
            items += [(t_s, b) for b in out]
    blob, n, _ = encode_records(items)
    path.write_bytes(blob)
    return n


def test_a_tlog_cut_mid_frame_replays_every_whole_record_and_says_where_it_was_cut(
    tmp_path, capsys, caplog
):
    import json

    from fgwp_mav.cli import main

    whole = tmp_path / "whole.tlog"
    n = _flight_tlog(whole, {})
    blob = whole.read_bytes()
    caplog.set_level(logging.WARNING)
    for cut_at, name in ((len(blob) - 7, "mid-frame"), (len(blob) - 33, "mid-timestamp")):
        cut = tmp_path / f"{name}.tlog"
        cut.write_bytes(blob[:cut_at])
        assert main(["replay", str(cut), "--fast", "--json"]) == 0, name
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]
        assert summary["cut_records"] == 1, summary
        assert summary["frames_fed"] == n - 1, (summary, n)  # every whole record is replayed
        assert summary["plans"] >= 1
        lines = logged(caplog, str(cut), "cut short", "at byte")
        assert lines, [r.getMessage() for r in caplog.records]
    assert main(["replay", str(whole), "--fast"]) == 0
    assert "cut short" not in capsys.readouterr().out


def test_replay_drops_the_demands_the_daemon_drops(tmp_path):
    """A demand above the channel's capacity x max_demand_factor is dropped by the daemon's
    registry; the replay of its tlog must drop it too, or it plans what the daemon never did."""
    from fgwp_mav.service.replay import replay

    path = tmp_path / "f.tlog"
    _flight_tlog(path, {1.0: 3.0e38, 1.2: 3.0e38})
    res = replay(service_cfg([2]), [path])
    assert res.plans
    demands = {f.demand_mbps for p in res.plans for f in p.plan.faps}
    assert demands == {30.0}, demands


# --- the configuration and the scenario files ----------------------------------------------------


def test_a_scenario_file_not_utf8_is_one_line_naming_the_file_and_the_byte(tmp_path, capsys):
    from fgwp_mav.cli import main

    path = tmp_path / "s.json"
    data = b'{"venue": {"min": [0, 0, 0], "max": [1, 1, 1]}, "faps": [\xff]}'
    path.write_bytes(data)
    assert main(["solve", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    at = data.index(b"\xff")
    assert f"{path}: not UTF-8 (byte {at}: 0xff)" in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize(
    ("toml", "env", "needle"),
    [
        (b"[planner]\nperiod_s = 1.0 # \xff\n", {}, "{path}: not UTF-8 (byte 27: 0xff)"),
        (
            b"",
            {"FGWP_FLEET__ACCESS_POINTS": "[2, 300]"},
            "environment variable FGWP_FLEET__ACCESS_POINTS: fleet.access_points.1: Input should "
            "be less than or equal to 255",
        ),
        (
            b"",
            {"FGWP_PLANER__PERIOD_S": "0.5", "FGWP_MAV_NO_NUMBA": "1"},
            "environment variable FGWP_PLANER__PERIOD_S: planer: not a section of the "
            "configuration (venue, radio, mavlink, fleet, planner,",
        ),
        (
            b"[mavlink]\nsystem_id = 3\n",
            {},
            "{path}: (top): mavlink.system_id 3 is also a FAP's (fleet.access_points)",
        ),
        (
            b"",
            {"FGWP_MAVLINK__SYSTEM_ID": "1"},
            "{path} with environment variable FGWP_MAVLINK__SYSTEM_ID: (top): mavlink.system_id 1 "
            "is also the FGW's",
        ),
    ],
)
def test_a_bad_configuration_is_one_line_naming_the_key_and_where_it_came_from(
    tmp_path, toml, env, needle
):
    """A system id beyond 255 can never be heard; the service's own id on a UAV makes the link
    drop that UAV's every frame as another ground station's; a misspelt section in a variable
    was ignored (the operator's setting silently lost); a file that is not UTF-8."""
    from fgwp_mav.service.config import ConfigError, load_config

    path = tmp_path / "site.toml"
    path.write_bytes(toml)
    with pytest.raises(ConfigError) as e:
        load_config(path, env)
    assert needle.format(path=path) in str(e.value), str(e.value)


def test_a_decision_log_with_torn_foreign_and_non_utf8_lines_is_read_around_them(tmp_path, caplog):
    """A replay's --decisions file: every readable entry is kept, the rest is one warning naming
    the file, the count and the first line (not UTF-8 was a traceback; a JSON line that is not an
    object, or a delta that is not one, was an AttributeError)."""
    import json

    from fgwp_mav.service.decision_log import read_decisions

    good = {"t": 1.0, "status": "optimal", "faps": [2], "snapshot": {}}
    path = tmp_path / "decisions.jsonl"
    path.write_bytes(
        json.dumps(good).encode()
        + b"\n\xff\xfe not utf-8\n[1, 2]\n3\n"
        + b'{"kind": "delta", "delta": 5}\n'
        + json.dumps({**good, "t": 2.0}).encode()
        + b'\n{"t": 3'
    )
    caplog.set_level(logging.WARNING)
    assert [e["t"] for e in read_decisions(path)] == [1.0, 2.0]
    lines = logged(caplog, str(path), "5 line(s) skipped from line 2")
    assert lines and "torn last line: 1" in lines[0], [r.getMessage() for r in caplog.records]
