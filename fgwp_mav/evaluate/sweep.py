"""The paper's network evaluation as a resumable sweep of independent ns-3 runs.

Who does what:

- ``bench_cases`` (or a ``NetworkCase`` of a user's Scenario) gives the networks: the bench's random
  networks (venue 15 x 15 x 20 m, SNR uniform in 11..40 dB), each drawn from its own seed ``(seed,
  N, k)`` so a network is the same whatever sizes are asked for, or a user's Scenario file.
- ``plan_runs`` places the FGW for every network and method (in this process: milliseconds) and
  makes one ``RunSpec`` per (network, method, RngRun).
- ``run_evaluation`` runs the specs not already in the store on a local process pool, or on a
  Dask cluster (``dask_address``), and appends each finished run to ``runs.jsonl`` as it
  arrives (flushed and fsynced), so an interrupted sweep resumes where it stopped.

Methods: ``exact``, ``slsqp`` and ``gwp`` (``placement.solve``) and two naive baselines,
``centroid_pmax`` (the FGW at the FAPs' centroid, every radio at p_max) and
``centroid_exact_power`` (at the centroid with exact's dispatched power).

Traffic: a FAP that gives ``demand_bps`` offers that. A FAP that gives only ``snr_db`` (the bench
networks) offers ``load`` times the fair share of the MCS its SNR names, ``load * R(MCS) / N``:
at ``load = 1`` that is the paper's model of a full cell, which saturates the 802.11ac MAC in ns-3
(about 630 of 780 Mbit/s reach the FGW at MCS 9), so the default offers half of it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

from ..benchmarks.placement import random_scenario
from ..placement import solve
from ..radio import MCS_TABLES, k_db, snr_db
from ..scenario import FiniteFloat, Scenario
from .netsim import NetworkSetup, RunResult, RunSpec, ns3_version, simulate

PAPER_SIZES = (2, 4, 6, 8, 10, 15, 20)
SOLVER_METHODS = ("exact", "slsqp", "gwp")
BASELINES = ("centroid_pmax", "centroid_exact_power")
ALL_METHODS = SOLVER_METHODS + BASELINES
# several FGWs (placement.multi), each a sink in ns-3; asked for by name, not part of "all"
GATEWAY_METHODS = {"exact_k2": 2, "exact_k3": 3}


class EvaluationError(Exception):
    """A sweep that cannot start or go on (bad settings, a store from other settings)."""


@dataclass(frozen=True)
class Settings:
    """Everything that makes two runs comparable; kept in the output folder's manifest."""

    seed: int = 2024
    load: float = 0.5
    min_separation_m: float = 1.0
    setup: NetworkSetup = field(default_factory=NetworkSetup)

    def __post_init__(self) -> None:
        if not (0 < self.load <= 10):
            raise EvaluationError(f"load {self.load}: must be in (0, 10]")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class NetworkCase:
    name: str
    scenario: Scenario

    @property
    def n(self) -> int:
        return len(self.scenario.faps)


