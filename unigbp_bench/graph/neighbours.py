"""Which robots are near each other: the collision factors worth having, by a k-d tree per step."""

from __future__ import annotations

import numpy as np


def near_pairs(positions: np.ndarray, radius: float) -> np.ndarray:
    """Robot pairs closer than ``radius`` at each step, by a k-d tree per step (not all R^2 pairs).

    Parameters
    ----------
    positions : ndarray (robots, N+1, 2)
    radius : float

    Returns
    -------
    ndarray of int (P, 3)
        Rows (i, j, k), i < j, k >= 1: the collision factors worth having.
    """
    from scipy.spatial import cKDTree

    rows = []
    for k in range(1, positions.shape[1]):
        pairs = cKDTree(positions[:, k]).query_pairs(radius, output_type="ndarray")
        if len(pairs):
            pairs = np.sort(pairs, axis=1)
            rows.append(np.column_stack([pairs, np.full(len(pairs), k)]))
    return np.concatenate(rows) if rows else np.zeros((0, 3), dtype=np.int64)
