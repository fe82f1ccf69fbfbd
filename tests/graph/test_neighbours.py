"""unigbp_bench.graph.neighbours: the k-d tree pairs against brute force."""

import itertools

import numpy as np

from unigbp_bench.graph import near_pairs


def test_near_pairs_against_brute_force(rng):
    pos = rng.uniform(0, 4, size=(12, 6, 2))
    radius = 1.1
    got = {tuple(r) for r in near_pairs(pos, radius)}
    want = {(i, j, k) for k in range(1, 6) for i, j in itertools.combinations(range(12), 2)
            if np.linalg.norm(pos[i, k] - pos[j, k]) < radius}
    assert got == want and want
    assert near_pairs(pos[:1], radius).shape == (0, 3)
