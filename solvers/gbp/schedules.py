"""GBP schedules: the rule one iteration follows, behind one small protocol (:class:`Schedule`).

* :class:`ChainSchedule` (``sweep``, alias ``robots``): an *internal* step, every robot's chain
  solved exactly by one forward-backward pass of square-root messages (:mod:`..chain`, batched over
  robots, compiled), with the cross factors' latest messages as extra priors; then an *external*
  step, every cross factor's new messages from the new beliefs (synchronous, damped), sent by a
  :class:`CrossExchange` (in-process here; over a lossy network in :mod:`..distributed`). Exact in one
  iteration on trees; loopy BP across robots otherwise. A robot's beliefs depend only on its own
  factors and the messages it receives: the schedule a distributed team runs.
* :class:`~.cluster.ClusterSchedule` (``cluster``, in :mod:`.cluster`): the robots' states of one step
  stacked into one chain node, exact on the time chain, nonlinear factors by steps in their own coordinates.
* :class:`FloodSchedule` (``flood``): every factor-to-variable message from the previous beliefs, all
  at once, in canonical form (the textbook schedule and the paper's). With information-form Schur
  complements:

      Lambda_{f->j} = Lambda_jj - Lambda_jo (Lambda_oo + blockdiag(Lambda_{o->f}))^+ Lambda_oj
      eta_{f->j}    = eta_j     - Lambda_jo (Lambda_oo + blockdiag(Lambda_{o->f}))^+ (eta_o + eta_{o->f})

  with variable-to-factor messages Lambda_{o->f} = belief_o - Lambda_{f->o} (likewise eta).

Each schedule also answers for its beliefs: the marginal covariances (:meth:`Schedule.covariance`),
whether they are exact, and whether one iteration is exact on this graph.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from unigbp_bench.graph import Covariances
from unigbp_bench.settings import GBPSettings
from unigbp_bench.solvers.chain import upper_inverse
from unigbp_bench.solvers.gbp.batches import AbsorbedFactor, MessageBatch
from unigbp_bench.solvers.gbp.beliefs import MessageState
from unigbp_bench.solvers.gbp.chains import ChainSystem
from unigbp_bench.solvers.gbp.divergence import GBPDivergence
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.linalg import add_at


class Schedule(Protocol):
    """What the driver needs of a schedule."""

    name: str

    def start(self) -> None:
        """Before the first iteration of a solve."""

    def iterate(self, settings: GBPSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One iteration: (means (V, Dv), informed (V,), indefinite (V,))."""

    def finish(self) -> None:
        """After the last iteration: make the per-variable beliefs current."""

    def exact(self) -> bool:
        """One iteration solves the linearised graph once every variable is informed."""

    def solves_linearised(self) -> bool:
        """One iteration gives the exact minimiser of the graph as linearised now (nonlinear graphs too)."""

    def relin_fraction(self, settings: GBPSettings) -> float:
        """The fraction of the way to the means a relinearisation moves."""

    def hint(self, settings: GBPSettings) -> str:
        """What to try when this schedule diverges."""

    def next_step(self, grad: np.ndarray) -> float:
        """max |G^-1 grad| (inf where it cannot tell): the step an iteration from the current means
        would take, G the precision of the last iteration's linearised graph, ``grad`` (V, Dv) the
        energy's gradient at the means."""

    def covariances_exact(self) -> bool:
        """The marginal covariances are the exact ones of the linearised graph."""

    def covariance(self, vids) -> np.ndarray:
        """Marginal covariances (len(vids), d, d) of non-leaf variables of one dimension d."""

    def covariances(self) -> Covariances:
        """Marginal covariances of every variable's belief, leaves included."""


