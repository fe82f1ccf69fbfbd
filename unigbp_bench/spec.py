"""Problem specs: a TOML file -> a typed, immutable, fully validated :class:`Spec`.

The keys are the user interface described in docs/model.md#8-the-spec-file and the README. Every key is
checked; an unknown key, a wrong type or shape, a non-finite number, a non-positive step, sigma or
radius, a weight that is not symmetric positive definite, a horizon below 1, or a robot without
what its mode needs, is refused with a :class:`SpecError` whose message is one line naming the file
and the key, for example::

    error: exp1.toml: weights.Q: expected 4 values, got 3
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unigbp_bench.io import printable
from unigbp_bench.settings import SCHEDULES, STALE_POLICIES, CommsSettings, GBPSettings

MODES = ("tracking", "planning")
MODEL_TYPES = ("double_integrator", "linear")
REFERENCE_TYPES = ("circle", "line", "state")
MIN_SIGMA = 1e-6  # precision <= 1e12: beyond it float64 message passing loses the weak directions
MAX_PRECISION = MIN_SIGMA ** -2
MAX_HORIZON = 1_000_000  # steps in one window: beyond this a graph does not fit in memory anyway
MAX_SPEC_BYTES = 1 << 20  # a spec file is read only up to 1 MiB (the shipped ones are < 2 KiB)
MAX_NESTING = 10  # tables / arrays inside each other (a spec needs 5: robots[i].reference.center)

#: Defaults of the optional keys (tests/test_docs.py checks the table of docs/model.md, section 8 against them).
DEFAULTS: dict[str, Any] = {
    "collisions": "planning mode with 2+ robots",
    "time.duration": "horizon * dt",
    "model.type": "double_integrator",
    "weights.S": "Q",
    "weights.sigma_start": 1e-3,
    "weights.sigma_dynamics": 1e-2,
    "weights.sigma_measurement": 1e-2,
    "weights.sigma_reference": 5.0,
    "weights.sigma_reference_ends": 1e-2,
    "weights.sigma_collision": 1e-2,
    "weights.safety_radius": 1.32,
    "weights.robot_radius": 0.6,  # with the default r*; in general min(0.6, safety_radius / 2.2)
    "noise.measurement_std": 0.01,
    "noise.process_std": 0.0,
    "noise.seed": 0,
    # the [solver] table: GBPSettings is their one home
    **{f"solver.{f.name}": f.default for f in dataclasses.fields(GBPSettings)},
    # the [comms] table (distributed GBP): CommsSettings is their one home
    **{f"comms.{f.name}": f.default for f in dataclasses.fields(CommsSettings)},
}


class SpecError(ValueError):
    """A spec is malformed. ``str(err)`` is the one-line message shown to the user."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}: " if key else f"{source}: "
        # one line, whatever a document's keys or values contain, and nothing a terminal acts on
        super().__init__(printable(f"error: {where}{message}"))


# --------------------------------------------------------------------------------------------
# the typed spec
# --------------------------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Reference:
    """A robot's reference trajectory (docs/model.md#4-reference-trajectories).

    ``type`` is ``"circle"`` (``center``, ``radius``, ``omega``, ``phase``), ``"line"``
    (``start``, ``end``, ``duration``) or ``"state"`` (a constant state ``value``).
    """

    type: str
    center: np.ndarray | None = None
    radius: float = 0.0
    omega: float = 0.0
    phase: float = 0.0
    start: np.ndarray | None = None
    end: np.ndarray | None = None
    duration: float = 0.0
    value: np.ndarray | None = None

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """States [px, py, vx, vy] (or the constant state) at times ``t`` (s); shape (len(t), n)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.type == "circle":
            ang = self.omega * t + self.phase
            c, s = np.cos(ang), np.sin(ang)
            p = self.center + self.radius * np.stack([c, s], axis=1)
            v = self.radius * self.omega * np.stack([-s, c], axis=1)
            return np.hstack([p, v])
        if self.type == "line":
            frac = np.minimum(t / self.duration, 1.0)[:, None]
            p = self.start + (self.end - self.start) * frac
            moving = (t < self.duration)[:, None]
            v = np.where(moving, (self.end - self.start) / self.duration, 0.0)
            return np.hstack([p, v])
        return np.tile(self.value, (t.size, 1))


@dataclass(frozen=True)
class Robot:
    """One robot: its start state (n,), and a reference and/or a goal position (2,)."""

    start: np.ndarray
    reference: Reference | None = None
    goal: np.ndarray | None = None


@dataclass(frozen=True)
class Weights:
    """Costs (Q, R, S are precisions) and factor standard deviations, docs/model.md#3-factors."""

    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    sigma_start: float
    sigma_dynamics: float
    sigma_measurement: float
    sigma_reference: float
    sigma_reference_ends: float
    sigma_collision: float
    safety_radius: float
    robot_radius: float


