"""The service's configuration: pydantic models loaded through pydantic-settings' sources, a TOML
file and ``FGWP_<SECTION>__<KEY>`` environment variables over it (e.g.
``FGWP_MAVLINK__LISTEN=udpin:0.0.0.0:14550``). Unknown keys and bad values fail at start-up with
one line naming the key and where the value came from (the file's path or the variable's name).

See ``configs/porto-city-park.toml`` for every key with its default.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, cast

from pydantic import (
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_serializer,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, EnvSettingsSource, SettingsConfigDict
from pydantic_settings.sources.utils import parse_env_vars

from fleet.link import parse_endpoint
from fleet.optional import MAVSDK_MISSING, mavsdk_installed
from fleet.transport import LinkUrlField

from ..scenario import Radio
from ..types import DEMO_ORIGIN, HostPort, Origin, Vec3, one_line, read_toml_file
from ..types import StrictModel as _Strict


class VenueCfg(_Strict):
    origin: Origin = (
        DEMO_ORIGIN  # documented default: the demo fleet's venue; a real venue sets its own
    )
    min: Vec3 = (-7.5, -7.5, 5.0)
    max: Vec3 = (7.5, 7.5, 25.0)

    @model_validator(mode="after")
    def _box(self) -> VenueCfg:
        for a, b, ax in zip(self.min, self.max, "xyz", strict=True):
            if not a < b:
                raise ValueError(f"min.{ax} ({a}) must be below max.{ax} ({b})")
        return self


class RadioCfg(Radio):
    """The scenario's radio model plus what only the service needs: the TX-power parameter it sets
    (name and component) and the SNR margin it plans with."""

    model_config = ConfigDict(frozen=False)  # as every other section (the scenario's is frozen)

    tx_power_param: str = Field("WIFI_TXPWR", min_length=1, max_length=16)
    tx_power_component: int = Field(191, ge=1, le=255)
    snr_margin_db: float = Field(0.0, ge=0)


class MavlinkCfg(_Strict):
    listen: str | None = "udpin:127.0.0.1:14550"
    peers: list[str] = []
    links: list[LinkUrlField] = Field(
        [], description="further links: udpin/udpout/tcpin/tcpout/serial URLs"
    )
    forward: list[LinkUrlField] = Field(
        [], description="every fleet frame goes out to these, unchanged"
    )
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
            raise ValueError(
                "listen cannot be udpout (a peer we send to: put it in peers or links)"
            )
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
    access_points: list[_SystemId] | Literal["auto"] = [2, 3, 4]
    heartbeat_timeout_s: float = Field(3.0, gt=0)
    position_stale_s: float = Field(3.0, gt=0)
    demand_stale_s: float = Field(5.0, gt=0)
    setpoint_rate_hz: float = Field(10.0, gt=2.0, le=100.0)
    altitude_frame: Literal["relative", "amsl"] = "relative"
    fgw_backend: Literal["mavlink", "mavsdk"] = "mavlink"
    # one MAVSDK URL per FGW with fgw_backend = "mavsdk": a string for one FGW, a list (as long as
    # ``gateway``, in its order) for several
    fgw_mavsdk_url: str | list[str] = "udpin://127.0.0.1:14541"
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

    @field_validator("fgw_mavsdk_url")
    @classmethod
    def _one_url_per_fgw(cls, v: str | list[str], info: ValidationInfo) -> str | list[str]:
        """A list has one URL per FGW; several FGWs through MAVSDK need the list (one MAVSDK
        instance and System each)."""
        gw = info.data.get("gateway")
        n = len(gw) if isinstance(gw, list) else 1
        if isinstance(v, list):
            if gw is not None and len(v) != n:
                raise ValueError(
                    f"{len(v)} URL(s) for the {n} FGW(s) of gateway = {gw}: one URL per FGW, "
                    "in the order of gateway"
                )
            if len(set(v)) != len(v):
                raise ValueError("the same URL twice: one MAVSDK connection per FGW")
        elif n > 1 and info.data.get("fgw_backend") == "mavsdk":
            raise ValueError(
                f'one URL for the {n} FGWs of gateway = {gw} with fgw_backend = "mavsdk": '
                "give a list, one URL per FGW, in the order of gateway"
            )
        return v

    @property
    def fgw_mavsdk_urls(self) -> list[str]:
        """Each FGW's MAVSDK URL, in ``gateways`` order."""
        v = self.fgw_mavsdk_url
        return list(v) if isinstance(v, list) else [v]

    _gateways: list[int] = PrivateAttr(default_factory=list)

    @field_serializer("gateway")
    def _dump_gateways(self, v: int) -> int | list[int]:
        """Dumped as configured: the list with several FGWs (re-validation keeps them all)."""
        return self.gateways if len(self.gateways) > 1 else v

    @property
    def allowed_systems(self) -> frozenset[int] | None:
        """The systems the fleet link accepts frames from: every FGW and every FAP; None (any)
        with ``access_points = "auto"``. The daemon and the replay both read it."""
        if self.access_points == "auto":
            return None
        return frozenset([*self.gateways, *self.access_points])

    @property
    def gateway_id(self) -> int:
        """``gateway`` as read after validation: the first FGW's system id, always an int
        (``_ids`` below keeps the list in ``gateways``; the list form is input only)."""
        return cast(int, self.gateway)

    @property
    def gateways(self) -> list[int]:
        """Every FGW's system id (``gateway`` is the first)."""
        return list(self._gateways) or [int(self.gateway)]  # type: ignore[arg-type]

    @model_validator(mode="after")
    def _ids(self) -> FleetCfg:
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
    power_threshold_db: float = Field(
        0.5, ge=0, description="no re-dispatch for smaller power changes"
    )
    demand_change_ratio: float = Field(
        0.1, ge=0, description="a relative demand change that triggers a plan at once"
    )
    target_move_m: float = Field(
        0.5, ge=0, description="a FAP target move that triggers a plan at once"
    )
    stale_demand: Literal["last", "exclude"] = "last"
    stale_demand_max_s: float = Field(
        30.0, gt=0, description="with 'last': beyond this age the FAP is excluded"
    )
    move_rule: Literal["calm", "optimal"] = Field(
        "calm",
        description="calm: the FGW moves only when its position no longer serves the plan or the "
        "move saves power_threshold_db; optimal: always to the max-margin point",
    )
    stay_margin_db: float = Field(
        0.0, ge=0, description="calm: every FAP needs this margin at the FGW's position to stay"
    )
    mcs_down_ratio: float = Field(
        0.1, ge=0, lt=1, description="a FAP steps down an MCS only this far below the threshold"
    )
    solver_kernel: Literal["numpy", "numba"] = Field(
        "numpy",
        description="numba: the exact solver's compiled kernels (the 'fast' extra), loaded once at "
        "start-up (about 1 s, 10-15 s the first time after an install); numpy: no numba",
    )
    # plausibility gates (see docs/reliability.md): what the air says is checked before it is
    # planned for
    max_distance_from_venue_m: float = Field(
        100.0, gt=0, description="a FAP farther from the venue box is left out"
    )
    max_speed_m_s: float = Field(
        30.0, gt=0, description="a FAP jumping faster than this is left out"
    )
    max_demand_factor: float = Field(
        2.0, ge=1.0, description="a demand above this x the MCS table's top rate is dropped"
    )


