"""The graph IR: variables and batches of factors, compiled from a spec (or built by hand).

Both backends compile from a :class:`Graph`, never from the spec, so that a study can build a graph
of its own (the paper's eq. 25 graph, a graph with clamped inputs, ...) and solve it with either.

* A variable is (robot, kind, step) with a dimension; its id is its index. All values of a graph
  live in one stacked vector; variable v occupies ``values[offsets[v]:offsets[v + 1]]``.
* A :class:`FactorBatch` is F factors of one template: their variable ids (F, k), precisions W
  (F, d, d) and per-factor parameters. Schedules read time from the variables' steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from unigbp_bench import factors as fac

KINDS = ("x", "u", "r", "y")

#: :meth:`Graph.gather` of at most this many values indexes them directly (3 us for 50 variables of 4); more
#: are taken through a sliding-window view, whose set-up costs about 30 us but which is ten times faster on
#: a team's 16 640 hinges.
GATHER_BY_INDEX = 1024


@dataclass
class FactorBatch:
    """F factors sharing one template.

    Attributes
    ----------
    template : factors.Template
    var_ids : ndarray of int, shape (F, k)
    W : ndarray, shape (F, d, d)
        Precisions (SPD).
    params : dict of ndarray
        Per-factor parameters (leading dimension F), e.g. the target ``b`` (F, d) of a linear factor.
    """

    template: fac.Template
    var_ids: np.ndarray
    W: np.ndarray
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.var_ids = np.asarray(self.var_ids, dtype=np.int64).reshape(-1, self.template.arity)
        F, d = self.var_ids.shape[0], self.template.dim
        self.W = np.broadcast_to(np.asarray(self.W, dtype=np.float64), (F, d, d))

    def __len__(self) -> int:
        return self.var_ids.shape[0]

    def subset(self, rows) -> FactorBatch:
        """The batch of factors ``rows`` (indices or a mask of length F): their ids, precisions and
        per-factor parameters."""
        F = len(self)
        params = {k: (np.asarray(v)[rows] if np.ndim(v) and np.shape(v)[0] == F else v) for k, v in self.params.items()}
        return FactorBatch(self.template, self.var_ids[rows], self.W[rows], params)

    @property
    def name(self) -> str:
        return self.template.name


@dataclass(frozen=True, eq=False)
class Window:
    """The arguments of :func:`compile_spec` that define one window, as the caller passed them.

    Kept on the compiled graph's layout (``graph.layout.window``) so that a second, independent
    compiler (:mod:`unigbp_bench.solvers.gtsam_spec`), given the spec, can build the same window
    without reading the IR. Arrays are copies (None where the caller left the default).
    """

    t0: float = 0.0
    starts: np.ndarray | None = None
    horizon: int | None = None
    measurements: dict | None = None
    known_inputs: np.ndarray | None = None
    collisions: bool | None = None
    objective: bool = True
    start_cov: np.ndarray | None = None
    collision_pairs: np.ndarray | None = None

    def kwargs(self) -> dict:
        """The keyword arguments of :func:`compile_spec` (and of the independent compiler)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def copy_array(a):
    """A float64 copy of ``a`` (None stays None)."""
    return None if a is None else np.array(a, dtype=np.float64)


def copy_measurements(measurements):
    """A copy of a window's ``{"z", "mask"}`` measurements (None stays None)."""
    if measurements is None:
        return None
    return {"z": copy_array(measurements["z"]), "mask": np.array(measurements["mask"], dtype=bool)}