@dataclass(frozen=True)
class Noise:
    """The simulated plant and sensors, and the random seed.

    ``measurement_std`` (m_y,) and ``process_std`` (n,) are standard deviations; ``measurement_cov``
    (m_y, m_y, SPD) and ``process_cov`` (n, n, PSD) are full covariances, given instead of the std
    keys (None when the spec gives the std form; ``measurement_std`` is then sqrt(diag(cov))).
    Read the covariances through :meth:`measurement_covariance` / :meth:`process_covariance`.
    """

    measurement_std: np.ndarray
    process_std: np.ndarray
    seed: int
    measurement_cov: np.ndarray | None = None
    process_cov: np.ndarray | None = None

    def measurement_covariance(self) -> np.ndarray:
        """Sensor noise covariance (m_y, m_y): ``measurement_cov``, else diag(measurement_std^2)."""
        return self.measurement_cov if self.measurement_cov is not None else np.diag(self.measurement_std ** 2)

    def process_covariance(self) -> np.ndarray:
        """Plant process noise covariance (n, n): ``process_cov``, else diag(process_std^2)."""
        return self.process_cov if self.process_cov is not None else np.diag(self.process_std ** 2)


#: The GBP settings a spec's ``[solver]`` table fixes (CLI options and keywords override them).
SolverSettings = GBPSettings

#: The communication model a spec's ``[comms]`` table fixes (distributed GBP; defaults: no faults).
Comms = CommsSettings


@dataclass(frozen=True)
class Spec:
    """A validated problem spec. Build one with :func:`load_spec` or :func:`parse_spec`."""

    name: str
    mode: str
    dt: float
    horizon: int
    duration: float
    A: np.ndarray  # continuous-time (n, n)
    B: np.ndarray  # continuous-time (n, m)
    weights: Weights
    noise: Noise
    robots: tuple[Robot, ...]
    collisions: bool
    solver: SolverSettings = field(default_factory=SolverSettings)
    source: str = "<spec>"
    C: np.ndarray | None = None  # (m_y, n) measurement matrix; None: the identity (every state measured)
    measurement_period: int = 1  # closed loop and T1: a measurement every k steps, none in between

    @property
    def sensor(self) -> np.ndarray:
        """The measurement matrix C (m_y, n) of y_k = C x_k + v_k (the identity when not given)."""
        return np.eye(self.n) if self.C is None else self.C

    @property
    def m_y(self) -> int:
        """Measurement dimension."""
        return self.sensor.shape[0]
    comms: Comms = field(default_factory=Comms)

    def fingerprint(self) -> str:
        """A content hash of everything that defines the problem (not the file name)."""
        import hashlib
        import json

        def plain(v):
            if dataclasses.is_dataclass(v):
                return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if f.name != "source"}
            if isinstance(v, np.ndarray):
                return [float(x) for x in v.ravel()] + [list(v.shape)]
            if isinstance(v, tuple | list):
                return [plain(x) for x in v]
            return v

        return hashlib.sha256(json.dumps(plain(self), sort_keys=True).encode()).hexdigest()

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]

    @property
    def n_robots(self) -> int:
        return len(self.robots)

    @property
    def A_d(self) -> np.ndarray:
        """Forward-Euler discrete state matrix I + dt A (paper eq. 18)."""
        return np.eye(self.n) + self.dt * self.A

    @property
    def B_d(self) -> np.ndarray:
        """Forward-Euler discrete input matrix dt B."""
        return self.dt * self.B


def default_robot_radius(safety_radius: float) -> float:
    """``weights.robot_radius`` when the spec leaves it out: min(0.6, r* / 2.2) (m).

    0.6 m for the default r* = 1.32 m (the paper's robots), and always below ``safety_radius``,
    so a spec that sets only ``safety_radius`` is never refused for a key it did not write.
    """
    return min(DEFAULTS["weights.robot_radius"], safety_radius / 2.2)


def nesting_depth(doc) -> int:
    """How deep tables and arrays sit inside each other in a parsed document (a flat table: 1).

    Iterative, so a hostile document cannot exhaust the stack here.
    """
    deepest, todo = 0, [(doc, 1)]
    while todo:
        v, depth = todo.pop()
        if isinstance(v, dict):
            items = v.values()
        elif isinstance(v, list):
            items = v
        else:
            continue
        deepest = max(deepest, depth)
        todo.extend((x, depth + 1) for x in items if isinstance(x, dict | list))
    return deepest


