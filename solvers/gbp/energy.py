"""The energy GBP minimises, its gradient and the residual of the verdict, and the energy change of a
line search: one evaluator of the reduced graph's energy.

With the leaves minimised out, the energy at padded values x is, up to a constant, the priors
0.5 x^T Lambda x - eta^T x, 0.5 |A x_f - c|^2 of every linear message batch, and 0.5 rho^T W rho
of every nonlinear factor.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.linalg import c_order, factor_gradient, prior_gradient


class Energy:
    """The energy of a :class:`~.reduced.ReducedGraph` and its derivatives (see the module docstring)."""

    def __init__(self, reduced: ReducedGraph):
        self.reduced = reduced

    def _nonlinear_residual(self, eb, xf: np.ndarray, b=None):
        """The residuals and precisions of a nonlinear batch at its slots' values ``xf`` (``b``: the IR
        batch of those factors; default: all of the batch's)."""
        b = self.reduced.graph.batches[eb.index] if b is None else b
        return b.template.residual(eb.split(xf), b.params), b.W

    def energy(self, padded: np.ndarray) -> float:
        """The energy at padded values (V, Dv)."""
        r = self.reduced
        x = np.where(r.active, padded, 0.0)
        total = float(0.5 * np.einsum("vi,vij,vj->", x, r.prior_lam, x) - np.einsum("vi,vi->", r.prior_eta, x))
        for eb in r.batches:
            xf = eb.slot_values(x)
            if eb.linear:
                res = np.einsum("fij,fj->fi", eb.A, xf) - eb.c
                total += 0.5 * float(np.einsum("fi,fi->", res, res))
            else:
                rho, W = self._nonlinear_residual(eb, xf)
                total += 0.5 * float(np.einsum("fi,fij,fj->", rho, W, rho))
        return total

    def gradient(self, padded: np.ndarray):
        """The gradient g of :meth:`energy` at padded values (V, Dv) (nonlinear factors at their
        linearisation) and its size s, the same sums taken in absolute values: |Lambda||x| + |eta|
        for the priors and |A|^T (|A||x| + |c|) for every batch. Zero outside ``active``."""
        r = self.reduced
        x = np.where(r.active, padded, 0.0)
        g, s = np.empty_like(x), np.empty_like(x)
        prior_gradient(r.prior_lam, r.prior_eta, x, g, s)
        for eb in r.batches:  # of a batch with compact rows, the factors that have some (zero rows add nothing)
            factor_gradient(*c_order(*eb.live_rows(), eb.offs), x, g, s)
        return np.where(r.active, g, 0.0), np.where(r.active, s, 0.0)

    def residual(self, means: np.ndarray) -> float:
        """First-order optimality of padded means: max_i |g_i| / s_i over the coordinates the
        messages determine, with g and s from :meth:`gradient` (the componentwise backward error
        of the normal equations: rounding-sized at an exact answer, whatever the precisions)."""
        return self.optimality(*self.gradient(means), self.reduced.active)

    @staticmethod
    def optimality(g: np.ndarray, s: np.ndarray, active: np.ndarray) -> float:
        """The residual of :meth:`residual` from a gradient and its size (:meth:`gradient`)."""
        ratio = np.abs(g)[active] / np.maximum(s[active], np.finfo(float).tiny)
        return float(ratio.max()) if ratio.size else 0.0

    def change(self, padded: np.ndarray, step: np.ndarray):
        """``alpha -> energy(padded + alpha step) - energy(padded)``, computed as a difference (the
        quadratic part exactly as alpha g.s + alpha^2 s.H.s / 2, the nonlinear factors' residuals
        evaluated), so that steps far below the energy's own size are still told apart. For alpha in [0, 1]
        (a line search's): the nonlinear factors that stay silent over that whole step are left out."""
        r = self.reduced
        x, s = np.where(r.active, padded, 0.0), np.where(r.active, step, 0.0)
        gs = float(np.einsum("vi,vij,vj->", s, r.prior_lam, x) - np.einsum("vi,vi->", r.prior_eta, s))
        sHs = float(np.einsum("vi,vij,vj->", s, r.prior_lam, s))
        nonlin = []
        for eb in r.batches:
            if eb.linear:
                xf, sf = eb.slot_values(x), eb.slot_values(s)
                As = np.einsum("fij,fj->fi", eb.A, sf)
                gs += float(np.einsum("fi,fi->", np.einsum("fij,fj->fi", eb.A, xf) - eb.c, As))
                sHs += float(np.einsum("fi,fi->", As, As))
            else:  # the factors that stay silent all along the step (hinges far apart) add nothing
                b = r.graph.batches[eb.index]
                silent = b.template.silent_along_in_place(x, s, eb.ids, b.params)
                if silent is None:
                    xf, sf = eb.slot_values(x), eb.slot_values(s)
                    silent = b.template.silent_along(eb.split(xf), eb.split(sf), b.params)
                live = np.flatnonzero(~silent)
                if live.size == 0:
                    continue
                xf, sf, b = eb.slot_values(x, live), eb.slot_values(s, live), b.subset(live)

                def energy_at(v, eb=eb, b=b):
                    rho, W = self._nonlinear_residual(eb, v, b)
                    return 0.5 * np.einsum("fi,fij,fj->f", rho, W, rho)

                nonlin.append((energy_at, xf, sf, energy_at(xf)))

        def change(alpha: float) -> float:
            total = alpha * gs + 0.5 * alpha * alpha * sHs
            for energy_at, xf, sf, e0 in nonlin:
                total += float(np.sum(energy_at(xf + alpha * sf) - e0))
            return total

        return change
