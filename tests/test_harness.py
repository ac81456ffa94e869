"""fgwp_mav/service/harness.py's failure paths (its happy path is every daemon_and_sim test and
the demo): a daemon that cannot open its link raises its own error, and no fleet is made; and a
sim faster than real time gets the setpoint stream scaled to its speed."""

import socket

import pytest
from aio import run

from fgwp_mav.service.config import ServiceConfig
from fgwp_mav.service.harness import daemon_against_sim, scaled_for_speed


def test_a_daemon_that_cannot_open_its_link_raises_its_error_and_makes_no_fleet() -> None:
    made: list[tuple[str, int]] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        cfg = ServiceConfig.model_validate(
            {
                "mavlink": {"listen": f"udpin:127.0.0.1:{busy.getsockname()[1]}"},
                "fleet": {"gateway": 1, "access_points": [2]},
            }
        )

        async def go() -> None:
            async with daemon_against_sim(cfg, made.append):  # type: ignore[arg-type]
                raise AssertionError("the harness yielded without a link")

        with pytest.raises(OSError):
            run(go(), 20.0)
    assert made == []


def test_a_faster_sim_gets_the_setpoint_stream_at_the_configured_rate_in_its_own_time():
    cfg = ServiceConfig.model_validate({"fleet": {"access_points": [2]}})
    assert cfg.fleet.setpoint_rate_hz == 10.0
    assert scaled_for_speed(cfg, 1.0) is cfg
    fast = scaled_for_speed(cfg, 4.0)
    assert fast.fleet.setpoint_rate_hz == 40.0 and cfg.fleet.setpoint_rate_hz == 10.0
    assert fast.fleet.access_points == cfg.fleet.access_points
    assert scaled_for_speed(cfg, 20.0).fleet.setpoint_rate_hz == 100.0  # the config's limit
