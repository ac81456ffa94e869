"""The crossing race: our offboard command in flight while the pilot switches the FGW away.

The service sends DO_SET_MODE OFFBOARD (GUIDED), or MAVSDK's offboard.start; before a heartbeat
shows it, the pilot switches to POSCTL (LOITER): latched. Then our command lands after the
pilot's switch and the FGW goes to OFFBOARD. That OFFBOARD is the service's doing, not the pilot's
hand-back: the service must stay latched, say so, and send no mode command (docs/safety.md, "The
crossing race").

Pure tests on :class:`OverrideLatch`, then the daemon against the simulator with the FGW's
autopilot holding our DO_SET_MODE until the test releases it (an asyncio.Event): pymavlink PX4
and ArduPilot, MAVSDK PX4, and the second of two FGWs.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any

import numpy as np
import pytest
from aio import free_udp_port, run, until
from helpers import prom
from pymavlink.dialects.v20 import common as mavlink2
from test_multi_fgw import cfg_for, two_clusters
from test_safety import FAPS, ardu, px4
from test_service import ORIGIN, real_time_offboard_loss, service_cfg

from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.daemon import Daemon
from fgwp_mav.service.metrics import metrics_text
from fgwp_mav.service.safety import OverrideLatch, offboard_cannot_land
from fleet.codec import new_codec
from fleet.commands import CommandResult, CommandStatus
from fleet.modes import Flavour, set_mode_params
from fleet.offboard import ModeResult, ModeStatus
from sim.demand import Constant
from sim.fleet import SimFleet
from sim.motion import MotionLimits
from sim.vehicle import VehicleSpec

# --- pure -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("obs", "hold", "pilot", "offboard"),
    [(px4, "AUTO.LOITER", "POSCTL", "OFFBOARD"), (ardu, "LOITER", "ALT_HOLD", "GUIDED")],
)
def test_our_offboard_command_landing_after_the_pilots_switch_is_not_a_hand_back(
    obs, hold, pilot, offboard
):
    latch = OverrideLatch()
    latch.observe_mode(obs(hold, 0.0))
    assert latch.command("offboard")  # t0: sent, no heartbeat shows it yet
    assert latch.offboard_in_flight
    assert latch.observe_mode(obs(pilot, 1.0)) == "latched"  # t1: the pilot's switch
    latch.offboard_accepted(1.2)  # t2 > t1: our ACK, after the pilot's switch
    assert latch.observe_mode(obs(offboard, 1.5)) == "crossed"  # t3: our command landed
    assert latch.crossings == 1 and latch.crossed_from == pilot
    assert latch.observe_position(1.6) is None and latch.latched  # t4: not "resumed"
    assert not latch.command("offboard") and not latch.command("hold")  # no mode command
    assert latch.observe_mode(obs(offboard, 2.5)) is None  # alarmed once
    latch.offboard_done(3.0)  # the attempt (cancelled by the latch) ends: window to 3 + 3 + 1 s
    assert latch.observe_mode(obs(offboard, 8.0)) is None and not latch.offboard_in_flight
    assert latch.observe_position(8.1) is None and latch.latched  # after the window: still ours
    # the pilot takes it again and hands it back: a genuine hand-back, as before
    assert latch.observe_mode(obs(pilot, 9.0)) is None
    assert latch.observe_mode(obs(offboard, 10.0)) is None
    assert latch.observe_position(10.1) == "resumed" and not latch.latched
    assert latch.crossings == 1 and latch.times == 1


def test_a_second_copy_of_our_command_within_its_window_is_ours_again():
    """A retransmitted DO_SET_MODE landing after the pilot switched away from the first one."""
    latch = OverrideLatch()
    latch.observe_mode(px4("AUTO.LOITER", 0.0))
    latch.command("offboard")
    latch.observe_mode(px4("POSCTL", 1.0))
    assert latch.observe_mode(px4("OFFBOARD", 1.5)) == "crossed"
    latch.offboard_done(2.0)  # window until 6.0
    assert latch.observe_mode(px4("POSCTL", 3.0)) is None  # the pilot switches again
    assert latch.observe_mode(px4("OFFBOARD", 4.0)) == "crossed"  # the copy lands: ours
    assert latch.observe_position(4.5) is None and latch.latched and latch.crossings == 2


def test_offboard_first_seen_after_the_window_is_the_pilots_hand_back():
    latch = OverrideLatch(offboard_timeout_s=3.0)
    latch.observe_mode(px4("AUTO.LOITER", 0.0))
    latch.command("offboard")
    assert latch.observe_mode(px4("POSCTL", 1.0)) == "latched"
    latch.offboard_done(1.0)  # window until 5.0
    assert latch.observe_mode(px4("POSCTL", 3.0)) is None and latch.offboard_in_flight
    assert latch.observe_mode(px4("OFFBOARD", 5.5)) is None  # after the window: the pilot's
    assert not latch.offboard_in_flight
    assert latch.observe_position(5.6) == "resumed"
    # an ACK heard late keeps the window open: the command is landing now
    late = OverrideLatch(offboard_timeout_s=3.0)
    late.observe_mode(px4("AUTO.LOITER", 0.0))
    late.command("offboard")
    late.observe_mode(px4("POSCTL", 1.0))
    late.offboard_done(1.0)  # window until 5.0
    late.offboard_accepted(5.5)  # ... now until 6.5
    assert late.observe_mode(px4("OFFBOARD", 6.0)) == "crossed"


def test_a_refused_or_shown_command_is_resolved_and_a_later_hand_back_works():
    nacked = OverrideLatch()
    nacked.observe_mode(px4("AUTO.LOITER", 0.0))
    nacked.command("offboard")
    nacked.offboard_done(0.5, never_landing=True)  # DENIED: it cannot land
    assert not nacked.offboard_in_flight
    assert nacked.observe_mode(px4("POSCTL", 1.0)) == "latched"
    assert nacked.observe_mode(px4("OFFBOARD", 1.5)) is None
    assert nacked.observe_position(1.6) == "resumed"
    shown = OverrideLatch()
    shown.observe_mode(px4("AUTO.LOITER", 0.0))
    shown.command("offboard")
    assert shown.observe_mode(px4("OFFBOARD", 0.5)) is None and not shown.offboard_in_flight
    assert shown.observe_mode(px4("POSCTL", 1.0)) == "latched"
    assert shown.observe_mode(px4("OFFBOARD", 1.5)) is None  # shown before: the pilot's
    assert shown.observe_position(1.6) == "resumed"


def test_which_offboard_results_can_no_longer_land():
    def res(status: ModeStatus, cmd: CommandStatus | None = None) -> ModeResult:
        c = None if cmd is None else CommandResult(cmd, 176, 1, 1, 1, 0.1)
        return ModeResult(status, 1, "offboard", 0.1, c)

    assert offboard_cannot_land(res(ModeStatus.NO_STREAM))
    assert offboard_cannot_land(res(ModeStatus.NO_VEHICLE))
    assert offboard_cannot_land(res(ModeStatus.REJECTED, CommandStatus.DENIED))
    assert offboard_cannot_land(res(ModeStatus.REJECTED, CommandStatus.TEMPORARILY_REJECTED))
    assert not offboard_cannot_land(res(ModeStatus.REJECTED, CommandStatus.TIMED_OUT))
    assert not offboard_cannot_land(res(ModeStatus.REJECTED))  # MAVSDK: maybe its own timeout
    assert not offboard_cannot_land(res(ModeStatus.NOT_CONFIRMED, CommandStatus.ACCEPTED))


def test_safe_port_opens_the_window_and_closes_it_at_the_attempts_end():
    """SafePort.start_offboard: the window is open while the attempt runs, closed by a NACK,
    left open ``mode_timeout_s`` + 1 s after a timeout or a cancellation (it may still land)."""
    from fgwp_mav.service.safety import SafePort, Safety

    now = [100.0]
    safety = Safety(service_cfg([2], dispatch={"mode_timeout_s": 2.5}), clock=lambda: now[0])

    class Inner:
        result: ModeResult | None = None
        seen_in_flight: bool | None = None
        gate = asyncio.Event()

        async def start_offboard(self) -> ModeResult:
            self.seen_in_flight = safety.latch.offboard_in_flight
            if self.result is None:
                await self.gate.wait()  # never set: cancelled by the test
            assert self.result is not None
            return self.result

    def res(cmd: CommandStatus) -> ModeResult:
        return ModeResult(
            ModeStatus.REJECTED, 1, "offboard", 0.1, CommandResult(cmd, 176, 1, 1, 1, 0.1)
        )

    async def main() -> None:
        inner = Inner()
        port = SafePort(inner, safety, lambda: [])
        inner.result = res(CommandStatus.DENIED)
        await port.start_offboard()
        assert inner.seen_in_flight and not safety.latch.offboard_in_flight  # refused: resolved
        inner.result = res(CommandStatus.TIMED_OUT)
        await port.start_offboard()
        assert safety.latch.offboard_open_until_s == 100.0 + 2.5 + 1.0  # may still land
        inner.result, inner.seen_in_flight = None, None
        t = asyncio.ensure_future(port.start_offboard())
        assert await until(lambda: inner.seen_in_flight is not None, 1.0)  # sent, in flight
        now[0] = 110.0
        t.cancel()  # the latch cancels the transition
        with contextlib.suppress(asyncio.CancelledError):
            await t
        assert safety.latch.offboard_open_until_s == 110.0 + 2.5 + 1.0

    run(main(), 10)


# --- the daemon against the simulator ------------------------------------------------------------


def other_gcs_sets_mode(address: tuple[str, int], sid: int, flavour: Flavour, mode: str) -> None:
    """A second ground station (its own socket, system id 200) commands ``mode`` on ``sid``."""
    mav = new_codec(200, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
    p = list(set_mode_params(flavour, mode)) + [0.0] * 7
    msg = mav.command_long_encode(sid, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, *p[:7])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(msg.pack(mav), address)


def hold_our_mode_commands(
    sim: SimFleet, sid: int, our_id: int, release: asyncio.Event, box: dict[str, Any]
) -> None:
    """FGW ``sid``'s autopilot keeps every DO_SET_MODE from ``our_id`` until ``release`` is set,
    then handles them in order (the command that lands after the pilot's switch). Those that
    arrive after the release are handled at once and listed in ``box["late"]``."""
    fgw = sim.by_id[sid]
    handle = fgw.commands.handle
    box.update(held=[], late=[], tasks=set())

    def held_handle(comp: int, m: Any, is_int: bool) -> None:
        if m.command != mavlink2.MAV_CMD_DO_SET_MODE or m.get_srcSystem() != our_id:
            handle(comp, m, is_int)
        elif release.is_set():
            box["late"].append(m)
            handle(comp, m, is_int)
        else:
            box["held"].append(m)

            async def later() -> None:
                await release.wait()
                handle(comp, m, is_int)

            t = asyncio.ensure_future(later())
            box["tasks"].add(t)

    fgw.commands.handle = held_handle


async def crossing_scenario(
    specs: list[VehicleSpec], cfg: ServiceConfig, sid: int, *, mavsdk_port: int | None = None
) -> dict[str, Any]:
    """The daemon flies; FGW ``sid`` holds our offboard command; the pilot switches it to their
    mode (latched); the command is released and lands (the FGW in offboard because of us). Then,
    the window over, the pilot switches out and a second ground station back to offboard (a
    genuine hand-back). Returns what was seen."""
    flavour = next(s.flavour for s in specs if s.system_id == sid)
    pilot_mode, offboard = ("POSCTL", "OFFBOARD") if flavour == "px4" else ("POSHOLD", "GUIDED")
    d = Daemon(cfg)
    release = asyncio.Event()
    box: dict[str, Any] = {}
    out: dict[str, Any] = {}

    def ready(dd: Daemon) -> None:
        gcs = [dd.fleet.link.local_address]
        if mavsdk_port is not None:
            gcs.append(("127.0.0.1", mavsdk_port))
        sim = SimFleet(
            specs, gcs=gcs, origin=ORIGIN, speed=4.0, limits=MotionLimits(max_speed_m_s=2.0)
        )
        real_time_offboard_loss(sim, 4.0)
        hold_our_mode_commands(sim, sid, cfg.mavlink.system_id, release, box)
        box["sim"] = sim
        box["start"] = asyncio.ensure_future(sim.start())

    task = asyncio.create_task(d.run(ready=ready))
    assert await until(lambda: "start" in box or task.done(), 5.0)
    await box["start"]
    sim: SimFleet = box["sim"]
    sim_task = asyncio.create_task(sim.run())
    fgw = sim.by_id[sid]
    try:
        assert await until(lambda: box["held"] or task.done(), 30.0), "no offboard command sent"
        safety = d.safety if sid == cfg.fleet.gateways[0] else d.multi.safeties[sid]
        positions: list[Any] = []
        safety.on_position(positions.append)
        assert fgw.pilot_take_over(pilot_mode) == 0  # while our command is in flight
        assert await until(lambda: safety.latched, 5.0), "the pilot's switch did not latch"
        release.set()  # our command lands now, after the pilot's switch
        assert await until(lambda: fgw.mode == offboard, 5.0), f"never landed: {fgw.mode}"
        assert await until(
            lambda: safety.latch.last is not None and safety.latch.last.mode == offboard, 5.0
        )
        held_at = fgw.position_enu.copy()
        n = len(positions)
        # 20 positions after the heartbeat that showed it (the bug resumed on the first one)
        assert await until(lambda: len(positions) >= n + 20, 10.0)
        out["latched"] = safety.latched
        out["resumed"] = safety.counters["resumed"]
        out["late_mode_commands"] = len(box["late"])
        out["mode"] = fgw.mode
        out["held_moved_m"] = float(np.linalg.norm(fgw.position_enu - held_at))
        out["alarms"] = list(d.state.alarms)
        out["crossings"] = safety.counters["offboard_crossed"]
        out["crossings_metric"] = prom(metrics_text(d)).get("fgwp_offboard_crossings_total")
        out["other_latched"] = [
            s for s, x in (d.multi.safeties.items() if d.multi else ()) if s != sid and x.latched
        ] + ([cfg.fleet.gateways[0]] if sid != cfg.fleet.gateways[0] and d.safety.latched else [])
        if not out["latched"]:
            return out
        # the window over, the FGW still in offboard because of us: still latched
        assert await until(lambda: not safety.latch.offboard_in_flight, 15.0)
        n = len(positions)
        assert await until(lambda: len(positions) >= n + 10, 10.0)
        out["latched_after_window"] = safety.latched
        # a genuine hand-back: the pilot switches out, another ground station back to offboard
        assert fgw.pilot_take_over(pilot_mode) == 0
        assert await until(lambda: safety.latch.last.mode == pilot_mode, 5.0)
        other_gcs_sets_mode(fgw.address, sid, Flavour(flavour), "offboard")
        out["handed_back"] = await until(lambda: not safety.latched, 10.0)
        out["late_mode_commands_at_hand_back"] = len(box["late"])
    finally:
        d.stop()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 20.0)
        sim_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sim_task
        for t in box.get("tasks", ()):
            t.cancel()
        sim.close()
    return out


def check_crossing(out: dict[str, Any], pilot_mode: str, offboard: str) -> None:
    assert out["latched"] and not out["resumed"], out  # not the pilot's hand-back
    assert out["late_mode_commands"] == 0, out  # no further mode command
    assert out["mode"] == offboard and out["held_moved_m"] < 0.5, out  # it holds where it is
    assert out["crossings"] == 1 and out["crossings_metric"] == 1, out
    assert any(
        f"our {offboard} command crossed the pilot's switch to {pilot_mode}" in a
        for a in out["alarms"]
    ), out["alarms"]
    assert out["latched_after_window"], out
    assert out["handed_back"] and out["late_mode_commands_at_hand_back"] == 0, out
    assert not out["other_latched"], out  # one latch per FGW


def single_fgw(flavour: str, **fleet: Any) -> tuple[list[VehicleSpec], ServiceConfig]:
    specs = [VehicleSpec(1, flavour=flavour, role="fgw", start_enu_m=(-6.0, 6.0, 7.0))]
    specs += [
        VehicleSpec(i, flavour=flavour, start_enu_m=p, demand=Constant(dm))
        for i, (p, dm) in enumerate(FAPS, 2)
    ]
    return specs, service_cfg([2, 3, 4], fleet={"setpoint_rate_hz": 25.0, **fleet})


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_our_late_offboard_command_does_not_undo_the_pilots_switch(flavour):
    specs, cfg = single_fgw(flavour)
    out = run(crossing_scenario(specs, cfg, 1), 120)
    check_crossing(out, *(("POSCTL", "OFFBOARD") if flavour == "px4" else ("POSHOLD", "GUIDED")))


def test_mavsdk_our_late_offboard_start_does_not_undo_the_pilots_switch():
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk extra")
    port = free_udp_port()
    specs, cfg = single_fgw("px4", fgw_backend="mavsdk", fgw_mavsdk_url=f"udpin://127.0.0.1:{port}")
    out = run(crossing_scenario(specs, cfg, 1, mavsdk_port=port), 120)
    check_crossing(out, "POSCTL", "OFFBOARD")


def test_two_fgws_a_crossing_on_the_second_latches_only_that_fgw():
    out = run(crossing_scenario(two_clusters("ardupilot"), cfg_for([2, 3, 4, 5]), 8), 120)
    check_crossing(out, "POSHOLD", "GUIDED")