class DispatchCfg(_Strict):
    arrival_tolerance_m: float = Field(0.3, gt=0)
    waypoint_settle_speed_m_s: float = Field(
        0.25,
        gt=0,
        description="at a detour's waypoint the next leg is sent only once the FGW is within "
        "arrival_tolerance_m and its own speed estimate is at most this: a FGW that turns "
        "at speed carries on past the waypoint, off the legs the separation was checked on",
    )
    arrival_timeout_s: float = Field(60.0, gt=0)
    mode_timeout_s: float = Field(3.0, gt=0)
    lost_fgw_policy: Literal["hold", "p_max"] = "hold"
    dry_run: bool = Field(
        False,
        description="plan, read and show everything, command nothing: the fleet link refuses "
        "every frame that could change a vehicle, and each plan is logged as what it would do",
    )


class LogCfg(_Strict):
    decision_log: str | None = "decisions.jsonl"
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["text", "json"] = "text"
    tlog_dir: str | None = None  # record every MAVLink frame received and sent here (.tlog files)
    tlog_max_mb: float = Field(100.0, gt=0, description="a new tlog file beyond this size")
    tlog_keep: int = Field(
        20, ge=1, description="tlog files kept in tlog_dir (the oldest are deleted)"
    )
    tlog_min_free_mb: float = Field(
        200.0, ge=0, description="recording stops below this free disk space"
    )
    tlog_mode: Literal["always", "while_armed"] = "always"
    decision_log_max_mb: float = Field(
        64.0, gt=0, description="rotate the decision log beyond this size"
    )
    decision_log_keep: int = Field(
        5, ge=0, le=1000, description="rotated files kept (decisions.jsonl.1 ...)"
    )
    decision_log_full_every: int = Field(
        60, ge=1, description="a full snapshot line at least every N lines"
    )
    decision_log_buffer_lines: int = Field(
        10000, ge=1, description="lines held while the disk refuses them"
    )


