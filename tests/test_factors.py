"""Every factor template's Jacobian against central finite differences, across batch sizes."""

import numpy as np
import pytest

from unigbp_bench import factors as fac
from unigbp_bench.spec import double_integrator


def numeric_jacobians(t, xs, params, eps=1e-6):
    out = []
    for j, xj in enumerate(xs):
        F, dj = xj.shape
        J = np.zeros((F, t.dim, dj))
        for c in range(dj):
            xp = [x.copy() for x in xs]
            xm = [x.copy() for x in xs]
            xp[j][:, c] += eps
            xm[j][:, c] -= eps
            J[:, :, c] = (t.residual(xp, params) - t.residual(xm, params)) / (2 * eps)
        out.append(J)
    return out


A, B = double_integrator()
A_d, B_d = np.eye(4) + 0.1 * A, 0.1 * B
A3, B3 = np.eye(3) + 0.2 * np.ones((3, 3)), np.ones((3, 1))


def _minus_b(xs, b):
    return xs[0] - b


#: Each linear template with its residual written out from the factor table (docs/model.md, factors.py's
#: docstring), independently of the J blocks the template is built from.
LINEAR = [
    (fac.start(4), _minus_b),
    (fac.dynamics(A_d, B_d), lambda xs, b: xs[2] - xs[0] @ A_d.T - xs[1] @ B_d.T - b),
    (fac.dynamics_known_input(A_d), lambda xs, b: xs[1] - xs[0] @ A_d.T - b),
    (fac.effort(2), _minus_b),
    (fac.tracking(4), _minus_b),
    (fac.reference_prior(4), _minus_b),
    (fac.plan_tracking(4), lambda xs, b: xs[0] - xs[1] - b),
    (fac.sensor_prior(4), _minus_b),
    (fac.measurement(4), lambda xs, b: xs[0] - xs[1] - b),
    (fac.dynamics(A3, B3), lambda xs, b: xs[2] - xs[0] @ A3.T - xs[1] @ B3.T - b),
]


@pytest.mark.parametrize("template,by_hand", LINEAR, ids=lambda t: f"{t.name}-{t.dims}" if hasattr(t, "dims") else "")
@pytest.mark.parametrize("F", [1, 7])
def test_linear_jacobians_match_finite_differences(template, by_hand, F, rng):
    """The template's residual equals the hand-written one, and its Jacobians equal central differences of
    the hand-written residual (not of the template's own, which is built from the same J)."""
    xs = [rng.normal(size=(F, d)) for d in template.dims]
    params = {"b": rng.normal(size=(F, template.dim))}
    np.testing.assert_allclose(template.residual(xs, params), by_hand(xs, params["b"]), atol=1e-13)

    class HandWritten:
        def residual(self, xs, params):
            return by_hand(xs, params["b"])

    HandWritten.dim = template.dim
    for Jn, Ja in zip(numeric_jacobians(HandWritten(), xs, params), template.jacobians(xs, params), strict=True):
        np.testing.assert_allclose(Ja, Jn, atol=1e-8)


def test_dynamics_residual_is_the_euler_step(rng):
    t = fac.dynamics(A_d, B_d)
    x, u = rng.normal(size=(3, 4)), rng.normal(size=(3, 2))
    x1 = x @ A_d.T + u @ B_d.T
    np.testing.assert_allclose(t.residual([x, u, x1], {"b": np.zeros((3, 4))}), 0.0, atol=1e-14)
    # p_{k+1} = p_k + dt v_k, v_{k+1} = v_k + dt a_k: the double integrator by hand
    np.testing.assert_allclose(x1[:, :2], x[:, :2] + 0.1 * x[:, 2:], atol=1e-15)
    np.testing.assert_allclose(x1[:, 2:], x[:, 2:] + 0.1 * u, atol=1e-15)


def _pair(rng, F, dist, n=4):
    xi = rng.normal(size=(F, n))
    ang = rng.uniform(0, 2 * np.pi, F)
    xj = xi.copy()
    xj[:, :2] -= dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    xj[:, 2:] = rng.normal(size=(F, n - 2))
    return [xi, xj]


