"""A chessboard lying flat on the floor: its geometry, its texture, and its
image through a homography (the synthetic world draws it with these).

Board frame: origin at inner corner (0, 0), local x along the `cols` inner
corners, local y 90 deg counter-clockwise from it (the board lies face up).
Inner corner (i, j) is at local ``(i square, j square)``; OpenCV's order is
row-major, ``j`` slow. Squares are indexed ``(a, b)``, ``a = 0..cols``,
``b = 0..rows``, square (a, b) spanning local ``x in [(a-1) s, a s]``,
``y in [(b-1) s, b s]``; square (a, b) is black when ``a + b`` is even (so the
corner square diagonal from the origin, outside the inner grid, is black).
``cols + rows`` must be odd: then the board has no 180 deg symmetry and its
orientation in an image is unambiguous.

Board-spec TOML (all keys at the top level, or a ``[board]`` table of a scenario):

```toml
cols = 9            # inner corners along the board's x
rows = 6            # inner corners along its y
square = 0.03       # m
origin = [-0.12, -0.075]   # world position of inner corner (0, 0), m
angle_deg = 0.0     # direction of the board's x axis, CCW from world +x
margin = 0.03       # white border around the squares, m (default: one square)
```
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.common.types import Matrix3, Points


@dataclass(frozen=True)
class BoardSpec:
    cols: int
    rows: int
    square: float
    origin: tuple[float, float] = (0.0, 0.0)
    angle_deg: float = 0.0
    margin: float | None = None   # m; default one square

    @classmethod
    def from_table(cls, t: Table) -> "BoardSpec":
        spec = cls(
            cols=t.int("cols", low=2, high=200),
            rows=t.int("rows", low=2, high=200),
            square=t.float("square", positive=True),
            origin=tuple(float(v) for v in t.vector("origin", 2, [0.0, 0.0])),
            angle_deg=t.float("angle_deg", 0.0, low=-360.0, high=360.0),
            margin=t.float("margin", None, positive=True),
        )
        t.done()
        if (spec.cols + spec.rows) % 2 == 0:
            raise InputError(f"{t.where} cols, rows: {spec.cols} x {spec.rows} inner corners: "
                             "cols + rows must be odd (else the board's orientation is ambiguous)")
        return spec

    @property
    def border(self) -> float:
        return self.square if self.margin is None else self.margin

    def local_to_world(self) -> Matrix3:
        """Board-frame metres to world metres (homogeneous 3x3)."""
        c, s = np.cos(np.radians(self.angle_deg)), np.sin(np.radians(self.angle_deg))
        return np.array([[c, -s, self.origin[0]], [s, c, self.origin[1]], [0.0, 0.0, 1.0]])


def _apply(M: Matrix3, p: Points) -> Points:
    q = np.asarray(p, dtype=float) @ M[:, :2].T + M[:, 2]
    return q[:, :2] / q[:, 2:]


def corners_world(spec: BoardSpec) -> Points:
    """World positions (cols * rows, 2) of the inner corners, OpenCV's order."""
    j, i = np.mgrid[0:spec.rows, 0:spec.cols]
    local = np.column_stack([i.ravel(), j.ravel()]) * spec.square
    return _apply(spec.local_to_world(), local)


def square_centres_world(spec: BoardSpec) -> tuple[Points, NDArray[np.bool_]]:
    """World centres ((cols+1) * (rows+1), 2) of all squares and whether each is black."""
    b, a = np.mgrid[0:spec.rows + 1, 0:spec.cols + 1]
    local = (np.column_stack([a.ravel(), b.ravel()]) - 0.5) * spec.square
    return _apply(spec.local_to_world(), local), (a.ravel() + b.ravel()) % 2 == 0


def texture(spec: BoardSpec, px_per_square: int = 32) -> tuple[NDArray[np.uint8], Matrix3]:
    """The board as a grey image (white margin included) and the 3x3 map from
    its pixel coordinates (centres at integers) to world metres."""
    ppm = px_per_square / spec.square
    lo = np.array([-spec.square - spec.border, -spec.square - spec.border])      # local min corner
    size = np.array([spec.cols + 1, spec.rows + 1]) * spec.square + 2 * spec.border
    w, h = np.ceil(size * ppm).astype(int)
    x = lo[0] + (np.arange(w) + 0.5) / ppm
    y = lo[1] + (np.arange(h) + 0.5) / ppm
    a = np.floor(x / spec.square).astype(int) + 1
    b = np.floor(y / spec.square).astype(int) + 1
    inside = (a[None, :] >= 0) & (a[None, :] <= spec.cols) & (b[:, None] >= 0) & (b[:, None] <= spec.rows)
    black = inside & ((a[None, :] + b[:, None]) % 2 == 0)
    img = np.where(black, 20, 235).astype(np.uint8)
    tex_to_local = np.array([[1 / ppm, 0.0, lo[0] + 0.5 / ppm], [0.0, 1 / ppm, lo[1] + 0.5 / ppm], [0, 0, 1]])
    return img, spec.local_to_world() @ tex_to_local


