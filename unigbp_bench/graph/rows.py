"""A factor batch linearised at given values, as the backends assemble it: Jacobian rows and their
right-hand side, plain or whitened by the batch's precisions."""

from __future__ import annotations

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph.ir import FactorBatch, Graph


def linearised_rows(graph: Graph, b: FactorBatch, flat_values: np.ndarray):
    """Batch ``b`` linearised at ``flat_values``: rho ~ J v - rhs, before whitening.

    Returns ``J`` (F, d, D) (all slots side by side; a broadcast view for a constant Jacobian) and
    ``rhs`` (F, d): ``b`` for a linear factor, ``J v0 - rho(v0)`` for a nonlinear one.
    """
    t = b.template
    if isinstance(t, fac.LinearTemplate):  # constant Jacobians: no values needed
        J = t.J_all
        return np.broadcast_to(J, (len(b), *J.shape)), np.asarray(b.params["b"], dtype=np.float64)
    xs = [graph.gather(flat_values, b.var_ids[:, j]) for j in range(t.arity)]
    if t.silent_where_zero:  # rows only where there is a residual (most hinges of a team are out of contact)
        rho = t.residual(xs, b.params)
        live = np.flatnonzero(np.any(rho != 0.0, axis=1))
        J = np.zeros((len(b), t.dim, sum(t.dims)))
        rhs = np.zeros((len(b), t.dim))
        if live.size:
            sub = [x[live] for x in xs]
            J_live = np.concatenate(t.jacobians(sub, b.subset(live).params), axis=2)
            J[live], rhs[live] = J_live, np.einsum("fdk,fk->fd", J_live, np.concatenate(sub, axis=1)) - rho[live]
        return J, rhs
    J = np.concatenate(t.jacobians(xs, b.params), axis=2)  # (F, d, D)
    if t.linear:
        return J, np.asarray(b.params["b"], dtype=np.float64)
    return J, np.einsum("fdk,fk->fd", J, np.concatenate(xs, axis=1)) - t.residual(xs, b.params)


def whitened_rows(graph: Graph, b: FactorBatch, flat_values: np.ndarray):
    """Whitened rows of batch ``b`` linearised at ``flat_values``: rho ~ A v - c with W = U^T U.

    Returns ``A`` (F, d, D) (all slots side by side) and ``c`` (F, d): ``A = U J``, ``c = U rhs``
    with J and rhs from :func:`linearised_rows`.
    """
    t = b.template
    F = len(b)
    if t.linear and b.W.strides[0] == 0 and isinstance(t, fac.LinearTemplate):
        # one precision and constant Jacobians for the whole batch: whiten once, broadcast
        U = np.linalg.cholesky(b.W[0]).T
        A = U @ t.J_all
        return np.broadcast_to(A, (F, *A.shape)), np.asarray(b.params["b"], dtype=np.float64) @ U.T
    J, rhs = linearised_rows(graph, b, flat_values)
    if b.W.strides[0] == 0:  # one precision for the batch (the hinge's): one factorisation
        U = np.linalg.cholesky(b.W[0]).T
        return U @ J, rhs @ U.T
    U = np.swapaxes(np.linalg.cholesky(b.W), 1, 2)
    return U @ J, np.einsum("fij,fj->fi", U, rhs)
