"""The typed spec: :class:`Spec` and its parts, immutable and validated (the schema builds them).

Each optional key of the ``[weights]`` and ``[noise]`` tables carries its default and its one-line
meaning as field metadata (``metadata["default"]``, ``metadata["help"]``), as the settings classes of
:mod:`unigbp_bench.settings` do for ``[solver]`` and ``[comms]``: :data:`unigbp_bench.spec.DEFAULTS`,
the starter spec and the docs test read them from here.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.spec.reference import Reference

MODES = ("tracking", "planning")
FORMULATIONS = ("paper", "gbpplanner")
DYNAMICS = ("input", "constant_velocity")
HINGE_DISTANCES = ("safety_radius", "robot_radius")
HINGE_PER_RADIUS = 2.2  # d_s = 2.2 r: twice the robot radius plus a 0.2 r margin (gbpplanner's rule)
MODEL_TYPES = ("double_integrator", "linear")
DISCRETISATIONS = ("euler", "zoh")  # model.discretisation: forward Euler (the paper's eq. 18) or zero-order hold
SENSORS = ("position",)
MIN_SIGMA = 1e-6  # precision <= 1e12: beyond it float64 message passing loses the weak directions
MAX_PRECISION = MIN_SIGMA ** -2
MAX_HORIZON = 1_000_000  # steps in one window: beyond this a graph does not fit in memory anyway


def frozen(a) -> np.ndarray:
    """A read-only float64 copy of ``a`` (the arrays of a :class:`Spec` cannot change)."""
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def key(meaning: str, default=None):
    """A spec field: its one-line meaning and, for an optional key, the default a spec without it gets."""
    meta = {"help": meaning}
    if default is not None:
        meta["default"] = default
    return field(metadata=meta)


@dataclass(frozen=True)
class Robot:
    """One robot: its start state (n,), and a reference and/or a goal position (2,)."""

    start: np.ndarray
    reference: Reference | None = None
    goal: np.ndarray | None = None


@dataclass(frozen=True)
class Weights:
    """Costs (Q, R, S are precisions) and factor standard deviations, docs/model.md#3-factors."""

    Q: np.ndarray = key("tracking precision on the state")
    R: np.ndarray = key("effort precision on the input")
    S: np.ndarray = key("terminal precision at k = N", "Q")
    sigma_start: float = key("start prior, standard deviation", 1e-3)
    sigma_dynamics: float = key("dynamics factor x_{k+1} - A_d x_k - B_d u_k", 1e-2)
    sigma_measurement: float = key("measurement factor y_k - x_k", 1e-2)
    sigma_reference: float = key("planning: prior of the plan r_k on its seed", 5.0)
    sigma_reference_ends: float = key("planning: the same at k = 0 and k = N", 1e-2)
    sigma_collision: float = key("collision hinge", 1e-2)
    safety_radius: float = key("r* (m): the collision hinge is active below this distance", 1.32)
    # with the default r*; in general min(0.6, safety_radius / 2.2), see default_robot_radius
    robot_radius: float = key("robot radius (m), for figures and checks; < safety_radius", 0.6)


@dataclass(frozen=True)
class Noise:
    """The simulated plant and sensors, and the random seed.

    ``measurement_std`` (m_y,) and ``process_std`` (n,) are standard deviations; ``measurement_cov``
    (m_y, m_y, SPD) and ``process_cov`` (n, n, PSD) are full covariances, given instead of the std
    keys (None when the spec gives the std form; ``measurement_std`` is then sqrt(diag(cov))).
    Read the covariances through :meth:`measurement_covariance` / :meth:`process_covariance`.
    """

    measurement_std: np.ndarray = key("sensor noise (standard deviation), a scalar or 4 values", 0.01)
    process_std: np.ndarray = key("plant noise in the closed loop, a scalar or 4 values", 0.0)
    seed: int = key("random seed of the simulated noise", 0)
    measurement_cov: np.ndarray | None = field(default=None, metadata={"help": "sensor noise covariance, "
                                                                       "instead of measurement_std"})
    process_cov: np.ndarray | None = field(default=None, metadata={"help": "plant noise covariance, instead "
                                                                   "of process_std"})

    def measurement_covariance(self) -> np.ndarray:
        """Sensor noise covariance (m_y, m_y): ``measurement_cov``, else diag(measurement_std^2)."""
        return self.measurement_cov if self.measurement_cov is not None else np.diag(self.measurement_std ** 2)

    def process_covariance(self) -> np.ndarray:
        """Plant process noise covariance (n, n): ``process_cov``, else diag(process_std^2)."""
        return self.process_cov if self.process_cov is not None else np.diag(self.process_std ** 2)


