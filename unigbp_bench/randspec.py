"""Random, valid problem specs (for tests and the verification study).

Every spec goes through :func:`unigbp_bench.spec.parse_spec`, so a random spec obeys exactly the
rules a user's file does.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.spec import Spec, parse_spec


def random_spec_doc(rng: np.random.Generator, robots: int = 2, mode: str = "tracking",
                    horizon: int = 12, full_weights: bool = False, collisions: bool = False) -> dict:
    """A random TOML document (as a dict): double integrator, random weights, starts, references.

    Parameters
    ----------
    rng : numpy.random.Generator
    robots : int
    mode : {"tracking", "planning"}
    horizon : int
    full_weights : bool
        Q, R, S as full SPD matrices instead of diagonals.
    collisions : bool
    """

    def spd(n):
        if not full_weights:
            return list(rng.uniform(0.5, 20.0, n))
        G = rng.normal(size=(n, n))
        return (G @ G.T + n * np.eye(n)).tolist()

    doc = {
        "name": f"random-{mode}-{robots}",
        "mode": mode,
        "collisions": collisions,
        "time": {"dt": float(rng.uniform(0.05, 0.2)), "horizon": horizon},
        "weights": {
            "Q": spd(4), "R": spd(2), "S": spd(4),
            "sigma_start": float(10 ** rng.uniform(-3, -1)),
            "sigma_dynamics": float(10 ** rng.uniform(-2.5, -0.5)),
            "sigma_reference": float(rng.uniform(1.0, 5.0)),
            "sigma_reference_ends": float(10 ** rng.uniform(-2, -1)),
        },
        "noise": {"measurement_std": float(rng.uniform(0.01, 0.1))},
        "robots": [],
    }
    for _ in range(robots):
        start = [*rng.uniform(-5, 5, 2), *rng.uniform(-1, 1, 2)]
        rob = {"start": [float(v) for v in start]}
        kind = rng.integers(3) if mode == "planning" else rng.integers(2)
        if kind == 0:
            rob["reference"] = {"type": "circle", "center": [float(v) for v in rng.uniform(-3, 3, 2)],
                                "radius": float(rng.uniform(1, 5)), "omega": float(rng.uniform(-0.5, 0.5)),
                                "phase": float(rng.uniform(0, 6.28))}
        elif kind == 1:
            rob["reference"] = {"type": "line", "from": [float(v) for v in rng.uniform(-5, 5, 2)],
                                "to": [float(v) for v in rng.uniform(-5, 5, 2)],
                                "duration": float(rng.uniform(1, 4))}
        else:
            rob["goal"] = [float(v) for v in rng.uniform(-5, 5, 2)]
        doc["robots"].append(rob)
    return doc


def random_spec(rng: np.random.Generator, **kwargs) -> Spec:
    """:func:`random_spec_doc`, validated into a :class:`Spec`."""
    return parse_spec(random_spec_doc(rng, **kwargs), source="<random>")
