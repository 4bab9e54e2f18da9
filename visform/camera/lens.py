"""Lens distortion: OpenCV's camera models as pure functions over point arrays,
the maps that warp whole images, and a thin `Lens` object on top.

Models: ``standard`` (OpenCV's pinhole model with k1, k2, p1, p2, k3) and
``fisheye`` (cv2.fisheye, k1..k4, for lenses beyond about 120 degrees).

**Ideal (undistorted) pixel coordinates.** A raw (distorted) pixel p is
K-normalised, undistorted, and re-projected through the same K:
``p_ideal = K undistort(K^-1 p)``. They are the pixels a pinhole camera with
the same intrinsics would see: the image plane in which the floor homography
(world metres -> ideal pixels), the seed's image-plane model (J_v, J_phi) and
the image-plane controller live. Without distortion ideal = raw pixels.

Points are (N, 2) arrays; poses are (n, 3) ``[u, v, heading]`` (image heading
in (-pi, pi], spec conventions). Headings map through the local Jacobian of
the distortion, so a direction stays tangent to the image of the same line.

OpenCV is imported by the functions that call it: a camera without a lens
model (every scenario's spec reads this module) never loads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.types import Matrix3, Points, Poses


MODELS = {"standard": 5, "fisheye": 4}      # model -> number of coefficients
# Iterate the undistortion to convergence (OpenCV's default is 5 fixed steps,
# 0.13 px off at the corners of a k1 = -0.3 lens); eps is in pixels (standard)
# or radians of the incidence angle (fisheye). 3: cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS.
_CRITERIA = (3, 100, 1e-10)
_STEP = 0.5          # px: half the baseline of the finite differences for headings
_SIDES = np.array([0.0, -1.0, 1.0])[:, None, None]     # a pose's centre, and -+ _STEP along its heading
_ZERO3 = np.zeros(3)


def intrinsics(focal_px: float, principal: tuple[float, float]) -> Matrix3:
    """K for square pixels and no skew."""
    return np.array([[focal_px, 0.0, principal[0]], [0.0, focal_px, principal[1]], [0.0, 0.0, 1.0]])


def _normalised(K: Matrix3, px: Points) -> Points:
    return (np.asarray(px, float) - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def distort_points(K: Matrix3, D: NDArray, model: str, ideal: Points) -> Points:
    """Ideal pixels (N, 2) to raw (distorted) pixels (N, 2)."""
    import cv2

    x = _normalised(K, ideal)
    if len(x) == 0:
        return np.zeros((0, 2))
    if model == "fisheye":
        return cv2.fisheye.distortPoints(x.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    xyz = np.concatenate([x, np.ones((len(x), 1))], axis=1).reshape(-1, 1, 3)
    return cv2.projectPoints(xyz, _ZERO3, _ZERO3, K, D)[0].reshape(-1, 2)


def undistort_points(K: Matrix3, D: NDArray, model: str, raw: Points) -> Points:
    """Raw pixels (N, 2) to ideal pixels (N, 2), iterated to convergence
    (round trip within 1e-9 px). NaN rows stay NaN."""
    raw = np.asarray(raw, float)
    ok = np.isfinite(raw).all(axis=-1)
    if ok.all():                        # the usual call: the detected robots only
        return _undistort(K, D, model, raw)
    out = np.full(raw.shape, np.nan)
    if ok.any():
        out[ok] = _undistort(K, D, model, raw[ok])
    return out


def _undistort(K: Matrix3, D: NDArray, model: str, raw: Points) -> Points:
    """`undistort_points` of finite points."""
    import cv2

    undistort = cv2.fisheye.undistortPoints if model == "fisheye" else cv2.undistortPoints
    return undistort(raw.reshape(-1, 1, 2), K, D, P=K, criteria=_CRITERIA).reshape(-1, 2)


def _map_poses(fn, poses: Poses) -> Poses:
    """Apply a point map to poses: the centre, and the heading from the images
    of centre -+ _STEP px along it (central differences: the heading's error
    is of the order of _STEP^2 times the map's third derivative)."""
    poses = np.asarray(poses, float)
    n = len(poses)
    step = _STEP * np.exp(1j * poses[:, 2]).view(np.float64).reshape(n, 2)    # _STEP (cos, sin)
    q = fn((poses[:, :2] + _SIDES * step).reshape(-1, 2))       # centres, centres - step, + step
    out = np.empty((n, 3))
    out[:, :2] = q[:n]
    ahead = q[2 * n:] - q[n:2 * n]
    heading = np.arctan2(ahead[:, 1], ahead[:, 0], out=out[:, 2])
    heading[heading == -np.pi] = np.pi        # atan2's [-pi, pi] to the spec's (-pi, pi]
    return out


def distort_poses(K: Matrix3, D: NDArray, model: str, ideal: Poses) -> Poses:
    """Ideal image poses (n, 3) to raw image poses (n, 3)."""
    return _map_poses(lambda p: distort_points(K, D, model, p), ideal)


def undistort_poses(K: Matrix3, D: NDArray, model: str, raw: Poses) -> Poses:
    """Raw image poses (n, 3) (measured) to ideal image poses (n, 3)."""
    return _map_poses(lambda p: undistort_points(K, D, model, p), raw)


def jacobian_det(K: Matrix3, D: NDArray, model: str, ideal: Points) -> NDArray[np.float64]:
    """det d(raw)/d(ideal) (N,): the local area scale of the distortion."""
    ideal = np.asarray(ideal, float)
    e = np.array([[_STEP, 0.0], [0.0, _STEP]])
    q = distort_points(K, D, model, np.concatenate([ideal - e[0], ideal + e[0], ideal - e[1], ideal + e[1]]))
    n = len(ideal)
    du, dv = (q[n:2 * n] - q[:n]) / (2 * _STEP), (q[3 * n:] - q[2 * n:3 * n]) / (2 * _STEP)
    return du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]