class MetricsCfg(_Strict):
    listen: HostPort | None = None  # HOST:PORT for a Prometheus text endpoint


class WebCfg(_Strict):
    listen: HostPort | None = (
        None  # HOST:PORT of the operator's page and JSON API (off when absent)
    )
    token_file: str | None = None  # required when listen is not loopback; not world-readable

    @model_validator(mode="after")
    def _exposed(self) -> WebCfg:
        if self.listen is not None:
            from ..types import parse_host_port
            from .web import is_loopback

            host, _ = parse_host_port(self.listen)
            if not is_loopback(host) and not self.token_file:
                raise ValueError(f"listen {self.listen!r} is not loopback: set web.token_file")
        return self


class SafetyCfg(_Strict):
    override_resume: Literal["mode", "never"] = Field(
        "mode",
        description="after an operator override: 'mode' resumes when the FGW is put back in "
        "OFFBOARD/GUIDED (position confirmed); 'never' until the daemon is restarted",
    )
    failsafe_policy: Literal["warn", "require"] = Field(
        "warn",
        description="'require': a FGW whose setpoint-loss action is none, whose GCS failsafe is "
        "off or whose SYSID_MYGCS is not our system_id is not flown",
    )
    fence: Literal["off", "check", "upload"] = Field(
        "check",
        description="the venue as the FGW's geofence: 'check' reads it back and reports, 'upload' "
        "sends it (and the altitude limits) and compares before the first setpoint",
    )
    fgw_battery_min_pct: float = Field(
        25.0, ge=0, le=100, description="below it: alarm, the FGW is sent nowhere new"
    )
    preflight_timeout_s: float = Field(
        10.0, gt=0, description="for the audit's parameter reads and the fence transfer"
    )
    fence_margin_m: float = Field(
        2.0, ge=0, description="the uploaded fence: the venue box grown by this, up and sideways"
    )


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

    @model_validator(mode="after")
    def _dry_run_backend(self) -> ServiceConfig:
        problem = dry_run_problem(self)
        if problem is not None:
            raise ValueError(problem)
        return self

    @model_validator(mode="after")
    def _own_id(self) -> ServiceConfig:
        """The service's own system id is none of the fleet's: the link drops every frame carrying
        it as another ground station's (or our own echo), so that UAV would never be heard."""
        own, f = self.mavlink.system_id, self.fleet
        if own in f.gateways:
            raise ValueError(
                f"mavlink.system_id {own} is also the FGW's (fleet.gateway): use another id"
            )
        if isinstance(f.access_points, list) and own in f.access_points:
            raise ValueError(
                f"mavlink.system_id {own} is also a FAP's (fleet.access_points): use another id"
            )
        return self


def dry_run_problem(cfg: ServiceConfig) -> str | None:
    """Why ``cfg`` cannot run dry (None: it can). MAVSDK commands the FGW over its own connection,
    past the fleet link's read-only send path, so a dry run refuses ``fgw_backend = "mavsdk"``."""
    if cfg.dispatch.dry_run and cfg.fleet.fgw_backend == "mavsdk":
        return (
            'dispatch.dry_run: not with fleet.fgw_backend = "mavsdk" (MAVSDK commands the FGW past '
            'the read-only fleet link); set fgw_backend = "mavlink" for the dry run'
        )
    return None


def with_dry_run(cfg: ServiceConfig) -> ServiceConfig:
    """``cfg`` with ``[dispatch] dry_run = true`` (``--dry-run``); :class:`ConfigError` when it
    cannot run dry (:func:`dry_run_problem`)."""
    out = cfg.model_copy(deep=True)
    out.dispatch.dry_run = True
    problem = dry_run_problem(out)
    if problem is not None:
        raise ConfigError(problem)
    return out


class ConfigError(ValueError):
    """A configuration that cannot be used: one line naming the file and the key."""


ENV_PREFIX = "FGWP_"
ENV_NESTED_DELIMITER = "__"


