"""The simulated vehicle's micro-services on their own (sim/params.py, sim/modes.py,
sim/commands.py over sim/endpoint.py): a vehicle is built from a SimContext and a FleetState
alone, no SimFleet, with a hand-driven clock; the ground end is fleet.transport's in-memory pair
and its frames are real MAVLink 2 parsed by pymavlink."""

from __future__ import annotations

import asyncio

import numpy as np
from aio import run
from helpers import ORIGIN
from pymavlink.dialects.v20 import common as mavlink2

from fleet.codec import new_codec
from fleet.modes import Flavour
from fleet.transport import memory_pair
from sim.clock import SimClock
from sim.context import SimContext
from sim.state import FleetState
from sim.vehicle import SimVehicle, VehicleSpec


class HandClock(SimClock):
    """Simulated time that moves only when the test moves it."""

    def __init__(self) -> None:
        super().__init__(1.0)
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s


def vehicle(spec: VehicleSpec) -> tuple[SimVehicle, FleetState, HandClock]:
    clock = HandClock()
    state = FleetState([spec], clock.now())
    return SimVehicle(spec, SimContext(clock, ORIGIN, seed=3), state, 0), state, clock


def at(v: SimVehicle, clock: HandClock, t_s: float) -> None:
    clock.t_s = v.fleet_state.now_s = t_s


class Ground:
    """A ground station on the other end of the vehicle's in-memory link."""

    def __init__(self) -> None:
        self.mav = new_codec(255, 190)
        self.parser = new_codec()
        self.got: list[object] = []
        self.arrived = asyncio.Event()

    def receive(self, data: bytes, peer: object) -> None:
        self.got.extend(self.parser.parse_buffer(data) or [])
        self.arrived.set()

    async def next(self, kind: str, timeout_s: float = 5.0) -> object:
        """The first ``kind`` message not taken yet (waits for it)."""

        async def first() -> object:
            while True:
                for i, m in enumerate(self.got):
                    if m.get_type() == kind:  # type: ignore[attr-defined]
                        return self.got.pop(i)
                self.arrived.clear()
                await self.arrived.wait()

        return await asyncio.wait_for(first(), timeout_s)


def test_the_parameter_server_snaps_checks_and_writes_the_fleet_state() -> None:
    async def main() -> None:
        v, state, _ = vehicle(VehicleSpec(1, role="fgw", tx_power_step_db=0.5))
        end_v, end_g = memory_pair()
        g = Ground()
        await end_g.start(g.receive, lambda what, peer: None)
        await v.attach(end_v)
        end_g.send(
            g.mav.param_set_encode(1, 191, b"WIFI_TXPWR", 7.3, mavlink2.MAV_PARAM_TYPE_REAL32).pack(
                g.mav
            ),
            end_v.local_address,
        )
        pv = await g.next("PARAM_VALUE")
        assert (pv.param_id, pv.param_value, pv.get_srcComponent()) == ("WIFI_TXPWR", 7.5, 191)  # type: ignore[attr-defined]
        assert state.txpwr[0] == 7.5 and v.counters["param_set"] == 1
        end_g.send(
            g.mav.param_set_encode(
                1, 191, b"WIFI_TXPWR", 25.0, mavlink2.MAV_PARAM_TYPE_REAL32
            ).pack(g.mav),
            end_v.local_address,
        )
        pv = await g.next("PARAM_VALUE")
        assert pv.param_value == 7.5 and state.txpwr[0] == 7.5  # type: ignore[attr-defined]
        assert v.counters["param_rejected"] == 1
        end_g.send(
            g.mav.command_long_encode(
                1, 191, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            ).pack(g.mav),
            end_v.local_address,
        )
        ack = await g.next("COMMAND_ACK")
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED  # type: ignore[attr-defined]
        v.reboot(2.0)
        assert (
            state.txpwr[0] == 20.0 and v.params[191]["WIFI_TXPWR"].value == 20.0
        )  # defaults again
        assert state.crashed_until[0] == 2.0 and not v.alive
        v.detach()

    run(main(), 10.0)


def test_px4_offboard_needs_a_stream_and_falls_back_to_hold_when_it_stops() -> None:
    v, state, clock = vehicle(VehicleSpec(1, role="fgw", start_enu_m=(0.0, 0.0, 10.0)))
    assert v.mode == "AUTO.LOITER" and v.armed and 0 not in state.watch
    goal = np.array([4.0, 3.0, 12.0])
    for k in range(5):
        at(v, clock, 0.1 * k)
        v.modes.setpoint(goal)
    assert v.request_mode("OFFBOARD") == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # 0.4 s of stream
    for k in range(5, 13):
        at(v, clock, 0.1 * k)
        v.modes.setpoint(goal)
    assert v.request_mode("OFFBOARD") == mavlink2.MAV_RESULT_ACCEPTED
    assert v.mode == "OFFBOARD" and 0 in state.watch and (state.target[0] == goal).all()
    at(v, clock, 1.2 + 0.9)
    v.update(state.now_s)
    assert v.mode == "OFFBOARD"  # COM_OF_LOSS_T is 1 s
    at(v, clock, 1.2 + 1.1)
    v.update(state.now_s)
    assert v.mode == "AUTO.LOITER" and v.offboard_lost == 1 and 0 not in state.watch
    assert (state.target[0] == state.pos[0]).all()  # holds where it is


def test_ardupilot_takes_off_only_armed_in_guided_and_lands_by_the_time_rules() -> None:
    v, state, clock = vehicle(
        VehicleSpec(2, flavour=Flavour.ARDUPILOT, start_enu_m=(3.0, 4.0, 0.0), airborne=False)
    )
    assert v.mode == "STABILIZE" and v.landed and not v.armed
    assert v.modes.takeoff(5.0) == mavlink2.MAV_RESULT_DENIED  # not armed
    assert v.modes.arm(True, False) == mavlink2.MAV_RESULT_ACCEPTED
    assert v.modes.takeoff(5.0) == mavlink2.MAV_RESULT_DENIED  # not in GUIDED
    assert v.request_mode("GUIDED") == mavlink2.MAV_RESULT_ACCEPTED
    assert v.modes.takeoff(5.0) == mavlink2.MAV_RESULT_ACCEPTED
    assert not v.landed and state.target[0].tolist() == [3.0, 4.0, 5.0]
    assert v.modes.arm(False, False) == mavlink2.MAV_RESULT_DENIED  # no disarming in the air
    state.pos[0] = (3.0, 4.0, 5.0)
    assert v.request_mode("LAND") == mavlink2.MAV_RESULT_ACCEPTED and 0 in state.watch
    state.pos[0] = (3.0, 4.0, 0.02)
    v.update(1.0)
    assert v.landed and not v.armed and v.mode == "STABILIZE" and 0 not in state.watch
