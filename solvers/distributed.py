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
message ever passes between them. Failures (gamma), drops and delays are the
:class:`~unigbp_bench.solvers.transport.Transport`'s, one per control step (drawn anew at each shift):
nothing is sent or received on a blacked-out robot's links. ``stale_policy``: a receiver that got
nothing in an exchange keeps the last message it received (``reuse``, gbpplanner) or uses none, zero
information (``zero``).

**Structure.** :class:`DistributedGBP` is the engine's chain schedule with a :class:`NetworkExchange`
as its external step: the exchange holds each owner's copies of the messages and sends them through
the transport; on a lossless network (no blackout, drop or delay: every message arrives in the exchange
it was sent in) the copies are the messages themselves: the owner's update is the engine's own, and the
messages are counted without being carried (the counts of an exchange, the same every time, made once).

**Counters** (the transport's). Per robot and per outer step: internal messages and bytes; external
messages and bytes sent and received; per robot pair, external messages sent; the number of
neighbours. A message's size is its canonical form: eta (d values) and the upper triangle of Lambda
(d (d + 1) / 2), float64, so 8 (d + d (d + 1) / 2) bytes (112 bytes for a 4-dimensional state).

**What is not local.** Relinearising the hinges is the engine's (:meth:`GBP.relinearise`): the
linearisation points move towards the belief means with a backtracking line search on the graph's
energy, a sum over robots of their own factors' energies (one scalar per robot per trial, not counted
above). With gamma = 0, unlimited radius, no drops and no delay the messages are the centralised
``robots`` schedule's, step for step, and so is the fixed point (tested to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unigbp_bench.graph import Graph, near_pairs
from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.solvers.gbp.batches import MessageBatch
from unigbp_bench.solvers.gbp.beliefs import MessageState
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.gbp.window import match_rows, transfer_map
from unigbp_bench.solvers.transport import COUNTERS, Tally, Transport, message_bytes

__all__ = ["COUNTERS", "DistributedGBP", "Link", "NetworkExchange", "message_bytes", "neighbour_matrix",
           "neighbour_pairs", "npz_arrays", "robot_positions", "solve_distributed", "summary_lines",
           "within_range"]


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
    out = graph.copy(batches=False)
    for b in graph.batches:
        r = rob[b.var_ids]  # (F, k)
        keep = np.ones(len(b), dtype=bool)
        for p in range(r.shape[1]):
            for q in range(p + 1, r.shape[1]):
                keep &= (r[:, p] == r[:, q]) | neighbours[r[:, p], r[:, q]]
        if keep.all():
            out.batches.append(b)
        elif keep.any():
            out.batches.append(b.subset(keep))
    return out


@dataclass
class Link:
    """The distributed state of one cross batch (F factors, k slots)."""

    owner: np.ndarray  # (F,) owning robot
    robot: np.ndarray  # (F, k) robot of each slot's variable
    external: np.ndarray  # (F, k) the slot's variable belongs to another robot than the owner
    nbytes: np.ndarray  # (F, k) bytes of a message on the slot's variable
    internal: Tally  # the internal messages an exchange counts (the same at every exchange)
    delivered: Tally  # all the messages a lossless exchange counts
    held_eta: np.ndarray = None  # (F, k, Dv) the owner's copy of each slot's variable-to-factor message
    held_lam: np.ndarray = None  # (F, k, Dv, Dv)
    sent_eta: np.ndarray = None  # (F, k, Dv) the owner's latest factor-to-variable messages
    sent_lam: np.ndarray = None
    copies: bool = True  # held_* and sent_* are current (not kept while the network is lossless)

    def start_copies(self, Dv: int):
        """A new link's copies: nothing received, nothing sent (zeros; made on a lossy network's first use)."""
        if self.held_eta is None:
            F, k = self.external.shape
            self.held_eta, self.held_lam = np.zeros((F, k, Dv)), np.zeros((F, k, Dv, Dv))
            self.sent_eta, self.sent_lam = np.zeros((F, k, Dv)), np.zeros((F, k, Dv, Dv))