@dataclass(frozen=True)
class Layout:
    """What a graph's variables are, for unpacking results (the compiler fills it in).

    Attributes
    ----------
    robots : int
    steps : dict of str -> tuple of int
        For each kind laid out at regular steps (``"x"``, ``"u"``, ``"r"``), the steps it has.
    horizon : int
        N, the window length in steps.
    t0 : float
        Window start time (s).
    mode : str
        ``"tracking"``, ``"planning"`` or a study's own label.
    known_inputs : ndarray or None
        The clamped inputs (robots, N, m) when the graph has no u variables.
    window : Window or None
        The arguments :func:`compile_spec` was called with (None for a hand-built graph and for a
        graph a study changed, e.g. :meth:`Graph.linearised`): what an independent compiler needs,
        with the spec the caller holds, to build the same window.

    The layout never points back at the spec: the backends see the graph alone, and a caller that
    needs the spec (the independent GTSAM compiler, :func:`retarget`) passes it.
    """

    robots: int
    steps: dict
    horizon: int = 0
    t0: float = 0.0
    mode: str = ""
    known_inputs: np.ndarray | None = None
    window: Window | None = None

    @classmethod
    def of(cls, graph: Graph) -> Layout:
        """The layout of a hand-built graph: robots and the steps of each kind, read off its variables."""
        rob, kind, step = np.asarray(graph.robot), np.asarray(graph.kind), np.asarray(graph.step)
        R = int(rob.max()) + 1 if rob.size else 0
        steps = {}
        for k in KINDS:
            sel = kind == k
            if sel.any():
                steps[k] = tuple(int(s) for s in np.unique(step[sel]))
        horizon = int(step.max()) if step.size else 0
        return cls(robots=R, steps=steps, horizon=horizon)


