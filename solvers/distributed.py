"""Distributed GBP: the ``robots`` schedule run as a team of robots that talk over a lossy network.

**Ownership.** Every variable belongs to its robot (``Graph.robot``). A factor on one robot's
variables (start, dynamics, effort, tracking, sensor, measurement) belongs to that robot. A factor
between robots (the collision hinge on x_{i,k}, x_{j,k}) belongs to the **lower-index robot** of
the pair, min(i, j): that robot holds its rows, computes its messages and relinearises it.

**Messages.** A message is *internal* when sender and receiver are the same robot, *external* when it
crosses robots. Per outer step (one GBP iteration of :meth:`DistributedGBP.solve`):

* ``internal_iters`` chain passes: each robot solves its own chain exactly (:mod:`.chain`, batched
  over robots), the cross factors' latest messages as priors. A pass counts 4 internal messages per
  chain factor (variable -> factor and factor -> variable, forward and backward). Unary factors and
  leaves (u, r, y) are folded in once at set-up and send nothing afterwards.
* ``external_iters`` exchanges: for every cross factor f owned by robot i on (x_i, x_j), robot j
  sends its variable-to-factor message b_j - m_{f->j} (external, j -> i); robot i computes both
  factor-to-variable messages from what it holds (the engine's own damped update) and sends
  m_{f->j} back (external, i -> j); the messages between f and x_i are internal (2 per exchange).

**The communication model** (:class:`~unigbp_bench.settings.CommsSettings`, the spec's ``[comms]``):
``radius``: robots are neighbours when their current positions (the first state of each robot's
window, or ``positions``) are at most ``radius`` apart, found with a k-d tree
(:func:`unigbp_bench.graph.near_pairs`); factors between robots that are not neighbours are removed
from the graph for this control step (gbpplanner creates and deletes them as robots move), so no
message ever passes between them. ``failure_rate`` gamma: round(gamma R) robots (half up), drawn once
per engine (one engine = one control step), have every external link off: nothing is sent or
received on those links. ``drop_probability``: each external message sent is lost independently.
``delay``: a message sent in exchange t arrives in exchange t + delay. ``stale_policy``: a receiver
that got nothing in an exchange keeps the last message it received (``reuse``, gbpplanner) or uses
none, zero information (``zero``). Draws come from ``numpy.random.default_rng([seed, step])``.

**Counters.** Per robot and per outer step: internal messages and bytes; external messages and bytes
sent and received; per robot pair, external messages sent; the number of neighbours. A message's size
is its canonical form: eta (d values) and the upper triangle of Lambda (d (d + 1) / 2), float64, so
8 (d + d (d + 1) / 2) bytes (112 bytes for a 4-dimensional state). Dropped messages count as sent,
not received; a message in flight when the solve ends is neither received nor lost.

**What is not local.** Relinearising the hinges is the engine's (:meth:`GBP._relinearise`): the
linearisation points move towards the belief means with a backtracking line search on the graph's
energy, a sum over robots of their own factors' energies (one scalar per robot per trial, not counted
above). With gamma = 0, unlimited radius, no drops and no delay the messages are the centralised
``robots`` schedule's, step for step, and so is the fixed point (tested to 1e-9).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from unigbp_bench.graph import FactorBatch, Graph, near_pairs
from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.solvers.gbp import GBP, _Batch
from unigbp_bench.solvers.linalg import add_at

#: The counters kept per robot and outer step, in this order (rows of :attr:`DistributedGBP.per_step`).
COUNTERS = ("messages_internal", "bytes_internal", "messages_external", "bytes_external",
            "messages_external_received", "bytes_external_received")


def message_bytes(d) -> np.ndarray:
    """Bytes of a message on a d-dimensional variable in canonical form: eta (d) and the upper
    triangle of Lambda (d (d + 1) / 2), float64. ``d`` may be an array."""
    d = np.asarray(d, dtype=np.int64)
    return 8 * (d + d * (d + 1) // 2)


def robot_positions(graph: Graph) -> np.ndarray:
    """(R, 2) each robot's position at the start of the window: the first two components of the
    initial value of its earliest state variable ``x``."""
    X = graph.ids("x")
    first = X[np.arange(X.shape[0]), np.argmax(X >= 0, axis=1)]
    if np.any(first < 0):
        raise ValueError("every robot needs an 'x' variable to be placed (or pass positions)")
    return graph.gather(graph.init, first)[:, :2]


def neighbour_matrix(positions: np.ndarray, radius: float) -> np.ndarray:
    """(R, R) bool: robots i != j at most ``radius`` apart (k-d tree; all pairs for ``inf``)."""
    R = positions.shape[0]
    if np.isinf(radius):
        return ~np.eye(R, dtype=bool)
    out = np.zeros((R, R), dtype=bool)
    pairs = near_pairs(np.repeat(positions[:, None, :2], 2, axis=1), radius)  # one step: k = 1
    out[pairs[:, 0], pairs[:, 1]] = out[pairs[:, 1], pairs[:, 0]] = True
    return out


def neighbour_pairs(positions: np.ndarray, radius: float, horizon: int) -> np.ndarray:
    """Collision-factor rows (i, j, k), i < j, k = 1..horizon, for every pair of neighbours (the
    ``collision_pairs`` of :func:`unigbp_bench.graph.compile_spec`): the window's inter-robot factors."""
    i, j = np.nonzero(np.triu(neighbour_matrix(positions, radius)))
    return np.column_stack([np.repeat(i, horizon), np.repeat(j, horizon), np.tile(np.arange(1, horizon + 1), i.size)])