def double_integrator() -> tuple[np.ndarray, np.ndarray]:
    """The planar double integrator of docs/model.md section 1: x = [px, py, vx, vy], u = [ax, ay]."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = 1.0
    return A, B


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------


class _Checker:
    """Reads values out of a TOML table, raising :class:`SpecError` with the dotted key."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise SpecError(self.source, key, message)

    def table(self, doc: dict, key: str, allowed: set[str], required: bool = False) -> dict:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if required:
                self.fail(key, "missing section")
            return {}
        value = doc[name]
        if not isinstance(value, dict):
            self.fail(key, f"expected a table, got {_kind(value)}")
        self.no_unknown(value, key, allowed)
        return value

    def no_unknown(self, doc: dict, prefix: str, allowed: set[str]) -> None:
        for k in doc:
            if k not in allowed:
                hint = _closest(k, allowed)
                dotted = f"{prefix}.{k}" if prefix else k
                self.fail(dotted, "unknown key" + (f" (did you mean '{hint}'?)" if hint else ""))

    def number(self, doc: dict, key: str, default=None, positive=False, nonneg=False) -> float:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return float(default)
        v = doc[name]
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.fail(key, f"expected a number, got {_kind(v)}")
        v = float(v)
        if not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v}")
        if positive and v <= 0:
            self.fail(key, f"must be > 0, got {v:g}")
        if nonneg and v < 0:
            self.fail(key, f"must be >= 0, got {v:g}")
        return v

    def integer(self, doc: dict, key: str, default=None, minimum=None) -> int:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return int(default)
        v = doc[name]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {_kind(v)}")
        if minimum is not None and v < minimum:
            self.fail(key, f"must be >= {minimum}, got {v}")
        return v

    def choice(self, doc: dict, key: str, options: tuple[str, ...], default=None) -> str:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key (one of " + ", ".join(repr(o) for o in options) + ")")
            return default
        v = doc[name]
        if not isinstance(v, str) or v not in options:
            self.fail(key, f"expected one of {', '.join(repr(o) for o in options)}, got {v!r}")
        return v

    def vector(self, doc: dict, key: str, size: int, default=None, positive=False, nonneg=False,
               scalar_ok=False) -> np.ndarray:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (size,)).copy()
        v = doc[name]
        if scalar_ok and isinstance(v, int | float) and not isinstance(v, bool):
            v = [v] * size
        out = self.numbers(v, key, size)
        if positive and np.any(out <= 0):
            self.fail(key, f"all values must be > 0, got {_fmt(out)}")
        if nonneg and np.any(out < 0):
            self.fail(key, f"all values must be >= 0, got {_fmt(out)}")
        return out

    def numbers(self, v, key: str, size: int) -> np.ndarray:
        """A raw TOML value that must be a list of ``size`` finite numbers."""
        if not isinstance(v, list):
            self.fail(key, f"expected a list of {size} numbers, got {_kind(v)}")
        if len(v) != size:
            self.fail(key, f"expected {size} values, got {len(v)}")
        out = np.empty(size)
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float):
                self.fail(f"{key}[{i}]", f"expected a number, got {_kind(x)}")
            if not math.isfinite(x):
                self.fail(f"{key}[{i}]", f"expected a finite number, got {x}")
            out[i] = x
        return out

    def matrix(self, doc: dict, key: str, rows: int | None, cols: int | None) -> np.ndarray:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            self.fail(key, "missing key")
        v = doc[name]
        if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
            self.fail(key, f"expected a nested list (matrix), got {_kind(v)}")
        if rows is not None and len(v) != rows:
            self.fail(key, f"expected {rows} rows, got {len(v)}")
        width = cols if cols is not None else len(v[0])
        if width == 0:
            self.fail(key, "expected at least one column")
        return np.vstack([self.numbers(r, f"{key}[{i}]", width) for i, r in enumerate(v)])

    def weight(self, doc: dict, key: str, size: int) -> np.ndarray:
        """A precision weight: a list is a diagonal, a nested list a full SPD matrix."""
        name = key.rsplit(".", 1)[-1]
        v = doc.get(name)
        if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            M = self.matrix(doc, key, size, size)
            if not np.allclose(M, M.T, rtol=1e-12, atol=0.0):
                self.fail(key, "matrix is not symmetric")
            with np.errstate(all="ignore"):
                eig = np.linalg.eigvalsh(0.5 * (M + M.T))
            if not np.all(np.isfinite(eig)) or abs(eig[-1]) > 1e200:
                self.fail(key, "matrix entries are too large")
            if eig[0] <= 1e-14 * max(abs(eig[-1]), 1e-300):
                self.fail(key, f"matrix is not positive definite (smallest eigenvalue {eig[0]:.3g})")
            return 0.5 * (M + M.T)
        diag = self.vector(doc, key, size)
        if np.any(diag <= 0):
            self.fail(key, f"not positive definite: diagonal values must be > 0, got {_fmt(diag)}")
        return np.diag(diag)


