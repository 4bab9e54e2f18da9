"""Blobs of one colour class, found in many patches at once.

Patches of equal size are stacked into one mosaic image, one patch under the
other with a blank (spacer) row between, so one ``cv2.connectedComponentsWithStats`` call
labels the blobs of every patch (one patch per robot bar, or per colour class
of a full-frame search) and each blob knows its patch from its row.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.types import Frame, Patches, Points


def patch_origins(centres: Points, side: int, size: tuple[int, int]) -> NDArray[np.intp]:
    """Top-left corners (b, 2) of `side`-px square patches centred near `centres`,
    moved inside a frame of `size` (width, height) so that none is cut."""
    hi = np.array([size[0] - side, size[1] - side])
    return np.minimum(np.maximum(np.rint(np.asarray(centres) - (side - 1) / 2.0), 0), hi).astype(np.intp)


def gather(frame: Frame, origins: NDArray[np.intp], side: int) -> Patches:
    """The patches at `origins` (b, 2), copied in one indexing call, as (b,
    side, side, 3)."""
    frame = np.ascontiguousarray(frame)
    h, w = frame.shape[:2]
    s0, s1, s2 = frame.strides
    win = np.ndarray((h - side + 1, w - side + 1, side, side, 3), np.uint8, frame,
                     strides=(s0, s1, s0, s1, s2))     # every window, as a view
    return win[origins[:, 1], origins[:, 0]]


def spaced(patches: NDArray, dtype=None) -> NDArray:
    """(b, h, w, ...) patches as (b, h + 1, w, ...) with a zero spacer row under
    each, which keeps them apart when stacked into a mosaic (in `dtype`)."""
    out = np.empty((patches.shape[0], patches.shape[1] + 1) + patches.shape[2:], dtype or patches.dtype)
    out[:, :-1] = patches
    out[:, -1] = 0
    return out


def mosaic(masks: NDArray) -> NDArray[np.uint8]:
    """(b, h + 1, w) masks, the last row of each cleared, as one (b (h + 1), w) uint8 image."""
    m = masks.view(np.uint8) if masks.dtype == bool else masks.astype(np.uint8)
    m[:, -1] = 0
    b, h1, w = m.shape
    return m.reshape(b * h1, w)


class PatchBuffers:
    """Arrays reused by every frame that measures `count` patches of `side` px
    (the tracked path's usual frame), in the mosaic's layout (a spacer row
    under each patch, which stays False or zero):

    - `masks` (count, side + 1, side), the patches' masks going in `patch_masks`;
      `mosaic`, the same as one uint8 image to label;
    - `colours` (count, side + 1, side, 3) float32, the patches' colours going
      in `patch_colours`;
    - the pixel weights (count, (side + 1) side), also seen as a column and as
      patches, and the support's steps.
    """

    def __init__(self, count: int, side: int):
        h1, w = side + 1, side
        size = count * h1 * w
        self.masks = np.zeros((count, h1, w), bool)
        self.patch_masks = self.masks[:, :side]
        self.mosaic = self.masks.view(np.uint8).reshape(count * h1, w)
        self.colours = np.zeros((count, h1, w, 3), np.float32)
        self.patch_colours = self.colours[:, :side]
        self.pixels = self.colours.reshape(count, h1 * w, 3)
        self.weights = np.empty((count, h1 * w), np.float32)
        self.weights_column, self.weights_patches = self.weights[:, :, None], self.weights.reshape(count, h1, w)
        self.grid = moment_grid(h1, w)
        # the chosen blobs, grown across, then down (3 x 3), by shifts of the flat
        # mosaic; the first two with a False row before and after it
        blob, across = np.zeros(size + 2 * w, bool), np.zeros(size + 2 * w, bool)
        self._blob = blob[w:-w].reshape(count, h1, w)
        self._left, self._right, self._mid = blob[w - 1:-w - 1], blob[w + 1:-w + 1], blob[w:-w]
        self._across, self._up, self._down = across[w:-w], across[:-2 * w], across[2 * w:]
        rows, grown = self._blob.reshape(-1, w), self._across.reshape(-1, w)
        self._ends = [(rows[:, 0], rows[:, 1], grown[:, 0]), (rows[:, -1], rows[:, -2], grown[:, -1])]
        self._support = np.empty(size, bool)
        self.support = self._support.reshape(count, h1, w)
        self._spacer = self.support[:, side]

    def grow(self, labels: NDArray, target: NDArray) -> NDArray[np.bool_]:
        """The blob labelled `target` (count,) of each patch in `labels` (the
        mosaic's), grown by one pixel (as ``cv2.dilate`` with a 3 x 3 kernel,
        nothing from beyond the mosaic's edges, without its row-by-row cost on
        narrow mosaics), spacer rows cleared: `support` (count, side + 1, side)."""
        np.equal(labels.reshape(self._blob.shape), target[:, None, None], out=self._blob)
        np.logical_or(self._left, self._right, out=self._across)
        self._across |= self._mid
        for a, b, out in self._ends:        # the first and last columns took the next rows' ends: redo them
            np.logical_or(a, b, out=out)
        np.logical_or(self._up, self._down, out=self._support)
        self._support |= self._across
        self._spacer[...] = False
        return self.support


class Blobs:
    """Connected components of a mosaic of patches of `h` rows (+ a spacer row);
    `patch`, `area` and `centroid` are computed once, the bounding boxes and
    extents on demand (the tracked path needs them for its chosen blobs only)."""

    __slots__ = ("labels", "stats", "rows", "patch", "area", "centroid")

    def __init__(self, labels: NDArray, stats: NDArray[np.int32], centroids: Points, h: int):
        self.labels = labels            # (b (h + 1), w) int: 0 background, k + 1 for blob k
        self.stats = stats              # (m, 5) OpenCV's left, top, width, height, area
        self.rows = h + 1               # rows of a patch in the mosaic
        self.patch = stats[:, cv2.CC_STAT_TOP] // (h + 1)     # (m,) which patch
        self.area = stats[:, cv2.CC_STAT_AREA].astype(float)  # (m,) px
        centroids[:, 1] -= self.patch * (h + 1.0)
        self.centroid = centroids       # (m, 2) u, v inside its patch

    def extent(self, k: NDArray[np.intp] | slice = slice(None)) -> NDArray[np.float64]:
        """Longer side of the bounding box of blobs `k`, px."""
        return self.stats[k, 2:4].max(axis=-1).astype(float)

    def box(self, k: NDArray[np.intp] | slice = slice(None)) -> NDArray[np.intp]:
        """(len(k), 4) first and last column and row of blobs `k` inside their patch."""
        x, y, w, h = self.stats[k, :4].astype(np.intp).T
        y = y - self.patch[k] * self.rows
        return np.stack([x, x + w - 1, y, y + h - 1], axis=1)


def blobs(masks: NDArray, small: bool = True) -> Blobs:
    """Label the blobs of (b, h + 1, w) masks (last row a spacer) in one pass;
    `small`: fewer than 65535 blobs (16-bit labels, several times faster)."""
    return label(mosaic(masks), masks.shape[1] - 1, small)


def label(image: NDArray[np.uint8], h: int, small: bool = True) -> Blobs:
    """The blobs of a mosaic `image` of patches of `h` rows (+ a spacer row)."""
    _, labels, stats, cents = cv2.connectedComponentsWithStats(
        image, connectivity=8, ltype=cv2.CV_16U if small else cv2.CV_32S)
    return Blobs(labels, stats[1:], cents[1:], h)


def second_moments(b: Blobs) -> NDArray[np.float64]:
    """(m, 3) central second moments (uu, vv, uv) of each blob, px^2."""
    w = b.labels.shape[1]
    nz = np.flatnonzero(b.labels)
    lab = b.labels.ravel()[nz].astype(np.intp) - 1
    v, u = np.divmod(nz, w)
    m = len(b.area)
    n = np.maximum(np.bincount(lab, minlength=m), 1)
    su, sv = np.bincount(lab, u, m) / n, np.bincount(lab, v, m) / n
    return np.stack([np.bincount(lab, u * u, m) / n - su * su,
                     np.bincount(lab, v * v, m) / n - sv * sv,
                     np.bincount(lab, u * v, m) / n - su * sv], axis=1)


def nearest(b: Blobs, targets: Points, max_dist: float, area_lo: NDArray,
            area_hi: NDArray) -> NDArray[np.intp]:
    """Per patch, the blob nearest its target (b, 2) within `max_dist` whose
    area lies in [area_lo, area_hi] (per patch); -1 where there is none."""
    chosen = np.full(len(targets), -1, np.intp)
    if len(b.area) == 0:
        return chosen
    p = b.patch
    d = np.hypot(*(b.centroid - targets[p]).T)
    ok = np.flatnonzero((d <= max_dist) & (b.area >= area_lo[p]) & (b.area <= area_hi[p]))
    if len(ok) == 0:
        return chosen
    order = ok[np.lexsort((d[ok], p[ok]))]
    po = p[order]
    starts = np.empty(len(po), bool)            # where each patch's blobs begin in `order`
    starts[0] = True
    np.not_equal(po[1:], po[:-1], out=starts[1:])
    first = order[starts]
    chosen[p[first]] = first
    return chosen


def soft_centroids(b: Blobs, chosen: NDArray[np.intp], pixels: Patches, buffers: PatchBuffers,
                   directions: NDArray, levels: NDArray,
                   keep: NDArray | None = None) -> tuple[Points, NDArray[np.float32]]:
    """Sub-pixel centroids (b, 2) inside each patch (b, h, w, 3) of its chosen
    blob, and the pixel weights (b, (h + 1) w) (a zero spacer row under each
    patch, as in the mosaic; they live in `buffers`, the patches' buffers,
    until their next use). The support is the blob grown by one pixel; each pixel
    weighs its colour's projection on the patch's class direction (b, 3) float32
    minus the background's projection `levels` (b,), which is proportional to
    the bar's coverage of an anti-aliased pixel, so edge pixels count by the
    part of them the bar covers. Where `keep` (b, h, w) is False, pixels are
    left out of the support (those of another class: a touching mark). A
    class direction sums to zero over B, G, R, so the weights follow the
    chroma alone: `visform.vision.chroma` corrects the centroids for video
    whose chroma is displaced (4:2:0 siting)."""
    # label k + 1 of blob k; -1 (65535 in 16-bit labels, of which there are fewer) matches none
    target = np.where(chosen >= 0, chosen + 1, -1).astype(b.labels.dtype)
    support = buffers.grow(b.labels, target)
    if keep is not None:
        support[:, :-1] &= keep
    buffers.patch_colours[...] = pixels
    weights = buffers.weights
    np.matmul(buffers.pixels, directions[:, :, None], out=buffers.weights_column)
    weights -= levels.astype(np.float32)[:, None]
    np.multiply(buffers.weights_patches, support, out=buffers.weights_patches)
    m = weights @ buffers.grid
    total = m[:, 0].astype(np.float64)
    return m[:, 1:] / np.where(total > 0, total, np.nan)[:, None], weights


_GRIDS: dict[tuple[int, int], NDArray[np.float32]] = {}


def moment_grid(h: int, w: int) -> NDArray[np.float32]:
    """(h w, 3) columns 1, u, v of an h x w patch, for moments by one product."""
    g = _GRIDS.get((h, w))
    if g is None:
        v, u = np.mgrid[0:h, 0:w]
        g = _GRIDS[(h, w)] = np.stack([np.ones(h * w), u.ravel(), v.ravel()], axis=1).astype(np.float32)
    return g
