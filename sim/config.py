"""The simulated fleet's description: a TOML file (``fgwp-mav sim --config``) validated with
pydantic (unknown keys and bad values fail naming the key), plus the command-line flags on top.

    [sim]
    gcs = "127.0.0.1:14550"        # where every vehicle sends (as SITL does); several: "A:P,B:Q"
    # or: the whole fleet on one link (tcpin/tcpout/serial), like a radio
    # link = "tcpin://127.0.0.1:5760"
    flavour = "px4"                # or "ardupilot"
    origin = { lat = 41.1687, lon = -8.6790, alt = 100.0 }
    speed = 1.0                    # simulated seconds per real second
    faps = 3                       # FAPs when no [[fap]] tables and no scenario
    scenario = "porto-city-park.json"   # optional: FAPs hover at its positions with its demands

    [fgw]
    position = [0.0, 0.0, 10.0]
    # several FGWs: [[fgw]] tables instead, each after the first with its system_id

    [[fap]]
    system_id = 2
    position = [3.0, -2.0, 8.0]
    demand = { kind = "random_walk", start_mbps = 40, sigma_mbps = 3 }
    moves = [[20.0, [4.0, -1.0, 9.0]]]      # the FAP's own placement algorithm moves it at t = 20 s

    params = { NAV_DLL_ACT = 0 }              # autopilot parameters (a misconfigured vehicle)
    battery_pct = 95                          # and battery_drain_pct_per_min = 0.5 while flying

    [link]                         # every vehicle's link
    loss = 0.02

    [[faults]]
    at_s = 30
    vehicle = 3
    kind = "crash"
    duration_s = 10

    [[faults]]                     # the pilot takes the FGW over (as from the RC) and flies it away
    at_s = 45
    vehicle = 1
    kind = "pilot"
    # PX4: POSCTL, AUTO.LAND, AUTO.RTL, OFFBOARD...; ArduPilot: LOITER, RTL, GUIDED...
    mode = "POSCTL"
    params = { x = -6.0, y = -6.0, z = 14.0 }   # optional waypoint (venue ENU metres)
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from fgwp_mav.scenario import Radio
from fgwp_mav.types import DEMO_ORIGIN, Origin, Vec3, one_line, parse_host_port, read_toml_file
from fgwp_mav.types import StrictModel as _Strict
from fleet.frames import GeoPoint
from fleet.modes import Flavour
from fleet.transport import LinkUrlField

from .demand import Constant, Piecewise, RandomWalk, Trace
from .faults import FaultEvent, LinkFaults
from .fleet import SimFleet, TelemetryRates
from .motion import MotionLimits
from .vehicle import VehicleSpec


class DemandCfg(_Strict):
    kind: Literal["constant", "piecewise", "random_walk", "trace"] = "constant"
    mbps: float | None = Field(None, ge=0)
    points: list[tuple[float, float]] | None = None
    start_mbps: float | None = Field(None, ge=0)
    sigma_mbps: float = Field(2.0, ge=0)
    min_mbps: float = Field(0.0, ge=0)
    max_mbps: float = Field(500.0, ge=0)
    step_s: float = Field(1.0, gt=0)
    seed: int = 0
    file: str | None = None

    @model_validator(mode="after")
    def _fields_for_kind(self) -> DemandCfg:
        need = {
            "constant": "mbps",
            "piecewise": "points",
            "random_walk": "start_mbps",
            "trace": "file",
        }[self.kind]
        if getattr(self, need) is None:
            raise ValueError(f"demand kind {self.kind!r} needs {need!r}")
        return self

    def build(self, base: Path) -> Any:
        if self.kind == "constant":
            assert self.mbps is not None  # _fields_for_kind requires it for this kind
            return Constant(float(self.mbps))
        if self.kind == "piecewise":
            return Piecewise(list(self.points or []))
        if self.kind == "random_walk":
            assert self.start_mbps is not None  # _fields_for_kind requires it for this kind
            return RandomWalk(
                float(self.start_mbps),
                self.sigma_mbps,
                self.min_mbps,
                self.max_mbps,
                self.step_s,
                self.seed,
            )
        return Trace.from_file(base / str(self.file))


class LinkCfg(_Strict):
    loss: float = Field(0.0, ge=0, le=1)
    delay_s: float = Field(0.0, ge=0)
    jitter_s: float = Field(0.0, ge=0)
    duplicate: float = Field(0.0, ge=0, le=1)
    reorder: float = Field(0.0, ge=0, le=1)
    corrupt: float = Field(0.0, ge=0, le=1)

    def build(self) -> LinkFaults:
        return LinkFaults(**self.model_dump())


class VehicleCfg(_Strict):
    system_id: int | None = Field(None, ge=1, le=250)
    position: Vec3 | None = None
    airborne: bool = True
    flavour: Flavour | None = None
    tx_power_dbm: float | None = None
    demand: DemandCfg | None = None
    moves: list[tuple[float, Vec3]] = []
    link: LinkCfg | None = None
    params: dict[
        str, float
    ] = {}  # autopilot parameters, e.g. { NAV_DLL_ACT = 2 } (a misconfigured vehicle)
    battery_pct: float = Field(95.0, ge=0, le=100)
    battery_drain_pct_per_min: float = Field(0.5, ge=0)


class FaultCfg(_Strict):
    at_s: float = Field(ge=0)
    vehicle: int = Field(ge=1, le=250)
    kind: Literal[
        "crash", "reboot", "gps_jump", "gps_nan", "demand_spike", "link", "battery", "pilot"
    ]
    duration_s: float = Field(0.0, ge=0)
    params: dict[str, float] = {}
    mode: str = Field(
        "", max_length=32, description="pilot: the mode the pilot switches to (e.g. POSCTL)"
    )


class RatesCfg(_Strict):
    heartbeat_hz: float = Field(1.0, ge=0)
    position_hz: float = Field(10.0, ge=0)
    target_hz: float = Field(4.0, ge=0)
    status_hz: float = Field(1.0, ge=0)
    demand_hz: float = Field(1.0, ge=0)
    home_hz: float = Field(0.2, ge=0)


class MotionCfg(_Strict):
    max_speed_m_s: float = Field(8.0, gt=0)
    max_climb_m_s: float = Field(3.0, gt=0)
    max_accel_m_s2: float = Field(4.0, gt=0)


class SimSection(_Strict):
    gcs: str = "127.0.0.1:14550"
    flavour: Flavour = Flavour.PX4
    origin: Origin = (
        DEMO_ORIGIN  # the demo venue's, as the service's default; a real venue sets its own
    )
    speed: float = Field(1.0, gt=0, le=1000)
    faps: int | None = Field(None, ge=0, le=249)
    scenario: str | None = None
    seed: int = 0
    bind_host: str = "127.0.0.1"
    base_port: int | None = Field(None, ge=1024, le=65000)
    signing_key_file: str | None = None
    default_demand_mbps: float = Field(50.0, ge=0)
    link: LinkUrlField | None = (
        None  # one link for the whole fleet (tcpin/tcpout/serial/udp), instead of a socket each
    )

    @field_validator("gcs")
    @classmethod
    def _hostport(cls, v: str) -> str:
        parse_gcs_list(v)
        return v


class SimConfig(_Strict):
    sim: SimSection = SimSection()
    fgw: VehicleCfg | list[VehicleCfg] = VehicleCfg()  # [fgw], or [[fgw]] tables for several FGWs
    fap: list[VehicleCfg] = []
    link: LinkCfg = LinkCfg()
    radio: Radio = Radio()  # the scenario's radio model, as is
    rates: RatesCfg = RatesCfg()
    motion: MotionCfg = MotionCfg()
    faults: list[FaultCfg] = []
    venue_min: Vec3 = (-7.5, -7.5, 5.0)
    venue_max: Vec3 = (7.5, 7.5, 25.0)


class SimConfigError(ValueError):
    """A fleet description that cannot be used (one line, naming the file and the key)."""


def parse_gcs_list(text: str) -> list[tuple[str, int]]:
    """``HOST:PORT[,HOST:PORT...]`` (each also as ``udpout://HOST:PORT``): every ground station the
    vehicles send to."""
    from fleet.transport import parse_link_url

    out = []
    for item in text.split(","):
        item = item.strip()
        if "://" in item or item.startswith("udpout:"):
            url = parse_link_url(item)
            if url.mode != "udpout":
                raise ValueError(f"{item!r}: a ground station to send to is udpout://HOST:PORT")
            out.append(url.address)
        else:
            out.append(parse_host_port(item))
    return out


def load_config(path: str | Path | None) -> tuple[SimConfig, Path]:
    if path is None:
        return SimConfig(), Path.cwd()
    p = Path(path)
    data = read_toml_file(p, SimConfigError)
    try:
        return SimConfig.model_validate(data), p.parent
    except ValidationError as e:
        raise SimConfigError(one_line(e, str(p))) from None


def build_fleet(
    cfg: SimConfig, base: Path, *, gcs: list[tuple[str, int]] | None = None
) -> SimFleet:
    """The FGW as system 1 and the FAPs as systems 2..N+1, from the config (and its scenario)."""
    s = cfg.sim
    lo, hi = np.array(cfg.venue_min), np.array(cfg.venue_max)
    fap_cfgs = list(cfg.fap)
    if s.scenario and not fap_cfgs:
        from fgwp_mav.scenario import Scenario

        sp = Path(s.scenario) if Path(s.scenario).is_absolute() else base / s.scenario
        try:
            sc = Scenario.model_validate(json.loads(sp.read_text()))
        except (OSError, ValueError) as e:
            raise SimConfigError(f"scenario {sp}: {str(e).splitlines()[0]}") from None
        lo, hi = np.array(sc.venue.min), np.array(sc.venue.max)
        for f in sc.faps[: (s.faps if s.faps is not None else None)]:
            mbps = f.demand_bps / 1e6 if f.demand_bps is not None else s.default_demand_mbps
            fap_cfgs.append(
                VehicleCfg(position=tuple(f.position), demand=DemandCfg(kind="constant", mbps=mbps))
            )
    n = len(fap_cfgs) if fap_cfgs else (3 if s.faps is None else s.faps)
    rng = np.random.default_rng(s.seed)
    specs = []
    radio = cfg.radio
    lone = n == 0

    def spec(sysid: int, role: str, c: VehicleCfg, default_pos: Vec3) -> VehicleSpec:
        from .flavours import rules_for

        unknown = sorted(set(c.params) - set(rules_for(c.flavour or s.flavour).params))
        if unknown:
            raise SimConfigError(
                f"system {sysid} params: {', '.join(unknown)} not simulated for "
                f"{(c.flavour or s.flavour).value}"
            )
        return VehicleSpec(
            system_id=sysid,
            flavour=c.flavour or s.flavour,
            role=role,
            start_enu_m=tuple(c.position) if c.position else default_pos,  # type: ignore[arg-type]
            airborne=c.airborne and not (lone and role == "fgw" and c.position is None),
            tx_power_dbm=radio.p_max_dbm if c.tx_power_dbm is None else c.tx_power_dbm,
            tx_power_range_dbm=(radio.p_min_dbm, radio.p_max_dbm),
            tx_power_step_db=radio.tx_power_step_db,
            demand=c.demand.build(base) if c.demand else None,
            moves=[(t, cast(tuple[float, float, float], tuple(p))) for t, p in c.moves],
            link=(c.link or cfg.link).build(),
            params=dict(c.params),
            battery_pct=c.battery_pct,
            battery_drain_pct_per_min=c.battery_drain_pct_per_min,
        )

    centre = tuple(float(x) for x in (lo + hi) / 2)
    fgws = cfg.fgw if isinstance(cfg.fgw, list) else [cfg.fgw]
    used: set[int] = set()
    for k, c in enumerate(
        fgws
    ):  # the first is system 1 unless it says otherwise; the others must say
        if c.system_id is None and k > 0:
            raise SimConfigError(f"fgw.{k}.system_id: required for every FGW after the first")
        sysid = c.system_id or 1
        if sysid in used:
            raise SimConfigError(f"fgw.{k}.system_id: {sysid} is already taken")
        used.add(sysid)
        specs.append(spec(sysid, "fgw", c, centre if not lone else (0.0, 0.0, 0.0)))  # type: ignore[arg-type]
    for k in range(n):
        c = fap_cfgs[k] if k < len(fap_cfgs) else VehicleCfg()
        sysid = c.system_id or (k + 2)
        if sysid in used:
            raise SimConfigError(f"fap.{k}.system_id: {sysid} is already taken")
        used.add(sysid)
        if c.demand is None:
            c = c.model_copy(
                update={"demand": DemandCfg(kind="constant", mbps=s.default_demand_mbps)}
            )
        default = tuple(float(x) for x in rng.uniform(lo, hi))
        specs.append(spec(sysid, "fap", c, default))  # type: ignore[arg-type]
    key = None
    if s.signing_key_file:
        from fleet.signing import SigningKey

        key = SigningKey.from_file(base / s.signing_key_file).secret
    events = [
        FaultEvent(f.at_s, f.vehicle, f.kind, f.duration_s, dict(f.params), f.mode)
        for f in cfg.faults
    ]
    for ev in events:
        if ev.vehicle not in used:
            raise SimConfigError(f"faults: vehicle {ev.vehicle} is not in the fleet")
    o = s.origin
    if not all(math.isfinite(x) for x in (o.lat, o.lon, o.alt)):
        raise SimConfigError("sim.origin: must be finite")
    return SimFleet(
        specs,
        gcs=gcs or parse_gcs_list(s.gcs),
        link=s.link,
        origin=GeoPoint(o.lat, o.lon, o.alt),
        speed=s.speed,
        rates=TelemetryRates(**cfg.rates.model_dump()),
        limits=MotionLimits(**cfg.motion.model_dump()),
        radio=radio,
        events=events,
        seed=s.seed,
        signing_key=key,
        bind_host=s.bind_host,
        base_port=s.base_port,
    )
