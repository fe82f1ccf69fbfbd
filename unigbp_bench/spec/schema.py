"""The TOML schema: a parsed document -> a validated :class:`~unigbp_bench.spec.model.Spec`, one parser per section.

The keys are the user interface described in docs/model.md#8-the-spec-file and docs/guide.md. Every key is
checked; an unknown key, a wrong type or shape, a non-finite number, a non-positive step, sigma or
radius, a weight that is not symmetric positive definite, a horizon below 1, or a robot without
what its mode needs, is refused with a :class:`~unigbp_bench.spec.errors.SpecError` whose message is
one line naming the file and the key, for example::

    error: exp1.toml: weights.Q: expected 4 values, got 3

The ``[solver]`` and ``[comms]`` tables are read field by field from their settings classes
(:mod:`unigbp_bench.settings`): the type from the field, the choices and the range from its metadata,
so each range is written once.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from unigbp_bench.io import printable
from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.spec.checker import Checker, fmt_values, kind_of
from unigbp_bench.spec.library import DEFAULTS, GBPPLANNER, default_robot_radius, double_integrator, growing_gaps
from unigbp_bench.spec.model import (
    DISCRETISATIONS,
    DYNAMICS,
    FORMULATIONS,
    HINGE_DISTANCES,
    MAX_HORIZON,
    MAX_PRECISION,
    MIN_SIGMA,
    MODEL_TYPES,
    MODES,
    SENSORS,
    Noise,
    Planner,
    Robot,
    Spec,
    Weights,
    frozen,
)
from unigbp_bench.spec.reference import REFERENCE_TYPES, Reference

MAX_NESTING = 10  # tables / arrays inside each other (a spec needs 5: robots[i].reference.center)

_TOP = {"name", "mode", "collisions", "time", "model", "weights", "noise", "solver", "robots", "comms", "planner"}
_TIME = {"dt", "horizon", "duration", "measurement_period", "gaps"}
_MODEL = {"type", "A", "B", "C", "sensor", "formulation", "discretisation"}
_PLANNER = {f.name for f in dataclasses.fields(Planner)} - {"formulation", "gaps"}
_WEIGHTS = {f.name for f in dataclasses.fields(Weights)}
_NOISE = {f.name for f in dataclasses.fields(Noise)}
_ROBOT = {"start", "reference", "goal"}
_REF_KEYS = {"circle": {"type", "center", "radius", "omega", "phase"},
             "line": {"type", "from", "to", "duration"},
             "state": {"type", "value"}}
_SIGMAS = ("sigma_start", "sigma_dynamics", "sigma_measurement", "sigma_reference", "sigma_reference_ends",
           "sigma_collision")
#: Settings a spec file must give as > 0 although the settings class takes 0 (tol = 0: run to max_iters, for
#: scripted runs; in a file it is a typo)
_POSITIVE_IN_A_FILE = {"solver.tol"}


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
    c = Checker(source)
    if not isinstance(doc, dict):
        c.fail("", "expected a TOML document")
    depth = nesting_depth(doc)
    if depth > MAX_NESTING:
        c.fail("", f"tables and arrays nested {depth} deep, at most {MAX_NESTING} allowed")
    c.no_unknown(doc, "", _TOP)
    name = _name(c, doc, source)
    mode = c.choice(doc, "mode", MODES)
    time = c.table(doc, "time", _TIME, required=True)
    dt, horizon, duration = _time(c, time)
    model = c.table(doc, "model", _MODEL)
    A, B, C = _model(c, model)
    n, m = B.shape
    m_y = n if C is None else C.shape[0]
    period = c.integer(time, "time.measurement_period", default=1, minimum=1)
    weights = _weights(c, c.table(doc, "weights", _WEIGHTS, required=True), n, m)
    noise = _noise(c, c.table(doc, "noise", _NOISE), n, m_y)
    solver = _settings(c, doc, "solver", GBPSettings)
    robots = _robots(c, doc, n, mode)
    collisions = _collisions(c, doc, mode, len(robots), n)
    planner = _planner(c, doc, time, horizon, mode, robots, "type" not in doc.get("model", {}) or
                       doc["model"]["type"] == "double_integrator")
    # gbpplanner's robots move along their plans: its formulation's plant is the hold, which can (model.md 1)
    discretisation = c.choice(model, "model.discretisation", DISCRETISATIONS,
                              default="zoh" if planner.formulation == "gbpplanner" else "euler")
    return Spec(name=name, mode=mode, dt=dt, horizon=horizon, duration=duration, A=frozen(A),
                B=frozen(B), weights=weights, noise=noise, robots=robots, collisions=collisions,
                solver=solver, source=source, C=None if C is None else frozen(C), measurement_period=period,
                comms=_settings(c, doc, "comms", CommsSettings), planner=planner, discretisation=discretisation)


def _name(c: Checker, doc: dict, source: str) -> str:
    """``name``: a non-empty printable string; default the file's stem."""
    name = doc["name"] if "name" in doc else printable(Path(source).stem)
    if not isinstance(name, str) or not name.strip():
        c.fail("name", f"expected a non-empty string, got {kind_of(name)}")
    if printable(name) != name:
        c.fail("name", f"control characters (newline, ESC, ...) are not allowed, got {kind_of(name)}")
    return name


