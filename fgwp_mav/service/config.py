"""The service's configuration: pydantic models loaded from TOML. Unknown keys and bad values fail
at start-up with one line naming the key; ``FGWP_<SECTION>__<KEY>`` environment variables override
the file (e.g. ``FGWP_MAVLINK__LISTEN=udpin:0.0.0.0:14550``).

See ``configs/porto-city-park.toml`` for every key with its default.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_serializer, field_validator, model_validator, PrivateAttr

from fleet.link import parse_endpoint
from fleet.optional import MAVSDK_MISSING, mavsdk_installed
from fleet.transport import LinkUrlField

from ..radio import MCS_TABLES
from ..tomlio import one_line, read_toml

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Origin(_Strict):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt: float = Field(ge=-1000, le=10000, description="metres AMSL")


class VenueCfg(_Strict):
    origin: Origin = Origin(lat=41.1687, lon=-8.6790, alt=100.0)
    min: Vec3 = (-7.5, -7.5, 5.0)
    max: Vec3 = (7.5, 7.5, 25.0)

    @model_validator(mode="after")
    def _box(self) -> "VenueCfg":
        for a, b, ax in zip(self.min, self.max, "xyz"):
            if not a < b:
                raise ValueError(f"min.{ax} ({a}) must be below max.{ax} ({b})")
        return self


class RadioCfg(_Strict):
    frequency_hz: float = Field(5.25e9, gt=0)
    noise_dbm: float = -85.0
    p_min_dbm: float = 0.0
    p_max_dbm: float = 20.0
    tx_power_step_db: float = Field(1.0, gt=0)
    tx_power_param: str = Field("WIFI_TXPWR", min_length=1, max_length=16)
    tx_power_component: int = Field(191, ge=1, le=255)
    mcs_table: str = "vht160"
    snr_margin_db: float = Field(0.0, ge=0)

    @field_validator("mcs_table")
    @classmethod
    def _mcs_table(cls, v: str) -> str:
        if v not in MCS_TABLES:
            raise ValueError(f"{v!r} is not an MCS table (one of {', '.join(sorted(MCS_TABLES))})")
        return v

    @model_validator(mode="after")
    def _range(self) -> "RadioCfg":
        if self.p_min_dbm > self.p_max_dbm:
            raise ValueError(f"p_min_dbm ({self.p_min_dbm}) must not exceed p_max_dbm ({self.p_max_dbm})")
        return self


class MavlinkCfg(_Strict):
    listen: str | None = "udpin:127.0.0.1:14550"
    peers: list[str] = []
    links: list[LinkUrlField] = Field([], description="further links: udpin/udpout/tcpin/tcpout/serial URLs")
    forward: list[LinkUrlField] = Field([], description="every fleet frame goes out to these, unchanged")
    forward_commands: bool = True
    system_id: int = Field(255, ge=1, le=255)
    component_id: int = Field(190, ge=1, le=255)
    signing_key_file: str | None = None
    max_datagrams_per_s_per_peer: float = Field(5000.0, gt=0)

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str | None) -> str | None:
        # any link but udpout: udpin is the one UDP socket that ``peers`` share; tcpin/tcpout/serial
        # make it the one-link shorthand of ``links``
        if v is not None and parse_endpoint(v).mode == "udpout":
            raise ValueError("listen cannot be udpout (a peer we send to: put it in peers or links)")
        return v

    @field_validator("peers")
    @classmethod
    def _peers(cls, v: list[str]) -> list[str]:
        for p in v:
            if parse_endpoint(p).mode != "udpout":
                raise ValueError(f"{p!r}: peers are udpout:HOST:PORT")
        return v


_SystemId = Annotated[int, Field(ge=1, le=255)]


class FleetCfg(_Strict):
    # one FGW's system id, or a list of them (several FGWs flown together, docs/multi-gateway.md);
    # after validation ``gateway`` is the first and ``gateways`` lists them all
    gateway: _SystemId | list[_SystemId] = Field(1, description="the FGW's system id (or ids)")
    access_points: list[int] | Literal["auto"] = [2, 3, 4]
    heartbeat_timeout_s: float = Field(3.0, gt=0)
    position_stale_s: float = Field(3.0, gt=0)
    demand_stale_s: float = Field(5.0, gt=0)
    setpoint_rate_hz: float = Field(10.0, gt=2.0, le=100.0)
    altitude_frame: Literal["relative", "amsl"] = "relative"
    fgw_backend: Literal["mavlink", "mavsdk"] = "mavlink"
    fgw_mavsdk_url: str = "udpin://127.0.0.1:14541"
    param_timeout_s: float = Field(0.5, gt=0)
    param_retries: int = Field(3, ge=0, le=20)
    command_timeout_s: float = Field(0.5, gt=0)
    command_retries: int = Field(3, ge=0, le=20)

    @field_validator("fgw_backend")
    @classmethod
    def _mavsdk_installed(cls, v: str) -> str:
        if v == "mavsdk" and not mavsdk_installed():
            raise ValueError(MAVSDK_MISSING)
        return v

    _gateways: list[int] = PrivateAttr(default_factory=list)

    @field_serializer("gateway")
    def _dump_gateways(self, v: int) -> int | list[int]:
        """Dumped as configured: the list with several FGWs (re-validation keeps them all)."""
        return self.gateways if len(self.gateways) > 1 else v

    @property
    def gateways(self) -> list[int]:
        """Every FGW's system id (``gateway`` is the first)."""
        return list(self._gateways) or [int(self.gateway)]  # type: ignore[arg-type]

    @model_validator(mode="after")
    def _ids(self) -> "FleetCfg":
        ids = list(self.gateway) if isinstance(self.gateway, list) else [self.gateway]
        if not ids:
            raise ValueError("gateway: at least one FGW system id")
        if len(set(ids)) != len(ids):
            raise ValueError("gateway: duplicate system ids")
        self._gateways, self.gateway = ids, ids[0]
        if isinstance(self.access_points, list):
            for g in ids:
                if g in self.access_points:
                    raise ValueError(f"access_points: the gateway {g} cannot also be a FAP")
            if len(set(self.access_points)) != len(self.access_points):
                raise ValueError("access_points: duplicate system ids")
        return self


