"""The GBP driver: builds the reduced graph, its chains and the schedules, and iterates one of them
with relinearisation, line search, warm starts and the verdict.

Nonlinear factors (the hinge) are linearised at a linearisation point that moves towards the belief
means every ``relinearise_every`` iterations by the schedule's fraction of the way (``relin_step``;
``cluster``: 1, Gauss-Newton); with ``line_search`` the move is halved (up to ``HALVINGS`` times)
until the true energy does not grow, else the smallest is taken.

**The verdict.** ``converged`` needs the means to settle (change and lag below ``tol``) *and* the
first-order optimality of the energy: its gradient relative to the size of its terms (the
componentwise backward error of the normal equations) below ``residual_tol``. An answer the
residual contradicts is reported unconverged, with the residual. A schedule whose iteration solves the
linearised graph exactly (``cluster``: its Gauss-Newton step, or the energy's minimum in the hinges'
coordinates from there) judges the point a step reaches at once, with the line
search moved to the end of the iteration: settled when the step an iteration from it would take,
predicted with the last pass's factor (:meth:`~.schedules.Schedule.next_step`), is below ``tol``; so
an already optimal warm start costs one pass and the check (Newton's stopping rule: the predicted
step, not the step just taken).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from unigbp_bench.graph import Covariances, Graph, Solution
from unigbp_bench.settings import GBPSettings
from unigbp_bench.solvers.gbp.beliefs import MessageState
from unigbp_bench.solvers.gbp.chains import ChainLayout, cluster_chain, robot_chains
from unigbp_bench.solvers.gbp.cluster import ClusterSchedule
from unigbp_bench.solvers.gbp.divergence import GBPDivergence
from unigbp_bench.solvers.gbp.energy import Energy
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.gbp.schedules import ChainSchedule, CrossExchange, FloodSchedule, Schedule
from unigbp_bench.solvers.gbp.window import transfer_map
from unigbp_bench.solvers.kernels import announce_compile

#: Schedule names and the one each stands for (``robots`` is the chain schedule's other name).
SCHEDULE_NAMES = {"sweep": "sweep", "robots": "sweep", "cluster": "cluster", "flood": "flood"}

#: Line search: at most this many halvings of a step to a new linearisation point.
HALVINGS = 10

#: Settled iterations with a residual above tolerance after which the driver gives up (unconverged).
STUCK = 20


class GBP:
    """Vectorised GBP on a :class:`~unigbp_bench.graph.Graph`.

    Parameters
    ----------
    graph : Graph
    settings : GBPSettings, optional
        The engine's options (default: ``GBPSettings()``); keywords override single fields.
    exchange : callable, optional
        ``exchange(reduced, state) -> CrossExchange``: the chain schedule's external step (default:
        cross messages computed in process; :mod:`~unigbp_bench.solvers.distributed` passes a network).

    Attributes
    ----------
    reduced : ReducedGraph
    state : MessageState
    schedules : dict
        The schedules built so far, by canonical name (see :meth:`schedule`).
    current : Schedule
        The schedule whose beliefs are current (the last to iterate; flooding's before any solve):
        it answers :meth:`covariance`.

    Examples
    --------
    >>> engine = GBP(graph, schedule="cluster")                # doctest: +SKIP
    >>> sol = engine.solve(tol=1e-9)                           # doctest: +SKIP
    """

    def __init__(self, graph: Graph, settings: GBPSettings | None = None, *,
                 exchange: Callable[[ReducedGraph, MessageState], CrossExchange] | None = None, **overrides):
        t0 = time.perf_counter()
        announce_compile()  # a fresh installation compiles the kernels on their first use: say so, once
        self.settings = (settings or GBPSettings()).replace(**overrides)
        self.graph = graph
        self.reduced = r = ReducedGraph(graph)
        self.layout = ChainLayout.find(r)  # marks the chain batches
        self.chains = robot_chains(r, self.layout) if self.layout is not None else None
        self.cross = [eb for eb in r.batches if not eb.chain]
        self.state = MessageState(r)
        self.energy_of = Energy(r)
        self.exchange_factory = exchange
        self.shift_maps = {}  # steps -> transfer map of advance()
        self.schedules: dict[str, Schedule] = {"flood": FloodSchedule(r, self.state)}
        self.current: Schedule = self.schedules["flood"]
        self.build_seconds = time.perf_counter() - t0

    # --- the parts' state, by the names callers read ---------------------------------------------
    vdim = property(lambda self: self.reduced.vdim, doc="(V,) variable dimensions.")
    vrobot = property(lambda self: self.reduced.vrobot, doc="(V,) variable robots.")
    vstep = property(lambda self: self.reduced.vstep, doc="(V,) variable steps.")
    Dv = property(lambda self: self.reduced.Dv, doc="The padded per-variable dimension.")
    active = property(lambda self: self.reduced.active, doc="(V, Dv) coordinates the messages determine.")
    is_leaf = property(lambda self: self.reduced.is_leaf, doc="(V,) leaves absorbed into their factor.")
    batches = property(lambda self: self.reduced.batches, doc="The message-passing batches.")
    nonlinear = property(lambda self: self.reduced.nonlinear, doc="Some factor is nonlinear.")
    prior_lam = property(lambda self: self.reduced.prior_lam, doc="(V, Dv, Dv) constant priors.")
    prior_eta = property(lambda self: self.reduced.prior_eta, doc="(V, Dv) constant priors.")
    msg_eta = property(lambda self: self.state.msg_eta, doc="(S, Dv) factor-to-variable messages.")
    msg_lam = property(lambda self: self.state.msg_lam, doc="(S, Dv, Dv) factor-to-variable messages.")
    bel_eta = property(lambda self: self.state.bel_eta, doc="(V, Dv) beliefs.")
    bel_lam = property(lambda self: self.state.bel_lam, doc="(V, Dv, Dv) beliefs.")

    @property
    def means(self) -> np.ndarray:
        """(V, Dv) the belief means."""
        return self.state.means

    @means.setter
    def means(self, value: np.ndarray):
        self.state.means = value

    @property
    def lin_point(self) -> np.ndarray:
        """(V, Dv) where the nonlinear factors are linearised."""
        return self.state.lin_point

    # --- schedules ---------------------------------------------------------------------------------
    def schedule(self, name: str) -> Schedule:
        """The schedule ``name`` (``sweep``, its other name ``robots``, ``cluster``, ``flood``), built once.

        Raises
        ------
        ValueError
            A chain schedule on a graph whose robots' variables do not form chains in time.
        """
        key = SCHEDULE_NAMES[name]
        if key not in self.schedules:
            if self.chains is None:
                raise ValueError(f"schedule {name!r} needs every robot's variables to form a chain in time "
                                 "(one variable per step); use schedule='flood'")
            r, st = self.reduced, self.state
            if key == "sweep":
                ex = self.exchange_factory(r, st) if self.exchange_factory is not None else None
                self.schedules[key] = ChainSchedule(r, st, self.chains, ex)
            else:
                self.schedules[key] = ClusterSchedule(r, st, cluster_chain(r, self.layout, self.cross))
        return self.schedules[key]

    def iterate_flood(self):
        """One flooding iteration; returns (means, informed, indefinite)."""
        return self.schedule("flood").iterate(self.settings)

    def iterate_chains(self):
        """One chain-schedule iteration; returns (means, informed, indefinite)."""
        return self.schedule("sweep").iterate(self.settings)

    def iterate_cluster(self):
        """One cluster-schedule iteration; returns (means, informed, indefinite)."""
        return self.schedule("cluster").iterate(self.settings)

    # --- energy --------------------------------------------------------------------------------------
    def belief_means(self):
        """(means (V, Dv), informed (V,), indefinite (V,)) of the current beliefs."""
        return self.state.belief_means()

    def energy(self, padded: np.ndarray) -> float:
        """The energy GBP minimises at padded values (see :mod:`.energy`)."""
        return self.energy_of.energy(padded)

    def gradient(self, padded: np.ndarray):
        """(g, s): the energy's gradient at padded values and its size (see :meth:`.Energy.gradient`)."""
        return self.energy_of.gradient(padded)

    def residual(self) -> float:
        """First-order optimality of the current means (see :meth:`.Energy.residual`)."""
        return self.energy_of.residual(self.state.means)

    # --- covariances ---------------------------------------------------------------------------------
    def covariance(self, vids) -> np.ndarray:
        """Marginal covariances (len(vids), d, d) of some variables of one dimension d, as the current
        schedule's beliefs give them (a leaf's from its conditional on the factor that absorbed it)."""
        vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
        leaf = self.reduced.is_leaf[vids]
        if not leaf.any():
            return self.current.covariance(vids)
        d = int(self.reduced.vdim[vids[0]])
        out = np.empty((vids.size, d, d))
        known = None
        if not leaf.all():
            out[~leaf] = self.current.covariance(vids[~leaf])
            known = dict(zip(vids[~leaf].tolist(), out[~leaf], strict=True))  # a leaf's neighbours among them
        of_leaf = self.current.leaf_covariances(vids[leaf], known)
        out[leaf] = [of_leaf[v] for v in vids[leaf].tolist()]
        return out

    def covariances(self) -> Covariances:
        """Marginal covariances of every variable's belief."""
        self.reduced.recover_leaf_means(self.state.means)
        return self.current.covariances()

    def covariances_exact(self) -> bool:
        """Whether :meth:`covariances` are the exact marginals of the linearised graph."""
        return self.current.covariances_exact()

    # --- nonlinear factors ------------------------------------------------------------------------
    def relinearise(self, step_fraction: float) -> float:
        """Move the linearisation point ``step_fraction`` of the way to the belief means.

        With ``line_search`` the move is halved (up to ``HALVINGS`` times) until the true energy
        (:meth:`energy`) does not grow; when no trial passes, the smallest step is taken, as
        Gauss-Newton with backtracking does: linearised just outside r* the hinge has no gradient,
        and any step that brings two robots into contact raises the energy at first. A step below
        ``tol`` is taken as it is (energies cannot tell it apart). Returns the fraction taken.
        """
        st = self.state
        step = st.means - st.lin_point
        alpha = step_fraction
        small = float(np.max(np.abs(step))) * alpha < self.settings.tol
        if self.settings.line_search and not small:
            change = self.energy_of.change(st.lin_point, step)
            for _ in range(HALVINGS):
                if change(alpha) <= 0.0:
                    break
                alpha *= 0.5
        self.relinearise_at(st.lin_point + alpha * step)
        return alpha

    def relinearise_at(self, point: np.ndarray):
        """Linearise the nonlinear factors at padded values ``point``."""
        self.state.lin_point = point
        self.reduced.relinearise_at(point)

    # --- changing a running graph (the closed loop) ---------------------------------------
    def set_prior(self, *priors):
        """Replace the constant prior (the sum of unary linear factors) of variables ``vids``.

        ``priors`` are ``vids, lam, eta`` triples, one per dimension: ``lam`` (len(vids), d, d) and
        ``eta`` (len(vids), d) in canonical form; beliefs follow.
        """
        self.reduced.set_prior(*priors)
        self.state.refresh_beliefs()

    def refresh(self):
        """Re-read every factor's precision and parameters from the graph, whose variables and factors
        are the same but whose numbers changed in place (a receding window's new start prior, targets
        and measurements); the messages, means and linearisation point are kept.

        Unary factors are folded again, absorbed factors re-absorb their leaves, the other linear
        factors get their new rows, and the nonlinear ones are relinearised at the current point. A prior
        replaced by :meth:`set_prior` is read from the graph again (write it into the graph instead).
        """
        self.reduced.refresh(self.state.lin_point)
        self.state.refresh_beliefs()

    def advance(self, steps: int = 1):
        """Move a receding window ``steps`` steps forward in time, in place.

        Call it after the graph's numbers have been rewritten for the window that starts ``steps``
        steps later (same variables and factors, see :meth:`refresh`). The messages of every factor,
        and the means and linearisation point of every variable, move from step s + ``steps`` to step
        s; those with no counterpart (the new last steps) start empty, at the graph's initial values.
        The maps are computed once per ``steps``, so a control step costs no Python loop over factors.
        """
        if steps not in self.shift_maps:
            self.shift_maps[steps] = transfer_map(self.reduced, self.reduced, steps)
        self.move_state(*self.shift_maps[steps])
        self.refresh()

    def move_state(self, dst: np.ndarray, src: np.ndarray, new: np.ndarray, old: np.ndarray,
                   n_slots: int | None = None):
        """The messages of slots ``src`` moved to slots ``dst`` (every other message zero; ``n_slots``: the
        message arrays' new length, default the same), the means and linearisation points of variables
        ``old`` to ``new`` (every other at the graph's initial values); the caller then calls :meth:`refresh`."""
        st = self.state
        S = len(st.msg_eta) if n_slots is None else n_slots
        msg_eta, msg_lam = np.zeros((S, self.Dv)), np.zeros((S, self.Dv, self.Dv))
        msg_eta[dst], msg_lam[dst] = st.msg_eta[src], st.msg_lam[src]
        st.msg_eta, st.msg_lam = msg_eta, msg_lam
        st.messages_written()
        start = self.reduced.padded(self.graph.init)
        start[new], lin = st.means[old], start.copy()
        lin[new] = st.lin_point[old]
        st.means, st.lin_point = start, lin

    def warm_start(self, prev: GBP, shift: int = 1):
        """Start from a previous window's state, ``shift`` steps earlier (receding horizon).

        Messages of factors present in both windows, and the means and linearisation point of
        shared variables, are copied; the rest start empty / at the graph's initial values. Of a batch
        with silent factors (a team's hinges) only those holding a message are looked for.
        """
        st, ps = self.state, prev.state
        held = {eb.index: np.flatnonzero(ps.holding(eb)) for eb in prev.reduced.batches if eb.sparse()}
        dst, src, new, old = transfer_map(prev.reduced, self.reduced, shift, held)
        if dst.size:
            st.msg_eta[dst] = ps.msg_eta[src]
            st.msg_lam[dst] = ps.msg_lam[src]
            st.sent = True
            st.messages_written()
        if new.size:
            st.means[new] = ps.means[old]
            st.lin_point[new] = ps.lin_point[old]
        self.relinearise_at(st.lin_point)
        st.refresh_beliefs()

    # --- the driver ------------------------------------------------------------------------
    def solve(self, covariances: bool = True, raise_on_divergence: bool = True, callback=None,
              beliefs: bool = True, **overrides) -> Solution:
        """Iterate until converged (see the module docstring) or ``max_iters``.

        Parameters
        ----------
        covariances : bool
            Also return marginal covariances.
        beliefs : bool
            Leave every variable's marginal belief in the state (``bel_lam``, ``bel_eta``) at the end.
            The ``cluster`` schedule computes them only then (the node covariances of its last pass);
            False skips that for a caller that reads the means alone (the closed loop's windows).
            :meth:`covariance` answers either way.
        raise_on_divergence : bool
            Raise :class:`GBPDivergence` on an indefinite belief or a growing change.
        callback : callable, optional
            ``callback(iteration, flat_means)`` after each iteration (e.g. to record errors).
        **overrides
            Fields of :class:`GBPSettings` for this solve (e.g. ``schedule="flood"``).

        Raises
        ------
        GBPDivergence
            Non-finite numbers, an indefinite belief precision, or a change of the means that
            grows by orders of magnitude (the message names the iteration and what to try).
        """
        saved = self.settings
        self.settings = saved.replace(**overrides)  # for this solve only
        try:
            return self._solve(covariances, raise_on_divergence, callback, beliefs)
        finally:
            self.settings = saved

    def _solve(self, covariances: bool, raise_on_divergence: bool, callback, beliefs: bool) -> Solution:
        s, st, r = self.settings, self.state, self.reduced
        t_start = time.perf_counter()
        sched = self.schedule(s.schedule)
        self.current = sched
        sched.start()
        exact, relin_fraction = sched.exact(), sched.relin_fraction(s)
        solves_linearised = sched.solves_linearised()
        history, converged, delta, it, stuck = [], False, np.inf, 0, 0
        first = None  # the means the solve started from (the divergence test's scale)
        # a schedule whose iteration solves the linearised graph exactly moves the linearisation point at the
        # end of the iteration instead of the start of the next, to judge the point it accepted at once
        step_now = r.nonlinear and solves_linearised and s.relinearise_every == 1
        for it in range(1, s.max_iters + 1):
            if r.nonlinear and it > 1 and (it - 1) % s.relinearise_every == 0 and not step_now:
                self.relinearise(relin_fraction)
            before = st.means.copy()
            first = before if first is None else first
            mu, informed, indefinite = sched.iterate(s)
            informed, indefinite = informed | r.is_leaf, indefinite & ~r.is_leaf
            if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(st.bel_lam))):
                raise GBPDivergence(it, "non-finite belief", sched.hint(s))
            if np.any(indefinite) and raise_on_divergence:
                raise GBPDivergence(it, f"{int(indefinite.sum())} belief precision(s) not positive "
                                    "definite (the graph is not walk-summable under this schedule)", sched.hint(s))
            delta = float(np.max(np.abs(mu - before)[r.active])) if r.active.any() else 0.0
            st.means = mu
            history.append(delta)
            if callback is not None:
                r.recover_leaf_means(st.means)
                callback(it, r.flat(st.means))
            if exact and np.all(informed):
                converged, delta = True, 0.0
                break
            if r.nonlinear and solves_linearised and np.all(informed) and r.same_rows_at(mu):
                # the means minimise the model linearised at the means themselves: a fixed point of
                # Gauss-Newton, reached without another pass (the residual below still judges it)
                st.lin_point = mu.copy()
                converged, delta = True, 0.0
                break
            if step_now and self.relinearise(relin_fraction) == 1.0 and np.all(informed):
                # the full step was accepted: converged if its point is first-order optimal (the
                # residual, the rows relinearised there) and the step a pass from it would take,
                # predicted with the last pass's factor, is below tol: the pass that would confirm
                # it is not run
                g, size = self.gradient(st.means)
                if Energy.optimality(g, size, r.active) <= s.residual_tol and sched.next_step(g) < s.tol:
                    converged = True
                    break
            # a nonlinear fixed point also needs the linearisation point to have caught up
            lag = float(np.max(np.abs(mu - st.lin_point)[r.active])) if r.nonlinear else 0.0
            if delta < s.tol and lag < s.tol and np.all(informed):
                # settled: the verdict is first-order optimality. A settled answer the residual
                # contradicts is a slow phase or a wrong fixed point: go on, and stop after STUCK of them.
                if self.residual() <= s.residual_tol:
                    converged = True
                    break
                stuck += 1
                if stuck >= STUCK:
                    break
            else:
                stuck = 0
            if (raise_on_divergence and it >= 10 and delta > 1e4 * min(history)
                    and delta > 1e6 * (1.0 + float(np.max(np.abs(first), initial=0.0)))):
                raise GBPDivergence(it, f"the change of the means grew to {delta:.3g}", sched.hint(s))
        t_iter = time.perf_counter()
        if beliefs or covariances:
            sched.finish()
        residual = self.residual()
        if converged and not residual <= s.residual_tol:
            converged = False
        r.recover_leaf_means(st.means)
        cov = self.covariances() if covariances else None
        t_end = time.perf_counter()
        return Solution(graph=self.graph, values=r.flat(st.means), cov=cov, iterations=it,
                        converged=converged, final_change=delta, seconds=t_end - t_start,
                        solver=f"gbp-{s.schedule}", history=history, residual=residual,
                        phases={"build": self.build_seconds, "iterate": t_iter - t_start, "unpack": t_end - t_iter})


def solve_gbp(graph: Graph, settings: GBPSettings | None = None, *, covariances: bool = True, callback=None,
              **overrides) -> Solution:
    """Build the engine and solve; the time reported includes building it.

    ``overrides`` are fields of :class:`~unigbp_bench.settings.GBPSettings` (e.g. ``schedule``,
    ``tol``, ``max_iters``, ``damping``) applied to ``settings``.
    """
    t0 = time.perf_counter()
    engine = GBP(graph, settings, **overrides)
    sol = engine.solve(covariances=covariances, callback=callback)
    sol.seconds = time.perf_counter() - t0
    return sol