def within_range(graph: Graph, neighbours: np.ndarray) -> Graph:
    """The graph without the factors whose robots are not all neighbours of each other."""
    rob = np.asarray(graph.robot, dtype=np.int64)
    out = Graph(robot=list(graph.robot), kind=list(graph.kind), step=list(graph.step), dim=list(graph.dim),
                init_parts=list(graph.init_parts), layout=graph.layout, _index=dict(graph._index))
    for b in graph.batches:
        r = rob[b.var_ids]  # (F, k)
        keep = np.ones(len(b), dtype=bool)
        for p in range(r.shape[1]):
            for q in range(p + 1, r.shape[1]):
                keep &= (r[:, p] == r[:, q]) | neighbours[r[:, p], r[:, q]]
        if keep.all():
            out.batches.append(b)
        elif keep.any():
            params = {k: (np.asarray(v)[keep] if np.ndim(v) and np.shape(v)[0] == len(b) else v)
                      for k, v in b.params.items()}
            out.batches.append(FactorBatch(b.template, b.var_ids[keep], b.W[keep], params))
    return out


@dataclass
class _Link:
    """The distributed state of one cross batch (F factors, k slots)."""

    owner: np.ndarray  # (F,) owning robot
    robot: np.ndarray  # (F, k) robot of each slot's variable
    external: np.ndarray  # (F, k) the slot's variable belongs to another robot than the owner
    nbytes: np.ndarray  # (F, k) bytes of a message on the slot's variable
    held_eta: np.ndarray  # (F, k, Dv) the owner's copy of each slot's variable-to-factor message
    held_lam: np.ndarray  # (F, k, Dv, Dv)
    sent_eta: np.ndarray  # (F, k, Dv) the owner's latest factor-to-variable messages
    sent_lam: np.ndarray
    queue: list = field(default_factory=list)  # in flight: (due, kind, mask (F, k), eta, lam)