class PlannerCfg(_Strict):
    period_s: float = Field(1.0, gt=0)
    min_separation_m: float = Field(1.0, gt=0)
    move_threshold_m: float = Field(0.3, ge=0, description="no re-dispatch for smaller FGW moves")
    power_threshold_db: float = Field(0.5, ge=0, description="no re-dispatch for smaller power changes")
    demand_change_ratio: float = Field(0.1, ge=0, description="a relative demand change that triggers a plan at once")
    target_move_m: float = Field(0.5, ge=0, description="a FAP target move that triggers a plan at once")
    stale_demand: Literal["last", "exclude"] = "last"
    stale_demand_max_s: float = Field(30.0, gt=0, description="with 'last': beyond this age the FAP is excluded")
    move_rule: Literal["calm", "optimal"] = Field(
        "calm", description="calm: the FGW moves only when its position no longer serves the plan or the move "
                            "saves power_threshold_db; optimal: always to the max-margin point")
    stay_margin_db: float = Field(0.0, ge=0, description="calm: every FAP needs this margin at the FGW's position to stay")
    mcs_down_ratio: float = Field(0.1, ge=0, lt=1, description="a FAP steps down an MCS only this far below the threshold")
    # plausibility gates (see docs/reliability.md): what the air says is checked before it is planned for
    max_distance_from_venue_m: float = Field(100.0, gt=0, description="a FAP farther from the venue box is left out")
    max_speed_m_s: float = Field(30.0, gt=0, description="a FAP jumping faster than this is left out")
    max_demand_factor: float = Field(2.0, ge=1.0, description="a demand above this x the MCS table's top rate is dropped")


class DispatchCfg(_Strict):
    arrival_tolerance_m: float = Field(0.3, gt=0)
    arrival_timeout_s: float = Field(60.0, gt=0)
    mode_timeout_s: float = Field(3.0, gt=0)
    lost_fgw_policy: Literal["hold", "p_max"] = "hold"


class LogCfg(_Strict):
    decision_log: str | None = "decisions.jsonl"
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["text", "json"] = "text"
    tlog_dir: str | None = None  # record every MAVLink frame received and sent here (.tlog files)
    tlog_max_mb: float = Field(100.0, gt=0, description="a new tlog file beyond this size")
    tlog_keep: int = Field(20, ge=1, description="tlog files kept in tlog_dir (the oldest are deleted)")
    tlog_min_free_mb: float = Field(200.0, ge=0, description="recording stops below this free disk space")
    tlog_mode: Literal["always", "while_armed"] = "always"
    decision_log_max_mb: float = Field(64.0, gt=0, description="rotate the decision log beyond this size")
    decision_log_keep: int = Field(5, ge=0, le=1000, description="rotated files kept (decisions.jsonl.1 ...)")
    decision_log_full_every: int = Field(60, ge=1, description="a full snapshot line at least every N lines")
    decision_log_buffer_lines: int = Field(10000, ge=1, description="lines held while the disk refuses them")


class MetricsCfg(_Strict):
    listen: str | None = None  # HOST:PORT for a Prometheus text endpoint

    @field_validator("listen")
    @classmethod
    def _host_port(cls, v: str | None) -> str | None:
        if v is None:
            return v
        host, sep, port = v.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(f"{v!r}: expected HOST:PORT")
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"{v!r}: port {port} is not in 1..65535")
        return v