def _kind(v) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int | float):
        return f"the number {v}"
    if isinstance(v, str):
        return f"the string {v!r}"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _fmt(a: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:g}" for x in a) + "]"


def _closest(word: str, options: set[str]) -> str | None:
    import difflib

    hits = difflib.get_close_matches(word, sorted(options), n=1, cutoff=0.6)
    return hits[0] if hits else None


_TOP = {"name", "mode", "collisions", "time", "model", "weights", "noise", "solver", "robots", "comms"}
_TIME = {"dt", "horizon", "duration", "measurement_period"}
_MODEL = {"type", "A", "B", "C", "sensor"}
SENSORS = ("position",)
_WEIGHTS = {"Q", "R", "S", "sigma_start", "sigma_dynamics", "sigma_measurement", "sigma_reference",
            "sigma_reference_ends", "sigma_collision", "safety_radius", "robot_radius"}
_NOISE = {"measurement_std", "process_std", "seed", "measurement_cov", "process_cov"}
_SOLVER = {f.name for f in dataclasses.fields(GBPSettings)}
_COMMS = {f.name for f in dataclasses.fields(CommsSettings)}
_ROBOT = {"start", "reference", "goal"}
_REF_KEYS = {"circle": {"type", "center", "radius", "omega", "phase"},
             "line": {"type", "from", "to", "duration"},
             "state": {"type", "value"}}


