"""`fgwp-mav evaluate`: traffic, planning, the resumable store and the report (pure), then ns-3
itself, the sweep as a real process on a local pool, and Dask on a LocalCluster (marked ``ns3``)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import make_scenario

from fgwp_mav.evaluate import report
from fgwp_mav.evaluate.netsim import FlowResult, NetworkSetup, RunResult, RunSpec
from fgwp_mav.evaluate.sweep import (
    ALL_METHODS,
    EvaluationError,
    NetworkCase,
    RunStore,
    Settings,
    bench_cases,
    plan_runs,
    run_evaluation,
    traffic_demand_bps,
)
from fgwp_mav.placement import solve
from fgwp_mav.radio import k_db, max_distance_m
from fgwp_mav.scenario import Scenario

REPO = Path(__file__).resolve().parents[1]


def _scenario(faps: list[dict], p_max: float = 20.0) -> Scenario:
    return make_scenario(faps, [-50, -50, 0], [50, 50, 40], radio={"p_max_dbm": p_max})


# --- pure parts: no ns-3 -------------------------------------------------------------------------


def test_noise_figure_makes_ns3_noise_the_scenario_noise() -> None:
    # independent: kTB at 290 K over 160 MHz is -91.934 dBm, so -85 dBm needs a 6.934 dB figure
    ktb_dbm = 10 * math.log10(1.380649e-23 * 290 * 160e6) + 30
    assert NetworkSetup(noise_dbm=-85.0).noise_figure_db() == pytest.approx(
        -85.0 - ktb_dbm, abs=1e-9
    )
    assert NetworkSetup(noise_dbm=-85.0).noise_figure_db() == pytest.approx(6.934, abs=1e-3)
    assert NetworkSetup(mcs_table="vht20", noise_dbm=-95.0).noise_figure_db() == pytest.approx(
        -95.0 - (10 * math.log10(1.380649e-23 * 290 * 20e6) + 30), abs=1e-9
    )
    assert NetworkSetup(implementation_loss_db=10.0).noise_figure_db() == pytest.approx(
        16.934, abs=1e-3
    )
    with pytest.raises(ValueError, match="implementation_loss_db"):
        NetworkSetup(implementation_loss_db=-1.0)
    with pytest.raises(ValueError, match="mcs_table"):
        NetworkSetup(mcs_table="he160")
    with pytest.raises(ValueError, match="packet_size_bytes"):
        NetworkSetup(packet_size_bytes=70000)


def test_traffic_demand_is_the_fap_demand_or_load_times_the_fair_share() -> None:
    sc = _scenario(
        [
            {"id": "a", "position": [1, 0, 10], "snr_db": 27.0},  # MCS 5: 468 Mbit/s
            {"id": "b", "position": [-1, 0, 10], "snr_db": 39.9},  # MCS 8: 702 Mbit/s
            {"id": "c", "position": [0, 1, 10], "snr_db": 11.0},  # MCS 0: 58.5 Mbit/s
            {"id": "d", "position": [0, -1, 10], "demand_bps": 33e6},
        ]
    )
    assert traffic_demand_bps(sc, 0.5) == pytest.approx(
        [0.5 * 468e6 / 4, 0.5 * 702e6 / 4, 0.5 * 58.5e6 / 4, 33e6]
    )
    assert traffic_demand_bps(sc, 1.0)[3] == 33e6  # a stated demand is not scaled
    low = _scenario([{"id": "weak", "position": [1, 0, 10], "snr_db": 9.0}])
    with pytest.raises(EvaluationError, match="'weak'"):
        traffic_demand_bps(low, 0.5)


def test_bench_cases_do_not_depend_on_the_sizes_asked_for() -> None:
    a = bench_cases([4], 2, seed=7)
    b = bench_cases([2, 4, 6], 2, seed=7)
    assert [c.name for c in a] == ["N4-01", "N4-02"]
    same = {c.name: c for c in b}
    for c in a:
        assert same[c.name].scenario == c.scenario
    assert bench_cases([4], 1, seed=8)[0].scenario != a[0].scenario


def test_plan_runs_places_every_method_and_the_baselines_follow_their_definition() -> None:
    case = bench_cases([6], 1, seed=3)[0]
    planned = plan_runs([case], ALL_METHODS, [1, 2], Settings())
    assert len(planned) == len(ALL_METHODS) * 2
    assert [p.run for p in planned] == [1] * 5 + [
        2
    ] * 5  # run-major: a partial sweep covers every method
    by = {(p.method, p.run): p for p in planned}
    exact = solve(case.scenario, "exact")
    centroid = np.mean([f.position for f in case.scenario.faps], axis=0)
    assert by["exact", 1].spec.fgw_position_m == pytest.approx(exact.position)
    assert by["exact", 1].spec.tx_power_dbm == exact.dispatch_tx_power_dbm
    assert by["exact", 1].served_by_model == 6
    assert by["centroid_pmax", 1].spec.fgw_position_m == pytest.approx(centroid)
    assert by["centroid_pmax", 1].spec.tx_power_dbm == case.scenario.radio.p_max_dbm
    assert by["centroid_exact_power", 1].spec.fgw_position_m == pytest.approx(centroid)
    assert by["centroid_exact_power", 1].spec.tx_power_dbm == exact.dispatch_tx_power_dbm
    # exact's power is the least that serves all: at the centroid it leaves someone short
    assert by["centroid_exact_power", 1].served_by_model < 6
    assert by["exact", 1].spec.rng_run == 1 and by["exact", 2].spec.rng_run == 2
    assert by["exact", 1].digest != by["exact", 2].digest
    with pytest.raises(EvaluationError, match="'nearest'"):
        plan_runs([case], ["exact", "nearest"], [1], Settings())
    with pytest.raises(EvaluationError, match="RngRun"):
        plan_runs([case], ["exact"], [0], Settings())


def _fake_result(spec: RunSpec, delivered: float = 1.0, delay_s: float = 0.002) -> RunResult:
    flows = tuple(
        FlowResult(
            fap_id=i,
            demand_bps=d,
            tx_packets=1000,
            rx_packets=int(1000 * delivered),
            throughput_bps=d * delivered,
            mean_delay_s=delay_s,
        )
        for i, d in zip(spec.fap_ids, spec.demand_bps, strict=True)
    )
    return RunResult(
        flows=flows,
        offered_bps=sum(spec.demand_bps),
        throughput_bps=sum(spec.demand_bps) * delivered,
        mean_delay_s=delay_s,
        events_wall_s=0.1,
    )


def test_store_keeps_finished_runs_drops_a_torn_line_and_refuses_other_settings(
    tmp_path: Path,
) -> None:
    planned = plan_runs(bench_cases([4], 1, seed=1), ["exact", "gwp"], [1, 2], Settings())
    store = RunStore(tmp_path, Settings())
    for p in planned[:3]:
        store.append(p, _fake_result(p.spec))
    # one writer at a time; a read-only store (--report-only) may look on
    with pytest.raises(EvaluationError, match="another sweep is writing"):
        RunStore(tmp_path, Settings())
    assert len(RunStore(tmp_path, Settings(), read_only=True).records) == 3
    store.close()
    with open(tmp_path / "runs.jsonl", "ab") as fh:  # a crash in the middle of a line
        fh.write(b'{"case": "N4-01", "method": "gwp", "ru')
    peek = RunStore(tmp_path, Settings(), read_only=True)
    assert len(peek.records) == 3 and not (tmp_path / "runs.jsonl").read_bytes().endswith(b"\n")
    with pytest.raises(EvaluationError, match="read-only"):
        peek.append(planned[3], _fake_result(planned[3].spec))
    again = RunStore(tmp_path, Settings())
    assert [again.done(p) for p in planned] == [True, True, True, False]
    assert (
        (tmp_path / "runs.jsonl").read_bytes().endswith(b"\n")
    )  # the writer cuts the torn line off
    again.append(planned[3], _fake_result(planned[3].spec))
    again.close()
    # a damaged line in the middle is skipped and counted, not fatal, and stays in the file
    lines = (tmp_path / "runs.jsonl").read_text().splitlines(keepends=True)
    (tmp_path / "runs.jsonl").write_text(lines[0] + "{not json}\n" + "".join(lines[1:]))
    damaged = RunStore(tmp_path, Settings())
    assert len(damaged.records) == 4 and damaged.unreadable_lines == 1
    assert "{not json}" in (tmp_path / "runs.jsonl").read_text()
    # a run of a changed network is not reused, even under the same key
    moved = replace(
        planned[0], spec=replace(planned[0].spec, tx_power_dbm=planned[0].spec.tx_power_dbm + 1)
    )
    assert moved.key == planned[0].key and not damaged.done(moved)
    damaged.close()
    with pytest.raises(EvaluationError, match=r"setup\.duration_s: stored 5\.0, now 2\.0"):
        RunStore(tmp_path, Settings(setup=NetworkSetup(duration_s=2.0)))
    with pytest.raises(EvaluationError, match="load"):
        RunStore(tmp_path, Settings(load=0.8))
    # a manifest written before a setup field existed still matches while that field is at its
    # default
    manifest = json.loads((tmp_path / "evaluation.json").read_text())
    del manifest["settings"]["setup"]["implementation_loss_db"]
    (tmp_path / "evaluation.json").write_text(json.dumps(manifest))
    old = RunStore(tmp_path, Settings())
    assert len(old.records) == 4
    old.close()
    with pytest.raises(EvaluationError, match="implementation_loss_db: stored 0.0, now 10.0"):
        RunStore(tmp_path, Settings(setup=NetworkSetup(implementation_loss_db=10.0)))
    RunStore(tmp_path, Settings(load=0.8), restart=True).close()
    assert not (tmp_path / "runs.jsonl").exists()


def test_run_evaluation_reports_each_failed_run_and_keeps_the_rest(
    tmp_path: Path, monkeypatch
) -> None:
    import fgwp_mav.evaluate.sweep as sweep

    planned = plan_runs(bench_cases([4], 1, seed=1), ["exact", "gwp"], [1], Settings())

    def fake_local(specs, workers):
        for p, spec in specs:
            yield p, (RuntimeError("ns-3 aborted") if p.method == "gwp" else _fake_result(spec))

    real_local = sweep._local_results
    monkeypatch.setattr(sweep, "_local_results", fake_local)
    store = RunStore(tmp_path, Settings())
    seen = []
    out = run_evaluation(planned, store, progress=lambda d, t, w: seen.append((d, t)))
    store.close()
    assert out.ran == 1 and out.reused == 0
    assert out.failed == [(("N4-01", "gwp", 1), "RuntimeError: ns-3 aborted")]
    assert [r["method"] for r in out.records] == ["exact"]
    assert seen[-1] == (2, 2)
    # without ns-3, a local sweep stops at once with what to install (not one failure per run)
    import importlib.util

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "ns" else real_find_spec(name, *a),
    )
    monkeypatch.setattr(sweep, "_local_results", real_local)
    with pytest.raises(EvaluationError, match=r"fgwp-mav\[evaluate\]"):
        run_evaluation(planned, RunStore(tmp_path / "none", Settings()))
    monkeypatch.setattr(importlib.util, "find_spec", real_find_spec)
    # the next call only retries the failed run
    monkeypatch.setattr(
        sweep, "_local_results", lambda specs, workers: ((p, _fake_result(s)) for p, s in specs)
    )
    out = run_evaluation(planned, RunStore(tmp_path, Settings()))
    assert (out.ran, out.reused, out.failed) == (1, 1, [])


def test_summary_figures_from_known_records(tmp_path: Path) -> None:
    planned = plan_runs(bench_cases([4], 1, seed=1), ["exact", "centroid_pmax"], [1, 2], Settings())
    recs = []
    store = RunStore(tmp_path, Settings())
    for p in planned:
        good = p.method == "exact" or p.run == 1
        recs.append(
            store.append(
                p, _fake_result(p.spec, delivered=1.0 if good else 0.5, delay_s=0.001 * p.run)
            )
        )
    store.close()
    rows = {r.method: r for r in report.summarize(recs)}
    ex, cp = rows["exact"], rows["centroid_pmax"]
    assert ex.runs == cp.runs == 2
    assert ex.delivered_ratio == pytest.approx(1.0) and cp.delivered_ratio == pytest.approx(0.75)
    assert ex.runs_all_served == 1.0 and cp.runs_all_served == 0.5
    assert cp.median_power_dbm == 30.0 and cp.mean_power_mw == pytest.approx(1000.0)
    assert ex.mean_power_mw == pytest.approx(10 ** (planned[0].spec.tx_power_dbm / 10))
    assert ex.median_delay_ms == pytest.approx(1.5)
    assert cp.throughput_mbps == pytest.approx(0.75 * cp.offered_mbps)
    report.write_runs_csv(recs, tmp_path / "runs.csv")
    report.write_flows_csv(recs, tmp_path / "flows.csv")
    report.write_summary(list(rows.values()), tmp_path / "s.csv", tmp_path / "s.md", "t")
    lines = (tmp_path / "runs.csv").read_text().splitlines()
    assert len(lines) == 1 + 4 and lines[0].startswith("case,n,method,run")
    assert len((tmp_path / "flows.csv").read_text().splitlines()) == 1 + 4 * 4
    assert "| centroid_pmax | 4 | 2 | 30 | 1000.0 |" in (tmp_path / "s.md").read_text()
    for png in report.write_plots(recs, tmp_path, "t"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _cli(*args: str, cwd: Path | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fgwp_mav.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def test_cli_bad_input_names_the_field(tmp_path: Path) -> None:
    r = _cli("evaluate", "--load", "0", "--out", str(tmp_path))
    assert r.returncode == 1 and "load 0.0" in r.stderr
    r = _cli("evaluate", "--methods", "exact,nearest", "--out", str(tmp_path))
    assert r.returncode == 64 and "nearest" in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"venue": {"min": [0, 0, 0], "max": [1, 1, 1]}, "faps": [{"id": "x"}]})
    )
    r = _cli("evaluate", "--scenario", str(bad), "--out", str(tmp_path))
    assert r.returncode == 1 and "faps.0.position" in r.stderr
    # settings other than the stored runs' are refused, naming what differs
    store = RunStore(tmp_path / "o", Settings())
    p = plan_runs(bench_cases([2], 1, seed=2024), ["exact"], [1], Settings())[0]
    store.append(p, _fake_result(p.spec))
    store.close()
    r = _cli(
        "evaluate",
        "--sizes",
        "2",
        "--networks",
        "1",
        "--runs",
        "1",
        "--load",
        "0.7",
        "--out",
        str(tmp_path / "o"),
        "--report-only",
    )
    assert r.returncode == 1 and "load: stored 0.5, now 0.7" in r.stderr
    r = _cli(
        "evaluate",
        "--sizes",
        "2",
        "--networks",
        "1",
        "--runs",
        "1",
        "--methods",
        "exact",
        "--out",
        str(tmp_path / "o"),
        "--report-only",
        "--no-plot",
    )
    assert r.returncode == 0, r.stderr
    assert "1 of 1 runs are in" in r.stderr and (tmp_path / "o" / "summary.md").exists()


# --- ns-3 ----------------------------------------------------------------------------------------

ns3 = pytest.mark.ns3


@ns3
def test_ns3_friis_is_the_placement_link_budget() -> None:
    from fgwp_mav.evaluate.netsim import friis_rx_power_dbm
    from fgwp_mav.radio import free_space_path_loss_db

    for d, f in [(1.0, 5.25e9), (8.1, 5.25e9), (72.0, 5.25e9), (30.0, 5.18e9)]:
        assert friis_rx_power_dbm(20.0, d, f) == pytest.approx(
            20.0 - float(free_space_path_loss_db(d, f)), abs=1e-9
        )


@ns3
def test_ns3_run_delivers_in_range_loses_out_of_range_and_is_repeatable() -> None:
    from fgwp_mav.evaluate.netsim import simulate

    k = k_db(5.25e9, -85.0)
    setup = NetworkSetup(duration_s=0.5)
    near = float(max_distance_m(10.0, 20.0, k))  # SNR 20 dB at 10 dBm
    far = float(max_distance_m(10.0, 0.0, k))  # SNR 0 dB: below what any MCS decodes
    spec = RunSpec(
        ("near", "far", "mid"),
        ((near, 0.0, 10.0), (-far, 0.0, 10.0), (0.0, 5.0, 10.0)),
        (40e6, 5e6, 80e6),
        (0.0, 0.0, 10.0),
        10.0,
        1,
        setup,
    )
    r = simulate(spec)
    near_f, far_f, mid_f = r.flows
    for f in (near_f, mid_f):
        assert f.rx_packets >= 0.99 * f.tx_packets > 0
        # Poisson traffic: within 10 % of the demand over half a second (sd ~ 1.5-2 %)
        assert f.throughput_bps == pytest.approx(f.demand_bps, rel=0.10)
        assert 0 < f.mean_delay_s < 0.05
    assert far_f.tx_packets > 100 and far_f.rx_packets == 0 and math.isnan(far_f.mean_delay_s)
    assert r.throughput_bps == pytest.approx(near_f.throughput_bps + mid_f.throughput_bps, rel=0.02)
    again = simulate(spec)
    assert [f.rx_packets for f in again.flows] == [f.rx_packets for f in r.flows]
    other = simulate(replace(spec, rng_run=2))
    assert [f.tx_packets for f in other.flows] != [f.tx_packets for f in r.flows]
    with pytest.raises(ValueError, match="far"):
        simulate(replace(spec, demand_bps=(1e6, 0.0, 1e6)))
    with pytest.raises(ValueError, match="tx_power_dbm"):
        simulate(replace(spec, tx_power_dbm=float("nan")))
    with pytest.raises(ValueError, match="finite"):
        simulate(replace(spec, fgw_position_m=(0.0, float("inf"), 1.0)))


@ns3
def test_ns3_rate_follows_the_snr() -> None:
    """One saturated FAP: more SNR, a higher MCS, more throughput (IdealWifiManager)."""
    from fgwp_mav.evaluate.netsim import simulate

    k = k_db(5.25e9, -85.0)
    setup = NetworkSetup(duration_s=0.2)
    got = []
    for snr in (8.0, 20.0, 40.0):
        d = float(max_distance_m(10.0, snr, k))
        r = simulate(RunSpec(("a",), ((d, 0.0, 10.0),), (900e6,), (0.0, 0.0, 10.0), 10.0, 1, setup))
        got.append(r.throughput_bps)
    assert got[0] < got[1] < got[2]
    assert got[2] < 780e6  # never above the top 1-SS, 160 MHz, 800 ns PHY rate
    # 10 dB of implementation loss: 8 dB by the link budget is -2 dB at the decoder, nothing decodes
    lossy = NetworkSetup(duration_s=0.2, implementation_loss_db=10.0)
    from fgwp_mav.evaluate.netsim import link_curve

    (_, at8), (_, at20) = link_curve([8.0, 20.0], lossy)
    assert at8 == 0.0 and 0 < at20 < got[1]


@ns3
def test_evaluate_link_prints_the_curve_and_writes_csv(tmp_path: Path) -> None:
    r = _cli(
        "evaluate-link",
        "--snr-range",
        "3:5",
        "--csv",
        str(tmp_path / "c.csv"),
        "--duration-s",
        "0.05",
    )
    assert r.returncode == 0, r.stderr
    rows = (tmp_path / "c.csv").read_text().splitlines()
    assert rows[0] == "snr_db,table_mcs,table_phy_mbps,ns3_udp_mbps" and len(rows) == 4
    assert (
        float(rows[1].split(",")[3]) == 0.0 and float(rows[3].split(",")[3]) > 50
    )  # 3 dB: nothing; 5 dB: MCS 1
    r = _cli("evaluate-link", "--snr-range", "9:3")
    assert r.returncode == 64 and "LOW must not exceed HIGH" in r.stderr


@ns3
def test_evaluate_process_pool_end_to_end_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    args = [
        "evaluate",
        "--sizes",
        "4",
        "--networks",
        "1",
        "--runs",
        "2",
        "--duration-s",
        "0.3",
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    assert "10 runs simulated, 0 kept" in r.stderr
    for name in (
        "runs.csv",
        "flows.csv",
        "summary.csv",
        "summary.md",
        "throughput_ccdf.png",
        "delay_cdf.png",
        "power_throughput.png",
    ):
        assert (out / name).stat().st_size > 0, name
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 11
    recs = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    assert {r["method"] for r in recs} == set(ALL_METHODS) and {r["run"] for r in recs} == {1, 2}
    exact = [r for r in recs if r["method"] == "exact"]
    assert all(
        f["rx_packets"] >= 0.95 * f["tx_packets"] for r in exact for f in r["result"]["flows"]
    )
    # the same command again simulates nothing
    r = _cli(*args)
    assert r.returncode == 0 and "0 runs simulated, 10 kept" in r.stderr
    # a sweep killed mid-way: three runs lost and a torn line; the rerun does exactly those three
    lines = (out / "runs.jsonl").read_text().splitlines(keepends=True)
    (out / "runs.jsonl").write_text("".join(lines[:7]) + lines[7][:25])
    r = _cli(*args)
    assert r.returncode == 0 and "3 runs simulated, 7 kept" in r.stderr, r.stderr
    again = {
        (x["case"], x["method"], x["run"]): x
        for x in map(json.loads, (out / "runs.jsonl").read_text().splitlines())
    }
    for rec in recs:  # ns-3 is deterministic per RngRun: the rerun reproduces the lost runs exactly
        got = again[(rec["case"], rec["method"], rec["run"])]["result"]["flows"]
        assert [f["rx_packets"] for f in got] == [f["rx_packets"] for f in rec["result"]["flows"]]


@ns3
def test_evaluate_on_a_dask_local_cluster_gives_the_local_results(tmp_path: Path) -> None:
    from distributed import LocalCluster

    from fgwp_mav.evaluate.netsim import simulate

    case = NetworkCase(
        "porto", Scenario.model_validate_json((REPO / "configs/porto-city-park.json").read_text())
    )
    settings = Settings(setup=NetworkSetup(duration_s=0.3))
    planned = plan_runs([case], ["exact", "centroid_pmax"], [1], settings)
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        out = run_evaluation(
            planned, RunStore(tmp_path, settings), dask_address=cluster.scheduler_address
        )
    assert out.ran == 2 and not out.failed
    by = {r["method"]: r for r in out.records}
    local = simulate(planned[0].spec)
    assert [f["rx_packets"] for f in by["exact"]["result"]["flows"]] == [
        f.rx_packets for f in local.flows
    ]
    assert by["exact"]["served_by_model"] == 5
    with pytest.raises(EvaluationError, match="tcp://127.0.0.1:9"):
        run_evaluation(
            planned,
            RunStore(tmp_path / "x", settings),
            dask_address="tcp://127.0.0.1:9",
            connect_timeout_s=1.0,
        )


def test_a_placement_made_elsewhere_is_evaluated_beside_the_methods(tmp_path: Path) -> None:
    from fgwp_mav.evaluate.sweep import GivenPlacement

    sc = Scenario.model_validate_json((REPO / "configs/porto-city-park.json").read_text())
    case = NetworkCase("porto", sc)
    solved = _cli("solve", str(REPO / "configs/porto-city-park.json"), "--json")
    assert solved.returncode == 0, solved.stderr
    given = {
        "solved": GivenPlacement.model_validate_json(solved.stdout),
        "mine": GivenPlacement(position=(0.0, 0.0, 15.0), tx_power_dbm=14.0),
    }
    planned = plan_runs([case], ["exact"], [1], Settings(), given)
    by = {p.method: p for p in planned}
    assert set(by) == {"exact", "solved", "mine"}
    assert by["solved"].spec == by["exact"].spec  # the same network, so the same ns-3 run
    assert (
        by["mine"].spec.fgw_position_m == (0.0, 0.0, 15.0) and by["mine"].spec.tx_power_dbm == 14.0
    )
    assert by["mine"].status == "given"
    with pytest.raises(EvaluationError, match="'gwp'"):
        plan_runs([case], ["exact"], [1], Settings(), {"gwp": given["mine"]})
    (tmp_path / "p.json").write_text('{"position": [0, 0, 15]}')
    r = _cli(
        "evaluate",
        "--scenario",
        str(REPO / "configs/porto-city-park.json"),
        "--placement",
        f"p={tmp_path / 'p.json'}",
        "--out",
        str(tmp_path / "o"),
    )
    assert r.returncode == 1 and "tx_power_dbm" in r.stderr
    r = _cli("evaluate", "--placement", f"p={tmp_path / 'p.json'}", "--out", str(tmp_path / "o"))
    assert r.returncode == 1 and "exactly one --scenario" in r.stderr


@ns3
def test_a_sweep_stopped_by_sigterm_stops_its_workers_and_resumes(tmp_path: Path) -> None:
    import os
    import signal
    import time

    out = tmp_path / "ev"
    args = [
        sys.executable,
        "-m",
        "fgwp_mav.cli",
        "evaluate",
        "--sizes",
        "6",
        "--networks",
        "2",
        "--runs",
        "2",  # 2 networks x 5 methods x 2 runs: 20 runs, cut after the third
        "--duration-s",
        "0.3",
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
        "--no-plot",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    store = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (
        not store.exists() or len(store.read_text().splitlines()) < 3
    ):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    children = subprocess.run(
        ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
    ).stdout.split()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    kept = len(store.read_text().splitlines())
    assert 3 <= kept < 20
    time.sleep(0.5)
    for pid in children:  # the pool's workers are gone too, not left simulating
        assert (
            not os.path.exists(f"/proc/{pid}")
            or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
        )
    r = subprocess.run(args, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert f"{20 - kept} runs simulated, {kept} kept" in r.stderr


# --- several FGWs (issue 16): each FGW a sink ----------------------------------------------------


def test_plan_runs_with_two_gateways_sends_each_fap_to_its_fgw() -> None:
    sc = _scenario(
        [
            {"id": "a", "position": [-40, 0, 10], "snr_db": 20},
            {"id": "b", "position": [-38, 2, 10], "snr_db": 20},
            {"id": "c", "position": [40, 0, 10], "snr_db": 20},
            {"id": "d", "position": [38, -2, 10], "snr_db": 20},
        ]
    )
    planned = plan_runs([NetworkCase("two", sc)], ["exact", "exact_k2"], [1], Settings())
    by = {p.method: p for p in planned}
    two = by["exact_k2"].spec
    assert (
        len(two.more_fgw_positions_m) == 1
        and two.fap_gateway[0] == two.fap_gateway[1] != two.fap_gateway[2]
    )
    assert two.tx_power_dbm < by["exact"].spec.tx_power_dbm  # two FGWs close by need less power
    assert by["exact_k2"].served_by_model == 4
    # one FGW: the fingerprint of a run is what it was before several FGWs existed
    assert by["exact"].spec.more_fgw_positions_m == () and "more_fgw" not in json.dumps(
        by["exact"].digest
    )
    with pytest.raises(EvaluationError, match="exact_k2"):
        plan_runs([NetworkCase("two", sc)], ["exact_k9"], [1], Settings())


@ns3
def test_ns3_two_gateways_each_a_sink() -> None:
    from fgwp_mav.evaluate.netsim import simulate

    k = k_db(5.25e9, -85.0)
    near = float(max_distance_m(10.0, 25.0, k))  # SNR 25 dB at 10 dBm
    setup = NetworkSetup(duration_s=0.3)
    faps = ((-300.0 + near, 0.0, 10.0), (300.0 - near, 0.0, 10.0))
    spec = RunSpec(
        ("west", "east"),
        faps,
        (20e6, 20e6),
        (-300.0, 0.0, 10.0),
        10.0,
        1,
        setup,
        more_fgw_positions_m=((300.0, 0.0, 10.0),),
        fap_gateway=(0, 1),
    )
    r = simulate(spec)
    for f in r.flows:  # each FAP reaches its own FGW; the other one is ~586 m away (SNR < 0 dB)
        assert f.rx_packets >= 0.99 * f.tx_packets > 0
    alone = simulate(replace(spec, fap_gateway=(0, 0)))
    assert alone.flows[1].rx_packets == 0 < alone.flows[0].rx_packets
    with pytest.raises(ValueError, match="fap_gateway"):
        simulate(replace(spec, fap_gateway=(0, 2)))


@ns3
def test_evaluate_compares_one_and_two_gateways(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    r = _cli(
        "evaluate",
        "--sizes",
        "4",
        "--networks",
        "1",
        "--runs",
        "1",
        "--duration-s",
        "0.3",
        "--methods",
        "exact,exact_k2",
        "--workers",
        "1",
        "--out",
        str(out),
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    recs = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    assert {x["method"] for x in recs} == {"exact", "exact_k2"}
    two = next(x for x in recs if x["method"] == "exact_k2")
    assert all(f["rx_packets"] >= 0.95 * f["tx_packets"] for f in two["result"]["flows"])
    assert "exact_k2" in (out / "summary.md").read_text()
