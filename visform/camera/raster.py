"""Sub-pixel, anti-aliased drawing of small polygons and rectangles.

Polygons are drawn into a patch supersampled `SUPERSAMPLE` (2) times per axis
with OpenCV's anti-aliased fill at 8 fractional bits, then box-averaged down:
the result is a premultiplied BGRA patch (alpha = coverage).  OpenCV's fills
grow a shape (the anti-aliased one by 0.68 of a supersampled pixel, the plain
one by half of one), so polygons are first inset by that much.  The rendered
marks' coverage centroids lie within 0.05 px of the exact centroids of their
projections (tests/test_camera_render.py; 0.07 px for a two-half tag under a
camera tilted 30 degrees).  2x was chosen over 4x for speed (a robot's patch
a quarter of the pixels); 4x halved those errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.specs import MarkerGeometry
from visform.common.types import Poses, Quads

Rect = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) in pixels

SUPERSAMPLE = 2                 # per axis; a power of two (box-averaged in 2x steps)
_SHIFT = 8                      # fractional bits of the fixed-point vertices
_HALVINGS = SUPERSAMPLE.bit_length() - 1
# px by which OpenCV's fills grow a shape (measured on 400 random rectangles, 10-25 x 5-12 px, at
# any angle: area less true area over perimeter, 0.68 +/- 0.03 supersampled pixels anti-aliased,
# 0.49 +/- 0.07 plain, alike at 2x and 4x)
AA_GROWTH = 0.68 / SUPERSAMPLE
FILL_GROWTH = 0.5 / SUPERSAMPLE
UNDER_REACH = 1.0 / SUPERSAMPLE   # px a tag's back half reaches past the cut, under the front's rim


def rectangles(centre: NDArray, forward: NDArray, along: NDArray, across: NDArray) -> Quads:
    """Corners (..., 4, 2) of rectangles centred at `centre` (..., 2), with half
    sizes `along` the unit vector `forward` (..., 2) and `across` it."""
    left = np.stack([-forward[..., 1], forward[..., 0]], axis=-1)
    a = forward * np.asarray(along)[..., None]
    b = left * np.asarray(across)[..., None]
    return np.stack([centre + a + b, centre - a + b, centre - a - b, centre + a - b], axis=-2)


_CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])   # (along, across) signs


def robot_quads(poses: Poses, m: MarkerGeometry, shrink: NDArray | float = 0.0) -> Quads:
    """World corners (n, 3, 4, 2) of each robot's body, front bar and back bar,
    every side moved in by `shrink` (n,) metres."""
    poses = np.asarray(poses, dtype=float)
    f = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=-1)[:, None, None, :]
    left = np.concatenate([-f[..., 1:], f[..., :1]], axis=-1)
    half = np.array([[m.body_length, m.body_width], [m.bar_width, m.bar_length],
                     [m.bar_width, m.bar_length]]) / 2                          # (3, 2)
    local = _CORNERS * (half[None, :, None, :] - np.asarray(shrink, float).reshape(-1, 1, 1, 1))
    along = local[..., :1] + np.array([0.0, m.bar_offset, -m.bar_offset])[None, :, None, None]
    return poses[:, None, None, :2] + along * f + local[..., 1:] * left


DISC_SIDES = 48                 # vertices of the polygon a disc mark is drawn as


def robot_polygons(m: MarkerGeometry, shrink: float = 0.0) -> list[NDArray[np.float64]]:
    """World corners (k, 2) of a robot's body, front mark and back mark at pose
    (0, 0, 0), every side moved in by `shrink` metres (bars: `robot_quads`'s).
    The marks lie along the back-to-front axis, turned by -heading_offset from
    the body's forward axis; a disc is a DISC_SIDES-gon of the disc's area."""
    if m.model == "bars":
        return list(robot_quads(np.zeros((1, 3)), m, shrink)[0])
    c, s = np.cos(-np.radians(m.heading_offset)), np.sin(-np.radians(m.heading_offset))
    turn = np.array([[c, s], [-s, c]])                      # row vectors times this: rotate by -offset
    body = _CORNERS * (np.array([m.body_length, m.body_width]) / 2 - shrink)
    polys = [body]
    k = np.arange(DISC_SIDES) * (2 * np.pi / DISC_SIDES)
    ring = np.stack([np.cos(k), np.sin(k)], axis=1)
    equal_area = np.sqrt(2 * np.pi / (DISC_SIDES * np.sin(2 * np.pi / DISC_SIDES)))
    for mark in m.marks:
        if mark.disc:
            local = ring * ((mark.radius - shrink) * equal_area)
        else:
            local = _CORNERS * (np.array([mark.along, mark.across]) / 2 - shrink)
        polys.append((local + [mark.offset, 0.0]) @ turn)
    return polys


def painted_polygons(m: MarkerGeometry, px: float) -> tuple[list[NDArray[np.float64]], tuple[int, int]]:
    """The polygons a robot is painted with, in painting order, and which of
    them carry the front and the back colour (indices; 0 is the body), for a
    scale of `px` metres a pixel: `robot_polygons`, inset by what each fill
    grows a shape (the body's plain fill FILL_GROWTH, the marks' anti-aliased
    one AA_GROWTH), except that a tag's back half reaches under its front
    half, painted over it, by UNDER_REACH past the cut. Painted side by side,
    each half's rim along the cut would mix in the body's colour (a dark seam
    that moves the centroids apart, 0.05 px at 4x supersampling); over the
    back colour the front's rim mixes with it alone. (Under the whole front,
    the back colour would show through the front's outer rim instead.)"""
    body = robot_polygons(m, FILL_GROWTH * px)[0]
    _, front, back = robot_polygons(m, AA_GROWTH * px)
    if m.model != "halves":
        return [body, front, back], (1, 2)
    axis = front[0] - front[1]          # _CORNERS order: front 1, 2 and back 0, 3 lie on the cut
    under = back.copy()
    under[[0, 3]] += (AA_GROWTH + UNDER_REACH) * px / np.linalg.norm(axis) * axis
    return [body, under, front], (2, 1)


def mark_samples(m: MarkerGeometry, k: tuple[int, int] = (8, 16)) -> NDArray[np.float64]:
    """Quadrature points (2, q, 2) over the front and back marks, in the
    back-to-front frame (along, across), equal area each: a k[0] x k[1] grid
    over a rectangle, k[0] rings of 2 k[1] points over a disc."""
    out = []
    for mark in m.marks:
        if mark.disc:
            r = np.sqrt((np.arange(k[0]) + 0.5) / k[0]) * mark.radius
            t = (np.arange(2 * k[1]) + 0.5) * (np.pi / k[1])
            r, t = [g.ravel() for g in np.meshgrid(r, t)]
            out.append(np.stack([mark.offset + r * np.cos(t), r * np.sin(t)], axis=1))
        else:
            a = ((np.arange(k[0]) + 0.5) / k[0] - 0.5) * mark.along
            b = ((np.arange(k[1]) + 0.5) / k[1] - 0.5) * mark.across
            a, b = [g.ravel() for g in np.meshgrid(a, b)]
            out.append(np.stack([mark.offset + a, b], axis=1))
    return np.stack(out)


def inset(quads: Quads, d: float) -> Quads:
    """Convex quads (..., 4, 2) with every edge moved inward by d pixels."""
    e = np.roll(quads, -1, axis=-2) - quads                        # edge k: p_k -> p_k+1
    x, y = quads[..., 0], quads[..., 1]
    area2 = np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)
    sign = np.where(area2 >= 0, 1.0, -1.0)[..., None, None]
    n = sign * np.stack([-e[..., 1], e[..., 0]], axis=-1) / np.linalg.norm(e, axis=-1)[..., None]
    c = np.sum(n * quads, axis=-1) + d                              # n_k . p = c_k (inward)
    # vertex k is on edges k-1 and k
    A = np.stack([np.roll(n, 1, axis=-2), n], axis=-2)             # (..., 4, 2, 2)
    b = np.stack([np.roll(c, 1, axis=-1), c], axis=-1)[..., None]
    return np.linalg.solve(A, b)[..., 0]


