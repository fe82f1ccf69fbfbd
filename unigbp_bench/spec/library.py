"""What a spec gets without writing it: the models a spec may name, and the defaults of the optional keys."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.spec.model import Noise, Planner, Weights


def _field_defaults(cls, table: str) -> dict[str, Any]:
    """``{"table.key": default}`` of the optional keys of a spec model class, read from its field metadata."""
    return {f"{table}.{f.name}": f.metadata["default"] for f in dataclasses.fields(cls) if "default" in f.metadata}


#: Defaults of the optional keys (tests/test_docs.py checks the table of docs/model.md, section 8 against them).
DEFAULTS: dict[str, Any] = {
    "collisions": "planning mode with 2+ robots",
    "time.duration": "horizon * dt",
    "model.type": "double_integrator",
    "model.formulation": "paper",
    "time.gaps": "1 each",
    # the [planner] table (and time.gaps): the paper's formulation; GBPPLANNER lists gbpplanner's
    **{f"planner.{f.name}": f.metadata["default"] for f in dataclasses.fields(Planner)
       if f.name not in ("formulation", "gaps")},
    # the [weights] and [noise] tables: their model classes' field metadata is their one home
    **_field_defaults(Weights, "weights"),
    **_field_defaults(Noise, "noise"),
    # the [solver] table: GBPSettings is their one home
    **{f"solver.{f.name}": f.default for f in dataclasses.fields(GBPSettings)},
    # the [comms] table (distributed GBP): CommsSettings is their one home
    **{f"comms.{f.name}": f.default for f in dataclasses.fields(CommsSettings)},
}

#: One-line meanings of the optional keys, from the same field metadata (the starter spec's comments).
MEANINGS: dict[str, str] = {
    **{f"weights.{f.name}": f.metadata["help"] for f in dataclasses.fields(Weights)},
    **{f"noise.{f.name}": f.metadata["help"] for f in dataclasses.fields(Noise)},
    **{f"solver.{f.name}": f.metadata["help"] for f in dataclasses.fields(GBPSettings)},
    **{f"comms.{f.name}": f.metadata["help"] for f in dataclasses.fields(CommsSettings)},
    **{f"planner.{f.name}": f.metadata["help"] for f in dataclasses.fields(Planner)
       if f.name not in ("formulation", "gaps")},
    "model.formulation": Planner.__dataclass_fields__["formulation"].metadata["help"],
    "time.gaps": Planner.__dataclass_fields__["gaps"].metadata["help"],
}

#: gbpplanner's lookahead multiple: the gaps grow by one step every this many variables.
GAP_GROUP = 3

#: The defaults ``model.formulation = "gbpplanner"`` gives the [planner] keys (the others keep the table's).
GBPPLANNER: dict[str, Any] = {"dynamics": "constant_velocity", "horizon_prior": True,
                              "hinge_distance": "robot_radius"}


def growing_gaps(horizon: int, group: int = GAP_GROUP) -> tuple[int, ...]:
    """gbpplanner's variable spacing for a window of ``horizon`` steps: gaps of 1 step for the first ``group``
    variables, then of 1.5 * 2, 2.5 * 3, ... (rounded down): the steps 0, 1, 2, 3, 5, 7, 9, 12, 15, 18, 22, ...,
    cut at ``horizon`` (the last gap shortened to end there).

    For 40 steps: 15 variables, gaps 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5.
    """
    steps, i = [0], 1
    while steps[-1] < horizon:
        section = i // group
        steps.append(min(horizon, int((i - section * group + 0.5 * group * section) * (section + 1))))
        i += 1
    return tuple(int(g) for g in np.diff(steps))


def default_robot_radius(safety_radius: float) -> float:
    """``weights.robot_radius`` when the spec leaves it out: min(0.6, r* / 2.2) (m).

    0.6 m for the default r* = 1.32 m (the paper's robots), and always below ``safety_radius``,
    so a spec that sets only ``safety_radius`` is never refused for a key it did not write.
    """
    return min(DEFAULTS["weights.robot_radius"], safety_radius / 2.2)


def double_integrator() -> tuple[np.ndarray, np.ndarray]:
    """The planar double integrator of docs/model.md section 1: x = [px, py, vx, vy], u = [ax, ay]."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = 1.0
    return A, B
