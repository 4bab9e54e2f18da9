"""Formation error model, seed eqs. (1)-(2).

The output y(xi) stacks the relative positions of consecutive robots and the
centroid, ``[x2-x1, y2-y1, ..., xn-x(n-1), yn-y(n-1), mean x, mean y]``.  It is
linear in xi, so its Jacobian J is constant and ``apply_jacobian`` is ``output``
applied to a velocity.  J^-1 is applied in O(n) from J's structure: positions
are the cumulative sums of the relative differences, shifted so that their mean
is the centroid.  Flattened vectors ``xi.ravel()`` order the coordinates as
``[x1, y1, x2, y2, ...]``, which is the column order of J.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from visform.common.types import Matrix2n, Outputs, Positions


def _positions(xi: ArrayLike) -> Positions:
    xi = np.asarray(xi, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] != 2 or xi.shape[0] < 2:
        raise ValueError(f"expected positions of shape (n, 2) with n >= 2, got {xi.shape}")
    return xi


def output(xi: ArrayLike) -> Outputs:
    """y(xi) of seed eq. (2): relative positions of consecutive robots, then the centroid."""
    xi = _positions(xi)
    n = xi.shape[0]
    y = np.empty(2 * n)
    np.subtract(xi[1:], xi[:-1], out=y[:-2].reshape(n - 1, 2))
    y[-2] = xi[:, 0].sum() / n    # column sums: much faster than sum(axis=0) on (n, 2)
    y[-1] = xi[:, 1].sum() / n
    return y


def jacobian(n: int) -> Matrix2n:
    """Dense J = dy/dxi of seed eq. (1) (2n x 2n): for tests and the dense baseline only."""
    if n < 2:
        raise ValueError(f"need n >= 2 robots, got {n}")
    J = np.zeros((2 * n, 2 * n))
    rows = np.arange(2 * n - 2)
    J[rows, rows] = -1.0
    J[rows, rows + 2] = 1.0
    J[-2, 0::2] = 1.0 / n
    J[-1, 1::2] = 1.0 / n
    return J


def apply_jacobian(dxi: ArrayLike) -> Outputs:
    """J dxi in O(n); y is linear in xi, so this is eq. (2) applied to dxi (n, 2)."""
    return output(dxi)


def solve_jacobian(dy: ArrayLike) -> Positions:
    """J^-1 dy in O(n), returned as (n, 2), without forming or factoring J.

    The first n-1 pairs of dy are consecutive differences d_k = xi_{k+1} - xi_k, so
    xi_k = xi_1 + S_k with S_1 = 0 and S_k = d_1 + ... + d_{k-1}; the last pair is the
    centroid c = xi_1 + mean(S), which fixes xi_1 = c - mean(S).
    """
    dy = np.asarray(dy, dtype=np.float64)
    if dy.ndim != 1 or dy.size % 2 or dy.size < 4:
        raise ValueError(f"expected a vector of length 2n with n >= 2, got shape {dy.shape}")
    n = dy.size // 2
    xi = np.empty((n, 2))
    xi[0] = 0.0
    np.cumsum(dy[:-2].reshape(n - 1, 2), axis=0, out=xi[1:])
    xi[:, 0] += dy[-2] - xi[:, 0].sum() / n
    xi[:, 1] += dy[-1] - xi[:, 1].sum() / n
    return xi


def formation_error(xi: ArrayLike, xi_d: ArrayLike) -> Outputs:
    """e = y(xi_d) - y(xi) (2n,), the formation error of section II (y is linear,
    so this is y(xi_d - xi))."""
    return output(np.subtract(xi_d, xi))
