"""Several cameras over one floor: where each calibrated view lies on the
floor, how much of the floor two views share, and how far apart two cameras
put the same floor point (the floor none sees: visform.camera.coverage).

A view's outline on the floor is its frame's border (raw pixels, sampled
along each edge), undistorted through the camera's lens if it has one and
unprojected through its homography. Areas are counted on a raster of the
floor (RASTER_M cells, polygons filled with sub-cell precision), so outlines
bent by a lens need no convexity. The disagreement of two cameras is measured
on floor points both saw (the same surveyed x, y in both cameras' point
lists, or a board's corners seen by both): each camera's estimate of the
point (its pixel unprojected through its own calibration), compared.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from visform.camera.homography import project_w
from visform.camera.lens import Lens
from visform.common.errors import InputError
from visform.common.types import Matrix3, Points

RASTER_M = 0.002            # floor raster cell for the areas (m)
EDGE_SAMPLES = 32           # points along each edge of a frame's border
SAME_POINT_M = 0.0005       # surveyed points this close are one floor point
_SHIFT = 4                  # fillPoly's fractional bits: outlines placed to 1/16 of a cell


def view_outline(H: Matrix3, size: tuple[int, int], lens: Lens | None = None, where: str = "camera") -> Points:
    """The view's border on the floor (k, 2) m, in order around it."""
    w, h = size
    s = np.linspace(0.0, 1.0, EDGE_SAMPLES, endpoint=False)
    u0, v0, u1, v1 = -0.5, -0.5, w - 0.5, h - 0.5
    border = np.concatenate([
        np.column_stack([u0 + s * (u1 - u0), np.full_like(s, v0)]),
        np.column_stack([np.full_like(s, u1), v0 + s * (v1 - v0)]),
        np.column_stack([u1 - s * (u1 - u0), np.full_like(s, v1)]),
        np.column_stack([np.full_like(s, u0), v1 - s * (v1 - v0)]),
    ])
    ideal = lens.undistort(border) if lens is not None else border
    floor, scale = project_w(np.linalg.inv(H), ideal)
    if not (np.all(scale > 0) or np.all(scale < 0)) or not np.all(np.isfinite(floor)):
        raise InputError(f"{where}: part of its view lies above the horizon (its floor outline is unbounded)")
    return floor


@dataclass(frozen=True)
class FloorRaster:
    """A raster of the floor rectangle `bounds` (xmin, xmax, ymin, ymax) m."""

    bounds: tuple[float, float, float, float]
    cell: float = RASTER_M

    @property
    def shape(self) -> tuple[int, int]:
        xmin, xmax, ymin, ymax = self.bounds
        return (max(1, int(np.ceil((ymax - ymin) / self.cell))), max(1, int(np.ceil((xmax - xmin) / self.cell))))

    def mask(self, outline: Points) -> np.ndarray:
        """Cells (rows: y, columns: x) inside `outline` (bool)."""
        xmin, _, ymin, _ = self.bounds
        m = np.zeros(self.shape, np.uint8)
        q = np.rint((np.asarray(outline) - [xmin, ymin]) / self.cell * (1 << _SHIFT) - (1 << (_SHIFT - 1)))
        cv2.fillPoly(m, [q.astype(np.int32).reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=_SHIFT)
        return m.astype(bool)

    def area(self, mask: np.ndarray) -> float:
        return float(mask.sum()) * self.cell ** 2


def _bounds(outlines: list[Points]) -> tuple[float, float, float, float]:
    p = np.concatenate(outlines)
    return float(p[:, 0].min()), float(p[:, 0].max()), float(p[:, 1].min()), float(p[:, 1].max())


def overlap_area(a: Points, b: Points, cell: float = RASTER_M) -> float:
    """The floor area (m^2) inside both outlines."""
    raster = FloorRaster(_bounds([a, b]), cell)
    return raster.area(raster.mask(a) & raster.mask(b))


@dataclass(frozen=True)
class Agreement:
    """Two cameras' estimates of the floor points both saw."""

    points: int             # floor points seen by both
    rms_mm: float           # RMS distance between the two estimates (nan without points)
    max_mm: float


def agreement(world_a: Points, ideal_a: Points, H_a: Matrix3,
              world_b: Points, ideal_b: Points, H_b: Matrix3) -> Agreement:
    """Over the points of camera a's list (surveyed floor `world_a`, seen at
    ideal pixels `ideal_a`) whose floor position is also in camera b's list:
    the distance between a's estimate (through H_a) and b's (through H_b)."""
    world_a, world_b = np.asarray(world_a, float), np.asarray(world_b, float)
    if len(world_a) == 0 or len(world_b) == 0:
        return Agreement(0, float("nan"), float("nan"))
    d = np.linalg.norm(world_a[:, None, :] - world_b[None, :, :], axis=2)
    j = d.argmin(axis=1)
    same = d[np.arange(len(world_a)), j] <= SAME_POINT_M
    if not same.any():
        return Agreement(0, float("nan"), float("nan"))
    est_a = project_w(np.linalg.inv(H_a), np.asarray(ideal_a, float)[same])[0]
    est_b = project_w(np.linalg.inv(H_b), np.asarray(ideal_b, float)[j[same]])[0]
    gap = np.linalg.norm(est_a - est_b, axis=1) * 1000.0
    return Agreement(int(same.sum()), float(np.sqrt(np.mean(gap ** 2))), float(gap.max()))