class ServiceSettings(BaseSettings, ServiceConfig):
    """The pydantic-settings view of :class:`ServiceConfig`: ``FGWP_`` variables, ``__`` nesting,
    names case-insensitive. :func:`load_config` reads its sources (the TOML file, then the
    environment over it) and validates the merged tables as a plain :class:`ServiceConfig`, so that
    constructing a ``ServiceConfig`` in code never reads the process environment."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_NESTED_DELIMITER,
        case_sensitive=False,
        extra="forbid",
        allow_inf_nan=False,
    )


class _EnvSource(EnvSettingsSource):
    """The environment source over a given mapping (``load_config``'s ``environ``), a list or table
    written as JSON or as a TOML literal (``["udpout:127.0.0.1:14551"]``, ``{ lat = 41.1 }``)."""

    def __init__(self, environ: Mapping[str, str]) -> None:
        self._environ = environ
        super().__init__(ServiceSettings)

    def _load_env_vars(self) -> Mapping[str, str | None]:
        return parse_env_vars(self._environ, False, False, None)

    def decode_complex_value(self, field_name: str, field: FieldInfo, value: Any) -> Any:
        try:
            return super().decode_complex_value(field_name, field, value)
        except ValueError:
            try:
                return tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                return value  # a bare string: the model says what it should have been


def _env_variables(environ: Mapping[str, str]) -> dict[tuple[str, ...], str]:
    """The key path (``("venue", "origin", "lat")``) -> the ``FGWP_VENUE__ORIGIN__LAT`` variable."""
    out: dict[tuple[str, ...], str] = {}
    for k in environ:
        if k.upper().startswith(ENV_PREFIX) and ENV_NESTED_DELIMITER in k:
            out[tuple(k[len(ENV_PREFIX) :].lower().split(ENV_NESTED_DELIMITER))] = k
    return out


def _provenance(loc: tuple[str, ...], where: str, variables: dict[tuple[str, ...], str]) -> str:
    """Where the value at ``loc`` came from: the variable that set it (or a table around it), else
    ``where`` (the file), naming the variables that set keys inside it (a check across keys)."""
    for n in range(len(loc), 0, -1):
        if loc[:n] in variables:
            return f"environment variable {variables[loc[:n]]}"
    inside = sorted(v for path, v in variables.items() if path[: len(loc)] == loc)
    return f"{where} with environment variable {', '.join(inside)}" if inside else where


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v
    return base


def load_config(path: str | Path | None, environ: Mapping[str, str] | None = None) -> ServiceConfig:
    """The configuration from ``path`` (None: the defaults, the embedded demo fleet) plus the
    environment's overrides (``environ``, default ``os.environ``). ``signing_key_file`` and
    ``token_file`` set in the file are relative to the file; raises :class:`ConfigError`."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        p = Path(path)
        where = str(p)
        data = read_toml_file(p, ConfigError)
        base = p.parent
        for section, key in (("mavlink", "signing_key_file"), ("web", "token_file")):
            sec = data.get(section, {})
            if isinstance(sec, dict) and isinstance(sec.get(key), str) and sec[key]:
                sec[key] = str((base / sec[key]).resolve())
    env = dict(os.environ if environ is None else environ)
    variables = _env_variables(env)
    for key_path, name in sorted(variables.items()):  # a misspelt section is not ignored
        if key_path[0] not in ServiceConfig.model_fields:
            raise ConfigError(
                f"environment variable {name}: {key_path[0]}: not a section of the configuration "
                f"({', '.join(ServiceConfig.model_fields)})"
            )
    data = _merge(data, _EnvSource(env)())
    try:
        cfg = ServiceConfig.model_validate(data)
    except ValidationError as e:
        where = _provenance(tuple(str(x) for x in e.errors()[0]["loc"]), where, variables)
        raise ConfigError(one_line(e, where)) from None
    from .secret_files import private_file_problem

    for key, secret in (
        ("mavlink.signing_key_file", cfg.mavlink.signing_key_file),
        ("web.token_file", cfg.web.token_file),
    ):
        if secret and (problem := private_file_problem(secret, key)):
            raise ConfigError(f"{where}: {problem}")
    if (
        cfg.web.token_file
        and not Path(cfg.web.token_file).read_text(encoding="utf-8", errors="replace").strip()
    ):
        raise ConfigError(f"{where}: web.token_file: {cfg.web.token_file} is empty")
    return cfg