def to_fixed(points: NDArray, origin: NDArray) -> NDArray[np.int32]:
    """Pixel coordinates (..., 2) to the fixed-point coordinates of supersampled
    patches whose top-left pixels are `origin` (broadcast against points; pixel
    centres at integers at both levels)."""
    k = SUPERSAMPLE * (1 << _SHIFT)
    return np.rint((points - origin) * k + (0.5 * SUPERSAMPLE - 0.5) * (1 << _SHIFT)).astype(np.int32)


def draw_patch(polygons: list[NDArray[np.int32]], colours: list[tuple[float, ...]],
               shape: tuple[int, int], convex: bool = True,
               line_types: list[int] | None = None) -> NDArray[np.uint8]:
    """Premultiplied BGRA patch `shape` (h, w) x 4 of the polygons (fixed-point,
    see `to_fixed`; convex ones inset by AA_GROWTH beforehand) painted in order
    with opaque BGR colours over transparency.  `line_types` (default all
    LINE_AA) may ask for cv2.LINE_8 where sub-pixel edge accuracy matters less:
    it is twice as fast, still anti-aliased by the supersampling."""
    buf = np.zeros((shape[0] * SUPERSAMPLE, shape[1] * SUPERSAMPLE, 4), np.uint8)
    line_types = line_types or [cv2.LINE_AA] * len(polygons)
    for poly, colour, line in zip(polygons, colours, line_types):
        bgra = (*colour, 255)
        if convex:
            cv2.fillConvexPoly(buf, poly, bgra, line, _SHIFT)
        else:
            cv2.fillPoly(buf, [poly], bgra, cv2.LINE_AA, _SHIFT)
    for _ in range(_HALVINGS):
        buf = cv2.resize(buf, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    return buf


def bounding_rects(points: NDArray, margin: int = 1) -> NDArray[np.int64]:
    """Integer pixel rectangles (n, 4) x0, y0, x1, y1 (exclusive) holding every
    pixel that the hull of each set of points (n, k, 2) touches, anti-aliasing
    included."""
    axes = points.transpose(0, 2, 1).copy()     # (n, 2, k): numpy reduces a contiguous last axis
    lohi = np.concatenate([axes.min(axis=2), axes.max(axis=2)], axis=1)   # ~9x faster than the k one
    rects = np.floor(lohi + 0.5).astype(np.int64)
    rects += (-margin, -margin, margin + 1, margin + 1)
    return rects


def box_coverage(x0: float, y0: float, x1: float, y1: float, rect: Rect) -> NDArray[np.float32]:
    """Exact area coverage (h, w) of the pixels of `rect` by the axis-aligned box
    [x0, x1] x [y0, y1] (pixel i spans [i - 0.5, i + 0.5])."""
    rx0, ry0, rx1, ry1 = rect
    i = np.arange(rx0, rx1, dtype=np.float64)
    j = np.arange(ry0, ry1, dtype=np.float64)
    cx = np.clip(np.minimum(i + 0.5, x1) - np.maximum(i - 0.5, x0), 0.0, 1.0)
    cy = np.clip(np.minimum(j + 0.5, y1) - np.maximum(j - 0.5, y0), 0.0, 1.0)
    return (cy[:, None] * cx[None, :]).astype(np.float32)


def band_coverage(centre: tuple[float, float], angle: float, length: float, width: float,
                  rect: Rect) -> NDArray[np.float32]:
    """Area coverage (h, w) of the pixels of `rect` by a rectangle `length` x
    `width` centred at `centre`, its length along `angle` (radians from +u
    towards +v): the product of the two box-filtered edge distances
    clip(half + 1/2 - |d|, 0, 1) -- exact for axis-aligned edges, within a few
    hundredths of a pixel's area for turned ones."""
    rx0, ry0, rx1, ry1 = rect
    u = np.arange(rx0, rx1, dtype=np.float32)[None, :] - np.float32(centre[0])
    v = np.arange(ry0, ry1, dtype=np.float32)[:, None] - np.float32(centre[1])
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    along = np.clip(np.float32(length / 2 + 0.5) - np.abs(u * c + v * s), 0.0, 1.0)
    across = np.clip(np.float32(width / 2 + 0.5) - np.abs(v * c - u * s), 0.0, 1.0)
    return along * across


@dataclass(slots=True)
class Sprite:
    """A layer over a pixel rectangle, composited as dst * keep + add (in float32)."""

    rect: Rect
    keep: NDArray[np.float32]   # (h, w, 3): 1 - coverage
    add: NDArray                # (h, w, 3): lit premultiplied colour, float32 (or uint8: whole levels, exact)

    def composite(self, dst: NDArray[np.float32], bounds: Rect) -> None:
        """Paint the part inside `bounds` onto `dst` (float32, h, w, 3), the
        pixels of rectangle `bounds`."""
        x0, y0, x1, y1 = self.rect
        cx0, cy0 = max(x0, bounds[0]), max(y0, bounds[1])
        cx1, cy1 = min(x1, bounds[2]), min(y1, bounds[3])
        if cx0 >= cx1 or cy0 >= cy1:
            return
        keep, add = self.keep, self.add
        if (cx0, cy0, cx1, cy1) != self.rect:
            part = slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0)
            keep, add = keep[part], add[part]
        view = dst[cy0 - bounds[1]:cy1 - bounds[1], cx0 - bounds[0]:cx1 - bounds[0]]
        cv2.multiply(view, keep, dst=view)     # OpenCV: faster than numpy on strided views
        cv2.add(view, add, dst=view, dtype=cv2.CV_32F)
