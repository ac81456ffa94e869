"""The one configuration model family (issue 13, part 1): where a bad value came from (the file or
the environment), the scenario's radio model everywhere, the shared HOST:PORT type, and every key of
the service's and the sim's models in their reference files."""

from __future__ import annotations

import re
import types
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from fgwp_mav.scenario import Radio
from fgwp_mav.service.config import ConfigError, RadioCfg, ServiceConfig, load_config
from fgwp_mav.types import HostPort, Origin, StrictModel, parse_host_port
from sim.config import SimConfig, SimConfigError, parse_gcs_list
from sim.config import load_config as load_sim_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


# --- provenance: the file's path or the variable's name ------------------------------------------


def test_an_error_names_the_key_and_the_file_it_came_from(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text('[metrics]\nlisten = "nonsense"\n')
    with pytest.raises(ConfigError) as e:
        load_config(f, environ={})
    assert str(e.value) == f"{f}: metrics.listen: 'nonsense': expected HOST:PORT"


def test_an_error_names_the_environment_variable_it_came_from(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text('[radio]\nmcs_table = "vht20"\n')
    with pytest.raises(ConfigError) as e:
        load_config(f, environ={"FGWP_RADIO__MCS_TABLE": "vht999"})
    msg = str(e.value)
    assert (
        msg.startswith("environment variable FGWP_RADIO__MCS_TABLE: radio.mcs_table:")
        and "vht999" in msg
    )
    assert str(f) not in msg
    with pytest.raises(
        ConfigError,
        match="^environment variable FGWP_WEB__LISTEN: web.listen: '127.0.0.1:70000': port 70000",
    ):
        load_config(None, environ={"FGWP_WEB__LISTEN": "127.0.0.1:70000"})
    with pytest.raises(
        ConfigError, match="^environment variable FGWP_MAVLINK__BOGUS: mavlink.bogus: Extra"
    ):
        load_config(None, environ={"FGWP_MAVLINK__BOGUS": "1"})
    # a check across two keys names the file and the variable that took part
    with pytest.raises(
        ConfigError,
        match=f"^{re.escape(str(f))} with environment variable FGWP_RADIO__P_MIN_DBM: "
        "radio: p_min_dbm",
    ):
        load_config(f, environ={"FGWP_RADIO__P_MIN_DBM": "30"})


def test_a_nested_key_from_the_environment_names_its_own_variable():
    f = CONFIGS / "porto-city-park.toml"
    env = {"FGWP_VENUE__ORIGIN__LAT": "40.5", "FGWP_VENUE__ORIGIN__LON": "200"}
    with pytest.raises(
        ConfigError, match="^environment variable FGWP_VENUE__ORIGIN__LON: venue.origin.lon:"
    ):
        load_config(f, environ=env)
    cfg = load_config(
        f, environ={"FGWP_VENUE__ORIGIN__LAT": "40.5"}
    )  # over the file's origin, key by key
    assert (cfg.venue.origin.lat, cfg.venue.origin.lon) == (40.5, -8.679)


def test_a_bad_file_value_is_the_file_s_even_when_the_environment_sets_its_neighbours(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text('[mavlink]\nlinks = ["tcpout://127.0.0.1:99999"]\n')
    with pytest.raises(ConfigError, match=f"^{re.escape(str(f))}: mavlink.links.0:"):
        load_config(f, environ={"FGWP_MAVLINK__SYSTEM_ID": "254"})


def test_the_environment_overrides_the_file_with_nesting_lists_and_any_case(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text("[radio]\np_max_dbm = 30\n[fleet]\naccess_points = [2, 3]\n")
    env = {
        "FGWP_RADIO__P_MAX_DBM": "23.5",
        "FGWP_MAVLINK__PEERS": '["udpout:127.0.0.1:14551"]',  # JSON
        "FGWP_MAVLINK__LINKS": "['tcpout://127.0.0.1:5760']",  # a TOML literal, as before
        "fgwp_log__level": "debug",
        "FGWP_CONFIG": "elsewhere.toml",
        "OTHER": "x",
    }
    cfg = load_config(f, environ=env)
    assert cfg.radio.p_max_dbm == 23.5 and cfg.mavlink.peers == ["udpout:127.0.0.1:14551"]
    assert str(cfg.mavlink.links[0]) == "tcpout://127.0.0.1:5760" and cfg.log.level == "debug"
    assert cfg.fleet.access_points == [2, 3]
    assert (
        load_config(f, environ={"FGWP_FLEET__ACCESS_POINTS": "auto"}).fleet.access_points == "auto"
    )
    assert (
        type(cfg) is ServiceConfig
    )  # constructing a ServiceConfig in code never reads the environment


def test_secret_paths_in_the_file_are_relative_to_the_file(tmp_path):
    (tmp_path / "etc").mkdir()
    key = tmp_path / "etc" / "fleet.key"
    key.write_text("00" * 32)
    key.chmod(0o600)
    f = tmp_path / "etc" / "svc.toml"
    f.write_text('[mavlink]\nsigning_key_file = "fleet.key"\n')
    assert load_config(f, environ={}).mavlink.signing_key_file == str(key.resolve())


def test_a_missing_or_broken_file_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml", environ={})
    (tmp_path / "bad.toml").write_text("[radio\n")
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path / "bad.toml", environ={})
    assert str(e.value).startswith(str(tmp_path / "bad.toml")) and "\n" not in str(e.value)
    with pytest.raises(SimConfigError, match="no such file"):
        load_sim_config(tmp_path / "absent.toml")


# --- one radio model ------------------------------------------------------------------------------


def test_the_scenario_radio_is_the_one_radio_model(tmp_path):
    assert issubclass(RadioCfg, Radio) and set(RadioCfg.model_fields) - set(Radio.model_fields) == {
        "tx_power_param",
        "tx_power_component",
        "snr_margin_db",
    }
    assert SimConfig.model_fields["radio"].annotation is Radio
    f = tmp_path / "svc.toml"
    f.write_text('[radio]\nmcs_table = "vht999"\n')
    with pytest.raises(ConfigError, match="radio.mcs_table: unknown MCS table 'vht999'"):
        load_config(f, environ={})


def test_the_sim_refuses_p_min_above_p_max_naming_the_key(tmp_path):
    f = tmp_path / "sim.toml"
    f.write_text("[radio]\np_min_dbm = 25.0\np_max_dbm = 20.0\n")
    with pytest.raises(SimConfigError) as e:
        load_sim_config(f)
    assert str(e.value).startswith(
        f"{f}: radio:"
    ) and "p_min_dbm (25.0) must not exceed p_max_dbm" in str(e.value)
    f.write_text('[radio]\nmcs_table = "vht999"\n')
    with pytest.raises(SimConfigError, match="radio.mcs_table"):
        load_sim_config(f)
    f.write_text("[radio]\np_min_dbm = 5.0\np_max_dbm = 20.0\n")
    assert load_sim_config(f)[0].radio.p_min_dbm == 5.0


def test_the_evaluation_takes_the_scenario_radio_as_is():
    from fgwp_mav.evaluate.netsim import NetworkSetup

    setup = NetworkSetup(duration_s=2.0).with_radio(
        Radio(mcs_table="vht20", frequency_hz=5.18e9, noise_dbm=-90.0)
    )
    assert (setup.mcs_table, setup.frequency_hz, setup.noise_dbm, setup.duration_s) == (
        "vht20",
        5.18e9,
        -90.0,
        2.0,
    )


# --- the shared types -----------------------------------------------------------------------------


class _Listen(StrictModel):
    listen: HostPort


@pytest.mark.parametrize(
    "text, problem",
    [
        ("nonsense", "expected HOST:PORT"),
        ("host:", "expected HOST:PORT"),
        (":80", "expected HOST:PORT"),
        ("host:0", "port 0 is not in 1..65535"),
        ("host:65536", "port 65536"),
        ("a:1,b:2", "expected HOST:PORT"),
        ("host:-1", "expected HOST:PORT"),
    ],
)
def test_the_endpoint_type_refuses_what_is_not_host_port(text, problem):
    with pytest.raises(ValidationError, match=problem):
        _Listen(listen=text)
    with pytest.raises(ValueError):
        parse_host_port(text)


def test_the_endpoint_type_is_used_by_metrics_web_and_the_sim_gcs():
    assert _Listen(listen=" 127.0.0.1:9108 ").listen == "127.0.0.1:9108"
    assert parse_host_port("[::1]:8080") == ("::1", 8080)
    assert parse_host_port("127.0.0.1:0", allow_port_0=True) == ("127.0.0.1", 0)
    for section in ("metrics", "web"):
        with pytest.raises(ConfigError, match=f"{section}.listen: 'x:99999': port 99999"):
            load_config(None, environ={f"FGWP_{section.upper()}__LISTEN": "x:99999"})
    assert parse_gcs_list("127.0.0.1:14550, udpout://127.0.0.1:14560") == [
        ("127.0.0.1", 14550),
        ("127.0.0.1", 14560),
    ]
    with pytest.raises(ValueError, match="port 0"):
        parse_gcs_list("127.0.0.1:0")
    with pytest.raises(ValidationError, match="sim.gcs"):
        SimConfig.model_validate({"sim": {"gcs": "nowhere"}})


def test_the_origin_is_configuration_not_a_library_default():
    import dataclasses

    from fleet.fleet import FleetConfig

    with pytest.raises(ValidationError):
        Origin()  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="origin"):
        FleetConfig()  # type: ignore[call-arg]
    assert {
        f.name
        for f in dataclasses.fields(FleetConfig)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    } == {"origin"}
    with pytest.raises(ValidationError, match="lat"):
        Origin(lat=91.0, lon=0.0, alt=0.0)


# --- every key in the reference files -------------------------------------------------------------


def _models_in(annotation: object) -> list[type[BaseModel]]:
    """The pydantic models an annotation holds (``X | None``, ``list[X]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType, list):
        return [m for a in typing.get_args(annotation) for m in _models_in(a)]
    return []


def _blocks(text: str) -> dict[str, str]:
    """Section name -> the text of every ``[name]`` / ``[[name]]`` table (commented ones too);
    ``""`` -> the top-level keys before the first table."""
    out: dict[str, str] = {}
    name = ""
    for line in text.splitlines():
        m = re.match(r"^\s*#?\s*\[\[?([a-z_]+)\]\]?", line)
        if m:
            name = m.group(1)
        out[name] = out.get(name, "") + line + "\n"
    return out


def _missing(
    model: type[BaseModel], text: str, blocks: dict[str, str] | None, path: str
) -> list[str]:
    """Every key of ``model`` (recursively) with no ``key =`` line, commented or not, in ``text``;
    a top-level section's keys are looked for in its own table(s)."""
    out = []
    for name, field in model.model_fields.items():
        if not re.search(rf"(^|[\s{{,#(]){name}\s*=", text, re.M):
            out.append(f"{path}{name}")
        for sub in _models_in(field.annotation):
            if blocks is None:  # an inline table: its keys in the same text
                sub_text = text
            else:
                # a section: its own tables and those of the sections of the same model ([fgw],
                # [[fap]])
                sub_text = "".join(
                    blocks.get(other, "")
                    for other, f in model.model_fields.items()
                    if sub in _models_in(f.annotation)
                )
            out += _missing(sub, sub_text, None, f"{path}{name}.")
    return out


@pytest.mark.parametrize(
    "model, reference", [(ServiceConfig, "porto-city-park.toml"), (SimConfig, "sim-fleet.toml")]
)
def test_every_key_is_in_the_reference_config(model, reference):
    text = (CONFIGS / reference).read_text()
    blocks = _blocks(text)
    # sections appear as tables; top-level scalars in the preamble
    top = "".join(
        f"{name} =\n" for name, f in model.model_fields.items() if _models_in(f.annotation)
    ) + blocks.get("", "")
    assert _missing(model, top, blocks, "") == [], f"keys missing from configs/{reference}"


def test_the_key_walker_can_fail():
    assert _missing(RadioCfg, "frequency_hz = 1\n# noise_dbm = 2\n", None, "radio.") == [
        f"radio.{k}" for k in RadioCfg.model_fields if k not in ("frequency_hz", "noise_dbm")
    ]
    blocks = _blocks("[venue]\norigin = { lat = 1, lon = 2 }\nmin = []\nmax = []\n")
    assert _missing(ServiceConfig, "venue =\n", blocks, "")[:1] == ["venue.origin.alt"]


def test_the_reference_configs_load():
    assert load_config(CONFIGS / "porto-city-park.toml", environ={}).fleet.gateway == 1
    assert load_sim_config(CONFIGS / "sim-fleet.toml")[0].sim.seed == 7


# --- the safety rules' own keys -------------------------------------------------------------------


@pytest.mark.parametrize("separation_m", [0.0, -1.0])
def test_a_separation_that_would_switch_the_rule_off_is_refused(separation_m):
    """``min_separation_m`` 0 (or less) would let every setpoint through the last-line check."""
    with pytest.raises(ValidationError, match="min_separation_m"):
        ServiceConfig.model_validate({"planner": {"min_separation_m": separation_m}})
    assert ServiceConfig.model_validate({"planner": {"min_separation_m": 0.5}})


def test_a_venue_box_must_have_a_volume():
    with pytest.raises(ValidationError, match=r"min\.z \(25\.0\) must be below max\.z"):
        ServiceConfig.model_validate({"venue": {"min": [-1, -1, 25], "max": [1, 1, 25]}})