class NetworkExchange:
    """The chain schedule's external step over a :class:`~unigbp_bench.solvers.transport.Transport`
    (see the module docstring); it also counts the chain passes' internal messages.

    Parameters
    ----------
    reduced : ReducedGraph
    state : MessageState
        The engine's messages and beliefs: each robot's own view of them.
    transport : Transport
    """

    def __init__(self, reduced: ReducedGraph, state: MessageState, transport: Transport):
        self.state, self.transport, self.Dv, self.reduced = state, transport, reduced.Dv, reduced
        self.links: dict[int, Link] = {eb.index: self.link(eb) for eb in reduced.batches if not eb.chain}
        # a chain pass: 4 internal messages per chain factor, 2 on each of its variables
        chain = [eb for eb in reduced.batches if eb.chain]
        owners = np.concatenate([reduced.vrobot[eb.ids[:, 0]] for eb in chain]) if chain else np.zeros(0, np.int64)
        nbytes = (np.concatenate([2 * message_bytes(reduced.vdim[eb.ids]).sum(axis=1) for eb in chain])
                  if chain else np.zeros(0, np.int64))
        self.chain_tally = transport.internal_tally(owners, np.full(owners.size, 4), nbytes)

    def link(self, eb: MessageBatch) -> Link:
        """A cross batch's :class:`Link`: each factor's owner, its slots' robots, and its counts."""
        r, transport = self.reduced, self.transport
        rob = r.vrobot[eb.ids]
        # the lower robot of each factor (a pair: elementwise, a tenth of a reduction's time on a team's hinges)
        owner = np.minimum(rob[:, 0], rob[:, 1]) if rob.shape[1] == 2 else rob.min(axis=1)
        ext, nbytes = rob != owner[:, None], message_bytes(r.vdim[eb.ids])
        slot_owner = np.broadcast_to(owner[:, None], ext.shape)
        # the internal messages between the factor and its owner's own variables (one each way)
        internal = transport.internal_tally(owner, 2 * np.sum(~ext, axis=1),
                                            2 * np.sum(np.where(ext, 0, nbytes), axis=1))
        delivered = (transport.delivered_tally(ext, rob, slot_owner, nbytes)
                     + transport.delivered_tally(ext, slot_owner, rob, nbytes) + internal)
        return Link(owner=owner, robot=rob, external=ext, nbytes=nbytes, internal=internal, delivered=delivered)

    @property
    def internal_passes(self) -> int:
        return self.transport.comms.internal_iters

    @property
    def exchanges(self) -> int:
        return self.transport.comms.external_iters

    def after_pass(self) -> None:
        self.transport.add(self.chain_tally)

    def after_exchange(self) -> None:
        self.transport.end_exchange()

    def end_iteration(self) -> None:
        self.transport.end_step()

    def changes(self, eb: MessageBatch) -> np.ndarray | slice:
        """The factors that send (lossless: :meth:`MessageBatch.sending`) or every factor (a lossy network
        writes what arrives; nothing to scan for)."""
        if not self.transport.lossless():
            return slice(None)
        return self.state.sending(eb)

    def exchange(self, eb: MessageBatch, settings: GBPSettings, sel=slice(None)) -> None:
        """One exchange of a cross batch over the network (``sel``: the factors that send on a lossless
        network; a lossy one sends them all)."""
        st, tr = self.state, self.transport
        ln = self.links[eb.index]
        if tr.lossless():
            # every message arrives now: the owner's copies are the messages themselves, so its update is
            # the engine's own (beliefs and messages as they are), and every message is counted delivered
            st.update(eb, settings.damping, sel=sel)
            ln.copies = False
            tr.add(ln.delivered)
            return
        if not ln.copies:
            self.hold(eb, ln)
        ln.start_copies(self.Dv)
        self.exchange_over(eb, ln, settings)
        tr.add(ln.internal)
        st.sent = True

    def exchange_over(self, eb: MessageBatch, ln: Link, settings: GBPSettings) -> None:
        """The exchange's messages over a network that blacks out, drops or delays them: what arrives is
        held, what does not is reused or zeroed (``stale_policy``)."""
        st, tr = self.state, self.transport
        owner = np.broadcast_to(ln.owner[:, None], ln.external.shape)
        # variable-to-factor messages, each computed by its variable's robot
        cur_eta = st.bel_eta[eb.ids] - st.msg_eta[eb.slots]
        cur_lam = st.bel_lam[eb.ids] - st.msg_lam[eb.slots]
        ext, pol = ln.external, tr.comms.stale_policy
        ln.held_eta[~ext], ln.held_lam[~ext] = cur_eta[~ext], cur_lam[~ext]
        up = ext & tr.up(ln.robot, ln.owner[:, None])
        tr.send(eb.index, "v2f", up, cur_eta, cur_lam, sender=ln.robot, receiver=owner, nbytes=ln.nbytes)
        got = np.zeros(ext.shape, dtype=bool)
        for mask, eta, lam in tr.deliver(eb.index, "v2f", owner, ln.nbytes):
            ln.held_eta[mask], ln.held_lam[mask] = eta[mask], lam[mask]
            got |= mask
        if pol == "zero":
            ln.held_eta[ext & ~got], ln.held_lam[ext & ~got] = 0.0, 0.0
        # the owner's update of every slot, from what it holds
        new_eta, new_lam = self.owner_update(eb, ln, settings.damping)
        ln.sent_eta, ln.sent_lam = new_eta, new_lam
        own = eb.slots[~ext]
        st.msg_eta[own], st.msg_lam[own] = new_eta[~ext], new_lam[~ext]
        tr.send(eb.index, "f2v", up, new_eta, new_lam, sender=owner, receiver=ln.robot, nbytes=ln.nbytes)
        got = np.zeros(ext.shape, dtype=bool)
        for mask, eta, lam in tr.deliver(eb.index, "f2v", ln.robot, ln.nbytes):
            st.msg_eta[eb.slots[mask]], st.msg_lam[eb.slots[mask]] = eta[mask], lam[mask]
            got |= mask
        if pol == "zero":
            stale = eb.slots[ext & ~got]
            st.msg_eta[stale], st.msg_lam[stale] = 0.0, 0.0
        st.messages_written()

    def owner_update(self, eb: MessageBatch, ln: Link, damping: float):
        """The engine's damped factor-to-variable update fed the owner's copies of the incoming
        messages: one belief per slot, belief = held + sent, so that "belief minus old message" is
        the held message. Returns the new messages (F, k, Dv), (F, k, Dv, Dv)."""
        F, k = eb.ids.shape
        Dv = self.Dv
        flat = np.arange(F * k).reshape(F, k)
        msg_eta = ln.sent_eta.reshape(F * k, Dv).copy()
        msg_lam = ln.sent_lam.reshape(F * k, Dv, Dv).copy()
        bel_eta = (ln.held_eta + ln.sent_eta).reshape(F * k, Dv)
        bel_lam = (ln.held_lam + ln.sent_lam).reshape(F * k, Dv, Dv)
        eb.send(bel_lam, bel_eta, msg_lam, msg_eta, damping, ids=flat, slots=flat)
        return msg_eta.reshape(F, k, Dv), msg_lam.reshape(F, k, Dv, Dv)

    def hold_current(self, cross: list):
        """Each owner's copies from the engine's current messages and beliefs (after a warm start or a
        shift); on a lossless network they are the messages themselves, made only if it stops being one."""
        lossless = self.transport.lossless()
        for eb in cross:
            ln = self.links[eb.index]
            if lossless:
                ln.copies = False
            else:
                self.hold(eb, ln)

    def hold(self, eb: MessageBatch, ln: Link):
        """The owner's copies of one cross batch from the engine's current messages and beliefs."""
        st = self.state
        ln.sent_eta, ln.sent_lam = st.msg_eta[eb.slots].copy(), st.msg_lam[eb.slots].copy()
        ln.held_eta = st.bel_eta[eb.ids] - ln.sent_eta
        ln.held_lam = st.bel_lam[eb.ids] - ln.sent_lam
        ln.copies = True