def board_layer(spec: BoardSpec, H: Matrix3, size: tuple[int, int],
                supersample: int = 3) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The board seen through the homography `H` (world metres to pixels) in a
    frame of `size` (width, height): its grey level (height, width) and its
    coverage alpha (height, width, 1), anti-aliased by rendering `supersample`
    times larger and area-averaging. Composite as ``bg (1 - alpha) + grey alpha``."""
    import cv2      # here: scenarios read BoardSpec, and most never draw a board

    width, height = size
    tex, tex_to_world = texture(spec, px_per_square=max(16, int(2 * supersample * _px_per_square(spec, H))))
    k = supersample
    up = np.array([[k, 0.0, (k - 1) / 2.0], [0.0, k, (k - 1) / 2.0], [0.0, 0.0, 1.0]])  # pixel centres
    M = up @ H @ tex_to_world
    big = (width * k, height * k)
    board = cv2.warpPerspective(tex, M, big, flags=cv2.INTER_LINEAR, borderValue=0)
    mask = cv2.warpPerspective(np.full(tex.shape, 255, np.uint8), M, big, flags=cv2.INTER_LINEAR, borderValue=0)
    board = cv2.resize(board, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    alpha = cv2.resize(mask, size, interpolation=cv2.INTER_AREA).astype(np.float32)[..., None] / 255.0
    return board, alpha


def render_board(spec: BoardSpec, H: Matrix3, size: tuple[int, int],
                 background: NDArray[np.uint8] | tuple[int, int, int] = (145, 150, 150),
                 supersample: int = 3) -> NDArray[np.uint8]:
    """A BGR frame (height, width, 3) of the board seen through the homography
    `H` (world metres to pixels) over `background` (a frame or a BGR colour);
    see :func:`board_layer`."""
    width, height = size
    board, alpha = board_layer(spec, H, size, supersample)
    if isinstance(background, np.ndarray):
        bg = background.astype(np.float32)
    else:
        bg = np.empty((height, width, 3), np.float32)
        bg[:] = background
    out = bg * (1.0 - alpha) + board[..., None] * alpha
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_board_view(spec: BoardSpec, K: Matrix3, rvec, tvec, size: tuple[int, int], lens=None,
                      background: tuple[int, int, int] = (145, 150, 150)) -> NDArray[np.uint8]:
    """A BGR frame of the board held anywhere in front of a camera with
    intrinsics K: the board frame (``spec``'s local metres, its world pose
    ignored) to the camera by the rotation vector `rvec` and translation
    `tvec` (m). With `lens` (visform.camera.lens.Lens), the board is drawn on
    the ideal canvas and warped into the raw (distorted) frame."""
    import cv2

    from visform.camera.lens import ideal_canvas, warp_to_raw

    R = cv2.Rodrigues(np.asarray(rvec, float))[0]
    H = K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float)])     # local m -> ideal px
    local = BoardSpec(spec.cols, spec.rows, spec.square, margin=spec.margin)
    if lens is None:
        return render_board(local, H / H[2, 2], size, background)
    origin, canvas = ideal_canvas(lens, size)
    shift = np.array([[1.0, 0.0, -origin[0]], [0.0, 1.0, -origin[1]], [0.0, 0.0, 1.0]])
    M = shift @ H
    return warp_to_raw(render_board(local, M / M[2, 2], canvas, background), lens, size, origin)


def _px_per_square(spec: BoardSpec, H: Matrix3) -> float:
    """Largest image size of one square (px), to choose the texture's resolution."""
    c = corners_world(spec)
    uv = _apply(H, c)
    d = np.linalg.norm(np.diff(uv.reshape(spec.rows, spec.cols, 2), axis=1), axis=2)
    return float(d.max()) if d.size else 32.0
