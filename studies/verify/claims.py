"""What every claim family shares: :class:`Claim` (one checked statement and its verdict), the cases
the claims run on (:class:`Cases`: the shipped specs, random specs per mode, the head-on swaps
:data:`SWAP` and :data:`GBP_SWAP`) and the helpers several families use: the deviation measured,
spec variants (other weights, a position-only sensor), simulated measurements and the closed-loop
controller's settings.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from unigbp_bench.baselines.kalman import spec_noise
from unigbp_bench.randspec import random_spec
from unigbp_bench.spec import Spec, load_spec, parse_spec

TOL = 1e-8


@dataclass
class Claim:
    """One checked claim, its figure and its verdict (``ok``, decided from ``kind``).

    ``kind`` is ``must-hold`` (ok when ``max_abs_deviation`` <= ``tolerance``), ``must-fail`` (ok when
    the claim is shown false: ``max_abs_deviation`` > ``tolerance``) or ``report`` (a measured series,
    ok when its figure, ``value`` or else ``max_abs_deviation``, is finite).
    """

    id: str
    statement: str
    kind: str
    max_abs_deviation: float
    tolerance: float | None
    cases: int
    detail: dict = field(default_factory=dict)
    ok: bool = False
    value: float | None = None  # a report row's headline figure (``unit`` says what it is)
    unit: str = ""
    deviation_label: str = ""  # a report row: what its max_abs_deviation is, when it is a deviation worth showing

    def __post_init__(self):
        if self.kind == "must-hold":
            self.ok = bool(self.max_abs_deviation <= self.tolerance)
        elif self.kind == "must-fail":
            self.ok = bool(self.max_abs_deviation > self.tolerance)
        else:
            self.ok = bool(np.isfinite(self.max_abs_deviation if self.value is None else self.value))

    def as_dict(self) -> dict:
        return {"id": self.id, "statement": self.statement, "kind": self.kind, "ok": self.ok,
                "max_abs_deviation": _num(self.max_abs_deviation), "tolerance": self.tolerance,
                "value": None if self.value is None else _num(self.value), "unit": self.unit,
                "deviation_label": self.deviation_label, "cases": self.cases, "detail": _jsonable(self.detail)}


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else str(v)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.floating | float):
        return _num(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def deviation(a, b) -> float:
    """max |a - b| over every entry: the figure every must-hold and must-fail claim is judged by."""
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def with_weights(spec: Spec, **weights) -> Spec:
    """A copy of a spec with some weights (or ``measurement_std``, ``collisions``) replaced."""
    noise = spec.noise
    if "measurement_std" in weights:
        ms = np.broadcast_to(np.asarray(weights.pop("measurement_std"), float), (spec.m_y,)).copy()
        noise = dataclasses.replace(noise, measurement_std=ms)
    top = {k: weights.pop(k) for k in ("collisions", "horizon") if k in weights}
    return dataclasses.replace(spec, weights=dataclasses.replace(spec.weights, **weights), noise=noise, **top)


def position_sensor(spec: Spec) -> Spec:
    """A copy that measures positions only (``model.sensor = "position"``: C = [I_2 0]), keeping the
    first two measurement standard deviations."""
    noise = dataclasses.replace(spec.noise, measurement_std=spec.noise.measurement_std[:2].copy(),
                                measurement_cov=None)
    return dataclasses.replace(spec, C=np.eye(2, spec.n), noise=noise)


def simulate_measurements(spec: Spec, robot: int, u: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """True states (N+1, n) from the spec's start under inputs u with process noise sigma_dynamics,
    and measurements z = C x + N(0, R_meas), (N+1, m_y)."""
    Q_proc, R_meas, _ = spec_noise(spec)
    N = u.shape[0]
    x = np.zeros((N + 1, spec.n))
    x[0] = spec.robots[robot].start
    for k in range(N):
        x[k + 1] = spec.A_d @ x[k] + spec.B_d @ u[k] + rng.multivariate_normal(np.zeros(spec.n), Q_proc)
    z = x @ spec.sensor.T + rng.multivariate_normal(np.zeros(spec.m_y), R_meas, size=N + 1)
    return x, z


def loop_settings(spec: Spec, window: int, **options):
    """The closed-loop GBP controller verify runs: converged each step, ``sweep`` for tracking specs and
    ``cluster`` for planning specs (as the studies)."""
    from unigbp_bench.control import LoopSettings

    return LoopSettings(window=min(window, spec.horizon), schedule="cluster" if spec.mode == "planning" else "sweep",
                        **options)


SWAP = parse_spec({"name": "swap", "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 20},
                   "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0]},
                   "robots": [{"start": [-1.5, 0.05, 0.0, 0.0], "goal": [1.5, 0.05]},
                              {"start": [1.5, -0.05, 0.0, 0.0], "goal": [-1.5, -0.05]}]}, "swap")


#: gbpplanner's formulation (docs/model.md section 3): the same head-on swap over a 10 s window of 40 steps of
#: 0.25 s on 15 state variables, constant-velocity dynamics, the horizon prior, the hinge at 2.2 r (robots
#: of 0.5 m: d_s = 1.1 m, apart from r* = 1.32 m)
GBP_SWAP = parse_spec({"name": "gbpplanner-swap", "mode": "planning", "collisions": True,
                       "time": {"dt": 0.25, "horizon": 40}, "model": {"formulation": "gbpplanner"},
                       "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0], "robot_radius": 0.5},
                       "robots": [{"start": [-1.5, 0.05, 0.0, 0.0], "goal": [1.5, 0.05]},
                                  {"start": [1.5, -0.05, 0.0, 0.0], "goal": [-1.5, -0.05]}]}, "gbpplanner-swap")


class Cases:
    """The specs every claim runs on: the shipped ones and ``seeds`` random ones per mode."""

    def __init__(self, seeds: int, horizon: int | None = None):
        """``horizon``: shorten the shipped specs' windows to this (small, fast checks)."""
        self.shipped = {name: load_spec(name) for name in ("exp1", "exp2", "exp3")}
        if horizon is not None:
            self.shipped = {k: with_weights(v, horizon=horizon) for k, v in self.shipped.items()}
        # graphs with active collision hinges at their MAP (T0's frozen-hinge graphs): the shipped
        # planning specs and a head-on swap of two robots that meet within any window of 20 steps
        self.colliding = {"exp2": self.shipped["exp2"], "exp3": self.shipped["exp3"], "swap": SWAP,
                          "gbpplanner-swap": GBP_SWAP}
        rng = np.random.default_rng(20240601)
        self.random = {}
        for s in range(seeds):
            for mode in ("tracking", "planning"):
                robots = 1 + s % 3
                self.random[f"random-{mode}-{s}"] = random_spec(
                    rng, robots=robots, mode=mode, horizon=int(rng.integers(8, 30)), full_weights=bool(s % 2))

    def tracking(self) -> dict[str, Spec]:
        out = {"exp1": self.shipped["exp1"]}
        out.update({k: v for k, v in self.random.items() if v.mode == "tracking"})
        return out

    def linear(self) -> dict[str, Spec]:
        """Every spec, collision factors off: trees."""
        out = {k: with_weights(v, collisions=False) for k, v in self.shipped.items()}
        out.update({k: with_weights(v, collisions=False) for k, v in self.random.items()})
        out["gbpplanner-swap"] = with_weights(GBP_SWAP, collisions=False)
        return out
