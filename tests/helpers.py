"""What many test files share: the venue origin, one scenario builder (the JSON-shaped dict and
the validated Scenario), a Prometheus exposition as a dict, ``fgwp-mav`` as a real process
(run to its end, or started and stopped), the fake ``FleetPort`` of the pure dispatcher tests,
and the recorders of the sim tests (every physics step, every transition). Free ports and asyncio
deadlines are in aio.py."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from fgwp_mav.scenario import Scenario
from fgwp_mav.types import DEMO_ORIGIN
from fleet.frames import GeoPoint
from fleet.offboard import ModeResult, ModeStatus
from fleet.params import ParamResult, ParamStatus

ORIGIN = GeoPoint(DEMO_ORIGIN.lat, DEMO_ORIGIN.lon, DEMO_ORIGIN.alt)  # Porto City Park, 100 m AMSL

VENUE_LO = (-7.5, -7.5, -10.0)  # the solver tests' 15 x 15 x 20 m venue around the origin
VENUE_HI = (7.5, 7.5, 10.0)

ROOT = Path(__file__).resolve().parents[1]  # the repository
PY = sys.executable


def scenario_data(
    faps: Iterable[Mapping[str, Any]],
    lo: Sequence[float] = VENUE_LO,
    hi: Sequence[float] = VENUE_HI,
    *,
    radio: Mapping[str, Any] | None = None,
    sep: float | None = None,
    gateways: int | None = None,
) -> dict[str, Any]:
    """A scenario as its JSON: each FAP's fields as given (``id`` defaults to ``f0``, ``f1``, ...);
    ``min_separation_m`` and ``gateways`` only when given (else the model's defaults)."""
    data: dict[str, Any] = {"venue": {"min": list(lo), "max": list(hi)}, "radio": dict(radio or {})}
    if sep is not None:
        data["min_separation_m"] = sep
    if gateways is not None:
        data["gateways"] = gateways
    data["faps"] = [{"id": f"f{i}", **f} for i, f in enumerate(faps)]
    return data


def make_scenario(
    faps: Iterable[Mapping[str, Any]],
    lo: Sequence[float] = VENUE_LO,
    hi: Sequence[float] = VENUE_HI,
    **kw: Any,
) -> Scenario:
    """:func:`scenario_data`, validated."""
    return Scenario.model_validate(scenario_data(faps, lo, hi, **kw))


def prom(text: str) -> dict[str, float]:
    """Every sample of a Prometheus exposition as 'name{a="x",b="y"}' -> value (labels sorted)."""
    from prometheus_client.parser import text_string_to_metric_families

    out = {}
    for fam in text_string_to_metric_families(text):
        for smp in fam.samples:
            labels = ",".join(f'{k}="{v}"' for k, v in sorted(smp.labels.items()))
            out[smp.name + ("{" + labels + "}" if labels else "")] = smp.value
    return out


def cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``fgwp-mav ARGS`` (this Python, from the repository) run to its end; its exit code and text
    output."""
    return subprocess.run(
        [PY, "-m", "fgwp_mav.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
    )


def start(*args: str, **kw: Any) -> subprocess.Popen[str]:
    """``fgwp-mav ARGS`` started (this Python, from the repository), its output piped as text."""
    return subprocess.Popen(
        [PY, "-m", "fgwp_mav.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        **kw,
    )


def stop(p: subprocess.Popen[str], sig: int = signal.SIGTERM) -> tuple[str, str]:
    """Send ``sig`` (if it still runs), wait up to 20 s, else kill it; its (stdout, stderr)."""
    if p.poll() is None:
        p.send_signal(sig)
    try:
        return p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


def confirmed_power(
    system: int, value_dbm: float | None, requested_dbm: float | None = None
) -> ParamResult:
    """A UAV's confirmed ``WIFI_TXPWR`` (component 191) at ``value_dbm``: a read
    (``requested_dbm`` None) or the echo of a write, first attempt."""
    return ParamResult(
        ParamStatus.CONFIRMED, system, 191, "WIFI_TXPWR", requested_dbm, value_dbm, 1, 0.0
    )


class ConfirmingPort:
    """What every fake ``dispatcher.FleetPort`` of the pure dispatcher tests shares: each mode
    command confirmed at once, the FGW alive and under offboard control. A test's port adds the
    powers, the setpoint and the FGW's flight."""

    async def start_offboard(self) -> ModeResult:
        return ModeResult(ModeStatus.CONFIRMED, 1, "offboard", 0.0)

    async def hold_fgw(self) -> ModeResult:
        return ModeResult(ModeStatus.CONFIRMED, 1, "hold", 0.0)

    def fgw_offboard(self) -> bool:
        return True

    def fgw_alive(self) -> bool:
        return True


# --- the sim tests' recorders -------------------------------------------------------------------


def after_each_step(sim: Any, record: Callable[[float], None]) -> None:
    """``record(now)`` after every physics step of ``sim`` (a ``sim.fleet.SimFleet``; its own
    ``tick`` first), from the next step on."""
    tick = sim.tick

    def recorded_tick(now: float, dt: float) -> None:
        tick(now, dt)
        record(now)

    sim.tick = recorded_tick


def after_each_apply(multi: Any, record: Callable[[Any, Any], None]) -> None:
    """``record(plan, outcome)`` after every transition of ``multi`` (a
    ``service.multi_fgw.MultiDispatch``) that ends (a cancelled one records nothing)."""
    apply: Callable[[Any], Awaitable[Any]] = multi.apply

    async def recorded_apply(plan: Any) -> Any:
        out = await apply(plan)
        record(plan, out)
        return out

    multi.apply = recorded_apply


def fgw_fap_distances_m(sim: Any, fgws: Sequence[int], faps: Sequence[int]) -> Any:
    """The sim's truth: the distance from each of ``fgws`` (rows) to each of ``faps`` (columns),
    in metres, as a numpy array."""
    import numpy as np

    g = np.array([sim.by_id[s].position_enu for s in fgws])
    f = np.array([sim.by_id[s].position_enu for s in faps])
    return np.linalg.norm(g[:, None] - f[None], axis=2)
