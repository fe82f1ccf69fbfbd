"""What a spec gets without writing it: the models a spec may name, and the defaults of the optional keys."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.spec.model import Noise, Weights


def _field_defaults(cls, table: str) -> dict[str, Any]:
    """``{"table.key": default}`` of the optional keys of a spec model class, read from its field metadata."""
    return {f"{table}.{f.name}": f.metadata["default"] for f in dataclasses.fields(cls) if "default" in f.metadata}


#: Defaults of the optional keys (tests/test_docs.py checks the table of docs/model.md, section 8 against them).
DEFAULTS: dict[str, Any] = {
    "collisions": "planning mode with 2+ robots",
    "time.duration": "horizon * dt",
    "model.type": "double_integrator",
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
}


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
