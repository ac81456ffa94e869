"""The compiled kernel of the exact solver (``placement.fast``, the ``fast`` extra) against the
numpy path it stands in for: the same optimum, position and certificate, the common case taken
by the kernel and every other case handed back to the numpy path; and the core install without
numba."""

import math
import os
import subprocess
import sys
from contextlib import contextmanager

import numpy as np
import pytest
from helpers import make_scenario
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_exact import instances, radii

from fgwp_mav.benchmarks.multi import scaled_scenario
from fgwp_mav.placement import PlacementProblem, fast, solve
from fgwp_mav.placement import exact as exact_module

pytest.importorskip("numba", reason="needs the fast extra: pip install 'fgwp-mav[fast]'")


@pytest.fixture(scope="module", autouse=True)
def kernel():
    """The compiled kernel, waited for (its compile is not part of any test's figure)."""
    assert fast.ENABLED
    fast.warm_up()
    k = fast.kernel()
    assert k is not None
    return k


@contextmanager
def numpy_path():
    """Solve with the numpy path, as without numba."""
    saved = fast.ENABLED
    fast.ENABLED = False
    try:
        assert fast.kernel() is None
        yield
    finally:
        fast.ENABLED = saved


def reference(p, a, lo, hi, d):
    with numpy_path():
        return exact_module.weighted_center(p, a, lo, hi, d)


def assert_same_center(got, ref, p, a, lo, hi):
    """The same answer, and a certificate for the same FAPs (coincident FAPs with the same
    SNR are one constraint twice: either of them may stand for it)."""
    assert got.feasible == ref.feasible
    assert got.separation_active == ref.separation_active
    if not ref.feasible:
        return
    length = max(float((hi - lo).max()), float(np.ptp(p, axis=0).max()), 1e-9)
    assert got.s == pytest.approx(ref.s, rel=1e-9, abs=1e-300)
    assert np.abs(got.x - ref.x).max() <= 1e-7 * length

    def key(c):
        if c.kind.startswith("venue"):
            return (c.kind, c.index)
        return (c.kind, *p[c.index].tolist(), float(a[c.index]))

    # the same constraints, in either order (a tie between FAPs may be broken either way)
    mine = sorted((key(c), c.multiplier) for c in got.active)
    theirs = sorted((key(c), c.multiplier) for c in ref.active)
    assert [k for k, _ in mine] == [k for k, _ in theirs]
    for (_, m), (_, r) in zip(mine, theirs, strict=True):
        assert m == pytest.approx(r, rel=1e-6, abs=1e-12)
    if len(np.unique(np.column_stack([p, a]), axis=0)) == len(p):
        np.testing.assert_allclose(got.dual_weights, ref.dual_weights, rtol=1e-6, atol=1e-9)
    assert exact_module.dual_lower_bound_s(p, a, lo, hi, got.dual_weights) == pytest.approx(
        exact_module.dual_lower_bound_s(p, a, lo, hi, ref.dual_weights), rel=1e-9, abs=1e-300
    )
    assert got.kkt_residual <= max(1e-9, 10 * ref.kkt_residual)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances(), st.sampled_from([1e-6, 0.01, 0.5, 1.0, 2.0, 6.0]))
def test_kernel_and_numpy_path_agree(kernel, inst, sep):
    """Boxes of every shape, FAPs inside and outside, coincident, collinear, coplanar, alone;
    separations from never binding to binding and to no free point at all."""
    p, snr, lo, hi, _ = inst
    a = radii(snr)
    ref = reference(p, a, lo, hi, sep)
    assert_same_center(exact_module.weighted_center(p, a, lo, hi, sep), ref, p, a, lo, hi)
    compiled = exact_module._compiled_center(kernel, p, a, lo, hi, sep, None)
    if compiled is not None:  # the kernel took it: the common case, and the same answer
        assert not ref.separation_active and ref.feasible
        assert compiled.iterations == ref.iterations
        assert compiled.candidates_evaluated == ref.candidates_evaluated
        assert compiled.dual_lower_bound_s == pytest.approx(
            exact_module.dual_lower_bound_s(p, a, lo, hi, ref.dual_weights), rel=1e-9, abs=1e-300
        )
    elif ref.feasible and not ref.separation_active:
        # handed back although convex: a venue face entered the working set (the optimum of
        # FAPs inside the venue is a convex combination of them, inside it too), or a
        # barycentric weight is negative by rounding
        outside = ((p < lo - 1e-9) | (p > hi + 1e-9)).any()
        weights = np.asarray([c.multiplier for c in ref.active])
        assert outside or weights.min() < 1e-9


