"""The GBP controller on a receding window, moved forward one step at a time in place.

One factor graph over the N steps from the current time. One control step k: the window's numbers are
rewritten for step k (:func:`~unigbp_bench.graph.retarget`: start prior, targets, the measurement of
x_k) and every message, mean and linearisation point is shifted by one step (:meth:`GBP.advance`), the
appended last step seeded with the plan carried on by the dynamics (:meth:`RecedingGBP.extend_plan`);
GBP iterates (``LoopSettings.iters``, or to convergence); the controller acts on the belief of x_0
(which also holds the window's control costs: T4's pull) and applies the belief mean of u_0.

A window with gaps (``time.gaps``, gbpplanner's formulation) moves by gbpplanner's rule instead
(:func:`~unigbp_bench.control.gbp_steps.receding_shift`): its variables keep their time offsets from
now, so nothing is shifted (``GBP.advance(0)``): the retarget replaces the current state's prior and
moves the horizon prior's target, and every message, mean and linearisation point stays, to be
iterated on. Without input variables (constant-velocity dynamics) the applied input is the one whose
one-step prediction comes nearest the plan's x_1 (:func:`~unigbp_bench.control.gbp_steps.planned_input`),
and the message from the past uses the plant's input dynamics (the paper's formulation of the same spec).

The current state enters through the **message from the past**
(:class:`~unigbp_bench.control.estimators.PastMessage`): x_k's belief from the factors before it (the
window's start prior and the measurement of x_k) sent through the dynamics factor with u_k fixed at
the applied input; it becomes the next window's start prior (mean and covariance). That is the message
a fixed-lag smoother keeps when it marginalises x_k, and its mean is the Kalman filter's estimate
(verify's ``T1-closed-loop``). ``LoopSettings(carry="belief")`` carries the window belief of x_1
instead: an ablation, which counts every control cost of a window again in the next one (up to N
times in the state estimate).
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.control.estimators import PastMessage
from unigbp_bench.control.gbp_steps import belief_means, iterate, planned_input, receding_shift, state_only
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.control.plant import n_steps
from unigbp_bench.graph import Graph, compile_spec, retarget
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.spec import Spec


class RecedingGBP:
    """The centralised receding-window GBP controller (see the module docstring).

    Attributes
    ----------
    graph, engine : Graph, GBP
        The current window and its engine (None before the first step).
    shift : int
        Steps the window's state moves per control step: 1, or 0 for a window with gaps.
    starts, covs : ndarray (R, n), (R, n, n)
        The next window's start prior: the message from the past (or, ``carry="belief"``, the belief of x_1).
    x_filt : ndarray (R, K+1, n)
        x_k's belief from the past at every step (``Run.x_filt``).
    """

    name = "gbp"

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        R, n = spec.n_robots, spec.n
        self.spec, self.settings, self.K = spec, settings, n_steps(spec)
        self.starts = np.array([r.start for r in spec.robots], dtype=np.float64)
        self.covs = np.broadcast_to(spec.weights.sigma_start ** 2 * np.eye(n), (R, n, n))
        self.x_filt = np.zeros((R, self.K + 1, n))
        self.past = PastMessage(state_only(spec))
        self.shift = receding_shift(spec, settings.window)
        self.inputs = spec.planner.dynamics == "input"
        if spec.planner.variable_steps(settings.window)[1] != 1:
            raise ValueError("a receding window needs a state variable at step 1 (the first of time.gaps is 1)")
        self.graph = self.engine = None
        self.iterations = 0

    def window(self, obs: Observation) -> dict:
        """The retarget / compile arguments of the window from step ``obs.k``: t0 (s), the start prior (means
        (R, n), covariances (R, n, n)) and the measurement of x_0 (z (R, N+1, m_y), mask (R, N+1))."""
        spec, N = self.spec, self.settings.window
        R, m_y = spec.n_robots, spec.m_y
        zk = np.zeros((R, N + 1, m_y))
        zk[:, 0] = obs.z
        mask = np.zeros((R, N + 1), bool)
        mask[:, 0] = obs.has_z
        return dict(t0=obs.k * spec.dt, starts=self.starts, start_cov=self.covs, measurements={"z": zk, "mask": mask})

    def next_window(self, obs: Observation, window: dict) -> tuple[Graph, GBP]:
        """The graph and engine of step ``obs.k``'s window: the previous one retargeted and advanced in
        place by ``shift`` steps, its new last step seeded by :meth:`extend_plan` (k = 0: compiled; its
        sensor node of x_0 exists from the start, as step 0 is measured)."""
        if self.engine is None:
            g = compile_spec(self.spec, horizon=self.settings.window, **window)
            return g, GBP(g, self.settings.gbp_settings(self.spec))
        retarget(self.graph, self.spec, **window)
        if self.shift == 1:
            self.extend_plan(self.graph)
        self.engine.advance(self.shift)
        return self.graph, self.engine

    def extend_plan(self, graph: Graph) -> None:
        """Seed the step a shifted window appends (its last) in ``graph``'s initial values with the
        current window's plan carried one step on: x_N = A_d x_N + B_d u_{N-1}, its last input held
        (without input variables, x_N = A_d x_N), instead of at the reference. A tail seeded at the
        reference can sit inside another robot (two robots on crossing lines meet there), and
        Gauss-Newton from inside a hinge overshoots it and then chatters across its edge for ten or
        more iterations."""
        old, spec, N = self.graph, self.spec, self.settings.window
        x = self.means(old.ids("x", [N])[:, 0]) @ spec.A_d.T
        init, o = np.array(graph.init), graph.offsets
        if self.inputs:
            u = self.means(old.ids("u", [N - 1])[:, 0])
            x += u @ spec.B_d.T
            init[(o[graph.ids("u", [N - 1])[:, 0]][:, None] + np.arange(spec.m)).reshape(-1)] = u.reshape(-1)
        init[(o[graph.ids("x", [N])[:, 0]][:, None] + np.arange(spec.n)).reshape(-1)] = x.reshape(-1)
        graph.set_init(init)

    def solved(self, obs: Observation) -> None:
        """Called after each step's iterations (a subclass reads the engine's counters here)."""

    def run_window(self) -> int:
        """Solve the current window (one half step's GBP iterations); returns the iterations run."""
        return iterate(self.engine, self.settings)

    def means(self, ids) -> np.ndarray:
        """The current window's means (len(ids), d) of variables ``ids`` (one dimension d)."""
        return belief_means(self.engine, ids)

    def covariance(self, ids) -> np.ndarray:
        """The current window's marginal covariances of variables ``ids`` (the ``carry="belief"`` ablation)."""
        return self.engine.covariance(ids)

    def _solve_step(self, obs: Observation) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Iterate step k's window; sets the estimate and x_filt[:, k]; returns the input u_k (R, m)
        (zeros at k = K) and the message from the past (mean (R, n), covariance (R, n, n))."""
        k, R = obs.k, self.spec.n_robots
        self.graph, self.engine = self.next_window(obs, self.window(obs))
        self.iterations += self.run_window()
        self.solved(obs)
        g = self.graph
        self.estimate = self.means([g.id(i, "x", 0) for i in range(R)])
        if k == self.K:
            u = np.zeros((R, self.spec.m))
        elif self.inputs:
            u = self.means([g.id(i, "u", 0) for i in range(R)])
        else:
            u = planned_input(self.spec, self.estimate, self.means([g.id(i, "x", 1) for i in range(R)]))
        self.x_filt[:, k], _, x_pred, cov_pred = self.past(self.starts, self.covs, obs.z, obs.has_z, u)
        return u, (x_pred, cov_pred)

    def act(self, obs: Observation) -> np.ndarray:
        u, (x_pred, cov_pred) = self._solve_step(obs)
        X1 = [self.graph.id(i, "x", 1) for i in range(self.spec.n_robots)]
        self.planned = self.means(X1)
        if self.settings.carry == "past":
            self.starts, self.covs = x_pred, cov_pred
        else:  # the ablation: the window belief, control costs included
            self.starts, self.covs = self.planned.copy(), self.covariance(X1)
        return u

    def finish(self, obs: Observation) -> None:
        self._solve_step(obs)

    def record(self) -> dict:
        return {"x_filt": self.x_filt}