def parse_spec(doc: dict, source: str = "<spec>") -> Spec:
    """Validate a parsed TOML document and build the :class:`Spec`.

    Parameters
    ----------
    doc : dict
        The document as :mod:`tomllib` returns it.
    source : str
        The file name used in error messages.

    Raises
    ------
    SpecError
        On the first rule the document breaks.
    """
    c = _Checker(source)
    if not isinstance(doc, dict):
        c.fail("", "expected a TOML document")
    depth = nesting_depth(doc)
    if depth > MAX_NESTING:
        c.fail("", f"tables and arrays nested {depth} deep, at most {MAX_NESTING} allowed")
    c.no_unknown(doc, "", _TOP)

    name = doc["name"] if "name" in doc else printable(Path(source).stem)
    if not isinstance(name, str) or not name.strip():
        c.fail("name", f"expected a non-empty string, got {_kind(name)}")
    if printable(name) != name:
        c.fail("name", f"control characters (newline, ESC, ...) are not allowed, got {_kind(name)}")
    mode = c.choice(doc, "mode", MODES)

    time = c.table(doc, "time", _TIME, required=True)
    dt = c.number(time, "time.dt", positive=True)
    horizon = c.integer(time, "time.horizon", minimum=1)
    if horizon > MAX_HORIZON:
        c.fail("time.horizon", f"must be <= {MAX_HORIZON}, got {horizon}")
    duration = c.number(time, "time.duration", default=horizon * dt, positive=True)

    model = c.table(doc, "model", _MODEL)
    mtype = c.choice(model, "model.type", MODEL_TYPES, default="double_integrator")
    if mtype == "double_integrator":
        for k in ("A", "B"):
            if k in model:
                c.fail(f"model.{k}", "only allowed with model.type = \"linear\"")
        A, B = double_integrator()
    else:
        A = c.matrix(model, "model.A", None, None)
        if A.shape[0] != A.shape[1]:
            c.fail("model.A", f"expected a square matrix, got {A.shape[0]} x {A.shape[1]}")
        B = c.matrix(model, "model.B", A.shape[0], None)
    n, m = B.shape
    C = _sensor_matrix(c, model, n)
    m_y = n if C is None else C.shape[0]
    period = c.integer(time, "time.measurement_period", default=1, minimum=1)

    w = c.table(doc, "weights", _WEIGHTS, required=True)
    Q = c.weight(w, "weights.Q", n)
    R = c.weight(w, "weights.R", m)
    S = c.weight(w, "weights.S", n) if "S" in w else Q.copy()
    sig = {k: c.number(w, f"weights.{k}", default=DEFAULTS[f"weights.{k}"], positive=True)
           for k in ("sigma_start", "sigma_dynamics", "sigma_measurement", "sigma_reference",
                     "sigma_reference_ends", "sigma_collision", "safety_radius")}
    # the default never conflicts with a valid safety_radius (0.6 for the default r* = 1.32)
    sig["robot_radius"] = c.number(w, "weights.robot_radius", default=default_robot_radius(sig["safety_radius"]),
                                   positive=True)
    for k, v in sig.items():
        if k.startswith("sigma") and v < MIN_SIGMA:
            c.fail(f"weights.{k}", f"must be >= {MIN_SIGMA:g} (precision <= {MAX_PRECISION:g}, what float64 "
                   f"GBP resolves next to unit weights), got {v:g}; for exact dynamics use GTSAM --hard-dynamics")
    for wname, M in (("Q", Q), ("R", R), ("S", S)):
        top = np.linalg.eigvalsh(M)[-1]
        if top > MAX_PRECISION:
            c.fail(f"weights.{wname}", f"largest eigenvalue must be <= {MAX_PRECISION:g}, got {top:g}")
    if "robot_radius" in w and sig["robot_radius"] >= sig["safety_radius"]:
        c.fail("weights.robot_radius",
               f"must be smaller than weights.safety_radius ({sig['safety_radius']:g}), got "
               f"{sig['robot_radius']:g}")
    weights = Weights(Q=_frozen(Q), R=_frozen(R), S=_frozen(S), **sig)

    nz = c.table(doc, "noise", _NOISE)
    noise = _noise(c, nz, n, m_y)

    sv = c.table(doc, "solver", _SOLVER)
    damping = c.number(sv, "solver.damping", default=DEFAULTS["solver.damping"], nonneg=True)
    if damping >= 1.0:
        c.fail("solver.damping", f"must be in [0, 1), got {damping:g}")
    relin_step = c.number(sv, "solver.relin_step", default=DEFAULTS["solver.relin_step"], positive=True)
    if relin_step > 1.0:
        c.fail("solver.relin_step", f"must be in (0, 1], got {relin_step:g}")
    solver = GBPSettings(
        schedule=c.choice(sv, "solver.schedule", SCHEDULES, default=DEFAULTS["solver.schedule"]),
        max_iters=c.integer(sv, "solver.max_iters", default=DEFAULTS["solver.max_iters"], minimum=1),
        tol=c.number(sv, "solver.tol", default=DEFAULTS["solver.tol"], positive=True),
        damping=damping,
        relinearise_every=c.integer(sv, "solver.relinearise_every", default=DEFAULTS["solver.relinearise_every"],
                                    minimum=1),
        relin_step=relin_step,
        residual_tol=c.number(sv, "solver.residual_tol", default=DEFAULTS["solver.residual_tol"], positive=True),
    )
    if "line_search" in sv:
        if not isinstance(sv["line_search"], bool):
            c.fail("solver.line_search", f"expected true or false, got {_kind(sv['line_search'])}")
        solver = dataclasses.replace(solver, line_search=sv["line_search"])

    if "robots" not in doc:
        c.fail("robots", "missing: give at least one [[robots]] table")
    rlist = doc["robots"]
    if not isinstance(rlist, list) or not rlist or not all(isinstance(r, dict) for r in rlist):
        c.fail("robots", f"expected one or more [[robots]] tables, got {_kind(rlist)}")
    robots = tuple(_robot(c, r, f"robots[{i}]", n, mode) for i, r in enumerate(rlist))

    if "collisions" in doc:
        collisions = doc["collisions"]
        if not isinstance(collisions, bool):
            c.fail("collisions", f"expected true or false, got {_kind(collisions)}")
    else:
        collisions = mode == "planning" and len(robots) > 1
    if collisions and len(robots) > 1 and n < 2:
        c.fail("collisions", f"collision factors need a position (px, py) in the state; the model has n = {n}")

    return Spec(name=name, mode=mode, dt=dt, horizon=horizon, duration=duration, A=_frozen(A),
                B=_frozen(B), weights=weights, noise=noise, robots=robots, collisions=collisions,
                solver=solver, source=source, C=None if C is None else _frozen(C), measurement_period=period,
                comms=_comms(c, doc))


def _sensor_matrix(c: _Checker, model: dict, n: int) -> np.ndarray | None:
    """``model.C`` (m_y, n), or the ``model.sensor`` preset; None when neither is given (C = I)."""
    if "C" in model and "sensor" in model:
        c.fail("model.sensor", "give model.C or model.sensor, not both")
    if "sensor" in model:
        c.choice(model, "model.sensor", SENSORS)
        if n < 2:
            c.fail("model.sensor", f"\"position\" measures (px, py) and needs n >= 2 states, the model has {n}")
        return np.eye(2, n)
    if "C" in model:
        return c.matrix(model, "model.C", None, n)
    return None