@pytest.mark.parametrize("F", [1, 5, 40])
@pytest.mark.parametrize("side", ["inside", "outside"])
def test_collision_jacobian_both_sides_of_r_star(F, side, rng):
    r_star = 1.32
    t = fac.Collision(4, r_star)
    lo, hi = (0.05, 0.95) if side == "inside" else (1.05, 3.0)
    xs = _pair(rng, F, rng.uniform(lo, hi, F) * r_star)
    Ja = t.jacobians(xs)
    for Jn, J in zip(numeric_jacobians(t, xs, None), Ja, strict=True):
        np.testing.assert_allclose(J, Jn, atol=1e-7)
    h = t.residual(xs)[:, 0]
    d = np.linalg.norm(xs[0][:, :2] - xs[1][:, :2], axis=1)
    np.testing.assert_allclose(h, np.maximum(0, 1 - d / r_star), atol=1e-15)
    if side == "outside":
        assert np.all(h == 0) and np.all(Ja[0] == 0) and np.all(Ja[1] == 0)
    else:
        assert np.all(Ja[0][:, 0, 2:] == 0), "the hinge never depends on velocities"


@pytest.mark.parametrize("side", ["inside", "outside"])
def test_collision_in_its_coordinates_is_the_residual_with_its_jacobian_and_hessian(side, rng):
    """In p = P [x_i; x_j] (the relative position): h(p) is the residual, J(p) P its Jacobian, and H(p)
    central differences of J (inside r*: negative along the tangent, zero along the normal); outside r*
    all three vanish."""
    r_star, n, F = 1.32, 4, 6
    t = fac.Collision(n, r_star)
    lo, hi = (0.1, 0.95) if side == "inside" else (1.05, 3.0)
    xs = _pair(rng, F, rng.uniform(lo, hi, F) * r_star)
    P = t.coordinates()
    p = np.concatenate(xs, axis=1) @ P.T
    np.testing.assert_array_equal(p, xs[0][:, :2] - xs[1][:, :2])
    h, J, H = t.in_coordinates(p)
    assert h.shape == (F, 1) and J.shape == (F, 1, 2) and H.shape == (F, 1, 2, 2)
    np.testing.assert_allclose(h, t.residual(xs), atol=1e-15)
    np.testing.assert_array_equal(t.in_coordinates(p, derivatives=False)[0], h)
    np.testing.assert_allclose(J @ P, np.concatenate(t.jacobians(xs), axis=2), atol=1e-15)
    eps, fd = 1e-6, np.zeros((F, 2, 2))
    for k in range(2):
        dp = np.zeros(2)
        dp[k] = eps
        fd[:, :, k] = (t.in_coordinates(p + dp)[1][:, 0] - t.in_coordinates(p - dp)[1][:, 0]) / (2 * eps)
    np.testing.assert_allclose(H[:, 0], fd, atol=1e-6)
    d = np.linalg.norm(p, axis=1)
    e = p / d[:, None]
    tangent = e @ np.array([[0.0, 1.0], [-1.0, 0.0]])
    if side == "outside":
        assert np.all(h == 0) and np.all(J == 0) and np.all(H == 0)
    else:
        curv = np.einsum("fa,fab,fb->f", tangent, H[:, 0], tangent)
        np.testing.assert_allclose(curv, -1 / (r_star * d), rtol=1e-12)  # d's curvature 1 / d, negated
        np.testing.assert_allclose(np.einsum("fa,fab,fb->f", e, H[:, 0], e), 0.0, atol=1e-12)