@dataclass
class Graph:
    """Variables and factor batches; see the module docstring.

    Attributes
    ----------
    robot, step, dim : ndarray of int, shape (V,)
    kind : ndarray of str, shape (V,)
    batches : list of FactorBatch
    init : ndarray, shape (total_dim,)
        Initial values (the linearisation point of nonlinear factors at iteration 0).
    layout : Layout or None
        What the variables are (robots, steps per kind, the window); read off the variables when None.
    """

    robot: list = field(default_factory=list)
    kind: list = field(default_factory=list)
    step: list = field(default_factory=list)
    dim: list = field(default_factory=list)
    batches: list = field(default_factory=list)
    init_parts: list = field(default_factory=list)
    layout: Layout | None = None
    _index: dict = field(default_factory=dict)
    _offsets: np.ndarray | None = field(default=None, repr=False)
    _init: np.ndarray | None = field(default=None, repr=False)
    _arrays: tuple | None = field(default=None, repr=False)
    _ids: dict = field(default_factory=dict, repr=False)  # (kind, steps) -> (layout steps, robots, ids())
    _retarget: tuple | None = field(default=None, repr=False)  # (its key, what retarget indexes by)
    _parts_stale: bool = field(default=False, repr=False)  # set_init replaced _init, init_parts not yet split

    def get_layout(self) -> Layout:
        """The graph's layout (computed from the variables for a hand-built graph)."""
        return self.layout if self.layout is not None else Layout.of(self)

    def ids(self, kind: str, steps=None) -> np.ndarray:
        """Variable ids of one kind as (robots, steps): -1 where a robot has no such variable."""
        lay = self.get_layout()
        key = (kind, None if steps is None else tuple(np.asarray(steps, dtype=np.int64).ravel().tolist()))
        hit = self._ids.get(key)
        # a receding window asks for the same ids at every control step; its layout is replaced then, but
        # keeps its robots and its steps (the same dict)
        if hit is None or hit[0] is not lay.steps or hit[1] != lay.robots:
            hit = self._ids[key] = (lay.steps, lay.robots, self._find_ids(lay, kind, steps))
        return hit[2].copy()

    def _find_ids(self, lay: Layout, kind: str, steps) -> np.ndarray:
        steps = np.asarray(lay.steps[kind] if steps is None else steps, dtype=np.int64)
        out = np.full((lay.robots, steps.size), -1, dtype=np.int64)
        sel = np.flatnonzero(np.asarray(self.kind) == kind)
        if sel.size and steps.size:
            st = np.asarray(self.step)[sel]
            pos = np.clip(np.searchsorted(steps, st), 0, steps.size - 1)
            hit = steps[pos] == st
            out[np.asarray(self.robot)[sel][hit], pos[hit]] = sel[hit]
        return out

    # --- building ------------------------------------------------------------------------
    def add_variable(self, robot: int, kind: str, step: int, dim: int, init=None) -> int:
        """Add a variable and return its id."""
        key = (robot, kind, step)
        if key in self._index:
            raise ValueError(f"variable {key} exists already")
        vid = len(self.dim)
        self._index[key] = vid
        self._split_init()
        self._offsets = self._init = self._arrays = None
        self._ids.clear()
        self.robot.append(robot)
        self.kind.append(kind)
        self.step.append(step)
        self.dim.append(dim)
        self.init_parts.append(np.zeros(dim) if init is None else np.asarray(init, dtype=np.float64))
        return vid

    def add_batch(self, template: fac.Template, var_ids, W, **params) -> FactorBatch:
        """Add F factors of one template (W broadcast to (F, d, d))."""
        batch = FactorBatch(template, var_ids, W, dict(params))
        dims = np.asarray(self.dim)[batch.var_ids]
        if np.any(dims != np.asarray(template.dims)):
            raise ValueError(f"{template.name}: variable dimensions {dims[0]} do not match the "
                             f"template's {template.dims}")
        ids = np.sort(batch.var_ids, axis=1)
        twice = np.flatnonzero(np.any(ids[:, 1:] == ids[:, :-1], axis=1))
        if twice.size:  # every backend and the dense reference assume distinct slots
            raise ValueError(f"{template.name}: factor {int(twice[0])} lists one variable twice "
                             f"({batch.var_ids[twice[0]].tolist()}); write it as a factor with one slot for it")
        if len(batch):
            self.batches.append(batch)
        return batch

    def copy(self, batches: bool = True) -> Graph:
        """A graph with the same variables, initial values and layout, and (``batches``) the same factors.

        The variable lists and the index are the copy's own, so variables added to either graph do
        not reach the other; each factor batch is copied (its ids, precisions and parameters), so
        :func:`~unigbp_bench.graph.retarget` on the copy leaves this graph as it is. The initial-value
        blocks and the (immutable) layout are shared: neither is ever changed in place. ``batches=False``
        gives the variables alone, for a caller that adds factors of its own.
        """
        self._split_init()
        out = Graph(robot=list(self.robot), kind=list(self.kind), step=list(self.step), dim=list(self.dim),
                    init_parts=list(self.init_parts), layout=self.layout, _index=dict(self._index))
        if batches:
            out.batches = [FactorBatch(b.template, b.var_ids.copy(), np.array(b.W),
                                       {k: np.array(v) for k, v in b.params.items()}) for b in self.batches]
        return out

    # --- queries -------------------------------------------------------------------------
    def id(self, robot: int, kind: str, step: int) -> int:
        """The id of variable (robot, kind, step)."""
        return self._index[(robot, kind, step)]

    def has(self, robot: int, kind: str, step: int) -> bool:
        return (robot, kind, step) in self._index

    @property
    def n_variables(self) -> int:
        return len(self.dim)

    @property
    def n_factors(self) -> int:
        return sum(len(b) for b in self.batches)

    @property
    def offsets(self) -> np.ndarray:
        """(V + 1,) start of each variable in the stacked vector (computed once, read-only)."""
        if self._offsets is None or len(self._offsets) != len(self.dim) + 1:
            o = np.concatenate([[0], np.cumsum(self.dim)]).astype(np.int64)
            o.setflags(write=False)
            self._offsets = o
        return self._offsets

    @property
    def arrays(self) -> tuple:
        """(robot, step, dim) as read-only int64 arrays of shape (V,) (computed once)."""
        if self._arrays is None or len(self._arrays[0]) != len(self.dim):
            a = tuple(np.asarray(v, dtype=np.int64) for v in (self.robot, self.step, self.dim))
            for v in a:
                v.setflags(write=False)
            self._arrays = a
        return self._arrays

    @property
    def init(self) -> np.ndarray:
        """(total_dim,) initial values, stacked (computed once, read-only)."""
        if self._init is None or self._init.size != self.offsets[-1]:
            v = np.concatenate(self.init_parts) if self.init_parts else np.zeros(0)
            v.setflags(write=False)
            self._init = v
        return self._init

    def set_init(self, values: np.ndarray) -> None:
        """Replace the initial values (total_dim,), e.g. a receding window's seeds for its new steps."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (int(self.offsets[-1]),):
            raise ValueError(f"initial values of shape {values.shape}, the graph has {int(self.offsets[-1])}")
        v = values.copy()  # the graph's own: the blocks will be views of it, and nothing writes to either
        v.setflags(write=False)
        self._init, self._parts_stale = v, True  # split into blocks when a variable is added or copied

    def _split_init(self) -> None:
        """``init_parts`` as views of the vector :meth:`set_init` gave (a receding window sets it twice a
        control step and reads only the vector)."""
        if self._parts_stale:
            o = self.offsets.tolist()  # Python ints: slicing by numpy integers costs more than the copy
            self.init_parts = [self._init[a:b] for a, b in zip(o[:-1], o[1:], strict=True)]
            self._parts_stale = False

    def block(self, values: np.ndarray, vid: int) -> np.ndarray:
        o = self.offsets
        return values[o[vid]:o[vid + 1]]

    def gather(self, values: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Values of variables ``ids`` (all of one dimension d), shape (len(ids), d)."""
        o = self.offsets
        d = self.dim[int(ids[0])] if len(ids) else 0
        if d == 0 or values.shape[0] < d or len(ids) * d <= GATHER_BY_INDEX:
            return values[o[ids][:, None] + np.arange(d)]
        # each variable's d values as a row of a sliding window (a view), taken by offset: no index array
        return np.take(np.lib.stride_tricks.sliding_window_view(values, d), np.take(o, ids), axis=0)

    def is_tree(self) -> bool:
        """True when the factor graph (variables + factors as nodes) has no cycle."""
        parent = list(range(self.n_variables))

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for b in self.batches:
            for row in b.var_ids:
                roots = {find(int(v)) for v in row}
                if len(roots) < len(row):
                    return False
                roots = list(roots)
                for r in roots[1:]:
                    parent[r] = roots[0]
        return True

    def linearised_system(self, values: np.ndarray | None = None):
        """The dense Gauss-Newton system (H, g) at ``values``: H delta = g.

        H = sum_f J_f^T W_f J_f and g = -sum_f J_f^T W_f rho_f; a small, independent reference
        for tests (dense solve), not used by the solvers.
        """
        x = self.init if values is None else values
        o = self.offsets
        H = np.zeros((o[-1], o[-1]))
        g = np.zeros(o[-1])
        for b in self.batches:
            xs = [self.gather(x, b.var_ids[:, j]) for j in range(b.template.arity)]
            rho = b.template.residual(xs, b.params)
            Js = b.template.jacobians(xs, b.params)
            for f in range(len(b)):
                idx = np.concatenate([np.arange(o[v], o[v + 1]) for v in b.var_ids[f]])
                J = np.hstack([Jj[f] for Jj in Js])
                H[np.ix_(idx, idx)] += J.T @ b.W[f] @ J
                g[idx] -= J.T @ b.W[f] @ rho[f]
        return H, g

    def linearised(self, values: np.ndarray) -> Graph:
        """A copy whose nonlinear batches are replaced by their linearisation at ``values``.

        Each becomes a :class:`~unigbp_bench.factors.FrozenLinear` batch with per-factor Jacobians:
        rho(v) ~ rho(v0) + J (v - v0) = J v - b with b = J v0 - rho(v0). Used to study GBP on loopy
        *linear* graphs (e.g. the collision hinge frozen at the solution).
        """
        out = self.copy(batches=False)
        # no window: the frozen graph is no longer what compile_spec(spec, **window) builds
        out.layout = None if self.layout is None else dataclasses.replace(self.layout, window=None)
        for b in self.batches:
            t = b.template
            if t.linear:
                out.batches.append(b)
                continue
            xs = [self.gather(values, b.var_ids[:, j]) for j in range(t.arity)]
            Js = t.jacobians(xs, b.params)
            rhs = sum(np.einsum("fij,fj->fi", Jj, xj) for Jj, xj in zip(Js, xs, strict=True))
            rhs = rhs - t.residual(xs, b.params)
            frozen = fac.FrozenLinear(f"{t.name}_linearised", t.kinds, t.dims, t.dim)
            params = {"b": rhs, **{f"J{j}": np.array(Jj) for j, Jj in enumerate(Js)}}
            out.batches.append(FactorBatch(frozen, b.var_ids, b.W, params))
        return out

    def energy(self, values: np.ndarray) -> float:
        """Total energy sum_f 0.5 rho^T W rho at ``values``."""
        total = 0.0
        for b in self.batches:
            xs = [self.gather(values, b.var_ids[:, j]) for j in range(b.template.arity)]
            rho = b.template.residual(xs, b.params)
            total += 0.5 * float(np.einsum("fi,fij,fj->", rho, b.W, rho))
        return total
