"""Network-level evaluation of placements in ns-3 (``pip install 'fgwp-mav[evaluate]'``).

``netsim.simulate`` runs one placed network; ``sweep`` plans and runs the paper's evaluation on a
process pool or a Dask cluster, resumably; ``report`` turns the runs into CSV, a summary and plots.
Nothing here imports ns-3 or Dask until a run needs it.
"""

from .netsim import FlowResult, NetworkSetup, RunResult, RunSpec, simulate
from .sweep import (
    ALL_METHODS,
    PAPER_SIZES,
    EvaluationError,
    NetworkCase,
    PlannedRun,
    RunStore,
    Settings,
    bench_cases,
    plan_runs,
    run_evaluation,
    traffic_demand_bps,
)

__all__ = [
    "ALL_METHODS",
    "PAPER_SIZES",
    "EvaluationError",
    "FlowResult",
    "NetworkCase",
    "NetworkSetup",
    "PlannedRun",
    "RunResult",
    "RunSpec",
    "RunStore",
    "Settings",
    "bench_cases",
    "plan_runs",
    "run_evaluation",
    "simulate",
    "traffic_demand_bps",
]