def test_the_kernel_takes_the_paper_networks_and_hands_back_the_rest(kernel):
    """Ten N = 20 networks of the paper's venue with 1 m separation: all taken by the kernel;
    the optimum on a separation sphere, a FAP beyond the venue pulling the FGW to a face,
    and a separation no point of the venue keeps: handed back to the numpy path."""
    rng = np.random.default_rng(2024)
    for _ in range(10):
        prob = PlacementProblem.from_scenario(scaled_scenario(20, rng, 1.0))
        args = (
            prob.positions_m,
            prob.radius_per_s_m,
            prob.box_min_m,
            prob.box_max_m,
            prob.min_separation_m,
        )
        got = exact_module._compiled_center(kernel, *args, None)
        assert got is not None
        assert_same_center(got, reference(*args), *args[:4])
    lo, hi = np.array([-7.5, -7.5, 0.0]), np.array([7.5, 7.5, 20.0])
    one = np.array([[1.0, 2.0, 3.0]])
    beyond = np.array([[0.0, 0.0, 5.0], [40.0, 0.0, 5.0]])
    for p, d in ((one, 1.0), (beyond, 1.0), (np.array([[0.0, 0.0, 10.0]]), 30.0)):
        a = np.ones(len(p))
        assert exact_module._compiled_center(kernel, p, a, lo, hi, d, None) is None
        assert_same_center(
            exact_module.weighted_center(p, a, lo, hi, d), reference(p, a, lo, hi, d), p, a, lo, hi
        )
    assert not exact_module.weighted_center(
        np.array([[0.0, 0.0, 10.0]]), np.ones(1), lo, hi, 30.0
    ).feasible