def raw_to_ideal_map(K: Matrix3, D: NDArray, model: str, size: tuple[int, int],
                     origin: tuple[int, int] = (0, 0)) -> NDArray[np.float32]:
    """For every raw pixel of a `size` (width, height) frame, its ideal
    position minus `origin`: a (height, width, 2) float32 map for cv2.remap
    that draws a distorted frame from an ideal-image canvas whose top-left
    pixel is `origin` (the renderer's last stage)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    q = undistort_points(K, D, model, np.column_stack([u.ravel(), v.ravel()]))
    return (q - np.asarray(origin, float)).reshape(h, w, 2).astype(np.float32)


def ideal_to_raw_map(K: Matrix3, D: NDArray, model: str, size: tuple[int, int],
                     origin: tuple[int, int] = (0, 0)) -> NDArray[np.float32]:
    """For every pixel of an ideal-image canvas of `size` (width, height)
    whose top-left pixel is `origin`, its raw position: (height, width, 2)
    float32, cv2.initUndistortRectifyMap's map (remapping a raw frame with it
    undistorts the frame)."""
    import cv2

    P = K.copy()
    P[:2, 2] -= origin
    init = cv2.fisheye.initUndistortRectifyMap if model == "fisheye" else cv2.initUndistortRectifyMap
    mx, my = init(K, D, np.eye(3), P, size, cv2.CV_32FC1)
    return np.dstack([mx, my])


CANVAS_MARGIN = 4     # px of ideal canvas beyond what the raw frame samples
CANVAS_LIMIT = 2      # the canvas reaches at most this many frame sizes beyond each side


def ideal_canvas(lens: "Lens", size: tuple[int, int], margin: int = 0) -> tuple[tuple[int, int], tuple[int, int]]:
    """Top-left ideal pixel (origin) and size (width, height) of the ideal
    image that holds every point the raw frame's pixels see, plus `margin`
    and CANVAS_MARGIN px (at most CANVAS_LIMIT frame sizes beyond each side:
    a fisheye's ideal image may be unbounded)."""
    w, h = size
    edge = np.concatenate([np.column_stack([np.arange(w), np.zeros(w)]),
                           np.column_stack([np.arange(w), np.full(w, h - 1)]),
                           np.column_stack([np.zeros(h), np.arange(h)]),
                           np.column_stack([np.full(h, w - 1), np.arange(h)])]).astype(float)
    q = lens.undistort(edge)
    k = CANVAS_MARGIN + margin
    lo = np.maximum(np.floor(q.min(axis=0)) - k, [-CANVAS_LIMIT * w, -CANVAS_LIMIT * h]).astype(int)
    hi = np.minimum(np.ceil(q.max(axis=0)) + k + 1, [(CANVAS_LIMIT + 1) * w, (CANVAS_LIMIT + 1) * h]).astype(int)
    return (int(lo[0]), int(lo[1])), (int(hi[0] - lo[0]), int(hi[1] - lo[1]))


def warp_to_raw(canvas: NDArray, lens: "Lens", size: tuple[int, int], origin: tuple[int, int]) -> NDArray:
    """A raw frame of `size` from an ideal-image `canvas` whose top-left pixel
    is `origin` (one full-frame remap; the renderer keeps its maps instead)."""
    import cv2

    m = raw_to_ideal_map(lens.K, lens.D, lens.model, size, origin)
    return cv2.remap(canvas, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def check_lens(K: Matrix3, D: NDArray, model: str, size: tuple[int, int], where: str) -> None:
    """InputError unless the model is a one-to-one map over the frame `size`:
    every frame point undistorts and distorts back within 0.01 px and the
    distortion keeps orientation (positive Jacobian) there. Catches NaN and
    absurd coefficients (a lens model that folds inside the frame)."""
    D = np.asarray(D, float)
    if not np.all(np.isfinite(D)) or not np.all(np.isfinite(K)):
        raise InputError(f"{where}: distortion coefficients must be finite")
    if np.any(np.abs(D) > 100.0):
        raise InputError(f"{where}: distortion coefficients {D.tolist()}: absurd (|k| > 100)")
    w, h = size
    u, v = np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 33))
    raw = np.column_stack([u.ravel(), v.ravel()])
    with np.errstate(all="ignore"):
        ideal = undistort_points(K, D, model, raw)
        back = distort_points(K, D, model, ideal) if np.all(np.isfinite(ideal)) else None
        ok = back is not None and np.all(np.abs(back - raw) < 0.01) \
            and np.all(jacobian_det(K, D, model, ideal) > 0)
    if not ok:
        raise InputError(f"{where}: distortion coefficients {D.tolist()} ({model}) do not map the "
                         f"{w}x{h} frame one-to-one (the lens model folds inside the frame)")


