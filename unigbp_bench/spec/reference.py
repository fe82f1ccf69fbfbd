"""A robot's reference trajectory: its parameters, and its states at given times.

See docs/model.md#4-reference-trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE_TYPES = ("circle", "line", "state")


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