def _flat(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _flat(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _flat(v, f"{path}.{i}")
    else:
        yield path, obj


def _dump(placement):
    """model_dump with the certificate's active constraints in one order (a tie between FAPs
    may list them in either)."""
    out = placement.model_dump()
    cert = out["diagnostics"]["certificate"]
    if cert is not None:
        cert["active"].sort(key=lambda c: (c["kind"], c["fap_id"] or "", c["axis"] or ""))
    return out


def assert_same_placement(got, ref):
    g = dict(_flat(_dump(got)))
    r = dict(_flat(_dump(ref)))
    assert g.keys() == r.keys()
    for k, v in r.items():
        if k.endswith("solve_time_s"):
            continue
        if isinstance(v, float) and not (math.isnan(v) or math.isinf(v)):
            assert g[k] == pytest.approx(v, rel=1e-9, abs=1e-7), k
        elif isinstance(v, float) and math.isnan(v):
            assert math.isnan(g[k]), k
        else:
            assert g[k] == v, k


@st.composite
def scenarios(draw):
    """Scenarios by SNR or by demand (some beyond the table's capacity), power ranges from
    ample to not enough, separations from 0.01 m to more than the venue keeps."""
    n = draw(st.integers(1, 24))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pos = rng.uniform((-7.5, -7.5, -10.0), (7.5, 7.5, 10.0), (n, 3))
    if draw(st.booleans()):  # some FAPs beyond the venue (warned; the FGW stays inside)
        pos *= rng.choice([1.0, 1.6], (n, 1))
    if draw(st.booleans()):
        req = [{"snr_db": float(v)} for v in rng.uniform(11, 40, n)]
    else:  # 0.1-60 Mbit/s per FAP: beyond capacity for the largest shares
        req = [{"demand_bps": float(v)} for v in 10 ** rng.uniform(5, 7.8, n)]
    p_max = draw(st.sampled_from([30.0, 10.0, 0.0]))
    sep = draw(st.sampled_from([0.01, 1.0, 3.0, 30.0]))
    return make_scenario(
        [{"position": list(p), **r} for p, r in zip(pos, req, strict=True)],
        radio={"p_min_dbm": min(0.0, p_max), "p_max_dbm": p_max},
        sep=sep,
    )


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios(), st.sampled_from(["exact", "exact", "gwp", "slsqp"]))
def test_solve_is_the_same_with_and_without_the_kernel(kernel, scenario, method):
    """solve() end to end: status (optimal, infeasible, over capacity), position, powers,
    per-FAP results, warnings and certificate, with the kernels and without them (the
    baselines' results are judged by the same compiled verdict)."""
    got = solve(scenario, method)
    with numpy_path():
        ref = solve(scenario, method)
    assert_same_placement(got, ref)


def test_gateways_are_the_same_with_and_without_the_kernel(kernel):
    """K = 2 uses the same 1-center core (placement.multi): the same placement either way."""
    rng = np.random.default_rng(7)
    for _ in range(3):
        sc = scaled_scenario(20, rng, 1.0)
        got = solve(sc, gateways=2)
        with numpy_path():
            ref = solve(sc, gateways=2)
        assert_same_placement(got, ref)


_WITHOUT_NUMBA = """
import sys
sys.modules["numba"] = None  # `import numba` now raises ImportError, as without the extra
from fgwp_mav.placement import fast, solve
from fgwp_mav.benchmarks.multi import scaled_scenario
import numpy as np
assert not fast.ENABLED and fast.kernel() is None and fast.warm_up() == 0.0
p = solve(scaled_scenario(20, np.random.default_rng(1), 1.0))
print(p.status.value, p.diagnostics.certificate.kind, sys.modules.get("numba"))
"""


_ONE_SOLVE = """
import sys
from fgwp_mav.placement import fast, solve
from fgwp_mav.benchmarks.multi import scaled_scenario
import numpy as np
assert fast.ENABLED
for _ in range(3):
    p = solve(scaled_scenario(20, np.random.default_rng(1), 1.0))
print(p.status.value, p.diagnostics.certificate.kind, sys.modules.get("numba"))
assert fast.kernel() is None and fast.judge() is None  # nothing compiled behind our back
assert fast.warm_up() > 0.0
assert fast.kernel() is not None and fast.judge() is not None and "numba" in sys.modules
"""


@pytest.mark.parametrize("how", ["not installed", "FGWP_MAV_NO_NUMBA=1", "until warm_up"])
def test_the_core_install_solves_without_numba(how):
    """Without numba (or with it turned off) solve() runs the numpy path; with it, numba is
    imported and the kernels used only once fast.warm_up() has run."""
    env = dict(os.environ)
    env.pop("FGWP_MAV_NO_NUMBA", None)
    code = _WITHOUT_NUMBA
    if how == "FGWP_MAV_NO_NUMBA=1":
        env["FGWP_MAV_NO_NUMBA"] = "1"
        code = code.replace('sys.modules["numba"] = None', "")
    elif how == "until warm_up":
        code = _ONE_SOLVE
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    status, _, numba_module = out.stdout.split()
    assert status == "optimal", out.stdout
    assert numba_module == "None", out.stdout  # never imported with the kernel off


def test_trusted_models_equal_model_construct_and_model_validate():
    """build_placement's models made without model_construct's loop (problem.trusted) are the
    models model_construct and model_validate make; a model it does not know goes through
    model_construct."""
    from pydantic import BaseModel, Field

    from fgwp_mav.placement.problem import trusted
    from fgwp_mav.scenario import ActiveConstraint, Certificate, Diagnostics, Placement

    p = solve(scaled_scenario(20, np.random.default_rng(3), 1.0))
    cert = p.diagnostics.certificate
    for m in (p, p.diagnostics, cert, cert.active[0]):
        cls = type(m)
        assert cls in (Placement, Diagnostics, Certificate, ActiveConstraint)
        values = dict(m.__dict__)
        made = trusted(cls, dict(values))
        assert made == cls.model_construct(**values) == m
        assert made.model_fields_set == set(cls.model_fields)
        assert made.model_dump() == cls.model_validate(m.model_dump()).model_dump()
        assert made.__pydantic_extra__ is None and made.__pydantic_private__ is None

    class Aliased(BaseModel):
        value: float = Field(alias="v")

    made = trusted(Aliased, {"v": 1.5})
    assert made.value == 1.5 and made == Aliased.model_construct(v=1.5)
    partial = trusted(ActiveConstraint, {"kind": "coverage", "multiplier": 0.5})
    assert partial == ActiveConstraint.model_construct(kind="coverage", multiplier=0.5)
    assert partial.model_fields_set == {"kind", "multiplier"}