@dataclass(frozen=True)
class Lens:
    """Intrinsics K (3, 3), distortion coefficients and model (see MODELS)."""

    K: Matrix3
    coefficients: tuple[float, ...]
    model: str = "standard"

    @property
    def D(self) -> NDArray[np.float64]:
        return np.asarray(self.coefficients, float)

    def distort(self, ideal: Points) -> Points:
        return distort_points(self.K, self.D, self.model, ideal)

    def undistort(self, raw: Points) -> Points:
        return undistort_points(self.K, self.D, self.model, raw)

    def distort_poses(self, ideal: Poses) -> Poses:
        return distort_poses(self.K, self.D, self.model, ideal)

    def undistort_poses(self, raw: Poses) -> Poses:
        return undistort_poses(self.K, self.D, self.model, raw)

    def check(self, size: tuple[int, int], where: str) -> None:
        check_lens(self.K, self.D, self.model, size, where)


def lens_from_values(K: Matrix3, coefficients, model: str, size: tuple[int, int], where: str) -> Lens:
    """A validated Lens (InputError naming `where` otherwise)."""
    if model not in MODELS:
        raise InputError(f"{where}.lens_model: {model!r}: expected one of {', '.join(MODELS)}")
    coefficients = tuple(float(c) for c in coefficients)
    if len(coefficients) != MODELS[model]:
        raise InputError(f"{where}.distortion: the {model} model takes {MODELS[model]} coefficients "
                         f"({'k1, k2, p1, p2, k3' if model == 'standard' else 'k1, k2, k3, k4'}), "
                         f"got {len(coefficients)}")
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or np.any(K[2] != [0.0, 0.0, 1.0]):
        raise InputError(f"{where}.camera_matrix: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                         "with positive focal lengths")
    lens = Lens(K, coefficients, model)
    lens.check(size, f"{where}.distortion")
    return lens
