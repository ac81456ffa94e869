"""One FGW: a refused switch to offboard control ends that transition at once (the power stays
up), instead of waiting ``arrival_timeout_s`` for an FGW that cannot move; the next plan retries.
(The several-FGW rule is in tests/test_multi_dispatch.py.)"""

from __future__ import annotations

import asyncio

import numpy as np
from aio import run, until
from test_service import converged, daemon_and_sim, fap_specs, service_cfg

from fgwp_mav.service import safety
from fleet.offboard import ModeResult, ModeStatus


def test_one_fgw_refused_offboard_is_not_waited_for_and_the_next_plan_retries(monkeypatch):
    real_start = safety.SafePort.start_offboard
    refused: list[float] = []  # loop time of the refusal

    async def refuse_once(self) -> ModeResult:
        if not refused:
            refused.append(asyncio.get_running_loop().time())
            return ModeResult(ModeStatus.REJECTED, 1, "offboard", 0.0, detail="refused by the test")
        return await real_start(self)

    monkeypatch.setattr(safety.SafePort, "start_offboard", refuse_once)

    async def main():
        specs = fap_specs(4)
        cfg = service_cfg([2, 3, 4, 5], dispatch={"arrival_timeout_s": 60.0})
        async with daemon_and_sim(specs, cfg) as (d, sim):
            start = sim.fgw.position_enu.copy()
            done: list[tuple[float, np.ndarray]] = []

            def on_phase(name: str, _p) -> None:
                if name == "done" and refused and not done:
                    done.append((asyncio.get_running_loop().time(), sim.fgw.position_enu.copy()))

            d.dispatcher.on_phase = on_phase
            assert await until(lambda: bool(done), 20.0), "the refused transition never ended"
            took_s = done[0][0] - refused[0]
            assert took_s < 5.0, f"waited {took_s:.1f} s for an FGW that was not flown"
            assert np.linalg.norm(done[0][1] - start) < 0.2  # it was not flown
            out = d.state.last_outcome
            assert out is not None and not out.arrived and "not flown" in out.detail, out
            # the operator is told at once, by an alarm, not only by the decision log
            [raised] = [a for a in d.state.alarm_log.active() if a.kind == "offboard_refused"]
            assert raised.system_id == 1 and "refused by the test" in raised.text, raised
            ok, why = await converged(d, sim, cfg, 30.0)  # the next plan retries and arrives
            assert ok, why
            assert sim.fgw.mode == "OFFBOARD"
            # ... and cleared once the FGW is flown; raised once, not at every retry
            assert not [a for a in d.state.alarm_log.active() if a.kind == "offboard_refused"]
            seen = [a for a in d.state.alarm_log.recent(200) if a.kind == "offboard_refused"]
            assert [a.active for a in seen] == [True, False], seen

    run(main(), 60)