def _covariance(c: _Checker, doc: dict, key: str, size: int, definite: bool) -> np.ndarray:
    """A covariance: a nested list (size x size), symmetric, SPD (``definite``) or PSD."""
    name = key.rsplit(".", 1)[-1]
    v = doc.get(name)
    if not (isinstance(v, list) and v and all(isinstance(r, list) for r in v)):
        c.fail(key, f"expected a nested list ({size} x {size} matrix), got {_kind(v)}")
    M = c.matrix(doc, key, size, size)
    if not np.allclose(M, M.T, rtol=1e-12, atol=0.0):
        c.fail(key, "matrix is not symmetric")
    M = 0.5 * (M + M.T)
    eig = np.linalg.eigvalsh(M)
    scale = max(abs(eig[-1]), 1e-300)
    if definite and eig[0] < MIN_SIGMA ** 2:
        c.fail(key, f"must be positive definite with eigenvalues >= {MIN_SIGMA ** 2:g} (precision <= "
               f"{MAX_PRECISION:g}), smallest eigenvalue {eig[0]:.3g}")
    if not definite and eig[0] < -1e-12 * scale:
        c.fail(key, f"must be positive semidefinite, smallest eigenvalue {eig[0]:.3g}")
    return M


def _noise(c: _Checker, nz: dict, n: int, m_y: int) -> Noise:
    """The [noise] table: std keys (scalar or vector) or full covariances, one or the other."""
    for std, cov in (("measurement_std", "measurement_cov"), ("process_std", "process_cov")):
        if std in nz and cov in nz:
            c.fail(f"noise.{cov}", f"give noise.{std} or noise.{cov}, not both")
    meas_cov = proc_cov = None
    if "measurement_cov" in nz:
        meas_cov = _covariance(c, nz, "noise.measurement_cov", m_y, definite=True)
        meas_std = np.sqrt(np.diag(meas_cov))
    else:
        meas_std = _at_least(c, c.vector(nz, "noise.measurement_std", m_y, DEFAULTS["noise.measurement_std"],
                                         positive=True, scalar_ok=True), "noise.measurement_std")
    if "process_cov" in nz:
        proc_cov = _covariance(c, nz, "noise.process_cov", n, definite=False)
        proc_std = np.sqrt(np.maximum(np.diag(proc_cov), 0.0))
    else:
        proc_std = c.vector(nz, "noise.process_std", n, DEFAULTS["noise.process_std"], nonneg=True, scalar_ok=True)
    return Noise(measurement_std=_frozen(meas_std), process_std=_frozen(proc_std),
                 seed=c.integer(nz, "noise.seed", default=0, minimum=0),
                 measurement_cov=None if meas_cov is None else _frozen(meas_cov),
                 process_cov=None if proc_cov is None else _frozen(proc_cov))


def _comms(c: _Checker, doc: dict) -> Comms:
    """The ``[comms]`` table (distributed GBP's communication model, :class:`CommsSettings`)."""
    cm = c.table(doc, "comms", _COMMS)
    if "radius" in cm:  # a number >= 0, or inf (TOML's `inf`): unlimited
        r = cm["radius"]
        if isinstance(r, bool) or not isinstance(r, int | float) or math.isnan(r):
            c.fail("comms.radius", f"expected a number (m) or inf, got {_kind(r)}")
        if r < 0:
            c.fail("comms.radius", f"must be >= 0 (inf: unlimited), got {r:g}")
    gamma = c.number(cm, "comms.failure_rate", default=DEFAULTS["comms.failure_rate"], nonneg=True)
    if gamma > 1.0:
        c.fail("comms.failure_rate", f"must be in [0, 1], got {gamma:g}")
    drop = c.number(cm, "comms.drop_probability", default=DEFAULTS["comms.drop_probability"], nonneg=True)
    if drop >= 1.0:
        c.fail("comms.drop_probability", f"must be in [0, 1), got {drop:g}")
    return Comms(radius=float(cm.get("radius", DEFAULTS["comms.radius"])), failure_rate=gamma, drop_probability=drop,
                 delay=c.integer(cm, "comms.delay", default=DEFAULTS["comms.delay"], minimum=0),
                 stale_policy=c.choice(cm, "comms.stale_policy", STALE_POLICIES,
                                       default=DEFAULTS["comms.stale_policy"]),
                 seed=c.integer(cm, "comms.seed", default=DEFAULTS["comms.seed"], minimum=0),
                 internal_iters=c.integer(cm, "comms.internal_iters", default=DEFAULTS["comms.internal_iters"],
                                          minimum=1),
                 external_iters=c.integer(cm, "comms.external_iters", default=DEFAULTS["comms.external_iters"],
                                          minimum=1))


