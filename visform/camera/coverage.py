"""Which floor points a set of calibrated cameras sees: each camera's frame
through its calibrated floor homography (world m -> ideal px), its lens
(ideal -> raw px) and its frame size. Used to warn of a floor that several
cameras leave partly unseen."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from visform.common.rig import CameraRig
from visform.common.types import Mask, Matrix3, Points


def front_sign(H: Matrix3, size: Sequence[float]) -> float:
    """The sign of the homogeneous scale w of floor points in front of the
    camera (H: world -> image): w's at the floor point seen at the image centre."""
    centre = np.linalg.solve(H, np.array([(size[0] - 1) / 2, (size[1] - 1) / 2, 1.0]))
    return float(np.sign(H[2] @ (centre / centre[2])))


def seen_mask(cameras: Sequence[CameraRig], xy: Points) -> Mask:
    """(N,) whether any camera's raw frame holds each floor point (N, 2), by
    its calibrated homography and lens."""
    seen = np.zeros(len(xy), bool)
    for c in cameras:
        if c.homography is None:
            continue
        H = np.asarray(c.homography, float)
        q = xy @ H[:, :2].T + H[:, 2]
        ahead = q[:, 2] * front_sign(H, np.asarray(c.size, float)) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = q[:, :2] / q[:, 2:]
        ok = ahead & np.isfinite(uv).all(axis=1)
        if c.lens is not None and ok.any():
            uv[ok] = c.lens.distort(uv[ok])
        W, Hh = c.size
        seen |= ok & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < Hh - 0.5)
    return seen


def unseen_area(cameras: Sequence[CameraRig], arena: Sequence[float], cell: float = 0.005) -> float:
    """The area (m^2) of the floor rectangle `arena` [xmin, xmax, ymin, ymax]
    that no camera's frame holds (by the calibrated homographies, lenses and
    frame sizes), counted on a grid of `cell` m."""
    x0, x1, y0, y1 = (float(v) for v in arena)
    nx, ny = max(1, int(round((x1 - x0) / cell))), max(1, int(round((y1 - y0) / cell)))
    xs = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    ys = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return float(np.count_nonzero(~seen_mask(cameras, grid))) * (x1 - x0) * (y1 - y0) / (nx * ny)