def _time(c: Checker, time: dict) -> tuple[float, int, float]:
    """The ``[time]`` table's step dt (s), horizon N (steps) and closed-loop duration (s)."""
    dt = c.number(time, "time.dt", positive=True)
    gaps = _gaps(c, time)
    horizon = c.integer(time, "time.horizon", minimum=1, default=None if gaps is None else sum(gaps))
    if gaps is not None and sum(gaps) != horizon:
        c.fail("time.gaps", f"the gaps add up to {sum(gaps)} steps, time.horizon is {horizon}")
    if horizon > MAX_HORIZON:
        c.fail("time.horizon", f"must be <= {MAX_HORIZON}, got {horizon}")
    return dt, horizon, c.number(time, "time.duration", default=horizon * dt, positive=True)


def _gaps(c: Checker, time: dict) -> tuple[int, ...] | None:
    """``time.gaps``: a non-empty list of positive integers (steps), or None when not given."""
    if "gaps" not in time:
        return None
    v = time["gaps"]
    if not isinstance(v, list) or not v or any(isinstance(g, bool) or not isinstance(g, int) or g < 1 for g in v):
        c.fail("time.gaps", f"expected a list of integers >= 1 (steps between state variables), got {kind_of(v)}")
    return tuple(v)


def _planner(c: Checker, doc: dict, time: dict, horizon: int, mode: str, robots, double_integrator: bool) -> Planner:
    """The window's formulation: ``model.formulation``, ``time.gaps`` and the ``[planner]`` table, the
    defaults from the formulation (the paper's: :class:`Planner`; gbpplanner's: ``GBPPLANNER``)."""
    form = c.choice(doc.get("model", {}), "model.formulation", FORMULATIONS, default="paper")
    tbl = c.table(doc, "planner", _PLANNER)
    base = {f.name: f.default for f in dataclasses.fields(Planner)}
    if form == "gbpplanner":
        base.update(GBPPLANNER, gaps=growing_gaps(horizon))
    gaps = _gaps(c, time) if "gaps" in time else base["gaps"]
    p = Planner(formulation=form, gaps=gaps,
                dynamics=c.choice(tbl, "planner.dynamics", DYNAMICS, default=base["dynamics"]),
                horizon_prior=c.boolean(tbl, "planner.horizon_prior", base["horizon_prior"]),
                max_speed=c.number(tbl, "planner.max_speed", default=base["max_speed"], positive=True),
                sigma_horizon=c.number(tbl, "planner.sigma_horizon", default=base["sigma_horizon"], positive=True),
                sigma_acceleration=c.number(tbl, "planner.sigma_acceleration", default=base["sigma_acceleration"],
                                            positive=True),
                hinge_distance=c.choice(tbl, "planner.hinge_distance", HINGE_DISTANCES,
                                        default=base["hinge_distance"]))
    for k in ("sigma_horizon", "sigma_acceleration"):
        if getattr(p, k) < MIN_SIGMA:
            c.fail(f"planner.{k}", f"must be >= {MIN_SIGMA:g}, got {getattr(p, k):g}")
    if p.gaps is not None and any(g != 1 for g in p.gaps) and p.dynamics != "constant_velocity":
        c.fail("time.gaps", "gaps other than 1 need planner.dynamics = \"constant_velocity\" (input dynamics "
               "hold u_k for one step)")
    if p.dynamics == "constant_velocity" and not double_integrator:
        c.fail("planner.dynamics", "\"constant_velocity\" is the double integrator's [px, py, vx, vy] without "
               "inputs: it needs model.type = \"double_integrator\"")
    if p.horizon_prior:
        if mode != "planning":
            c.fail("planner.horizon_prior", "needs mode = \"planning\"")
        for i, r in enumerate(robots):
            if r.goal is None and (r.reference is None or r.reference.type != "line"):
                c.fail(f"robots[{i}].goal", "missing: planner.horizon_prior needs a goal (or a line reference, "
                       "whose end is the goal)")
    return p


