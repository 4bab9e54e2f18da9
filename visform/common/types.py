"""Shape-named array types used across the stages, defined here only
(n robots, N or k points or items, m samples, T time steps, H x W frames).
Each comment gives the shape, the contents and the units."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

# float vectors and per-robot values
Vector = NDArray[np.float64]           # (k,) a flat vector (parameters, one value per item)
Vector2 = NDArray[np.float64]          # (2,) one plane vector, e.g. a velocity (x', y') m/s
PerRobot = NDArray[np.float64]         # (n,) one value per robot
Series = NDArray[np.float64]           # (T,) one sample per time step
Angles = NDArray[np.float64]           # (N,) one angle per point, rad
Mask = NDArray[np.bool_]               # (k,) one flag per robot (or per candidate, per point)

# robot states and commands
Positions = NDArray[np.float64]        # (n, 2) one position per robot (x, y m or u, v px)
Poses = NDArray[np.float64]            # (n, 3) x, y, heading per robot (world m, rad; or image px, rad)
Twists = NDArray[np.float64]           # (n, 2) forward speed v (m/s), yaw rate omega (rad/s) per robot
PlaneVelocities = NDArray[np.float64]  # (n, 2) planar velocity (x', y') per robot, e.g. the reference xi_ri'
Rates = NDArray[np.float64]            # (n, 3) du, dv (px/s), dheading (rad/s) per robot
Voltages = NDArray[np.float64]         # (n, 2) uR, uL per robot, V
Lags = NDArray[np.float64]             # (n, 4) motor lag coefficients a_v, b_v, a_w, b_w per robot

# the formation's stacked outputs (seed eq. (2) order: x_1, y_1, x_2, y_2, ...)
Outputs = NDArray[np.float64]          # (2n,) output or error vector
Matrix2n = NDArray[np.float64]         # (2n, 2n) a matrix acting on Outputs

# geometry
Points = NDArray[np.float64]           # (N, 2) image (u, v) px or world (x, y) m
Polygon = NDArray[np.float64]          # (k, 2) a polygon's vertices in order, u, v px
Corners = NDArray[np.float64]          # (4, 2) one box's corners in order, x, y m
Quads = NDArray[np.float64]            # (..., 4, 2) quads' corners in order around each quad
Bars = NDArray[np.float64]             # (n, 2, 2) [front, back] mark x (u, v) px per robot
Jacobians = NDArray[np.float64]        # (N, 2, 2) one 2 x 2 Jacobian per point
Matrix3 = NDArray[np.float64]          # (3, 3) a homography, camera matrix or homogeneous transform

# images and colours
Frame = NDArray[np.uint8]              # (H, W, 3) BGR image
Patches = NDArray[np.uint8]            # (b, h, w, 3) BGR patches cut from a frame
Pixels = NDArray[np.uint8]             # (m, 3) BGR colour samples
BGRArray = NDArray[np.uint8]           # (..., 3) BGR values of any leading shape (samples, patches, a frame)
Lut = NDArray[np.uint8]                # (2**15,) colour class index (0: none) per quantised BGR
Floor = NDArray[np.float32]            # (H, W, 3) BGR floor texture, 0-255
Gain = NDArray[np.float32]             # (H, W, 1) lighting factor per pixel