def _at_least(c: _Checker, v: np.ndarray, key: str) -> np.ndarray:
    if np.any(v < MIN_SIGMA):
        c.fail(key, f"all values must be >= {MIN_SIGMA:g} (precision <= {MAX_PRECISION:g}), got {_fmt(v)}")
    return v


def _robot(c: _Checker, r: dict, key: str, n: int, mode: str) -> Robot:
    c.no_unknown(r, key, _ROBOT)
    start = c.vector(r, f"{key}.start", n)
    ref = None
    if "reference" in r:
        ref = _reference(c, r["reference"], f"{key}.reference", n)
    goal = c.vector(r, f"{key}.goal", 2) if "goal" in r else None
    if mode == "tracking" and ref is None:
        c.fail(f"{key}.reference", "missing: a tracking-mode robot needs a reference")
    if mode == "planning" and ref is None and goal is None:
        c.fail(f"{key}.goal", "missing: a planning-mode robot needs a reference or a goal")
    if ref is not None and ref.type != "state" and n != 4:
        c.fail(f"{key}.reference.type",
               f"'{ref.type}' gives [px, py, vx, vy] and needs n = 4 states, the model has {n}; "
               "use type = \"state\"")
    if ref is None and goal is not None and n != 4:
        c.fail(f"{key}.goal", f"a goal seeds [px, py, vx, vy] and needs n = 4 states, the model has {n}")
    return Robot(start=_frozen(start), reference=ref, goal=None if goal is None else _frozen(goal))


def _reference(c: _Checker, ref, key: str, n: int) -> Reference:
    if not isinstance(ref, dict):
        c.fail(key, f"expected an inline table, got {_kind(ref)}")
    rtype = c.choice(ref, f"{key}.type", REFERENCE_TYPES)
    c.no_unknown(ref, key, _REF_KEYS[rtype])
    if rtype == "circle":
        return Reference(type="circle", center=_frozen(c.vector(ref, f"{key}.center", 2)),
                         radius=c.number(ref, f"{key}.radius", positive=True),
                         omega=c.number(ref, f"{key}.omega"),
                         phase=c.number(ref, f"{key}.phase", default=0.0))
    if rtype == "line":
        return Reference(type="line", start=_frozen(c.vector(ref, f"{key}.from", 2)),
                         end=_frozen(c.vector(ref, f"{key}.to", 2)),
                         duration=c.number(ref, f"{key}.duration", positive=True))
    return Reference(type="state", value=_frozen(c.vector(ref, f"{key}.value", n)))


def read_spec_file(path: Path, shown: str | None = None) -> str:
    """The text of a spec file, read without blocking and never more than :data:`MAX_SPEC_BYTES`.

    Only a regular file is read: a folder, a device (``/dev/zero``), a FIFO or a socket is refused
    before it is opened for reading, and the open is non-blocking, so a FIFO that appears in between
    cannot hang the reader either.

    Parameters
    ----------
    path : Path
        The file.
    shown : str, optional
        The name error messages use (default: ``path.name``).

    Raises
    ------
    SpecError
        Missing, not a regular file, larger than the cap, unreadable or not UTF-8 (one line).
    """
    shown = path.name if shown is None else shown
    try:
        st = os.stat(path)
        if stat.S_ISDIR(st.st_mode):
            raise SpecError(shown, "", "is a folder, not a spec file")
        if not stat.S_ISREG(st.st_mode):
            raise SpecError(shown, "", "is not a regular file (a device, FIFO or socket); a spec is read "
                            "only from a regular file")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise SpecError(shown, "", "is not a regular file; a spec is read only from a regular file")
            chunks, size = [], 0
            while size <= MAX_SPEC_BYTES:
                chunk = os.read(fd, MAX_SPEC_BYTES + 1 - size)
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
        finally:
            os.close(fd)
    except FileNotFoundError:
        raise SpecError(shown, "", "no such file (and no shipped spec of that name; "
                        "`unigbp-bench specs` lists them)") from None
    except OSError as e:
        raise SpecError(shown, "", f"cannot read: {e.strerror}") from None
    if size > MAX_SPEC_BYTES:
        raise SpecError(shown, "", f"larger than {MAX_SPEC_BYTES // 1024} KiB, the most a spec file may be")
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as e:
        raise SpecError(shown, "", f"not UTF-8 text (byte {e.start})") from None