@dataclass(frozen=True)
class PlannedRun:
    case: str
    n: int
    method: str
    run: int
    status: str
    spec: RunSpec
    served_by_model: int  # FAPs whose link budget meets their requirement at this power

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.case, self.method, self.run)

    @property
    def digest(self) -> str:
        """Fingerprint of the network as simulated: a stored run is reused only if it matches.

        Setup fields at their default are left out, so a field added later with a neutral
        default keeps the runs stored before it.
        """
        spec = asdict(self.spec)
        spec["setup"] = _non_default_setup(spec["setup"])
        for key in (
            "more_fgw_positions_m",
            "fap_gateway",
        ):  # one FGW: as stored before they existed
            if not spec[key]:
                del spec[key]
        text = json.dumps(spec, sort_keys=True, allow_nan=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _non_default_setup(setup: dict) -> dict:
    default = asdict(NetworkSetup())
    return {k: v for k, v in setup.items() if k not in default or v != default[k]}


def _comparable(settings: dict) -> dict:
    """Settings with any setup field the manifest predates filled in with its default."""
    return {**settings, "setup": {**asdict(NetworkSetup()), **settings.get("setup", {})}}


def bench_cases(
    sizes: Sequence[int], networks: int, seed: int, min_separation_m: float = 1.0
) -> list[NetworkCase]:
    """The bench's random networks, network k of size N drawn from ``default_rng([seed, N, k])``."""
    return [
        NetworkCase(
            f"N{n}-{k + 1:02d}",
            random_scenario(n, np.random.default_rng([seed, n, k]), min_separation_m),
        )
        for n in sizes
        for k in range(networks)
    ]


def traffic_demand_bps(scenario: Scenario, load: float) -> list[float]:
    """What each FAP offers: its ``demand_bps``, else ``load`` x the fair share its SNR names."""
    table = MCS_TABLES[scenario.radio.mcs_table]
    n = len(scenario.faps)
    out = []
    for f in scenario.faps:
        if f.demand_bps is not None:
            out.append(float(f.demand_bps))
            continue
        assert f.snr_db is not None  # a Fap has exactly one of demand_bps and snr_db
        rate = table.phy_rate_for_snr_bps(f.snr_db)
        if rate <= 0:
            raise EvaluationError(
                f"FAP {f.id!r}: snr_db {f.snr_db} is below MCS 0 of {table.name}, so it names no "
                "traffic; give it a demand_bps"
            )
        out.append(load * rate / n)
    return out


Vec3 = tuple[float, float, float]


def _vec3(v: Sequence[float]) -> Vec3:
    x, y, z = (float(c) for c in v)
    return (x, y, z)


def _placements(
    scenario: Scenario,
    methods: Sequence[str],
    more: dict[str, tuple[tuple[Vec3, ...], tuple[int, ...]]] | None = None,
) -> dict[str, tuple[str, Vec3, float]]:
    """method -> (status, FGW position, dispatched TX power) for one network.

    For the several-FGW methods ``more[method]`` gets (the other FGWs, the FGW of each FAP).
    """
    out: dict[str, tuple[str, Vec3, float]] = {}
    exact = solve(scenario, "exact") if {"exact", "centroid_exact_power"} & set(methods) else None
    centroid = _vec3(np.mean([f.position for f in scenario.faps], axis=0))
    for m in methods:
        if m in SOLVER_METHODS:
            p = exact if m == "exact" and exact is not None else solve(scenario, m)  # type: ignore[arg-type]
            out[m] = (str(p.status), _vec3(p.position), float(p.dispatch_tx_power_dbm))
        elif m in GATEWAY_METHODS:
            p = solve(scenario, "exact", gateways=GATEWAY_METHODS[m])
            out[m] = (str(p.status), _vec3(p.position), float(p.dispatch_tx_power_dbm))
            if more is not None:
                more[m] = (
                    tuple(_vec3(x) for x in p.positions[1:]),
                    tuple(f.gateway for f in p.faps),
                )
        elif m == "centroid_pmax":
            out[m] = ("baseline", centroid, float(scenario.radio.p_max_dbm))
        elif m == "centroid_exact_power" and exact is not None:
            out[m] = ("baseline", centroid, float(exact.dispatch_tx_power_dbm))
        else:
            raise EvaluationError(f"unknown method {m!r}; choose from {', '.join(ALL_METHODS)}")
    return out


def _served_by_model(
    scenario: Scenario,
    placed: dict[str, tuple[str, Vec3, float]],
    more: dict[str, tuple[tuple[Vec3, ...], tuple[int, ...]]] | None = None,
) -> dict[str, int]:
    """method -> FAPs whose link budget meets their requirement at that method's position and power
    (with several FGWs: at the FGW that serves each FAP)."""
    from ..placement import PlacementProblem

    prob = PlacementProblem.from_scenario(scenario)
    k = k_db(scenario.radio.frequency_hz, scenario.radio.noise_dbm)
    out = {}
    for m, (_, position, power_dbm) in placed.items():
        if more and m in more:
            fgws = np.array([position, *more[m][0]])
            d = np.sqrt(((prob.positions_m - fgws[np.array(more[m][1])]) ** 2).sum(-1))
        else:
            d = np.sqrt(((prob.positions_m - np.asarray(position)) ** 2).sum(-1))
        snr = snr_db(power_dbm, np.maximum(d, 1e-9), k)
        out[m] = int((snr >= prob.required_snr_db - 1e-9).sum())
    return out


class GivenPlacement(BaseModel):
    """A placement made elsewhere, to be evaluated beside the built-in methods.

    Reads a ``Placement`` as ``fgwp-mav solve --json`` writes it (``position`` and
    ``dispatch_tx_power_dbm``) or just ``{"position": [x, y, z], "tx_power_dbm": p}``.
    """

    model_config = ConfigDict(extra="ignore", frozen=True)
    position: tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    tx_power_dbm: FiniteFloat | None = None
    dispatch_tx_power_dbm: FiniteFloat | None = None

    @model_validator(mode="after")
    def _has_power(self) -> GivenPlacement:
        if self.tx_power_dbm is None and self.dispatch_tx_power_dbm is None:
            raise ValueError("give tx_power_dbm (or dispatch_tx_power_dbm)")
        return self

    @property
    def power_dbm(self) -> float:
        power = (
            self.dispatch_tx_power_dbm
            if self.dispatch_tx_power_dbm is not None
            else self.tx_power_dbm
        )
        assert power is not None  # the validator asks for one of them
        return float(power)


def plan_runs(
    cases: Sequence[NetworkCase],
    methods: Sequence[str],
    runs: Sequence[int],
    settings: Settings,
    given: dict[str, GivenPlacement] | None = None,
) -> list[PlannedRun]:
    """Every (network, method, run), ordered run-major so a partial sweep covers every method.

    ``given`` adds placements made elsewhere as extra methods (by name); they apply to every case,
    so they are meant for a single scenario.
    """
    given = dict(given or {})
    clash = [g for g in given if g in ALL_METHODS]
    if clash:
        raise EvaluationError(
            f"given placement {clash[0]!r} has the name of a built-in method; rename it"
        )
    unknown = [m for m in methods if m not in ALL_METHODS and m not in GATEWAY_METHODS]
    if unknown:
        raise EvaluationError(
            f"unknown method {unknown[0]!r}; choose from "
            f"{', '.join([*ALL_METHODS, *GATEWAY_METHODS])}"
        )
    if not runs or min(runs) < 1:
        raise EvaluationError("runs are ns-3 RngRun numbers, 1 or more")
    names = [*methods, *given]
    per_case = []
    for case in cases:
        sc = case.scenario
        setup = NetworkSetup(**asdict(settings.setup)).with_radio(sc.radio)
        demand = tuple(traffic_demand_bps(sc, settings.load))
        more: dict[str, tuple[tuple[Vec3, ...], tuple[int, ...]]] = {}
        placed = _placements(sc, methods, more)
        for g, gp in given.items():
            placed[g] = ("given", _vec3(gp.position), gp.power_dbm)
        faps = (tuple(f.id for f in sc.faps), tuple(_vec3(f.position) for f in sc.faps))
        per_case.append(
            (case, setup, demand, faps, placed, _served_by_model(sc, placed, more), more)
        )
    planned: list[PlannedRun] = []
    for r in runs:
        for case, setup, demand, (ids, positions), placed, served, more in per_case:
            for m in names:
                status, pos, power = placed[m]
                others, gateway = more.get(m, ((), ()))
                spec = RunSpec(
                    fap_ids=ids,
                    fap_positions_m=positions,
                    demand_bps=demand,
                    fgw_position_m=pos,
                    tx_power_dbm=power,
                    rng_run=r,
                    setup=setup,
                    more_fgw_positions_m=others,
                    fap_gateway=gateway,
                )
                planned.append(PlannedRun(case.name, case.n, m, r, status, spec, served[m]))
    return planned


class RunStore:
    """``runs.jsonl`` in the output folder: one finished run per line, appended and fsynced.

    A line cut short by a crash is dropped (and cut off the file) when the store is opened.
    """

    def __init__(
        self, folder: Path, settings: Settings, restart: bool = False, read_only: bool = False
    ) -> None:
        """Open (or create) the store in ``folder``.

        A writer takes ``folder/runs.lock`` so two sweeps cannot append to one store; a
        ``read_only`` store (``--report-only``, safe beside a running sweep) changes no file.
        """
        self.folder = folder
        self.path = folder / "runs.jsonl"
        self.manifest = folder / "evaluation.json"
        self.read_only = read_only
        self.unreadable_lines = 0
        self._lock_file: IO[str] | None = None
        wanted = {"settings": settings.to_dict()}
        if not read_only:
            folder.mkdir(parents=True, exist_ok=True)
            self._take_lock()
            if restart:
                self.path.unlink(missing_ok=True)
        try:
            self._check_manifest(wanted, restart)
        except EvaluationError:
            self.close()
            raise
        if not read_only:
            self.manifest.write_text(json.dumps({**wanted, "ns3": ns3_version()}, indent=2) + "\n")
        self.records: dict[tuple[str, str, int], dict] = {}
        self._load()

    def _check_manifest(self, wanted: dict, restart: bool) -> None:
        if not (self.manifest.exists() and self.path.exists()) or restart:
            return
        try:
            have = json.loads(self.manifest.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvaluationError(
                f"{self.manifest}: unreadable ({e}); use --restart or another --out"
            ) from None
        diff = _diff(_comparable(have.get("settings", {})), _comparable(wanted["settings"]))
        if diff:
            raise EvaluationError(
                f"{self.folder} holds runs made with other settings ({'; '.join(diff)}); "
                "use the same settings to resume, --restart to discard them, or another --out"
            )

    def _take_lock(self) -> None:
        import fcntl

        fh = open(self.folder / "runs.lock", "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise EvaluationError(
                f"{self.folder}: another sweep is writing to it; wait for it or use another --out"
            ) from None
        self._lock_file = fh

    def close(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()  # closing the file releases the lock
            self._lock_file = None

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        good = data.rfind(b"\n") + 1  # a crash may leave a partial last line
        if good < len(data) and not self.read_only:
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
        for line in data[:good].splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = (rec["case"], rec["method"], int(rec["run"]))
            except (ValueError, KeyError, TypeError):
                self.unreadable_lines += 1  # kept in the file, not used; the run is simulated again
                continue
            self.records[key] = rec

    def done(self, planned: PlannedRun) -> bool:
        rec = self.records.get(planned.key)
        return rec is not None and rec.get("digest") == planned.digest

    def append(self, planned: PlannedRun, result: RunResult) -> dict:
        if self.read_only:
            raise EvaluationError(f"{self.path}: opened read-only")
        rec = {
            "case": planned.case,
            "n": planned.n,
            "method": planned.method,
            "run": planned.run,
            "digest": planned.digest,
            "status": planned.status,
            "fgw_position_m": list(planned.spec.fgw_position_m),
            "tx_power_dbm": planned.spec.tx_power_dbm,
            "served_by_model": planned.served_by_model,
            "result": result.to_dict(),
        }
        line = json.dumps(rec, allow_nan=True, separators=(",", ":")) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records[planned.key] = rec
        return rec


def _diff(have: dict, want: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(have) | set(want)):
        a, b = have.get(k), want.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: stored {a!r}, now {b!r}")
    return out


@dataclass
class Outcome:
    """What ``run_evaluation`` did: records of every finished run (old and new) and failures."""

    records: list[dict]
    ran: int
    reused: int
    failed: list[tuple[tuple[str, str, int], str]]


def _local_results(
    specs: list[tuple[PlannedRun, RunSpec]], workers: int
) -> Iterator[tuple[PlannedRun, RunResult | BaseException]]:
    import multiprocessing as mp

    # spawn: a worker starts clean (no inherited threads), imports ns-3 once and keeps it
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        pending = {pool.submit(simulate, spec): planned for planned, spec in specs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    planned = pending.pop(fut)
                    exc = fut.exception()
                    yield planned, (exc if exc is not None else fut.result())
        finally:
            if pending:  # interrupted: runs under way are lost anyway, so stop the workers now
                for fut in pending:
                    fut.cancel()
                for proc in list(getattr(pool, "_processes", {}).values()):
                    proc.terminate()


def _dask_results(
    specs: list[tuple[PlannedRun, RunSpec]], address: str, connect_timeout_s: float
) -> Iterator[tuple[PlannedRun, RunResult | BaseException]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise EvaluationError(
            "--dask needs dask.distributed: pip install 'fgwp-mav[evaluate]'"
        ) from None
    try:
        client = Client(address, timeout=f"{connect_timeout_s}s")
    except (OSError, TimeoutError) as e:
        raise EvaluationError(f"Dask scheduler {address}: cannot connect ({e})") from None
    try:
        sweep_id = uuid.uuid4().hex[:8]  # keys readable on the dashboard, unique across sweeps
        futures = {}
        for planned, spec in specs:
            key = f"fgwp-{planned.case}-{planned.method}-{planned.run}-{sweep_id}"
            futures[client.submit(simulate, spec, pure=False, key=key)] = planned
        try:
            for fut in as_completed(list(futures)):
                planned = futures[fut]
                try:
                    yield planned, fut.result()
                except Exception as e:  # the run's own error, raised again here by Dask
                    yield planned, e
        finally:
            client.cancel(list(futures))
    finally:
        client.close()


def run_evaluation(
    planned: Sequence[PlannedRun],
    store: RunStore,
    workers: int | None = None,
    dask_address: str | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    connect_timeout_s: float = 10.0,
) -> Outcome:
    """Run every planned run not yet in ``store``; ``progress(done, total, label)`` after each."""
    todo = [p for p in planned if not store.done(p)]
    reused = len(planned) - len(todo)
    total = len(planned)
    done = reused
    if progress:
        progress(done, total, f"{reused} runs kept" if reused else "starting")
    failed: list[tuple[tuple[str, str, int], str]] = []
    ran = 0
    specs = [(p, p.spec) for p in todo]
    if specs:
        if dask_address:
            results = _dask_results(specs, dask_address, connect_timeout_s)
        else:
            if importlib.util.find_spec("ns") is None:  # else every run would fail the same way
                raise EvaluationError(
                    "ns-3 is not installed here; install the evaluate extra: "
                    "pip install 'fgwp-mav[evaluate]'"
                )
            workers = max(1, workers or (os.cpu_count() or 1))
            results = _local_results(specs, min(workers, len(specs)))
        for p, res in results:
            done += 1
            if isinstance(res, BaseException):
                failed.append((p.key, f"{type(res).__name__}: {res}"))
            else:
                store.append(p, res)
                ran += 1
            if progress:
                progress(done, total, f"{p.case} {p.method} run {p.run}")
    records = [store.records[p.key] for p in planned if store.done(p)]
    return Outcome(records=records, ran=ran, reused=reused, failed=failed)
