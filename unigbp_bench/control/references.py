"""The reference every controller of a closed-loop run follows, evaluated over the run's steps."""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.control.plant import n_steps
from unigbp_bench.spec import Reference, Spec


def run_references(spec: Spec) -> Spec:
    """The spec every controller of a closed-loop run follows: a goal-only robot gets the line reference
    from its start to its goal over the run's duration (held at the goal after it).

    Over steps 0..K this line is the planning seed of a K-step window (docs/model.md, zero velocity
    at the goal), and every window of every controller evaluates the *same* function of time: the LQR
    baselines' longer look-ahead does not stretch the line beyond the run.
    """
    if all(r.reference is not None for r in spec.robots):
        return spec
    T = n_steps(spec) * spec.dt
    robots = tuple(r if r.reference is not None else dataclasses.replace(
        r, reference=Reference(type="line", start=r.start[:2], end=r.goal, duration=T)) for r in spec.robots)
    return dataclasses.replace(spec, robots=robots)


def references(spec: Spec, K: int) -> np.ndarray:
    """The reference each robot follows over steps 0..K, (R, K+1, n): see :func:`run_references`.

    ``K`` may exceed the run (a look-ahead); the first n_steps(spec) + 1 rows do not depend on it.
    """
    spec = run_references(spec)
    return np.array([r.reference(spec.dt * np.arange(K + 1)) for r in spec.robots])
