"""The safety rules' last lines, one unit at a time: :class:`SafePort` while latched (no mode
command, no planned setpoint; PX4 streams the FGW's own position, ArduPilot's stream stops) and
while an accepted offboard command is unresolved (never a second one); the setpoint rule's
tolerances and every FAP; the refusal's log line; the look-ahead's speed; the daemon's follow power
(the whole look-ahead sphere served, a plan at once every ``FOLLOW_WAKE_M``); PX4's hold; a fresh
hold confirmed only by a heartbeat heard after the command. Each test kills a mutant of
``tests/mutation/safety_mutants.py`` that the rest of the suite let live (see docs/testing.md)."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import numpy as np
import pytest
from aio import run
from pymavlink.dialects.v20 import common as mavlink2
from scripted_vehicle import ScriptedVehicle
from test_service import ORIGIN

from fgwp_mav.service.calm import power_needed_dbm
from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.daemon import Daemon
from fgwp_mav.service.dispatcher import Dispatcher
from fgwp_mav.service.planner import Plan, PlannedFap
from fgwp_mav.service.safety import (
    FOLLOW_MARGIN_M,
    FOLLOW_WAKE_M,
    FgwMotion,
    SafePort,
    Safety,
    follow_lookahead_m,
    setpoint_violation,
)
from fleet import Fleet, FleetConfig, LinkConfig, parse_endpoint
from fleet.codec import new_codec
from fleet.frames import EnuPoint, GeoPoint, enu_to_geodetic
from fleet.modes import Flavour, is_hold, px4_custom_mode
from fleet.offboard import ModeResult, ModeStatus

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
PX4_MODES = {"OFFBOARD": px4_custom_mode(6), "POSCTL": px4_custom_mode(3)}
ARDU_MODES = {"GUIDED": 4, "LOITER": 5}
FAPS = [(-6.0, 0.0, 10.0), (6.0, 0.0, 10.0)]


class InnerPort:
    """The port under the SafePort: records what would have reached the FGW."""

    def __init__(self) -> None:
        self.targets: list[GeoPoint] = []
        self.offboard_commands = 0
        self.hold_commands = 0
        self.powers: dict[int, float] = {}

    async def set_power(self, systems: list[int], power_dbm: float) -> dict:
        self.powers.update({s: power_dbm for s in systems})
        return {}

    async def read_power(self, systems: list[int]) -> dict:
        return {}

    def set_fgw_target(self, target: GeoPoint) -> None:
        self.targets.append(target)

    async def start_offboard(self) -> ModeResult:
        self.offboard_commands += 1
        return ModeResult(ModeStatus.NOT_CONFIRMED, 1, "offboard", 0.0)

    async def hold_fgw(self) -> ModeResult:
        self.hold_commands += 1
        return ModeResult(ModeStatus.CONFIRMED, 1, "hold", 0.0)

    def fgw_offboard(self) -> bool:
        return False

    def fgw_position_enu(self) -> tuple[float, float, float] | None:
        return None

    def fgw_speed_m_s(self) -> float | None:
        return None

    def fgw_alive(self) -> bool:
        return True


class FgwFrames:
    """MAVLink frames from the FGW (system 1), as the link hands them to :class:`Safety`."""

    def __init__(self, autopilot: int) -> None:
        self.tx, self.rx, self.autopilot = new_codec(1, 1), new_codec(255, 190), autopilot

    def _wire(self, msg: Any) -> Any:
        return self.rx.decode(bytearray(msg.pack(self.tx)))

    def heartbeat(self, custom_mode: int) -> Any:
        return self._wire(self.tx.heartbeat_encode(2, self.autopilot, ARMED, custom_mode, 4))

    def position(self, enu: tuple[float, float, float], speed_m_s: float = 0.0) -> Any:
        g = geo(enu)
        return self._wire(
            self.tx.global_position_int_encode(
                0,
                int(round(g.lat_deg * 1e7)),
                int(round(g.lon_deg * 1e7)),
                int(round(g.alt_amsl_m * 1000)),
                10000,
                int(round(speed_m_s * 100)),
                0,
                0,
                0,
            )
        )

    def offboard_ack(self, gcs_system: int) -> Any:
        return self._wire(
            self.tx.command_ack_encode(
                mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, gcs_system, 190
            )
        )


def geo(enu: tuple[float, float, float]) -> GeoPoint:
    return enu_to_geodetic(EnuPoint(*enu), ORIGIN)


def safe_port(flavour: str) -> tuple[SafePort, Safety, InnerPort, FgwFrames, list[int]]:
    cfg = ServiceConfig.model_validate({"dispatch": {"mode_timeout_s": 5.0}})
    s = Safety(cfg)
    inner = InnerPort()
    stops: list[int] = []
    port = SafePort(inner, s, lambda: list(FAPS), lambda: stops.append(1))
    ap = mavlink2.MAV_AUTOPILOT_PX4 if flavour == "px4" else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    return port, s, inner, FgwFrames(ap), stops


def take_over(s: Safety, f: FgwFrames, flavour: str, at_s: float = 2.0) -> None:
    """The FGW under offboard control, then a pilot switches it to their mode."""
    on, pilot = ("OFFBOARD", "POSCTL") if flavour == "px4" else ("GUIDED", "LOITER")
    modes = PX4_MODES if flavour == "px4" else ARDU_MODES
    s.on_message(f.heartbeat(modes[on]), None, at_s - 1.0)
    s.on_message(f.heartbeat(modes[pilot]), None, at_s)
    assert s.latched, s.latch


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_latched_no_mode_command_and_no_planned_setpoint_reaches_the_fgw(flavour):
    async def main():
        port, s, inner, f, _ = safe_port(flavour)
        take_over(s, f, flavour)
        sent = len(inner.targets)
        off, hold = await port.start_offboard(), await port.hold_fgw()
        assert off.status is ModeStatus.REJECTED and hold.status is ModeStatus.REJECTED
        assert "operator override" in off.detail
        assert inner.offboard_commands == 0 and inner.hold_commands == 0
        port.set_fgw_target(geo((0.0, 3.0, 12.0)))  # a valid plan's target: not while latched
        assert len(inner.targets) == sent and s.counters["setpoint_suppressed"] == 1

    run(main(), 10)


def test_latched_px4_streams_the_fgw_own_position_on_every_report():
    port, s, inner, f, stops = safe_port("px4")
    s.on_message(f.position((1.0, 1.0, 12.0)), None, 0.5)
    take_over(s, f, "px4")
    assert [round(g.lat_deg, 7) for g in inner.targets] == [round(geo((1.0, 1.0, 12.0)).lat_deg, 7)]
    for i, here in enumerate([(2.0, 1.0, 12.0), (5.0, -7.0, 24.0)]):  # the pilot flies it
        s.on_message(f.position(here), None, 3.0 + i)
        assert inner.targets[-1].lat_deg == pytest.approx(geo(here).lat_deg, abs=1e-7)
        assert inner.targets[-1].lon_deg == pytest.approx(geo(here).lon_deg, abs=1e-7)
        assert inner.targets[-1].alt_amsl_m == pytest.approx(geo(here).alt_amsl_m, abs=1e-3)
    assert len(inner.targets) == 3 and not stops


def test_latched_ardupilot_gets_no_setpoint_at_all():
    port, s, inner, f, stops = safe_port("ardupilot")
    s.on_message(f.position((1.0, 1.0, 12.0)), None, 0.5)
    take_over(s, f, "ardupilot")
    assert stops == [1]  # the stream is stopped at the override
    s.on_message(f.position((3.0, 1.0, 12.0)), None, 3.0)
    port.set_fgw_target(geo((0.0, 3.0, 12.0)))
    assert inner.targets == []


def test_an_accepted_offboard_command_is_never_followed_by_a_second_one():
    """ArduPilot: GUIDED accepted, no heartbeat shows it; a second start_offboard waits for the
    first to resolve instead of sending again, and a LOITER heartbeat after the grace latches."""

    async def main():
        port, s, inner, f, _ = safe_port("ardupilot")
        s.on_message(f.heartbeat(ARDU_MODES["LOITER"]), None, 0.0)
        first = await port.start_offboard()
        assert inner.offboard_commands == 1 and not first.ok
        s.on_message(f.offboard_ack(s.cfg.mavlink.system_id), None, 1.0)
        assert s.latch.offboard_pending
        second = asyncio.ensure_future(port.start_offboard())
        await asyncio.sleep(0)  # it runs up to its wait
        s.on_message(f.heartbeat(ARDU_MODES["LOITER"]), None, 2.5)  # 1.5 s after the ACK
        res = await asyncio.wait_for(second, 5.0)
        assert s.latched and res.status is ModeStatus.REJECTED, res
        assert inner.offboard_commands == 1  # never a second command

    run(main(), 10)


def test_setpoint_rule_tolerances_are_rounding_only_and_every_fap_counts():
    lo, hi = (-7.5, -7.5, 5.0), (7.5, 7.5, 25.0)
    assert setpoint_violation((7.5, -7.5, 25.0), FAPS, lo, hi, 1.0) is None  # on the box
    for out in [(7.55, 0.0, 10.0), (0.0, -7.55, 10.0), (0.0, 0.0, 4.95), (0.0, 0.0, 25.05)]:
        assert "venue" in setpoint_violation(out, FAPS, lo, hi, 1.0), out  # 5 cm out
    assert setpoint_violation((-6.0, 0.9995, 10.0), FAPS, lo, hi, 1.0) is None  # on the sphere
    assert "separation" in setpoint_violation((-6.0, 0.95, 10.0), FAPS, lo, hi, 1.0)  # 5 cm in
    # the second FAP is as much a FAP as the first
    assert "separation" in setpoint_violation((6.0, 0.5, 10.0), FAPS, lo, hi, 1.0)
    assert "separation" in setpoint_violation((6.0, 0.5, 10.0), FAPS[::-1], lo, hi, 1.0)


def test_a_refused_setpoint_is_logged_with_its_reason(caplog):
    port, s, inner, _, _ = safe_port("px4")
    with caplog.at_level(logging.ERROR, logger="fgwp_mav.safety"):
        port.set_fgw_target(geo((6.0, 0.5, 10.0)))
    assert inner.targets == [] and s.counters["setpoint_refused"] == 1
    refused = [r.getMessage() for r in caplog.records if "setpoint refused" in r.getMessage()]
    assert refused and "separation" in refused[0], caplog.text


def test_the_lookahead_covers_a_period_of_flight_at_the_fgw_speed():
    assert follow_lookahead_m(0.0, 1.0) == FOLLOW_MARGIN_M
    assert follow_lookahead_m(-1.0, 1.0) == FOLLOW_MARGIN_M  # a speed is never negative
    for speed, period in [(2.0, 1.0), (8.0, 0.5), (15.0, 2.0)]:
        assert follow_lookahead_m(speed, period) == pytest.approx(speed * period + FOLLOW_MARGIN_M)


def test_px4_hold_is_auto_loiter_only():
    base = ARMED
    assert is_hold(Flavour.PX4, base, px4_custom_mode(4, 3))  # AUTO.LOITER
    for sub in (2, 4, 5, 6, 9):  # TAKEOFF, MISSION, RTL, LAND, PRECLAND: not the service's hold
        assert not is_hold(Flavour.PX4, base, px4_custom_mode(4, sub)), sub
    assert not is_hold(Flavour.PX4, base, px4_custom_mode(6))
    assert is_hold(Flavour.ARDUPILOT, base, 5) and not is_hold(Flavour.ARDUPILOT, base, 6)


def test_a_fresh_hold_is_confirmed_only_by_a_heartbeat_heard_after_the_command():
    """The FGW's last heartbeat shows AUTO.LOITER; it ACKs the hold but never sends another
    heartbeat: a fresh hold is sent, and not confirmed (the cached mode proves nothing)."""

    async def main():
        cfg = FleetConfig(
            link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")), origin=ORIGIN
        )
        async with Fleet.open(cfg) as fleet:
            v = await ScriptedVehicle(1, fleet.link.local_address).start()
            try:
                v.base_mode, v.custom_mode = ARMED, px4_custom_mode(4, 3)
                v.heartbeat()
                assert not await fleet.wait_for_vehicles([1], 5.0)
                commands: list[int] = []
                v.on_command = lambda m: commands.append(m.command)
                v.heartbeat = lambda compid=1: None  # silent from now on (the ACK still goes)
                res = await fleet.offboard.hold(1, timeout_s=0.5, fresh=True)
                assert commands == [mavlink2.MAV_CMD_DO_SET_MODE]  # sent, not assumed
                assert res.status is ModeStatus.NOT_CONFIRMED, res
            finally:
                v.close()

    run(main(), 15)


# --- the daemon while latched: the network follows the pilot --------------------------------------


def latched_daemon(speed_m_s: float, here: tuple[float, float, float]) -> tuple[Daemon, InnerPort]:
    """A daemon (not run) whose FGW a pilot flies at ``speed_m_s``, now at ``here``."""
    d = Daemon(ServiceConfig.model_validate({"log": {"decision_log": None}}))
    inner = InnerPort()
    d.dispatcher = Dispatcher(inner, d.cfg)
    d.safety.latch.latched, d.safety.latch.reason = True, "a pilot (the test)"
    d.safety.motion = FgwMotion(geo(here), here, speed_m_s, 0.0)
    return d, inner


def test_latched_the_power_serves_every_point_of_the_lookahead_sphere():
    here, speed = (-6.0, -6.0, 14.0), 4.0
    d, inner = latched_daemon(speed, here)
    faps = [PlannedFap(s, p, False, 100.0, 0.5, False) for s, p in enumerate(FAPS, 2)]
    p = Plan(faps, {}, None, (0.0, 0.0, 10.0), geo((0.0, 0.0, 10.0)), 5.0)
    d.dispatcher.power_dbm = {1: 0.0, 2: 0.0, 3: 0.0}  # far too low for where the pilot is
    run(d._follow(p, {}, None), 10)
    assert set(inner.powers) == {1, 2, 3} and len(set(inner.powers.values())) == 1
    power = inner.powers[1]
    r = follow_lookahead_m(speed, d.cfg.planner.period_s)
    assert r > 4.0
    rng = np.random.default_rng(3)
    for _ in range(200):  # anywhere the pilot can be before the next plan
        u = rng.normal(size=3)
        q = tuple(np.array(here) + r * u / np.linalg.norm(u))
        assert power_needed_dbm(d.cfg, q, faps, 0.0) <= power + 1e-9, (q, power)


def test_latched_a_plan_runs_at_once_every_follow_wake_of_travel():
    d, _ = latched_daemon(1.0, (0.0, 0.0, 10.0))
    d.state.follow_from_enu_m = (0.0, 0.0, 10.0)  # where the last follow plan saw the FGW
    d._on_fgw_position(FgwMotion(geo((0.3, 0.0, 10.0)), (0.3, 0.0, 10.0), 1.0, 0.3))
    assert not d.state.follow_moved and not d._wake.is_set()
    step = (FOLLOW_WAKE_M + 0.01, 0.0, 10.0)
    d._on_fgw_position(FgwMotion(geo(step), step, 1.0, 0.6))
    assert d.state.follow_moved and d._wake.is_set()
