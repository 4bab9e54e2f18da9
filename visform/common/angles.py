"""Angle helpers shared by every stage."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_TWO_PI = 2.0 * np.pi


def wrap_angle(x: ArrayLike) -> NDArray[np.float64]:
    """Angles wrapped to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    w = x - _TWO_PI * np.rint(x / _TWO_PI)             # [-pi, pi], faster than np.mod (rint: np.round's
                                                       # values without its Python wrapper)
    return np.where(w <= -np.pi, w + _TWO_PI, w)
