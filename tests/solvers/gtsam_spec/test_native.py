"""The maths written again from docs/model.md (:mod:`unigbp_bench.solvers.gtsam_spec.native`): the hinge
and its CustomFactor against GTSAM's numerical derivatives."""

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from unigbp_bench.solvers import gtsam_spec


def _pairs(rng, P=40, radius=1.32):
    pi = rng.uniform(-1, 1, (P, 4))
    pj = pi + np.column_stack([rng.uniform(-1.6, 1.6, (P, 2)), rng.normal(size=(P, 2))])
    return pi, pj


def test_hinge_jacobians_match_gtsam_numerical_derivative(rng):
    radius = 1.32
    pi, pj = _pairs(rng)
    h, g = gtsam_spec.hinge(pi[:, :2], pj[:, :2], radius)
    d = np.linalg.norm(pi[:, :2] - pj[:, :2], axis=1)
    np.testing.assert_allclose(h, np.maximum(0.0, 1.0 - d / radius), rtol=0, atol=1e-15)
    active = 0
    for p in range(len(pi)):
        if abs(d[p] - radius) < 1e-4:
            continue  # the kink: no derivative
        f = lambda a, b: gtsam_spec.hinge(a[None, :2], b[None, :2], radius)[0]  # noqa: E731
        Ji = numericalDerivative21(f, pi[p], pj[p], 1e-6)
        Jj = numericalDerivative22(f, pi[p], pj[p], 1e-6)
        np.testing.assert_allclose(Ji[0, :2], g[p], atol=1e-8)
        np.testing.assert_allclose(Jj[0, :2], -g[p], atol=1e-8)
        np.testing.assert_allclose(Ji[0, 2:], 0.0, atol=1e-12)
        active += d[p] < radius
    assert active >= 5


def test_hinge_factor_linearises_to_the_whitened_numerical_derivative(rng):
    n, radius, sigma = 4, 1.32, 0.01
    pi, pj = _pairs(rng, P=10)
    for p in range(len(pi)):
        f = gtsam_spec.hinge_factor(1, 2, n, radius, sigma)
        vals = gtsam.Values()
        vals.insert(1, pi[p])
        vals.insert(2, pj[p])
        A, b = f.linearize(vals).jacobian()
        h = gtsam_spec.hinge(pi[p][None, :2], pj[p][None, :2], radius)[0]
        np.testing.assert_allclose(b, -h / sigma, atol=1e-12)
        if abs(np.linalg.norm(pi[p, :2] - pj[p, :2]) - radius) > 1e-4:
            fn = lambda a, c: gtsam_spec.hinge(a[None, :2], c[None, :2], radius)[0]  # noqa: E731
            num = np.hstack([numericalDerivative21(fn, pi[p], pj[p], 1e-6),
                             numericalDerivative22(fn, pi[p], pj[p], 1e-6)])
            np.testing.assert_allclose(A, num / sigma, atol=1e-5)
        assert np.isclose(f.error(vals), 0.5 * (h[0] / sigma) ** 2, rtol=1e-12)


def test_hinge_at_coincident_positions_pushes_along_plus_x():
    h, g = gtsam_spec.hinge(np.zeros((1, 2)), np.zeros((1, 2)), 2.0)
    assert h[0] == 1.0
    np.testing.assert_array_equal(g, [[-0.5, 0.0]])  # dh/dp_i = -(+x) / r*: h falls as robot i moves along +x


def test_the_independent_discretisation_is_the_specs():
    """native.discretised (the hold's power series, or Euler) against Spec.A_d / B_d (Van Loan's matrix
    exponential): the double integrator, a rotation (A not nilpotent: the series' many terms) and Euler."""
    import dataclasses

    from unigbp_bench.solvers.gtsam_spec.native import discretised
    from unigbp_bench.spec import load_spec

    spec = load_spec("exp1")
    w = 2.0
    rotation = dataclasses.replace(spec, A=np.array([[0.0, w, 0.0, 0.0], [-w, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                                                     [0.0, 0.0, 0.0, 0.0]]), discretisation="zoh")
    for s in (spec, dataclasses.replace(spec, discretisation="zoh"), rotation):
        A_d, B_d = discretised(s)
        np.testing.assert_allclose(A_d, s.A_d, rtol=0, atol=1e-14)
        np.testing.assert_allclose(B_d, s.B_d, rtol=0, atol=1e-14)
    c, sn = np.cos(w * spec.dt), np.sin(w * spec.dt)
    np.testing.assert_allclose(discretised(rotation)[0][:2, :2], [[c, sn], [-sn, c]], rtol=0, atol=1e-15)