class DistributedGBP(GBP):
    """GBP on a team of robots with a communication model; see the module docstring.

    Parameters
    ----------
    graph : Graph
    settings : GBPSettings, optional
        The engine's options; the schedule is always ``robots``.
    comms : CommsSettings, optional
        The communication model (default: unlimited radius, no faults).
    positions : array (R, 2), optional
        The robots' current positions (m) for the radius (default: :func:`robot_positions`).
    step : int
        The control step (seeds this step's blackouts and drops with ``comms.seed``).
    **overrides
        Fields of :class:`GBPSettings`.

    Examples
    --------
    >>> eng = DistributedGBP(graph, comms=CommsSettings(radius=5.0, failure_rate=0.3))  # doctest: +SKIP
    >>> sol = eng.solve()                                                                 # doctest: +SKIP
    >>> eng.report()["bytes_external"]          # per robot                               # doctest: +SKIP
    """

    def __init__(self, graph: Graph, settings: GBPSettings | None = None, comms: CommsSettings | None = None,
                 positions=None, step: int = 0, **overrides):
        self.comms = comms or CommsSettings()
        self.n_robots = R = graph.get_layout().robots
        pos = robot_positions(graph) if positions is None else np.asarray(positions, dtype=np.float64)
        self.positions = pos
        self.neighbours = neighbour_matrix(pos, self.comms.radius)
        overrides["schedule"] = "robots"
        super().__init__(within_range(graph, self.neighbours), settings, **overrides)
        c = self.comms
        self.rng = np.random.default_rng([c.seed, step])
        self.blackout = np.zeros(R, dtype=bool)
        n_off = int(np.floor(c.failure_rate * R + 0.5))
        if n_off:
            self.blackout[self.rng.choice(R, size=n_off, replace=False)] = True
        Dv = self.Dv
        self.links = {}
        for eb in self.cross:
            rob = self.vrobot[eb.ids]
            owner = rob.min(axis=1)
            F, k = eb.ids.shape
            self.links[eb.index] = _Link(owner=owner, robot=rob, external=rob != owner[:, None],
                                         nbytes=message_bytes(self.vdim[eb.ids]),
                                         held_eta=np.zeros((F, k, Dv)), held_lam=np.zeros((F, k, Dv, Dv)),
                                         sent_eta=np.zeros((F, k, Dv)), sent_lam=np.zeros((F, k, Dv, Dv)))
        # a chain pass: 4 internal messages per chain factor, 2 on each of its variables
        self._chain_messages = np.zeros(R, dtype=np.int64)
        self._chain_bytes = np.zeros(R, dtype=np.int64)
        for eb in self.batches:
            if eb.chain:
                np.add.at(self._chain_messages, self.vrobot[eb.ids[:, 0]], 4)
                np.add.at(self._chain_bytes, self.vrobot[eb.ids[:, 0]],
                          2 * message_bytes(self.vdim[eb.ids]).sum(axis=1))
        self.exchange = 0
        self.per_step: list[np.ndarray] = []  # per outer step: (len(COUNTERS), R) int64
        self._count = np.zeros((len(COUNTERS), R), dtype=np.int64)
        self.pair_messages = np.zeros((R, R), dtype=np.int64)  # external messages sent from row to column
        self._internal_only = False

    # --- one outer step ----------------------------------------------------------------------
    def iterate_chains(self):
        """``internal_iters`` chain passes, then ``external_iters`` exchanges (see the module docstring)."""
        c = self.comms
        self._internal_only = True
        for _ in range(c.internal_iters - 1):
            super().iterate_chains()
            self._count_chain_pass()
        self._internal_only = False
        # the cross messages the chain pass's beliefs take in
        seen = [(self.msg_eta[eb.slots], self.msg_lam[eb.slots]) for eb in self.cross]
        out = super().iterate_chains()  # the last chain pass and the first exchange
        self._count_chain_pass()
        self.exchange += 1
        for _ in range(c.external_iters - 1):
            for i, eb in enumerate(self.cross):  # the beliefs take the latest cross messages in
                eta, lam = self.msg_eta[eb.slots], self.msg_lam[eb.slots]
                add_at(self.bel_eta, eb.ids, (eta - seen[i][0]).reshape(-1, self.Dv))
                add_at(self.bel_lam, eb.ids, (lam - seen[i][1]).reshape(-1, self.Dv, self.Dv))
                seen[i] = eta, lam
            for eb in self.cross:
                self._messages(eb)
            self.exchange += 1
        self.per_step.append(self._count)
        self._count = np.zeros_like(self._count)
        return out

    def _count_chain_pass(self):
        self._count[0] += self._chain_messages
        self._count[1] += self._chain_bytes

    def _messages(self, eb: _Batch, sel=slice(None)):
        """One exchange of a cross batch over the network (the engine calls it for every cross batch)."""
        if self._internal_only:
            return
        if sel != slice(None):
            raise ValueError("the distributed exchange updates whole batches")
        ln, pol = self.links[eb.index], self.comms.stale_policy
        ext = ln.external
        # variable-to-factor messages, each computed by its variable's robot
        cur_eta = self.bel_eta[eb.ids] - self.msg_eta[eb.slots]
        cur_lam = self.bel_lam[eb.ids] - self.msg_lam[eb.slots]
        ln.held_eta[~ext], ln.held_lam[~ext] = cur_eta[~ext], cur_lam[~ext]
        up = ext & ~self.blackout[ln.robot] & ~self.blackout[ln.owner][:, None]
        owner = np.broadcast_to(ln.owner[:, None], ext.shape)
        self._send(ln, "v2f", up, cur_eta, cur_lam, sender=ln.robot, receiver=owner)
        got = self._deliver(ln, "v2f", owner)
        if pol == "zero":
            ln.held_eta[ext & ~got], ln.held_lam[ext & ~got] = 0.0, 0.0
        # the owner's update of every slot, from what it holds
        new_eta, new_lam = self._factor_update(eb, ln)
        ln.sent_eta, ln.sent_lam = new_eta, new_lam
        own = eb.slots[~ext]
        self.msg_eta[own], self.msg_lam[own] = new_eta[~ext], new_lam[~ext]
        self._send(ln, "f2v", up, new_eta, new_lam, sender=owner, receiver=ln.robot)
        got = self._deliver(ln, "f2v", ln.robot, slots=eb.slots)
        if pol == "zero":
            stale = eb.slots[ext & ~got]
            self.msg_eta[stale], self.msg_lam[stale] = 0.0, 0.0
        # the internal messages between the factor and its owner's own variables (one each way)
        np.add.at(self._count[0], ln.owner, 2 * np.sum(~ext, axis=1))
        np.add.at(self._count[1], ln.owner, 2 * np.sum(np.where(ext, 0, ln.nbytes), axis=1))
        self._messages_sent = True

    def _send(self, ln: _Link, kind: str, up, eta, lam, sender, receiver):
        """Put messages on the links that are up; each survives a drop with 1 - drop_probability."""
        if not up.any():
            return
        s, r, b = sender[up], receiver[up], ln.nbytes[up]
        np.add.at(self._count[2], s, 1)
        np.add.at(self._count[3], s, b)
        np.add.at(self.pair_messages, (s, r), 1)
        arrive = up.copy()
        p = self.comms.drop_probability
        if p > 0.0:
            arrive[up] = self.rng.random(int(up.sum())) >= p
        ln.queue.append((self.exchange + self.comms.delay, kind, arrive, eta.copy(), lam.copy()))

    def _deliver(self, ln: _Link, kind: str, receiver, slots=None) -> np.ndarray:
        """Deliver the ``kind`` messages due now: into the owner's copy (``v2f``) or the receiving
        robot's message slots (``f2v``). Returns the (F, k) mask of slots that received one."""
        got = np.zeros(ln.external.shape, dtype=bool)
        keep = []
        for item in ln.queue:
            due, k, mask, eta, lam = item
            if k != kind or due > self.exchange:
                keep.append(item)
                continue
            if kind == "v2f":
                ln.held_eta[mask], ln.held_lam[mask] = eta[mask], lam[mask]
            else:
                self.msg_eta[slots[mask]], self.msg_lam[slots[mask]] = eta[mask], lam[mask]
            got |= mask
            np.add.at(self._count[4], receiver[mask], 1)
            np.add.at(self._count[5], receiver[mask], ln.nbytes[mask])
        ln.queue = keep
        return got

    def _factor_update(self, eb: _Batch, ln: _Link):
        """The engine's damped factor-to-variable update (:meth:`GBP._messages`), fed the owner's
        copies of the incoming messages: run on a view of the batch with one belief per slot,
        belief = held + sent, so that its "belief minus old message" is the held message."""
        self._padded(eb)
        F, k = eb.ids.shape
        flat = np.arange(F * k).reshape(F, k)
        view = dataclasses.replace(eb, ids=flat, slots=flat)
        Dv = self.Dv
        saved = self.bel_eta, self.bel_lam, self.msg_eta, self.msg_lam
        try:
            self.msg_eta = ln.sent_eta.reshape(F * k, Dv).copy()
            self.msg_lam = ln.sent_lam.reshape(F * k, Dv, Dv).copy()
            self.bel_eta = (ln.held_eta + ln.sent_eta).reshape(F * k, Dv)
            self.bel_lam = (ln.held_lam + ln.sent_lam).reshape(F * k, Dv, Dv)
            GBP._messages(self, view)
            return self.msg_eta.reshape(F, k, Dv), self.msg_lam.reshape(F, k, Dv, Dv)
        finally:
            self.bel_eta, self.bel_lam, self.msg_eta, self.msg_lam = saved

    def warm_start(self, prev: GBP, shift: int = 1):
        """:meth:`GBP.warm_start`; each owner's copies start from the carried messages."""
        super().warm_start(prev, shift)
        for eb in self.cross:
            ln = self.links[eb.index]
            ln.sent_eta, ln.sent_lam = self.msg_eta[eb.slots].copy(), self.msg_lam[eb.slots].copy()
            ln.held_eta = self.bel_eta[eb.ids] - ln.sent_eta
            ln.held_lam = self.bel_lam[eb.ids] - ln.sent_lam

    # --- what was sent -------------------------------------------------------------------------
    def report(self) -> dict:
        """The counters: per robot totals (R,), per step and robot (steps, R), totals and maxima.

        Keys: every name of :data:`COUNTERS` (per robot, summed over the outer steps), ``per_step_<name>``
        (steps, R), ``total_<name>``, ``max_<name>`` (the largest robot's), ``pair_messages`` (R, R),
        ``neighbours`` (R,), ``blackout`` (R,), ``steps`` and ``exchanges``.
        """
        steps = np.array(self.per_step, dtype=np.int64).reshape(-1, len(COUNTERS), self.n_robots)
        out = {"steps": len(self.per_step), "exchanges": self.exchange, "pair_messages": self.pair_messages.copy(),
               "neighbours": self.neighbours.sum(axis=1), "blackout": self.blackout.copy()}
        for i, name in enumerate(COUNTERS):
            per_robot = steps[:, i].sum(axis=0)
            out[name] = per_robot
            out[f"per_step_{name}"] = steps[:, i]
            out[f"total_{name}"] = int(per_robot.sum())
            out[f"max_{name}"] = int(per_robot.max()) if per_robot.size else 0
        return out


