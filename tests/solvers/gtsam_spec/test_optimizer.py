"""Solving one compiled window (:mod:`unigbp_bench.solvers.gtsam_spec.optimizer`): the energy is GTSAM's
error, why the hinge path keeps its own backtracking loop, the hard-dynamics first step, and LM."""

import gtsam
import numpy as np

import unigbp_bench as ub
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers import gtsam_spec
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec.optimizer import Energy
from unigbp_bench.studies import verify


def test_the_energy_is_gtsams_error_with_the_hinges(swap_spec):
    spec = ub.load_spec(swap_spec(12))
    z = np.random.default_rng(3).normal(size=(2, 13, 4))
    mask = np.zeros((2, 13), bool)
    mask[:, ::4] = True
    sg = gtsam_spec.compile_window(spec, measurements={"z": z, "mask": mask})
    fg = gtsam.NonlinearFactorGraph(sg.graph)
    for a, b in sg.hinge_keys:
        fg.add(gtsam_spec.hinge_factor(int(a), int(b), sg.n, sg.radius, sg.sigma_collision))
    lin = sg.graph.linearize(sg.zero())
    energy = Energy(sg, lin)
    x = sg.flat(sg.initial) + np.random.default_rng(4).normal(scale=0.3, size=int(sg.offsets[-1]))
    vals = gtsam.Values()
    for i, k in enumerate(sg.order):
        vals.insert(int(k), x[sg.offsets[i]:sg.offsets[i + 1]])
    assert np.isclose(energy(x), fg.error(vals), rtol=1e-12)
    # and the IR's energy of the same window at the same values (matched by (robot, kind, step))
    g = ub.compile_spec(spec, measurements={"z": z, "mask": mask})
    pos = sg.ir_positions(g)
    x_ir = np.concatenate([x[sg.offsets[p]:sg.offsets[p + 1]] for p in pos])
    assert np.isclose(g.energy(x_ir), energy(x), rtol=1e-12)


def test_gauss_newton_optimizer_alone_does_not_converge_on_exp2():
    """Why the hinge path keeps a hand-written backtracking loop: GTSAM's GaussNewtonOptimizer (full
    steps) on the same factors, hinges as CustomFactors, does not settle on exp2."""
    sg = gtsam_spec.compile_window(ub.load_spec("exp2"))
    fg = gtsam.NonlinearFactorGraph(sg.graph)
    for a, b in sg.hinge_keys:
        fg.add(gtsam_spec.hinge_factor(int(a), int(b), sg.n, sg.radius, sg.sigma_collision))
    params = gtsam.GaussNewtonParams()
    params.setMaxIterations(60)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    params.setErrorTol(0.0)
    gn = sg.flat(gtsam.GaussNewtonOptimizer(fg, sg.initial, params).optimize())
    spec = ub.load_spec("exp2")
    g = ub.compile_spec(spec)
    ours = gtsam_spec.solve_window(g, spec=spec, covariances=False)
    assert ours.converged
    pos = sg.ir_positions(g)
    gn_ir = np.concatenate([gn[sg.offsets[p]:sg.offsets[p + 1]] for p in pos])
    assert g.energy(gn_ir) > g.energy(ours.values) + 1e-3

def test_hard_dynamics_with_hinges_match_the_ir_path():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    a = ub.solve(g, spec=spec, solver="gtsam", hard_dynamics=True, covariances=False)
    b = solve_gtsam_ir(g, hard_dynamics=True, covariances=False)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.values, b.values, atol=1e-8)
    x, u = a.stack("x")[0], a.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ verify.SWAP.A_d.T + u @ verify.SWAP.B_d.T, atol=1e-12)


def test_lm_reaches_the_same_minimum_as_the_gauss_newton_loop():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    gn = gtsam_spec.solve_window(g, spec=spec, covariances=False)
    lm = gtsam_spec.solve_window(g, GTSAMSettings(method="lm", max_iters=100), spec=spec, covariances=False)
    assert gn.converged and lm.final_change < 1e-7  # LM stops near it (its step bound), as on the IR
    np.testing.assert_allclose(lm.values, gn.values, atol=1e-7)
    assert np.isclose(g.energy(lm.values), g.energy(gn.values), rtol=1e-12)