def option(meaning: str, default, shown=None):
    """A spec field with a default value (``shown``: how the docs write the default, when not the value)."""
    return field(default=default, metadata={"help": meaning, "default": default if shown is None else shown})


@dataclass(frozen=True)
class Planner:
    """How a planning window is formulated (docs/model.md#3-factors, #8-the-spec-file).

    ``Planner()`` is the paper's formulation: a variable at every step, input dynamics, reference
    tracking, the hinge at r*. ``model.formulation = "gbpplanner"`` sets the defaults of the other keys to
    gbpplanner's (growing gaps, constant-velocity dynamics, a goal-directed horizon prior, d_s = 2.2 r);
    each stays overridable. ``gaps`` is None for a variable at every step.
    """

    formulation: str = option("which formulation sets the defaults of the keys below: paper or gbpplanner",
                           "paper")
    gaps: tuple[int, ...] | None = option("time.gaps: steps between consecutive state variables (sum = "
                                       "horizon); gbpplanner: growing 1, 1, 1, 2, 2, 2, 3, ...", None, "1 each")
    dynamics: str = option("input (x_{k+1} = A_d x_k + B_d u_k) or constant_velocity (white-noise "
                        "acceleration, no inputs)", "input")
    horizon_prior: bool = option("priors only on the current and the horizon state, the horizon moving to the "
                              "goal at max_speed (no reference tracking)", False)
    max_speed: float = option("speed (m/s) of the horizon state towards the goal", 2.0)
    sigma_horizon: float = option("standard deviation of the horizon prior", 1e-3)
    sigma_acceleration: float = option("sigma_d of the constant-velocity dynamics (m s^-1.5)", 0.1)
    hinge_distance: str = option("d_s of the collision hinge: safety_radius (r*) or robot_radius (2.2 r)",
                              "safety_radius")

    def variable_steps(self, horizon: int) -> np.ndarray:
        """The steps of the state variables of a window of ``horizon`` steps, (M+1,) int from 0 to horizon.

        Every step without ``gaps``; otherwise the running sum of ``gaps``, cut at ``horizon`` (the last
        variable at ``horizon``) or, for a longer window, continued with the last gap.
        """
        if self.gaps is None:
            return np.arange(horizon + 1)
        gaps = list(self.gaps)
        total = sum(gaps)
        if total < horizon:
            gaps += [gaps[-1]] * (-(-(horizon - total) // gaps[-1]))
        s = np.concatenate([[0], np.cumsum(gaps)])
        return np.append(s[s < horizon], horizon).astype(np.int64)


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
    planner: Planner = field(default_factory=Planner)  # the window's formulation (the paper's by default)
    discretisation: str = "euler"  # model.discretisation: how A, B become A_d, B_d (DISCRETISATIONS)

    @property
    def sensor(self) -> np.ndarray:
        """The measurement matrix C (m_y, n) of y_k = C x_k + v_k (the identity when not given)."""
        return np.eye(self.n) if self.C is None else self.C

    @property
    def m_y(self) -> int:
        """Measurement dimension."""
        return self.n if self.C is None else int(np.shape(self.C)[0])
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

        doc = plain(self)
        if self.planner == Planner():  # the paper's formulation hashes as before the planner keys existed
            del doc["planner"]
        if self.discretisation == "euler":  # likewise the default discretisation
            del doc["discretisation"]
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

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

    def hinge_distance(self) -> float:
        """d_s (m) of the collision hinge: r* or 2.2 robot radii (``planner.hinge_distance``)."""
        w = self.weights
        return w.safety_radius if self.planner.hinge_distance == "safety_radius" else HINGE_PER_RADIUS * w.robot_radius

    @property
    def A_d(self) -> np.ndarray:
        """The discrete state matrix: forward Euler I + dt A (paper eq. 18), or with ``discretisation =
        "zoh"`` the exact exp(dt A)."""
        return np.eye(self.n) + self.dt * self.A if self.discretisation == "euler" else self._zoh[0]

    @property
    def B_d(self) -> np.ndarray:
        """The discrete input matrix: forward Euler dt B, or with ``discretisation = "zoh"`` the input held
        over the step, integral_0^dt exp(s A) ds B (the double integrator: [dt^2 / 2 I; dt I], so that the
        input moves the position within the step)."""
        return self.dt * self.B if self.discretisation == "euler" else self._zoh[1]

    @functools.cached_property
    def _zoh(self) -> tuple[np.ndarray, np.ndarray]:
        """(A_d, B_d) of the zero-order hold: the blocks of exp(dt [[A, B], [0, 0]]) (Van Loan)."""
        from scipy.linalg import expm

        n, m = self.n, self.m
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = self.A, self.B
        E = expm(self.dt * M)
        return frozen(E[:n, :n].copy()), frozen(E[:n, n:].copy())
