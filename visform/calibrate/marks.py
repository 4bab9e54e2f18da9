"""A robot's two marks around a click, found by the marker model's size and
shape rather than by the nominal colours (which the rig's light, camera and
codec may have moved far away).

The model in px gives the marks' template: a front and a back mark (discs,
halves of a tag, or bars) at the model's spacing, and the surround just
outside them (the body, or the floor). At every pose near the click --
position on a 1 px grid, back-to-front direction in ANGLE_STEP steps -- the
template is laid on the frame in CIELAB, and a pose scores by how well its
three regions differ: the smallest colour distance among front-surround,
back-surround and front-back (marks stand out from what is around them and
from each other, in colour or in lightness) over the spread of colour inside
the marks (a mark is one colour: a template straddling an edge, a line or a
pole spreads) and, a quarter as much, around them (a pose that takes the
body beside a mark for a mark has the mark in its surround). Each region's inner core leaves a pixel's margin to its edges,
so blur and half-resolution colour do not count. The best pose is the robot;
its mark pixels are those within a pixel and a half of each mark nearer (in
Lab) to that mark's core than to the other mark's or the surround's. Which
mark is the front is told by the nominal colours' hues (nearest direction of
chromaticity from grey), so only the hue ordering has to survive the light.

A pose that does not stand out (CONTRAST_MIN, SCORE_MIN) is no robot.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft as sfft
from numpy.typing import NDArray

from visform.common.specs import Mark, MarkerGeometry
from visform.common.types import Frame
from visform.vision.colours import chromaticity


ANGLE_STEP = np.radians(5.0)     # back-to-front directions tried
EDGE_MARGIN = 1.0                # px: a region's core keeps this far inside its edges
GROW = 1.5                       # px: a mark's pixels lie within this of the template's mark
NOISE_LAB = 2.0                  # Lab units: colour spread of a flat region (sensor noise) at least
CONTRAST_MIN = 10.0              # Lab units: a robot's marks differ this much from the surround and each other
SCORE_MIN = 2.0                  # ... and by this many times their own colour spread
SURROUND_WEIGHT = 0.25           # the surround's spread counts this much (a mark in it: a wrong pose)


@dataclass(frozen=True)
class FoundMarks:
    """A robot's marks found around a click: the pose (centre u, v px, image
    back-to-front angle rad), the front and back mark pixels (boolean masks
    over the frame's window at `origin`), and the surround's."""

    centre: tuple[float, float]
    angle: float
    origin: tuple[int, int]              # window's top-left corner (x, y) in the frame
    front: NDArray[np.bool_]             # (h, w) window masks
    back: NDArray[np.bool_]
    surround: NDArray[np.bool_]
    contrast: float                      # Lab units, the smallest of the three region distances
    score: float                         # contrast over the marks' colour spread


def _sdf(mark: Mark, x: NDArray, y: NDArray) -> NDArray:
    """Signed distance (px, negative inside) of points in the robot's frame (x
    along back-to-front) to a mark."""
    if mark.disc:
        return np.hypot(x - mark.offset, y) - mark.radius
    qx, qy = np.abs(x - mark.offset) - mark.along / 2, np.abs(y) - mark.across / 2
    return np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)


def _ring(model: MarkerGeometry) -> float:
    """Width (px) of the surround region."""
    return max(2.0, 0.2 * model.mark_spacing)


def _half_size(model: MarkerGeometry) -> int:
    """Half-side (px) of a template that holds the marks and their surround."""
    along, across = model.footprint
    return int(np.ceil(np.hypot(along, across) / 2 + EDGE_MARGIN + 1 + _ring(model) + GROW))


def _distances(model: MarkerGeometry, angle: float, half: int) -> tuple[NDArray, NDArray]:
    """Signed distances (2, K, K) to the front and back marks of pixels around
    the centre of a K = 2 half + 1 template turned by `angle`."""
    v, u = np.mgrid[-half:half + 1, -half:half + 1].astype(float)
    c, s = np.cos(angle), np.sin(angle)
    x, y = u * c + v * s, -u * s + v * c
    front, back = model.marks
    return _sdf(front, x, y), _sdf(back, x, y)


@functools.lru_cache(maxsize=16)
def _templates(model: MarkerGeometry) -> tuple[NDArray, NDArray, int]:
    """Angles (a,) and kernels (a, 3, K, K) float32: front core, back core,
    surround, for every direction tried; and the half-side."""
    half = _half_size(model)
    f, b = model.marks
    symmetric = f == Mark(-b.offset, b.along, b.across, b.radius)
    angles = np.arange(0.0, (1 if symmetric else 2) * np.pi - 1e-9, ANGLE_STEP)
    kernels = np.zeros((len(angles), 3, 2 * half + 1, 2 * half + 1), np.float32)
    ring = _ring(model)
    for k, a in enumerate(angles):
        df, db = _distances(model, a, half)
        near = np.minimum(df, db)
        kernels[k, 0] = df <= -EDGE_MARGIN
        kernels[k, 1] = db <= -EDGE_MARGIN
        kernels[k, 2] = (near >= 1 + EDGE_MARGIN) & (near <= 1 + EDGE_MARGIN + ring)
    return angles, kernels, half


@functools.lru_cache(maxsize=16)
def _spectra(model: MarkerGeometry, side: int) -> NDArray[np.complex128]:
    """Conjugate spectra (a, 3, side, side // 2 + 1) of the kernels zero-padded to
    a `side` window: the product with a window's spectrum correlates them."""
    _, kernels, _ = _templates(model)
    return np.conj(sfft.rfft2(kernels, s=(side, side), workers=1))


def _lab(win: Frame) -> NDArray[np.float32]:
    """CIELAB (L 0-100, a, b) of BGR pixels."""
    return cv2.cvtColor(win.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)


def find_marks(frame: Frame, click: tuple[float, float], model: MarkerGeometry,
               reach: float | None = None) -> FoundMarks | None:
    """The marks of the robot whose centre is within `reach` px of `click`
    (default: the model's mark spacing, at least 6 px) on `frame`, by the model
    in px (front and back as the template has them: for marks of one shape,
    the caller tells them apart by colour); None when nothing there stands
    out as a robot's marks."""
    angles, kernels, half = _templates(model)
    reach = float(max(6.0, model.mark_spacing) if reach is None else reach)
    h, w = frame.shape[:2]
    r = int(np.ceil(reach))
    cu, cv = int(round(click[0])), int(round(click[1]))
    x0, y0 = cu - r - half, cv - r - half
    side = sfft.next_fast_len(2 * (r + half) + 1, real=True)     # (zero-padded beyond)
    win = np.zeros((side, side, 3), np.uint8)
    valid = np.zeros((side, side), np.float32)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, w), min(y0 + side, h)
    if sx1 <= sx0 or sy1 <= sy0:
        return None
    win[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = frame[sy0:sy1, sx0:sx1]
    valid[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = 1.0
    lab = _lab(win) * valid[..., None]
    channels = [*np.moveaxis(lab, -1, 0), (lab ** 2).sum(axis=2)]
    cut = x0 < 0 or y0 < 0 or x0 + 2 * (r + half) + 1 > w or y0 + 2 * (r + half) + 1 > h
    spectrum = sfft.rfft2(np.stack(channels + [valid] if cut else channels), workers=1)
    spectra, full = _spectra(model, side), kernels.sum(axis=(2, 3))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    allowed = np.hypot(xx - (click[0] - cu), yy - (click[1] - cv)) <= reach
    # every third direction, then those around the best of them
    coarse = np.arange(0, len(angles), 3)
    best = _best(spectrum, spectra[coarse], full[coarse], r, side, allowed)
    fine = (coarse[best[0]] + np.arange(-2, 3)) % len(angles)
    k, j, i, contrast, score, centres = _best(spectrum, spectra[fine], full[fine], r, side, allowed)
    k = fine[k]
    if not np.isfinite(score) or contrast < CONTRAST_MIN or score < SCORE_MIN:
        return None
    # the marks' pixels at that pose: near each mark, nearer its core colour than the others'
    angle = float(angles[k])
    df, db = _distances(model, angle, half)
    cx, cy = i + half, j + half                                     # the centre in the window
    region = lambda dist: np.pad(dist, ((cy - half, side - cy - half - 1),   # noqa: E731
                                        (cx - half, side - cx - half - 1)), constant_values=np.inf)
    df, db = region(df), region(db)
    nearest = np.linalg.norm(lab[..., None, :] - centres, axis=-1).argmin(axis=-1)
    inside = valid > 0
    front = (df <= GROW) & (nearest == 0) & inside
    back = (db <= GROW) & (nearest == 1) & inside
    near = np.minimum(df, db)
    surround = (near >= 1 + EDGE_MARGIN) & (near <= 1 + EDGE_MARGIN + _ring(model)) & inside
    return FoundMarks((float(x0 + cx), float(y0 + cy)), angle, (x0, y0), front, back, surround,
                      contrast, score)


def _best(spectrum: NDArray, spectra: NDArray, full: NDArray, r: int, side: int, allowed: NDArray):
    """The best pose of the templates whose conjugate spectra are `spectra` (a,
    3, ...) (region sizes `full` (a, 3)) on a window of spectrum `spectrum` (4
    or 5 channels: L, a, b, their squares' sum, [pixels inside the frame]):
    its angle index, row and column of the centre (within the central (2r +
    1)^2 positions, where `allowed`), contrast, score, and the regions' mean
    colours (3, 3) Lab."""
    # the sums of every channel over each region at every position: correlations by FFT
    corr = sfft.irfft2(spectra[:, :, None] * spectrum[None, None], s=(side, side), workers=1)
    sums = np.moveaxis(corr[..., :2 * r + 1, :2 * r + 1], 2, -1)  # (a, 3, 2r + 1, 2r + 1, channels)
    if sums.shape[-1] == 5:
        count = sums[..., 4]
        seen = (count >= 0.75 * full[:, :, None, None]).all(axis=1)   # most of each region inside the frame
    else:
        count = np.broadcast_to(full[:, :, None, None], sums.shape[:-1])
        seen = True
    n = np.maximum(count, 1.0)
    mean = sums[..., :3] / n[..., None]
    spread = np.maximum(sums[..., 3] / n - (mean ** 2).sum(axis=-1), 0.0)   # per region, Lab units^2
    d = lambda i, j: np.linalg.norm(mean[:, i] - mean[:, j], axis=-1)        # noqa: E731
    contrast = np.minimum(np.minimum(d(0, 2), d(1, 2)), d(0, 1))
    inner = (count[:, 0] * spread[:, 0] + count[:, 1] * spread[:, 1]) / np.maximum(count[:, 0] + count[:, 1], 1)
    score = np.where(seen & allowed, contrast / np.sqrt(NOISE_LAB ** 2 + inner + SURROUND_WEIGHT * spread[:, 2]),
                     -np.inf)
    k, j, i = np.unravel_index(np.argmax(score), score.shape)
    return k, j, i, float(contrast[k, j, i]), float(score[k, j, i]), mean[k, :, j, i]


def hue_cost(pixels_bgr: NDArray, nominal_rgb) -> float:
    """1 - cos of the angle between the pixels' median chromaticity and a
    nominal colour's, both seen from grey (0: the same hue)."""
    c = np.median(chromaticity(np.asarray(pixels_bgr, float)[:, ::-1]), axis=0) - 1 / 3
    n = chromaticity(np.asarray(nominal_rgb, float)) - 1 / 3
    return float(1.0 - c @ n / max(np.linalg.norm(c) * np.linalg.norm(n), 1e-9))