class BeliefSchedule:
    """The parts every schedule shares: covariances from the beliefs' precisions, and the leaves'.

    Parameters
    ----------
    reduced : ReducedGraph
    state : MessageState
    """

    name = "beliefs"
    suggest_cluster = True  # name the cluster schedule in the divergence hint

    def __init__(self, reduced: ReducedGraph, state: MessageState):
        self.reduced, self.state = reduced, state
        self.chains: ChainSystem | None = None  # a chain schedule's system (its pairwise beliefs)

    def start(self) -> None:
        return None

    def finish(self) -> None:
        return None

    def exact(self) -> bool:
        return False

    def solves_linearised(self) -> bool:
        return False

    def relin_fraction(self, settings: GBPSettings) -> float:
        return settings.relin_step

    def next_step(self, grad: np.ndarray) -> float:
        return np.inf

    def hint(self, settings: GBPSettings) -> str:
        return ("damping 0.5 (--damping 0.5)" if settings.damping < 0.5 else "more damping (--damping 0.8)") + \
            (", or the cluster schedule" if self.suggest_cluster else "")

    def covariances_exact(self) -> bool:
        return self.reduced.graph.is_tree()

    def covariance(self, vids) -> np.ndarray:
        vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
        d = int(self.reduced.vdim[vids[0]])
        lam = self.state.bel_lam[vids][:, :d, :d]
        try:
            cov = np.linalg.solve(lam, np.broadcast_to(np.eye(d), lam.shape))
        except np.linalg.LinAlgError:
            raise GBPDivergence(-1, "a belief precision is singular (a variable no factor determines)",
                                "check the graph: every variable needs a prior or a path to one") from None
        return 0.5 * (cov + np.swapaxes(cov, 1, 2))

    def factor_covariance(self, eb: MessageBatch) -> np.ndarray:
        """The belief covariance over a batch's slots: its joint plus the incoming variable-to-factor
        messages (flooding's factor belief)."""
        st = self.state
        M = eb.joint()[0].copy()
        pos = 0
        for p, d in enumerate(eb.dims):
            inc = st.bel_lam[eb.ids[:, p], :d, :d] - st.msg_lam[eb.slots[:, p], :d, :d]
            M[:, pos:pos + d, pos:pos + d] += inc
            pos += d
        cov = np.linalg.solve(M, np.broadcast_to(np.eye(M.shape[1]), M.shape))
        return 0.5 * (cov + np.swapaxes(cov, 1, 2))

    def kept_covariance(self, ab: AbsorbedFactor, known=None) -> np.ndarray:
        """The belief covariance over an absorbed factor's kept slots: one variable's marginal (from
        ``known``, {id: covariance}, where it holds them all), or for a chain factor the pairwise belief
        (x_k, x_{k+1}) of the last chain pass, or the factor belief."""
        if ab.keep_ids.shape[1] == 1:
            ids = ab.keep_ids[:, 0].tolist()
            if known is not None and all(v in known for v in ids):
                return np.array([known[v] for v in ids])
            return self.covariance(ab.keep_ids[:, 0])
        if self.chains is not None and ab.batch.chain:
            return self.chains.pair_covariance(ab.batch)
        return self.factor_covariance(ab.batch)

    def leaf_covariances(self, leaves=None, known=None) -> dict:
        """{leaf id: covariance}: from the conditional R_ll leaf + H rest ~ d of the absorption,
        R_ll^-1 (I + H Sigma_rest H^T) R_ll^-T; of every leaf, or of the absorbed factors holding one
        of ``leaves`` (``known``: covariances already computed, see :meth:`kept_covariance`)."""
        out = {}
        if leaves is not None:
            asked = np.zeros(self.reduced.graph.n_variables, dtype=bool)
            asked[leaves] = True
        for ab in self.reduced.absorbed:
            if leaves is not None and not asked[ab.leaf_ids].any():
                continue
            dl = ab.dl
            Rll, H = ab.cond_R[:, :, :dl], ab.cond_R[:, :, dl:]
            Rinv = upper_inverse(Rll)
            S = self.kept_covariance(ab, known)
            inner = np.eye(dl) + H @ S @ np.swapaxes(H, 1, 2)
            cov = Rinv @ inner @ np.swapaxes(Rinv, 1, 2)
            out.update(zip(ab.leaf_ids.tolist(), 0.5 * (cov + np.swapaxes(cov, 1, 2)), strict=True))
        return out

    def covariances(self) -> Covariances:
        r = self.reduced
        blocks = {}
        leaf_cov = self.leaf_covariances()
        for d in np.unique(r.vdim):
            sel = np.flatnonzero(r.vdim == d)
            out = np.zeros((sel.size, d, d))
            free = ~r.is_leaf[sel]
            if free.any():
                out[free] = self.covariance(sel[free])
            for i in np.flatnonzero(~free):
                out[i] = leaf_cov[int(sel[i])]
            blocks[int(d)] = out
        return Covariances(r.vdim, blocks)


