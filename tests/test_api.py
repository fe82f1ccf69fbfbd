"""The Python API: which options win, and what a solve returns."""

import dataclasses

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.settings import GBPSettings, GTSAMSettings
from unigbp_bench.spec import DEFAULTS


def test_settings_have_one_home():
    """The spec loader's defaults are GBPSettings' own."""
    for f in dataclasses.fields(GBPSettings):
        assert DEFAULTS[f"solver.{f.name}"] == f.default


def test_caller_options_win_over_the_spec(tmp_path):
    spec = ub.load_spec("exp1")
    spec = dataclasses.replace(spec, solver=spec.solver.replace(schedule="flood", max_iters=3))
    g = ub.compile_spec(spec)
    from_spec = ub.solve(g, spec=spec, covariances=False)
    assert from_spec.solver == "gbp-flood" and from_spec.iterations == 3 and not from_spec.converged
    caller = ub.solve(g, spec=spec, schedule="sweep", covariances=False)  # max_iters still the spec's 3
    assert caller.solver == "gbp-sweep" and caller.converged and caller.iterations == 1
    ref = ub.solve(g, solver="gtsam", spec=spec, covariances=False)
    assert np.max(np.abs(caller.values - ref.values)) < 1e-9


def test_options_are_checked():
    with pytest.raises(ValueError, match="schedule"):
        GBPSettings(schedule="fast")
    with pytest.raises(TypeError, match="unknown"):
        GBPSettings().replace(hard_dynamics=True)
    with pytest.raises(ValueError, match="method"):
        GTSAMSettings(method="newton")


def test_solution_unpacks_a_hand_built_graph():
    """No spec and no layout given: the layout is read off the variables."""
    from unigbp_bench import factors as fac
    from unigbp_bench.graph import Graph

    g = Graph()
    x = [g.add_variable(r, "x", k, 2) for r in range(2) for k in range(4)]
    g.add_batch(fac.start(2), x, np.eye(2), b=np.arange(16.0).reshape(8, 2))
    sol = ub.solve(g)
    assert sol.converged
    assert np.allclose(sol.stack("x"), np.arange(16.0).reshape(2, 4, 2))
    assert sol.stack_cov("x").shape == (2, 4, 2, 2) and np.allclose(sol.stack_cov("x"), np.eye(2))


def test_a_distributed_solve_carries_its_comms_report():
    """``distributed=True``: the robots schedule over the spec's network; on the ideal network the answer is the
    central MAP, and the counters ride on the Solution (as ``solve --distributed`` prints and writes them)."""
    from unigbp_bench.solvers.distributed import solve_distributed

    spec = ub.load_spec("exp1")
    sol = ub.solve(spec, distributed=True, covariances=False, tol=1e-12)
    ref = ub.solve(spec, solver="gtsam", covariances=False)
    assert sol.solver == "gbp-distributed" and sol.converged
    assert np.max(np.abs(sol.values - ref.values)) < 1e-8
    direct, report = solve_distributed(ub.compile_spec(spec), spec.solver.replace(tol=1e-12), spec.comms,
                                       covariances=False)
    assert np.array_equal(sol.values, direct.values)
    assert sol.comms.keys() == report.keys()
    assert np.array_equal(sol.comms["messages_external"], report["messages_external"])
    assert ub.solve(spec, covariances=False).comms is None
    with pytest.raises(ValueError, match="robots schedule"):
        ub.solve(spec, solver="gtsam", distributed=True)
    with pytest.raises(ValueError, match="robots schedule"):
        ub.solve(spec, distributed=True, schedule="flood")


def test_the_independent_gtsam_needs_the_spec_beside_a_compiled_graph():
    """The IR does not point back at its spec: a compiled graph asked for "gtsam" without ``spec=`` is refused
    (not quietly solved by the IR path), a hand-built one falls back to "gtsam-ir", a wrong spec is refused."""
    spec = ub.load_spec("exp1")
    g = ub.compile_spec(spec, horizon=20)
    assert not hasattr(g.layout, "spec") and not hasattr(g, "spec")
    with pytest.raises(ValueError, match="pass spec="):
        ub.solve(g, solver="gtsam", covariances=False)
    ref = ub.solve(g, solver="gtsam", spec=spec, covariances=False)
    ir = ub.solve(g, solver="gtsam-ir", covariances=False)
    assert ref.solver == "gtsam" and ir.solver == "gtsam-ir" and ref.spec is spec and ir.spec is None
    assert np.max(np.abs(ref.values - ir.values)) < 1e-9
    with pytest.raises(ValueError, match="is not the spec this graph was compiled from"):
        ub.solve(g, solver="gtsam", spec=ub.load_spec("exp2"), covariances=False)
    with pytest.raises(ValueError, match="spec= goes with a Graph"):
        ub.solve(spec, spec=spec)
    frozen = g.linearised(ref.values)
    assert ub.solve(frozen, solver="gtsam", covariances=False).solver == "gtsam-ir"
