"""Pairs of points within a distance of each other: every pair at once for a
few points, a KD-tree for many (scipy.spatial, loaded only then: importing it
takes longer than importing numpy, more than a short run of a few robots)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

ALL_PAIRS_MAX = 64      # points up to which every pair is tested at once (2016 pairs)


def pairs_within(xy: ArrayLike, radius: float) -> NDArray[np.intp]:
    """Pairs (m, 2), i < j, of the points xy (n, 2) at most `radius` apart
    (as ``scipy.spatial.cKDTree(xy).query_pairs(radius)``), in no particular
    order."""
    xy = np.asarray(xy, dtype=float)
    n = len(xy)
    if n > ALL_PAIRS_MAX:
        from scipy.spatial import cKDTree

        return cKDTree(xy).query_pairs(radius, output_type="ndarray").astype(np.intp).reshape(-1, 2)
    i, j = np.triu_indices(n, 1)
    d = xy[j] - xy[i]
    near = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= radius * radius
    return np.stack([i[near], j[near]], axis=1)