def _model(c: Checker, model: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The ``[model]`` table: continuous-time A (n, n), B (n, m) and the sensor matrix C (m_y, n) or None."""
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
    return A, B, _sensor_matrix(c, model, B.shape[0])


def _sensor_matrix(c: Checker, model: dict, n: int) -> np.ndarray | None:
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


def _weights(c: Checker, w: dict, n: int, m: int) -> Weights:
    """The ``[weights]`` table: precisions Q, R, S and the sigmas and radii, each within float64's reach."""
    Q = c.weight(w, "weights.Q", n)
    R = c.weight(w, "weights.R", m)
    S = c.weight(w, "weights.S", n) if "S" in w else Q.copy()
    sig = {k: c.number(w, f"weights.{k}", default=DEFAULTS[f"weights.{k}"], positive=True)
           for k in (*_SIGMAS, "safety_radius")}
    # the default never conflicts with a valid safety_radius (0.6 for the default r* = 1.32)
    sig["robot_radius"] = c.number(w, "weights.robot_radius", default=default_robot_radius(sig["safety_radius"]),
                                   positive=True)
    for k in _SIGMAS:
        if sig[k] < MIN_SIGMA:
            c.fail(f"weights.{k}", f"must be >= {MIN_SIGMA:g} (precision <= {MAX_PRECISION:g}, what float64 "
                   f"GBP resolves next to unit weights), got {sig[k]:g}; for exact dynamics use GTSAM --hard-dynamics")
    for wname, M in (("Q", Q), ("R", R), ("S", S)):
        top = np.linalg.eigvalsh(M)[-1]
        if top > MAX_PRECISION:
            c.fail(f"weights.{wname}", f"largest eigenvalue must be <= {MAX_PRECISION:g}, got {top:g}")
    if "robot_radius" in w and sig["robot_radius"] >= sig["safety_radius"]:
        c.fail("weights.robot_radius",
               f"must be smaller than weights.safety_radius ({sig['safety_radius']:g}), got "
               f"{sig['robot_radius']:g}")
    return Weights(Q=frozen(Q), R=frozen(R), S=frozen(S), **sig)


def _covariance(c: Checker, doc: dict, key: str, size: int, definite: bool) -> np.ndarray:
    """A covariance: a nested list (size x size), symmetric, SPD (``definite``) or PSD."""
    name = key.rsplit(".", 1)[-1]
    v = doc.get(name)
    if not (isinstance(v, list) and v and all(isinstance(r, list) for r in v)):
        c.fail(key, f"expected a nested list ({size} x {size} matrix), got {kind_of(v)}")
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


def _noise(c: Checker, nz: dict, n: int, m_y: int) -> Noise:
    """The ``[noise]`` table: std keys (scalar or vector) or full covariances, one or the other."""
    for std, cov in (("measurement_std", "measurement_cov"), ("process_std", "process_cov")):
        if std in nz and cov in nz:
            c.fail(f"noise.{cov}", f"give noise.{std} or noise.{cov}, not both")
    meas_cov = proc_cov = None
    if "measurement_cov" in nz:
        meas_cov = _covariance(c, nz, "noise.measurement_cov", m_y, definite=True)
        meas_std = np.sqrt(np.diag(meas_cov))
    else:
        meas_std = c.vector(nz, "noise.measurement_std", m_y, DEFAULTS["noise.measurement_std"], positive=True,
                            scalar_ok=True)
        if np.any(meas_std < MIN_SIGMA):
            c.fail("noise.measurement_std", f"all values must be >= {MIN_SIGMA:g} (precision <= "
                   f"{MAX_PRECISION:g}), got {fmt_values(meas_std)}")
    if "process_cov" in nz:
        proc_cov = _covariance(c, nz, "noise.process_cov", n, definite=False)
        proc_std = np.sqrt(np.maximum(np.diag(proc_cov), 0.0))
    else:
        proc_std = c.vector(nz, "noise.process_std", n, DEFAULTS["noise.process_std"], nonneg=True, scalar_ok=True)
    return Noise(measurement_std=frozen(meas_std), process_std=frozen(proc_std),
                 seed=c.integer(nz, "noise.seed", default=DEFAULTS["noise.seed"], minimum=0),
                 measurement_cov=None if meas_cov is None else frozen(meas_cov),
                 process_cov=None if proc_cov is None else frozen(proc_cov))


def _settings(c: Checker, doc: dict, table: str, cls):
    """A settings table (``[solver]``, ``[comms]``) read field by field from the settings class ``cls``:
    each key's type from its field, its choices and its range from the field's metadata."""
    tbl = c.table(doc, table, {f.name for f in dataclasses.fields(cls)})
    values = {}
    for f in dataclasses.fields(cls):
        key = f"{table}.{f.name}"
        if f.name not in tbl:
            continue
        if f.type == "bool":
            values[f.name] = c.boolean(tbl, key, f.default)
        elif "choices" in f.metadata:
            values[f.name] = c.choice(tbl, key, f.metadata["choices"])
        elif f.type == "int":
            values[f.name] = c.integer(tbl, key)
        elif key == "comms.radius":  # a number >= 0, or inf (TOML's `inf`): unlimited
            r = tbl["radius"]
            if isinstance(r, bool) or not isinstance(r, int | float) or math.isnan(r):
                c.fail(key, f"expected a number (m) or inf, got {kind_of(r)}")
            values[f.name] = float(r)
        else:
            values[f.name] = c.number(tbl, key, positive=key in _POSITIVE_IN_A_FILE)
        if "range" in f.metadata:
            c.in_range(key, values[f.name], f.metadata["range"])
    return cls(**values)


def _robots(c: Checker, doc: dict, n: int, mode: str) -> tuple[Robot, ...]:
    """The ``[[robots]]`` tables: at least one."""
    if "robots" not in doc:
        c.fail("robots", "missing: give at least one [[robots]] table")
    rlist = doc["robots"]
    if not isinstance(rlist, list) or not rlist or not all(isinstance(r, dict) for r in rlist):
        c.fail("robots", f"expected one or more [[robots]] tables, got {kind_of(rlist)}")
    return tuple(_robot(c, r, f"robots[{i}]", n, mode) for i, r in enumerate(rlist))


def _robot(c: Checker, r: dict, key: str, n: int, mode: str) -> Robot:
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
    return Robot(start=frozen(start), reference=ref, goal=None if goal is None else frozen(goal))


def _reference(c: Checker, ref, key: str, n: int) -> Reference:
    if not isinstance(ref, dict):
        c.fail(key, f"expected an inline table, got {kind_of(ref)}")
    rtype = c.choice(ref, f"{key}.type", REFERENCE_TYPES)
    c.no_unknown(ref, key, _REF_KEYS[rtype])
    if rtype == "circle":
        return Reference(type="circle", center=frozen(c.vector(ref, f"{key}.center", 2)),
                         radius=c.number(ref, f"{key}.radius", positive=True),
                         omega=c.number(ref, f"{key}.omega"),
                         phase=c.number(ref, f"{key}.phase", default=0.0))
    if rtype == "line":
        return Reference(type="line", start=frozen(c.vector(ref, f"{key}.from", 2)),
                         end=frozen(c.vector(ref, f"{key}.to", 2)),
                         duration=c.number(ref, f"{key}.duration", positive=True))
    return Reference(type="state", value=frozen(c.vector(ref, f"{key}.value", n)))


def _collisions(c: Checker, doc: dict, mode: str, robots: int, n: int) -> bool:
    """``collisions``: default true in planning mode with 2+ robots; needs a position in the state."""
    collisions = c.boolean(doc, "collisions", mode == "planning" and robots > 1)
    if collisions and robots > 1 and n < 2:
        c.fail("collisions", f"collision factors need a position (px, py) in the state; the model has n = {n}")
    return collisions
