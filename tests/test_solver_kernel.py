"""``[planner] solver_kernel``: the daemon loads the exact solver's compiled kernels at start-up
when asked, and refuses to start, in one line naming the key, when they are not there."""

from __future__ import annotations

import asyncio
import os

import pytest
from helpers import PY, ROOT

from fgwp_mav.placement import fast
from fgwp_mav.service.config import ConfigError, load_config


def test_the_key_is_numpy_by_default_and_checked(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("")
    assert load_config(f, environ={}).planner.solver_kernel == "numpy"
    f.write_text('[planner]\nsolver_kernel = "llvm"\n')
    with pytest.raises(ConfigError, match="planner.solver_kernel"):
        load_config(f, environ={})


@pytest.mark.skipif(not fast.ENABLED, reason="needs numba (the fast extra)")
def test_warm_up_at_start_up_gives_every_later_solve_the_kernels():
    from fgwp_mav.service.daemon import warm_solver_kernel

    took_s = asyncio.run(warm_solver_kernel())
    assert took_s > 0.0 and fast.kernel() is not None and fast.judge() is not None


def test_the_daemon_without_numba_refuses_the_numba_kernel_in_one_line(tmp_path):
    import subprocess

    from aio import free_udp_port

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[mavlink]\nlisten = "udpin:127.0.0.1:{free_udp_port()}"\n'
        f'[log]\ndecision_log = "{tmp_path / "d.jsonl"}"\n'
        '[planner]\nsolver_kernel = "numba"\n'
    )
    env = {**os.environ, "FGWP_MAV_NO_NUMBA": "1"}
    p = subprocess.run(
        [PY, "-m", "fgwp_mav.cli", "daemon", "--config", str(cfg), "--no-live"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
    )
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1, p.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert "planner.solver_kernel" in lines[0] and "fgwp-mav[fast]" in lines[0], lines[0]