def load_spec(path: str | Path, overrides=()) -> Spec:
    """Read and validate a spec file; a bare name (``exp1``) finds a shipped spec.

    The keys, their defaults and their meaning are listed in docs/model.md, section 8;
    ``unigbp-bench init FILE`` writes a commented starter.

    Parameters
    ----------
    path : str or Path
        A TOML file, or the name of a shipped spec (``"exp1"``, ``"exp2"``, ``"exp3"``; see
        ``unigbp-bench specs``). A string is a file path when it looks like one (it contains a path
        separator or ends in ``.toml``), otherwise a shipped spec's name
        (:func:`unigbp_bench.studies.find_spec`); a :class:`~pathlib.Path` is always a file path.
    overrides : sequence of str
        ``KEY=VALUE`` texts applied to the document before validation (see
        :func:`apply_overrides`), as ``--set`` does.

    Returns
    -------
    Spec
        Validated and immutable: weights as (n, n) / (m, m) precision matrices, sigmas as standard
        deviations, continuous-time ``A`` (n, n) and ``B`` (n, m), ``dt`` (s), ``horizon`` N (steps).

    Raises
    ------
    SpecError
        When the file is missing, not a regular file, too large, nested too deep, is not TOML, or
        breaks a rule (one-line message naming the file and the key, e.g.
        ``error: exp1.toml: weights.Q: expected 4 values, got 3``).

    Examples
    --------
    >>> import unigbp_bench as ub
    >>> spec = ub.load_spec("exp1")
    >>> spec.mode, spec.n_robots, spec.horizon, spec.dt
    ('tracking', 2, 200, 0.1)
    """
    from unigbp_bench.studies import find_spec

    p = find_spec(path)
    shown = printable(p.name)
    text = read_spec_file(p, shown)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(shown, "", f"not valid TOML: {e}") from None
    except RecursionError:
        raise SpecError(shown, "", f"tables and arrays nested too deep (at most {MAX_NESTING})") from None
    return parse_spec(apply_overrides(doc, overrides), source=shown)


# --------------------------------------------------------------------------------------------
# --set KEY=VALUE: overrides of the raw document, validated by the same loader
# --------------------------------------------------------------------------------------------

OVERRIDE_SOURCE = "--set"


def parse_override(text: str) -> tuple[list[str | int], object]:
    """``"weights.sigma_dynamics=1e-4"`` -> (``["weights", "sigma_dynamics"]``, ``1e-4``).

    The key is dotted, with ``[i]`` for an element of an array of tables (``robots[0].start``). The
    value is a TOML value (``1e-4``, ``100``, ``true``, ``[0, 0, 0, 0]``, ``"flood"``); a bare word
    that is not TOML (``flood``) is taken as a string.

    Raises
    ------
    SpecError
        One line naming the override, when it is not ``KEY=VALUE`` or the key is malformed.
    """
    import re

    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise SpecError(OVERRIDE_SOURCE, key or text, f"expected KEY=VALUE, got {text!r}")
    path: list[str | int] = []
    for part in key.split("."):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)", part)
        if m is None:
            raise SpecError(OVERRIDE_SOURCE, key, "not a dotted spec key (e.g. weights.sigma_dynamics, "
                            "robots[0].start)")
        path.append(m.group(1))
        path += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", raw):
            raise SpecError(OVERRIDE_SOURCE, key, f"not a TOML value: {raw!r}") from None
        value = raw
    return path, value


def _key_text(path) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


def apply_overrides(doc: dict, overrides=()) -> dict:
    """A copy of the TOML document ``doc`` with each ``KEY=VALUE`` of ``overrides`` set.

    Missing tables on the way are created (``solver.damping=0.5`` on a spec without ``[solver]``);
    whether the key exists and the value is valid is then :func:`parse_spec`'s to say, so a bad key
    or value is refused with the loader's own one-line message.

    Raises
    ------
    SpecError
        When an override is malformed or walks through something that is not a table or array.
    """
    import copy

    doc = copy.deepcopy(doc)
    for text in overrides or ():
        path, value = parse_override(text)
        node = doc
        for i, step in enumerate(path):
            last = i == len(path) - 1
            where = _key_text(path[: i + 1])
            if isinstance(step, int):
                if not isinstance(node, list) or not -len(node) <= step < len(node):
                    size = len(node) if isinstance(node, list) else 0
                    raise SpecError(OVERRIDE_SOURCE, where, f"no such element (the spec has {size})")
                if last:
                    node[step] = value
                else:
                    node = node[step]
                continue
            if not isinstance(node, dict):
                raise SpecError(OVERRIDE_SOURCE, where, f"{_key_text(path[:i])} is not a table")
            if last:
                node[step] = value
            else:
                node = node.setdefault(step, [] if isinstance(path[i + 1], int) else {})
    return doc