class WebCfg(_Strict):
    listen: str | None = None  # HOST:PORT of the operator's page and JSON API (off when absent)
    token_file: str | None = None  # required when listen is not loopback; not world-readable

    @model_validator(mode="after")
    def _exposed(self) -> "WebCfg":
        if self.listen is not None:
            from .web import is_loopback, split_listen

            host, _ = split_listen(self.listen)
            if not is_loopback(host) and not self.token_file:
                raise ValueError(f"listen {self.listen!r} is not loopback: set web.token_file")
        return self


class SafetyCfg(_Strict):
    override_resume: Literal["mode", "never"] = Field(
        "mode", description="after an operator override: 'mode' resumes when the FGW is put back in "
                            "OFFBOARD/GUIDED (position confirmed); 'never' until the daemon is restarted")
    failsafe_policy: Literal["warn", "require"] = Field(
        "warn", description="'require': a FGW whose setpoint-loss action is none, whose GCS failsafe is off or "
                            "whose SYSID_MYGCS is not our system_id is not flown")
    fence: Literal["off", "check", "upload"] = Field(
        "check", description="the venue as the FGW's geofence: 'check' reads it back and reports, 'upload' sends it "
                             "(and the altitude limits) and compares before the first setpoint")
    fgw_battery_min_pct: float = Field(25.0, ge=0, le=100, description="below it: alarm, the FGW is sent nowhere new")
    preflight_timeout_s: float = Field(10.0, gt=0, description="for the audit's parameter reads and the fence transfer")
    fence_margin_m: float = Field(2.0, ge=0, description="the uploaded fence: the venue box grown by this, up and sideways")


class ServiceConfig(_Strict):
    venue: VenueCfg = VenueCfg()
    radio: RadioCfg = RadioCfg()
    mavlink: MavlinkCfg = MavlinkCfg()
    fleet: FleetCfg = FleetCfg()
    planner: PlannerCfg = PlannerCfg()
    dispatch: DispatchCfg = DispatchCfg()
    log: LogCfg = LogCfg()
    metrics: MetricsCfg = MetricsCfg()
    web: WebCfg = WebCfg()
    safety: SafetyCfg = SafetyCfg()


class ConfigError(ValueError):
    """A configuration that cannot be used: one line naming the file and the key."""


ENV_PREFIX = "FGWP_"


def _env_overrides(data: dict[str, Any], environ: dict[str, str],
                   sources: dict[tuple[str, str], str] | None = None) -> dict[str, Any]:
    """Apply ``FGWP_<SECTION>__<KEY>`` variables; ``sources`` gets (section, key) -> variable."""
    for k, raw in environ.items():
        if not k.startswith(ENV_PREFIX) or "__" not in k:
            continue
        section, _, key = k[len(ENV_PREFIX):].lower().partition("__")
        try:
            value: Any = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # a bare string
        data.setdefault(section, {})[key] = value
        if sources is not None:
            sources[(section, key)] = k
    return data


def load_config(path: str | Path | None, environ: dict[str, str] | None = None) -> ServiceConfig:
    """The configuration from ``path`` (None: the defaults, the embedded demo fleet) plus the
    environment's overrides."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        p = Path(path)
        where = str(p)
        data = read_toml(p, ConfigError)
        base = p.parent
        ml = data.get("mavlink", {})
        if isinstance(ml, dict) and ml.get("signing_key_file"):
            ml["signing_key_file"] = str((base / ml["signing_key_file"]).resolve())
        wb = data.get("web", {})
        if isinstance(wb, dict) and wb.get("token_file"):
            wb["token_file"] = str((base / wb["token_file"]).resolve())
    sources: dict[tuple[str, str], str] = {}
    data = _env_overrides(data, dict(os.environ if environ is None else environ), sources)
    try:
        cfg = ServiceConfig.model_validate(data)
    except ValidationError as e:
        loc = tuple(str(x) for x in e.errors()[0]["loc"][:2])
        if loc in sources:  # the value came from the environment, not the file
            where = f"environment variable {sources[loc]}"  # type: ignore[index]
        raise ConfigError(one_line(e, where)) from None
    from .secret_files import private_file_problem

    for key, secret in (("mavlink.signing_key_file", cfg.mavlink.signing_key_file),
                        ("web.token_file", cfg.web.token_file)):
        if secret and (problem := private_file_problem(secret, key)):
            raise ConfigError(f"{where}: {problem}")
    if cfg.web.token_file and not Path(cfg.web.token_file).read_text(encoding="utf-8", errors="replace").strip():
        raise ConfigError(f"{where}: web.token_file: {cfg.web.token_file} is empty")
    return cfg
