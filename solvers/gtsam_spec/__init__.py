"""The independent GTSAM reference: a problem spec compiled straight into GTSAM's own factor graph.

The GBP engine solves the graph IR of :func:`unigbp_bench.graph.compile_spec`, whose residuals and
Jacobians are the templates of :mod:`unigbp_bench.factors`. This package is the *second compilation*
the project's "GBP matches GTSAM" claim rests on: it reads the :class:`~unigbp_bench.spec.Spec` (and
the same window arguments as ``compile_spec``) and writes every factor of docs/model.md, section 3,
again, from that page, with GTSAM's own factor types. It imports nothing from ``unigbp_bench.factors``
nor from the IR's compile step (``compile_spec``, ``seed_trajectory``, ``whitened_rows``); a bug in
either is then a disagreement between the two answers (tests/solvers/gtsam_spec/test_compiler.py mutates
each template and checks that it is seen).

Factors (keys ``gtsam.symbol(kind, index)``, kind ``x``, ``u``, ``r``, ``y``):

* start: ``PriorFactorVector(x_0, start)``, noise ``Isotropic.Sigma(n, sigma_start)`` or
  ``Gaussian.Covariance(start_cov)``;
* dynamics: ``JacobianFactor(x_k: -A_d, u_k: -B_d, x_k+1: I; b = 0)`` in a ``LinearContainerFactor``,
  ``Isotropic.Sigma(n, sigma_dynamics)`` (``Constrained.All(n)`` for hard dynamics);
  dynamics_known_input: ``JacobianFactor(x_k: -A_d, x_k+1: I; b = B_d u_k)``, the same noise;
* effort: ``PriorFactorVector(u_k, 0)``, ``Gaussian.Information(R)``;
* tracking: ``PriorFactorVector(x_k, ref_k)``, ``Gaussian.Information(Q)`` (``S`` at k = N);
* reference_prior: ``PriorFactorVector(r_k, seed_k)``, ``Isotropic.Sigma(n, sigma_reference)``
  (``sigma_reference_ends`` at k = 0 and N);
* plan_tracking: ``BetweenFactorVector(r_k, x_k, 0)`` (error x_k - r_k), ``Gaussian.Information(Q or S)``;
* sensor_prior: ``PriorFactorVector(y_k, z_k)``, ``Gaussian.Covariance(measurement_cov)``;
* measurement: ``JacobianFactor(y_k: I, x_k: -C; b = 0)``, ``Isotropic.Sigma(m_y, sigma_measurement)``;
* collision: the hinge of eq. (24) at d_s (:func:`hinge_radius`: r*, or 2.2 robot radii), :func:`hinge`
  (NumPy, every pair at once) and :func:`hinge_factor` (a ``CustomFactor``, only for ``method="lm"``);
* constant_velocity (gbpplanner's formulation): ``JacobianFactor(x_s: -F(dt), x_s': I; b = 0)`` for each gap
  dt between consecutive state variables, F(dt) = [[I, dt I], [0, I]], with the noise of
  ``Gaussian.Covariance(sigma_d^2 [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]])`` (the covariance, not the
  IR's closed-form precision), whitened by that model's R (a JacobianFactor takes diagonal noise);
* horizon_prior: ``PriorFactorVector(x_N, h, Isotropic.Sigma(n, sigma_horizon))``, h from
  :func:`horizon_goal`; with it no plan variables and no tracking.

The state variables sit at ``spec.planner.variable_steps(N)`` (every step unless ``time.gaps``).

A_d = I + dt A and B_d = dt B are formed here from the spec's continuous-time A and B (forward Euler,
docs/model.md section 1). The planning seed is written here from docs/model.md section 3 (:func:`plan_seed`).

Modules, each importing only those above it:

* :mod:`~unigbp_bench.solvers.gtsam_spec.native`: the maths of docs/model.md and the factor builders;
* :mod:`~unigbp_bench.solvers.gtsam_spec.compiler`: one window as GTSAM factors (:func:`compile_window`,
  :class:`SpecFactorGraph`), and the match of its variables to the IR's by (robot, kind, step);
* :mod:`~unigbp_bench.solvers.gtsam_spec.optimizer`: which optimiser runs when (GTSAM's for a linear
  graph, a backtracking Gauss-Newton loop with collision hinges, or GTSAM's Levenberg-Marquardt), and why;
* :mod:`~unigbp_bench.solvers.gtsam_spec.cache`: repeated windows of one structure, what does not move
  built once (:class:`WindowCache`, :func:`window_cache`);
* :mod:`~unigbp_bench.solvers.gtsam_spec.solve`: the entry points, the answer and its covariances on the IR
  graph's variables (:func:`solve_spec_gtsam`, :func:`solve_window`), and the GTSAM reference for any
  graph (:func:`solve_gtsam`: this compilation, or the IR path for a graph without a window).

Variables get their keys here; they are matched to the IR graph's ids by (robot, kind, step) only at the
end, and a variable that one side has and the other has not is an error.
"""

from unigbp_bench.solvers.gtsam_spec.cache import CACHE_SIZE, WindowCache, clear_window_caches, window_cache
from unigbp_bench.solvers.gtsam_spec.compiler import SpecFactorGraph, compile_window
from unigbp_bench.solvers.gtsam_spec.native import HINGE_EPS, hinge, hinge_factor, hinge_radius, horizon_goal, plan_seed
from unigbp_bench.solvers.gtsam_spec.optimizer import optimize
from unigbp_bench.solvers.gtsam_spec.solve import has_window, solve_gtsam, solve_spec_gtsam, solve_window

__all__ = [
    "CACHE_SIZE",
    "HINGE_EPS",
    "SpecFactorGraph",
    "WindowCache",
    "clear_window_caches",
    "compile_window",
    "has_window",
    "hinge",
    "hinge_factor",
    "hinge_radius",
    "horizon_goal",
    "optimize",
    "plan_seed",
    "solve_gtsam",
    "solve_spec_gtsam",
    "solve_window",
    "window_cache",
]