class DistributedGBP(GBP):
    """GBP on a team of robots with a communication model: the chain schedule whose external step is a
    :class:`NetworkExchange`; see the module docstring.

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
        comms = comms or CommsSettings()
        self.n_robots = R = graph.get_layout().robots
        pos = robot_positions(graph) if positions is None else np.asarray(positions, dtype=np.float64)
        self.positions = pos
        self.neighbours = neighbour_matrix(pos, comms.radius)
        self.transport = Transport(comms, R, step)
        self.network: NetworkExchange | None = None  # set below, once the engine's state exists
        overrides["schedule"] = "robots"
        super().__init__(within_range(graph, self.neighbours), settings, exchange=lambda r, st: self.network,
                         **overrides)
        self.network = NetworkExchange(self.reduced, self.state, self.transport)
        self.fixed_maps = {}  # steps -> the shift map of every factor but the hinges (see rewire)

    @property
    def comms(self) -> CommsSettings:
        """The communication model (the transport's; may be replaced between solves). A network that stops
        being lossless this way starts each owner's copies from the current messages and beliefs, as a
        :meth:`shift` does with its new network (a lossless network keeps none: they are the messages)."""
        return self.transport.comms

    @comms.setter
    def comms(self, value: CommsSettings):
        was_lossless = self.transport.lossless()
        self.transport.comms = value
        if was_lossless and not self.transport.lossless():
            self.network.hold_current(self.cross)

    @property
    def links(self) -> dict:
        """Per cross batch index, its :class:`Link`."""
        return self.network.links

    @property
    def blackout(self) -> np.ndarray:
        """(R,) the robots whose external links are off."""
        return self.transport.blackout

    def warm_start(self, prev: GBP, shift: int = 1):
        """:meth:`GBP.warm_start`; each owner's copies start from the carried messages."""
        super().warm_start(prev, shift)
        self.network.hold_current(self.cross)

    def shift(self, graph: Graph, step: int, positions=None, steps: int = 1, collisions=None) -> None:
        """Move the window ``steps`` steps forward in place, for control step ``step``: ``graph`` is the
        graph this engine was built on, its numbers already rewritten (:func:`unigbp_bench.graph.retarget`);
        the network's transport is drawn anew for ``step`` (its blackouts and drops; a message still in
        flight is lost); messages, means and linearisation points move ``steps`` steps earlier (as
        :meth:`GBP.advance` moves them), and each owner's copies follow them.

        With other neighbours, ``collisions`` (F', 2) are the variables of the window's new collision
        factors (:func:`unigbp_bench.graph.collision_rewired`): the hinge batch takes them in place, the
        hinges of pairs in both windows keeping their messages (moved ``steps`` on), the new ones starting
        empty, those of pairs out of range gone; nothing is compiled again. What a new engine warm-started
        from this one would hold (:meth:`warm_start`; tested).

        ``positions`` (R, 2), the robots' positions now, give :meth:`report`'s neighbour counts (default:
        the last ones given).

        Raises
        ------
        ValueError
            Before anything moves, when ``graph`` has other factors than this engine's, or for a rewiring
            (``collisions`` given, or collision factors in the window) whose window has no collision factors
            as its last batch, whose ``collisions`` is empty (no neighbours), or whose hinges have more than
            one precision: build a new engine.
        """
        if len(graph.batches) != len(self.graph.batches) or any(
                a is not b for a, b in zip(graph.batches, self.graph.batches, strict=True)):
            raise ValueError("the window's factors changed: build a new engine")
        hinges = [eb for eb in self.cross if self.graph.batches[eb.index].name == "collision"]
        ids = None if collisions is None else np.asarray(collisions, dtype=np.int64).reshape(-1, 2)
        if hinges or ids is not None:  # what rewiring needs, checked before anything moves
            if not hinges or hinges[0].slot_range.stop != self.reduced.n_slots:
                raise ValueError("the window has no collision factors to rewire, or they are not its last batch: "
                                 "build a new engine")
            eb = hinges[0]
            W = self.graph.batches[eb.index].W
            if ids is not None and len(ids) == 0:
                raise ValueError("no collision factors left (no neighbours): build a new engine")
            if not (W.strides[0] == 0 or np.all(W == W[:1])):
                raise ValueError("the collision factors have more than one precision: build a new engine")
        self.graph.set_init(np.array(graph.init))
        self.graph.layout = graph.layout  # the window's (retargeted, its collision pairs named)
        if positions is not None:
            self.positions = np.asarray(positions, dtype=np.float64)
        self.transport = self.network.transport = Transport(self.comms, self.n_robots, step)
        if not hinges:
            self.advance(steps)
        else:
            self._rewire(eb, eb.ids if ids is None else ids, steps)
            self.neighbours = neighbour_matrix(self.positions, self.comms.radius)
        self.network.hold_current(self.cross)

    def _rewire(self, eb: MessageBatch, ids: np.ndarray, steps: int):
        """:meth:`shift`'s move with hinge batch ``eb`` (the last: its slots end the message arrays) on the
        variables ``ids`` (F', 2): the other factors' messages along their shift map (made once), the hinges'
        from the old hinges holding one whose pair is in both windows; then :meth:`refresh` (each owner's
        copies are :meth:`shift`'s to make)."""
        r, st = self.reduced, self.state
        first, (F, k) = eb.slot_range.start, ids.shape
        if steps not in self.fixed_maps:  # the factors other than the hinges never change
            dst, src, new, old = transfer_map(r, r, steps)
            keep = dst < first
            self.fixed_maps[steps] = dst[keep], src[keep], new, old
        dst, src, new, old = self.fixed_maps[steps]
        held = np.flatnonzero(st.holding(eb))
        moved = np.full(r.graph.n_variables, -1, dtype=np.int64)
        moved[old] = new
        to = moved[eb.ids[held]]  # each old hinge holding a message, on its variables moved ``steps`` on
        ok = np.all(to >= 0, axis=1)
        at = match_rows(ids, to[ok])  # its row among the new hinges, or -1
        slots = first + np.arange(F * k).reshape(F, k)
        found = at >= 0
        self.move_state(np.concatenate([dst, slots[at[found]].ravel()]),
                        np.concatenate([src, eb.slots[held[ok][found]].ravel()]), new, old, first + F * k)
        b = self.graph.batches[eb.index]
        b.var_ids, b.W = ids, np.broadcast_to(b.W[0], (F, *b.W.shape[1:]))
        eb.ids, eb.slots, eb.slot_range = ids, slots, slice(first, first + F * k)
        eb.set_rows(*eb.rows_of(np.zeros(0, dtype=np.int64)), np.zeros(0, dtype=np.int64))  # relinearised below
        r.n_slots, r.last_rows = first + F * k, None
        self.shift_maps.clear()  # advance()'s maps knew the old hinges, the cluster schedule their count
        if self.schedules.pop("cluster", None) is self.current:
            self.current = self.schedules["flood"]
        carried = np.zeros(F, dtype=bool)  # the new hinges holding a message: those carried over, if nonzero
        carried[at[found]] = True
        carried[carried] = eb.heard(st.msg_lam, st.msg_eta, slots[carried])
        st.holders[eb.index] = carried
        self.network.links[eb.index] = self.network.link(eb)
        self.refresh()

    def report(self) -> dict:
        """The transport's counters (see :meth:`~unigbp_bench.solvers.transport.Transport.report`) with
        ``neighbours`` (R,), the number of each robot's neighbours."""
        return self.transport.report(self.neighbours.sum(axis=1))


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