class FloodSchedule(BeliefSchedule):
    """Every message at once from the previous beliefs (see the module docstring)."""

    name = "flood"

    def update(self, eb: MessageBatch, settings: GBPSettings):
        """New messages of one batch from the current beliefs."""
        self.state.update(eb, settings.damping)

    def iterate(self, settings: GBPSettings):
        for eb in self.reduced.batches:
            self.update(eb, settings)
        self.state.refresh_beliefs()
        return self.state.belief_means()


class CrossExchange(Protocol):
    """How the chain schedule's external step reaches the cross factors."""

    internal_passes: int  # chain passes per iteration; the cross factors' messages follow the last
    exchanges: int  # rounds of cross messages per iteration

    def changes(self, eb: MessageBatch) -> np.ndarray | slice:
        """The factors of ``eb`` whose messages an exchange can write (at most those a send can change,
        :meth:`MessageBatch.sending`), what :meth:`exchange` then takes as ``sel``."""

    def exchange(self, eb: MessageBatch, settings: GBPSettings, sel=slice(None)) -> None:
        """New messages of one cross batch (``sel``: the factors that send, what :meth:`changes` gave)."""

    def after_pass(self) -> None:
        """A chain pass is done."""

    def after_exchange(self) -> None:
        """A round of cross messages is done."""

    def end_iteration(self) -> None:
        """The iteration is done."""


class LocalExchange:
    """Cross messages computed in process from the beliefs, one round per chain pass."""

    internal_passes = 1
    exchanges = 1

    def __init__(self, state: MessageState):
        self.state = state

    def changes(self, eb: MessageBatch) -> np.ndarray | slice:
        return self.state.sending(eb)

    def exchange(self, eb: MessageBatch, settings: GBPSettings, sel=slice(None)) -> None:
        self.state.update(eb, settings.damping, sel=sel)

    def after_pass(self) -> None:
        return None

    def after_exchange(self) -> None:
        return None

    def end_iteration(self) -> None:
        return None


class ChainSchedule(BeliefSchedule):
    """Every robot's chain exactly, then the cross factors' messages (see the module docstring).

    Parameters
    ----------
    reduced, state
    chains : ChainSystem
        The per-robot chains.
    exchange : CrossExchange, optional
        The external step (default: :class:`LocalExchange`).
    """

    name = "sweep"

    def __init__(self, reduced: ReducedGraph, state: MessageState, chains: ChainSystem,
                 exchange: CrossExchange | None = None):
        super().__init__(reduced, state)
        self.chains = chains
        self.cross = [eb for eb in reduced.batches if not eb.chain]
        self.exchange = exchange if exchange is not None else LocalExchange(state)

    def exact(self) -> bool:
        return not self.cross

    def solves_linearised(self) -> bool:
        return not self.cross

    def chain_pass(self):
        """Every robot's chain exactly, the cross factors' latest messages as priors."""
        st, r, ch = self.state, self.reduced, self.chains
        if self.cross:
            st.refresh_beliefs(cross_only=True)
            prior_lam, prior_eta = st.bel_lam, st.bel_eta  # priors + the cross factors' messages
        else:
            prior_lam, prior_eta = r.prior_lam, r.prior_eta
        ids = ch.vids[:, :, 0]
        nv = ch.nv
        ch.run(prior_lam[ids][..., :nv, :nv], prior_eta[ids][..., :nv], st)

    def iterate(self, settings: GBPSettings):
        st, ex, Dv = self.state, self.exchange, self.reduced.Dv
        for _ in range(ex.internal_passes - 1):
            self.chain_pass()
            ex.after_pass()
        self.chain_pass()
        ex.after_pass()
        for round_ in range(ex.exchanges):
            later = round_ < ex.exchanges - 1
            written = []  # (batch, the factors it may write, their messages before)
            for eb in self.cross:
                sel = ex.changes(eb)
                if later:
                    written.append((eb, sel, st.msg_eta[eb.slots[sel]], st.msg_lam[eb.slots[sel]]))
                ex.exchange(eb, settings, sel)
            ex.after_exchange()
            for eb, sel, eta, lam in written:  # the beliefs take the new cross messages in, for the next round
                slots = eb.slots[sel]
                add_at(st.bel_eta, eb.ids[sel], (st.msg_eta[slots] - eta).reshape(-1, Dv))
                add_at(st.bel_lam, eb.ids[sel], (st.msg_lam[slots] - lam).reshape(-1, Dv, Dv))
        ex.end_iteration()
        return st.means.copy(), st.informed.copy(), np.zeros(self.reduced.graph.n_variables, dtype=bool)