def test_collision_silent_along_a_step_is_zero_all_along_it(rng):
    """A hinge flagged silent along a step has a zero residual at every sampled point of it; the hinges
    that touch r* somewhere along their step are never flagged."""
    r_star, F = 1.32, 400
    t = fac.Collision(4, r_star)
    xs = _pair(rng, F, rng.uniform(0.5, 4.0, F) * r_star)
    steps = [rng.normal(scale=1.5, size=(F, 4)) for _ in range(2)]
    silent = t.silent_along(xs, steps)
    along = np.array([t.residual([x + a * s for x, s in zip(xs, steps, strict=True)])[:, 0]
                      for a in np.linspace(0.0, 1.0, 201)])  # (alphas, F)
    touches = np.any(along > 0.0, axis=0)
    assert not np.any(silent & touches)
    assert silent.sum() > 50 and touches.sum() > 50  # both kinds occur in this sample
    assert not fac.start(4).silent_along([xs[0]], [steps[0]], {}).any()  # the default: none known


def test_collision_at_zero_distance_uses_the_fallback_direction():
    t = fac.Collision(4, 1.32)
    x = np.array([[1.0, 2.0, 0.3, -0.1]])
    xs = [x, x.copy()]
    np.testing.assert_allclose(t.residual(xs), [[1.0]])
    Ji, Jj = t.jacobians(xs)
    np.testing.assert_allclose(Ji[0, 0], [-1 / 1.32, 0, 0, 0])
    np.testing.assert_allclose(Jj[0, 0], [1 / 1.32, 0, 0, 0])
    # it is the limit of the true gradient as robot i approaches j from the +x side
    eps = 1e-9
    xs_near = [x + [eps, 0, 0, 0], x.copy()]
    np.testing.assert_allclose(t.jacobians(xs_near)[0], Ji, atol=1e-12)
    # a GN step along the fallback separates the robots: h decreases to first order
    step = 0.1 * np.array([[1.0, 0, 0, 0]])
    assert t.residual([x + step, x - step])[0, 0] < 1.0


def test_min_pair_distance_closed_form():
    pos = np.zeros((3, 2, 2))
    pos[1, :, 0] = [3.0, 1.0]
    pos[2, :, 1] = [5.0, 4.0]
    dmin, per_step = fac.min_pair_distance(pos)
    np.testing.assert_allclose(per_step, [3.0, 1.0])
    assert dmin == 1.0


def test_the_hinges_compiled_rows_and_silence_are_the_generic_ones():
    """Collision.rows_in_place (read from padded values, compact: the hinges in contact alone) against
    whitened_rows (gathered, generic, every hinge): the same hinges with nonzero rows, the same Jacobian rows,
    right-hand sides to rounding; silent_along_in_place equal to silent_along."""
    from unigbp_bench.graph import compile_spec
    from unigbp_bench.graph.rows import whitened_rows
    from unigbp_bench.solvers.gbp import GBP
    from unigbp_bench.studies.scenarios import scenario_spec

    g = compile_spec(scenario_spec("circle-swap", 6, "gbpplanner"))
    r = GBP(g, schedule="sweep").reduced
    rng = np.random.default_rng(0)
    x = r.padded(g.init) + 0.3 * rng.standard_normal((g.n_variables, r.Dv))
    step = 0.5 * rng.standard_normal(x.shape)
    (eb,) = r.nonlinear_batches()
    b = g.batches[eb.index]
    A, c, live = b.template.rows_in_place(x, eb.ids, b.W[0], b.params)
    A_ref, c_ref = whitened_rows(g, b, r.flat(x))
    contact = np.any(A_ref.reshape(len(b), -1) != 0.0, axis=1)
    assert 0 < contact.sum() < len(b)  # some hinges in contact, some not
    np.testing.assert_array_equal(live, np.flatnonzero(contact))
    assert not np.any(c_ref[~contact])
    np.testing.assert_array_equal(A, A_ref[live])
    np.testing.assert_allclose(c, c_ref[live], rtol=1e-14, atol=1e-14 * np.abs(c_ref).max())
    silent = b.template.silent_along_in_place(x, step, eb.ids, b.params)
    ref = b.template.silent_along(eb.split(eb.slot_values(x)), eb.split(eb.slot_values(step)), b.params)
    assert 0 < silent.sum() < len(b)
    np.testing.assert_array_equal(silent, ref)
