"""Formation shapes by name: n slot offsets (n, 2) about their centroid, in
control-plane units (m or px), for any size and rotation.

| shape | slots | `size` |
|---|---|---|
| ``line`` | along x | spacing of neighbouring slots |
| ``column`` | along y | spacing |
| ``wedge`` | a V, apex ahead (+x), arms 45 deg back on either side | spacing along an arm |
| ``grid`` | rows of ceil(sqrt n), filled row by row | spacing |
| ``ring`` | evenly on a circle, the first on +x | radius |
| ``polygon`` | evenly along the perimeter of a regular ``sides``-gon, a vertex on +x | circumradius |
| ``points`` | the given points (e.g. from a CSV file), scaled | scale factor |

Every shape is centred on its centroid (so the path gives the centroid of the
formation, as in the seed's eq. 2) and then rotated by ``rotation`` (rad,
counter-clockwise in the plane's coordinates).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from visform.common.types import Positions

SHAPES = ("line", "column", "wedge", "grid", "ring", "polygon", "points")
WEDGE_HALF_ANGLE = np.deg2rad(45.0)


def rotate(xy: ArrayLike, angle: float) -> Positions:
    """Points (N, 2) rotated by `angle` (rad) about the origin."""
    c, s = np.cos(angle), np.sin(angle)
    xy = np.asarray(xy, dtype=float)
    return xy @ np.array([[c, s], [-s, c]])


def _line(n: int) -> Positions:
    return np.column_stack([np.arange(n, dtype=float), np.zeros(n)])


def _wedge(n: int) -> Positions:
    """Apex (slot 0) ahead, then alternately on the left and right arm."""
    k = np.arange(n)
    along = (k + 1) // 2                       # 0, 1, 1, 2, 2, ...
    side = np.where(k % 2 == 1, 1.0, -1.0)     # left arm first
    back = -np.cos(WEDGE_HALF_ANGLE) * along
    return np.column_stack([back, side * np.sin(WEDGE_HALF_ANGLE) * along])


def _grid(n: int) -> Positions:
    cols = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    return np.column_stack([k % cols, -(k // cols)]).astype(float)


def _ring(n: int) -> Positions:
    a = 2.0 * np.pi * np.arange(n) / n
    return np.column_stack([np.cos(a), np.sin(a)])


def _polygon(n: int, sides: int) -> Positions:
    """n points evenly spaced by arc length along the perimeter (circumradius 1)."""
    corners = _ring(sides)
    s = np.arange(n) * sides / n                # position along the perimeter, in edges
    edge = np.floor(s).astype(int)
    f = (s - edge)[:, None]
    return corners[edge] * (1.0 - f) + corners[(edge + 1) % sides] * f


def shape_offsets(name: str, n: int, size: float, rotation: float = 0.0, *, sides: int = 0,
                  points: ArrayLike | None = None) -> Positions:
    """Slot offsets (n, 2) of shape `name` about its centroid (see the module table).
    `sides` is for ``polygon`` (>= 3), `points` (n, 2) for ``points``."""
    if name not in SHAPES:
        raise ValueError(f"unknown shape {name!r} (one of {', '.join(SHAPES)})")
    if n < 1 or not size > 0:
        raise ValueError(f"need n >= 1 and size > 0, got n={n}, size={size}")
    if name == "line":
        unit = _line(n)
    elif name == "column":
        unit = _line(n)[:, ::-1]
    elif name == "wedge":
        unit = _wedge(n)
    elif name == "grid":
        unit = _grid(n)
    elif name == "ring":
        unit = _ring(n)
    elif name == "polygon":
        if sides < 3:
            raise ValueError(f"polygon needs sides >= 3, got {sides}")
        unit = _polygon(n, sides)
    else:
        unit = np.asarray(points, dtype=float)
        if unit.shape != (n, 2):
            raise ValueError(f"points: expected ({n}, 2), got {unit.shape}")
    unit = unit - unit.mean(axis=0)
    return rotate(unit * size, rotation)


def min_spacing(xy: ArrayLike) -> float:
    """Smallest distance between two of the points (N, 2) (inf for one point)."""
    from scipy.spatial import cKDTree     # here: scipy.spatial is slow to load, and few callers need it

    xy = np.asarray(xy, dtype=float)
    if len(xy) < 2:
        return float("inf")
    d, _ = cKDTree(xy).query(xy, k=2)
    return float(d[:, 1].min())
