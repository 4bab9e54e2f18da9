"""Pairs of points within a distance: every pair at once for a few points,
scipy's KD-tree beyond; both give the pairs the KD-tree gives (the reference:
scipy.spatial.cKDTree.query_pairs)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from visform.common.neighbours import ALL_PAIRS_MAX, pairs_within


@pytest.mark.parametrize("n", [0, 1, 2, 3, 30, ALL_PAIRS_MAX, ALL_PAIRS_MAX + 1, 300])
def test_pairs_are_the_kd_trees(n):
    xy = np.random.default_rng(n).uniform(-1.0, 1.0, (n, 2))
    for radius in (0.05, 0.3, 3.0):
        got = pairs_within(xy, radius)
        assert got.shape[1:] == (2,) and np.all(got[:, 0] < got[:, 1])
        assert {tuple(p) for p in got.tolist()} == cKDTree(xy).query_pairs(radius)


def test_a_pair_exactly_at_the_radius_is_within():
    assert pairs_within([[0.0, 0.0], [0.5, 0.0], [3.0, 4.0]], 0.5).tolist() == [[0, 1]]
    assert pairs_within([[0.0, 0.0], [3.0, 4.0]], 5.0).tolist() == [[0, 1]]