def solve_distributed(graph: Graph, settings: GBPSettings | None = None, comms: CommsSettings | None = None, *,
                      covariances: bool = True, callback=None, positions=None, **overrides):
    """Build a :class:`DistributedGBP` and solve; returns (Solution, engine.report())."""
    engine = DistributedGBP(graph, settings, comms, positions=positions, **overrides)
    sol = engine.solve(covariances=covariances, callback=callback)
    sol.solver = "gbp-distributed"
    return sol, engine.report()


def npz_arrays(report: dict) -> dict:
    """The arrays ``unigbp-bench solve --distributed --out`` adds to the solution's: per robot
    ``messages_internal``, ``messages_external`` (sent), ``messages_external_received``, ``bytes_internal``,
    ``bytes_external`` (sent), ``bytes_external_received``, ``neighbours``, ``blackout``; ``pair_messages``
    (R, R); ``total_*`` and ``max_*`` of each counter; ``outer_steps`` and ``exchanges``."""
    out = {k: np.asarray(v) for k, v in report.items() if not k.startswith("per_step_") and k not in ("steps",)}
    out["outer_steps"] = np.int64(report["steps"])
    out["per_step_bytes_external"] = np.asarray(report["per_step_bytes_external"])
    return out


def summary_lines(report: dict) -> str:
    """The lines ``unigbp-bench solve --distributed`` prints after the solution's summary."""
    R = len(report["neighbours"])
    steps = max(report["steps"], 1)
    per = report["total_bytes_external"] / (R * steps)
    return "\n".join([
        f"  distributed     {R} robots, {report['steps']} outer steps, {report['exchanges']} exchanges, "
        f"{int(report['blackout'].sum())} blacked out",
        f"  messages        internal {report['total_messages_internal']}, external {report['total_messages_external']} "
        f"sent / {report['total_messages_external_received']} received",
        f"  bytes external  {report['total_bytes_external']} sent (max per robot {report['max_bytes_external']}); "
        f"{per:.1f} per robot per outer step",
        f"  neighbours      {' '.join(str(int(n)) for n in report['neighbours'])}"])
