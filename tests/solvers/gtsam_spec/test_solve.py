"""The entry points (:mod:`unigbp_bench.solvers.gtsam_spec.solve`): the fall-back to the IR path, graphs
changed after compiling refused, the window as keywords, and the start ``initial``."""

import dataclasses

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench.solvers import gtsam_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import SolverError
from unigbp_bench.studies import verify

TOL = verify.TOL  # T0's tolerance


def test_api_falls_back_to_the_ir_for_graphs_without_a_window():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    assert ub.solve(g, spec=spec, solver="gtsam", covariances=False).solver == "gtsam"
    assert ub.solve(g, solver="gtsam-ir", covariances=False).solver == "gtsam-ir"
    frozen = g.linearised(g.init)
    assert frozen.layout.window is None and ub.solve(frozen, solver="gtsam", covariances=False).solver == "gtsam-ir"
    with pytest.raises(ValueError, match="gtsam-ir"):
        gtsam_spec.solve_window(frozen, spec=spec)
    paper = verify.paper_eq25_graph(dataclasses.replace(ub.load_spec("exp1"), horizon=5))
    assert ub.solve(paper, solver="gtsam", covariances=False).solver == "gtsam-ir"


def test_a_graph_changed_after_compiling_is_refused():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    g = ub.compile_spec(spec)
    g.add_variable(0, "y", 3, 4)
    with pytest.raises(SolverError, match="independent compilation"):
        gtsam_spec.solve_window(g, spec=spec)


def test_a_factor_added_after_compiling_is_refused():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    g = ub.compile_spec(spec)
    g.add_batch(fac.effort(spec.m), [g.id(0, "u", 0)], np.eye(spec.m), b=np.ones((1, spec.m)))
    with pytest.raises(SolverError, match="factors"):
        gtsam_spec.solve_window(g, spec=spec)


def test_solve_spec_gtsam_takes_the_window_as_keywords():
    from unigbp_bench.solvers import solve_spec_gtsam

    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=8)
    starts = np.array([r.start for r in spec.robots]) + 0.1
    g = ub.compile_spec(spec, t0=1.5, starts=starts)
    sol = solve_spec_gtsam(spec, g, t0=1.5, starts=starts, covariances=False)
    np.testing.assert_allclose(sol.values, solve_gbp(g, covariances=False, tol=1e-12).values, atol=TOL)
    assert np.abs(solve_spec_gtsam(spec, g, covariances=False).values - sol.values).max() > 1e-3  # another window


def test_the_window_is_a_copy_of_the_callers_arrays():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    starts = np.array([r.start for r in spec.robots])
    g = ub.compile_spec(spec, starts=starts)
    starts[:] = 99.0
    np.testing.assert_allclose(gtsam_spec.solve_window(g, spec=spec, covariances=False).values,
                               solve_gbp(g, covariances=False, tol=1e-12).values, atol=TOL)

def test_initial_is_checked_and_only_for_gtsam():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    with pytest.raises(ValueError, match="initial"):
        gtsam_spec.solve_window(g, spec=spec, initial=np.zeros(3))
    with pytest.raises(ValueError, match="initial"):
        ub.solve(g, spec=spec, solver="gtsam", initial=np.full(g.offsets[-1], np.nan))
    with pytest.raises(ValueError, match="GTSAM"):
        ub.solve(g, solver="gbp", initial=g.init)
    ref = gtsam_spec.solve_window(g, spec=spec, covariances=False, cache=False)
    again = ub.solve(g, spec=spec, solver="gtsam", covariances=False,
                     initial=ref.values)  # at the answer: one pass + check
    assert again.iterations <= 2 and np.abs(again.values - ref.values).max() < 1e-8
    lin_spec = dataclasses.replace(ub.load_spec("exp1"), horizon=6)
    lin = ub.compile_spec(lin_spec)  # linear: any start
    a = ub.solve(lin, spec=lin_spec, solver="gtsam", covariances=False)
    b = ub.solve(lin, spec=lin_spec, solver="gtsam", covariances=False, initial=np.ones(lin.offsets[-1]))
    np.testing.assert_allclose(a.values, b.values, atol=1e-10)


@pytest.mark.parametrize("name", ["exp1", "exp3"])
def test_a_zero_order_hold_spec_is_solved_alike_by_both_compilations(name):
    """model.discretisation = "zoh": GBP on the IR (Spec.B_d) and GTSAM on its own factors (native's series)
    give the same MAP, which is not Euler's."""
    spec = ub.load_spec(name)
    zoh = dataclasses.replace(spec, discretisation="zoh")
    g = ub.compile_spec(zoh)
    gbp = solve_gbp(g, covariances=False)
    ref = gtsam_spec.solve_gtsam(g, spec=zoh, covariances=False)
    euler = gtsam_spec.solve_gtsam(ub.compile_spec(spec), spec=spec, covariances=False)
    assert ref.solver == "gtsam"  # the independent compilation
    assert np.abs(gbp.stack("x") - ref.stack("x")).max() < 1e-6
    assert np.abs(ref.stack("x") - euler.stack("x")).max() > 1e-3
