"""Shape-named array types used across the stages (n robots, N points)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Vector = NDArray[np.float64]       # (k,) a flat parameter vector
Points = NDArray[np.float64]       # (N, 2) image (u, v) px or world (x, y) m
Positions = NDArray[np.float64]    # (n, 2) one position per robot
Poses = NDArray[np.float64]        # (n, 3) x, y, heading per robot (world m, rad; or image px, rad)
Voltages = NDArray[np.float64]     # (n, 2) uR, uL per robot, V
Matrix3 = NDArray[np.float64]      # (3, 3) a homography or homogeneous transform
Frame = NDArray[np.uint8]          # (H, W, 3) BGR image
Mask = NDArray[np.bool_]           # (n,) one flag per robot
