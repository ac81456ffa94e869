"""The `fgwp-mav` command as a user runs it: a real process, exit codes, JSON, errors."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import cli, scenario_data

from fgwp_mav.cli import EXIT_INFEASIBLE, EXIT_USAGE

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "porto-city-park.json"


def run(*args, stdin=None):
    return subprocess.run(
        [sys.executable, "-m", "fgwp_mav.cli", *args],
        input=stdin,
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def write(tmp_path, data):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(data))
    return str(p)


def two_faps(snr=40.0, **radio):
    return scenario_data(
        [
            {"id": "a", "position": [-7, 0, 0], "snr_db": snr},
            {"id": "b", "position": [7, 0, 0], "snr_db": snr},
        ],
        radio=radio,
    )


def test_solve_example_table():
    r = run("solve", str(EXAMPLE))
    assert r.returncode == 0, r.stderr
    assert "FGW" in r.stdout and "fap5" in r.stdout and "optimal" in r.stdout


@pytest.mark.parametrize("method", ["exact", "slsqp", "gwp"])
def test_solve_json_each_method(method):
    r = run("solve", str(EXAMPLE), "--json", "--method", method)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["method"] == method and out["status"] == "optimal"
    assert len(out["faps"]) == 5 and len(out["position"]) == 3


def test_exit_2_infeasible(tmp_path):
    r = run("solve", write(tmp_path, two_faps(p_max_dbm=10.0)), "--json")
    assert r.returncode == 2
    out = json.loads(r.stdout)
    assert out["status"] == "infeasible" and set(out["underserved"]) == {"a", "b"}


def test_exit_3_over_capacity(tmp_path):
    data = two_faps()
    data["faps"][0] = {"id": "a", "position": [-7, 0, 0], "demand_bps": 5e8}
    r = run("solve", write(tmp_path, data), "--json")
    assert r.returncode == 3
    assert json.loads(r.stdout)["over_capacity"] == ["a"]


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"venue": {"min": [0,0,0], "max": [1,1,1]}, "faps": []}', "faps:"),
        (
            '{"venue": {"min": [0,0,0], "max": [1,1,1]}, "faps": [{"id": "x", '
            '"position": [0,0,0]}]}',
            "faps.0:",
        ),
        ('{"venue": {"min": [0,0,0], "max": [1,1,1]}, "fap": []}', "fap"),
        ('{"venue": ', "invalid JSON"),
        (
            '{"venue": {"min": [0,0,NaN], "max": [1,1,1]}, "faps": [{"id": "x", "position": '
            '[0,0,0], "snr_db": 3}]}',
            "venue.min.2",
        ),
    ],
)
def test_exit_1_bad_input_one_line(text, needle):
    r = run("solve", "-", stdin=text)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_missing_file():
    r = run("solve", "/no/such/file.json")
    assert r.returncode == 1 and "No such file" in r.stderr


def test_bench_smoke(tmp_path):
    r = run(
        "bench",
        "--sizes",
        "2,4",
        "--networks",
        "3",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--min-time-s",
        "0.01",
    )
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "bench.csv").open()))
    assert {(row["method"], row["n"]) for row in rows} == {
        (m, n) for m in ("exact", "slsqp", "gwp") for n in ("2", "4")
    }
    for row in rows:
        assert float(row["median_ms"]) > 0 and float(row["peak_mem_kib"]) > 0
        if row["method"] == "exact":
            assert float(row["time_ratio"]) == 1.0
        else:
            assert float(row["dp_min_db"]) >= -1.0  # baselines never far below exact
    assert (tmp_path / "bench.png").stat().st_size > 10_000
    md = (tmp_path / "bench.md").read_text()
    assert md.count("| exact |") == 2 and "| slsqp | 4 |" in md


def test_bench_skips_a_baseline_that_would_be_too_slow(tmp_path):
    r = run(
        "bench",
        "--sizes",
        "2,200",
        "--networks",
        "2",
        "--methods",
        "gwp",
        "--max-seconds",
        "0.5",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--no-plot",
        "--min-time-s",
        "0.01",
    )
    assert r.returncode == 0, r.stderr
    rows = {
        (row["method"], row["n"]): row for row in csv.DictReader((tmp_path / "bench.csv").open())
    }
    assert rows[("gwp", "200")]["note"].startswith("skipped")
    assert float(rows[("exact", "200")]["median_ms"]) > 0


def test_bad_bench_arguments():
    r = run("bench", "--sizes", "2,x")
    assert r.returncode == EXIT_USAGE == 64 and "comma-separated integers" in r.stderr


def test_bench_fleet_smoke(tmp_path):
    """A small real run: a second process plays 5 vehicles over UDP; every figure is checked."""
    r = cli(
        "bench-fleet", "--vehicles", "5", "--seconds", "0.5", "--out", str(tmp_path), timeout_s=120
    )
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "bench-fleet.json").read_text())
    assert res["notes"] == []
    assert res["decoder_alone_msgs_per_s"] > 1000 and res["link_in_process_msgs_per_s"] > 1000
    assert res["udp_msgs_handled"] > 100 and res["udp_msgs_handled"] <= res["udp_msgs_sent"]
    assert 9.0 <= res["setpoints_received_per_vehicle_per_s"] <= 11.0
    assert 0 < res["param_rtt_median_ms"] < 50 and len(res["param_all_confirmed_runs"]) == 15
    assert "PARAM_SET round trip" in r.stdout


def test_bench_fleet_bad_flags_exit_1_naming_the_flag():
    r = cli("bench-fleet", "--vehicles", "0", timeout_s=60)
    assert r.returncode == 1 and "--vehicles" in r.stderr and "Traceback" not in r.stderr


def test_usage_error_exits_64_not_the_infeasible_2(tmp_path):
    """argparse's usage error has its own code: 2 stays "infeasible" for solve and dispatch."""
    for args in (
        ("solve", "--method", "nearest", str(EXAMPLE)),
        ("dispatch", "--no-such-flag"),
        ("bench", "--networks", "0"),
        ("no-such-command",),
    ):
        r = run(*args)
        assert r.returncode == EXIT_USAGE, (args, r.returncode, r.stderr)
        assert "error:" in r.stderr and "Traceback" not in r.stderr
    r = run("solve", "--help")
    assert r.returncode == 0 and f"exits {EXIT_USAGE}" in r.stdout
    assert "{exact,slsqp,gwp}" in r.stdout  # the choices come from fgwp_mav.placement.METHODS
    r = run("solve", write(tmp_path, two_faps(p_max_dbm=10.0)), "--json")
    assert r.returncode == EXIT_INFEASIBLE != EXIT_USAGE
