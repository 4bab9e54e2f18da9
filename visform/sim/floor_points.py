"""Floor calibration of a scenario's cameras from their rendered frames, as a
lab would make it: a chessboard laid flat at known places over the floor
(a grid of placements across the arena), each placement photographed by every
camera, the board's inner corners found in each frame where the whole board
is in view (:func:`visform.calibrate.camera.find_board`), clicked with
Gaussian noise of `click_px`, and each camera's floor homography fitted to
its corners (:func:`visform.calibrate.camera.fit_homography`, the fit of
``visform calibrate camera --points``). A board seen by two cameras at once
ties their homographies to one floor frame. Nothing here reads a camera's
true matrix: only its frames.

``python -m visform.sim.floor_points SCENARIO OUT`` writes the scenario's
calibration file (the ``[[cameras]]`` list); the built-in ``arena-*``
scenarios' files were written so.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from visform.calibrate.camera import fit_homography, find_board
from visform.calibrate.file import write_table
from visform.camera.board import BoardSpec, corners_world
from visform.camera.render import Renderer
from visform.common.errors import InputError
from visform.sim.scenario import Scenario

BOARD = BoardSpec(cols=9, rows=6, square=0.05)    # 0.4 m x 0.25 m of inner corners
CLICK_PX = 0.3        # px: the clicking noise (one standard deviation per coordinate)
SPACING = 0.5         # m between board placements, across the arena


@dataclass(frozen=True)
class FloorPoints:
    """One camera's calibration points: floor (N, 2) m, image (N, 2) px, and
    how many board placements it saw whole."""

    world: np.ndarray
    image: np.ndarray
    boards: int


def placements(arena, board: BoardSpec = BOARD, spacing: float = SPACING) -> list[BoardSpec]:
    """The board laid on a grid across `arena` [xmin, xmax, ymin, ymax],
    `spacing` m apart, the whole board (margin included) on the floor."""
    x0, x1, y0, y1 = (float(v) for v in arena)
    w, h = (board.cols - 1) * board.square, (board.rows - 1) * board.square
    pad = board.border
    xs = np.arange(x0 + pad, x1 - pad - w + 1e-9, spacing)
    ys = np.arange(y0 + pad, y1 - pad - h + 1e-9, spacing)
    return [replace(board, origin=(float(x), float(y))) for y in ys for x in xs]


def board_corners(frame: np.ndarray, board: BoardSpec) -> np.ndarray | None:
    """The board's inner corners in `frame` (as :func:`find_board`), or None
    when the whole grid is not in view: found first on the half-size frame
    (a quick look), then on the full-size crop around it."""
    import cv2

    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    small = cv2.resize(grey, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    found, rough = cv2.findChessboardCornersSB(small, (board.cols, board.rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    rough = rough.reshape(-1, 2) * 2.0 + 0.5                   # half-size pixel centres -> full size
    lo, hi = rough.min(axis=0), rough.max(axis=0)
    pad = 0.35 * float((hi - lo).max())                         # the outer squares and a margin
    x0, y0 = (int(max(0, np.floor(v - pad))) for v in lo)
    x1, y1 = int(min(grey.shape[1], np.ceil(hi[0] + pad))), int(min(grey.shape[0], np.ceil(hi[1] + pad)))
    try:
        return find_board(frame[y0:y1, x0:x1], board) + np.array([x0, y0], float)
    except InputError:
        return None


def floor_points(s: Scenario, click_px: float = CLICK_PX, seed: int = 0,
                 boards: list[BoardSpec] | None = None) -> list[FloorPoints]:
    """Each camera's clicked board corners over the floor of scenario `s`
    (rendered with its effects; `seed` draws the clicks)."""
    rng = np.random.default_rng([seed, 0x5EA7])
    boards = placements(s.arena) if boards is None else boards
    out = []
    for c, cam in enumerate(s.cameras):
        world, image, seen = [], [], 0
        for k, board in enumerate(boards):
            frame = Renderer(cam, s.markers, [], s.effects_of(c), s.seed + 7919 * c + k, arena=s.arena,
                             board=board).render(np.zeros((0, 3)), 0.0)
            corners = board_corners(frame, board)
            if corners is None:         # not wholly in this view
                continue
            seen += 1
            world.append(corners_world(board))
            image.append(corners + rng.normal(0.0, click_px, corners.shape))
        if seen == 0:
            raise InputError(f"{s.name}: camera {cam.id} sees none of the {len(boards)} board placements")
        out.append(FloorPoints(np.concatenate(world), np.concatenate(image), seen))
    return out


def floor_calibration(s: Scenario, click_px: float = CLICK_PX, seed: int = 0) -> list[dict]:
    """The ``[[cameras]]`` entries of scenario `s`'s calibration file: each
    camera's fitted homography, its residuals and its frames' size."""
    tables = []
    for cam, pts in zip(s.cameras, floor_points(s, click_px, seed)):
        fit = fit_homography(pts.world, pts.image, where=f"{s.name}: camera {cam.id}")
        tables.append({"id": cam.id, "homography": [[float(v) for v in row] for row in fit.H],
                       "reprojection_rms_px": round(fit.rms_px, 4), "reprojection_rms_mm": round(fit.rms_mm, 3),
                       "points": int(fit.inliers.sum()), "image_size": [int(v) for v in cam.size],
                       "source": f"{pts.boards} board placements, corners clicked with {click_px:g} px noise"})
    return tables


def main(argv: list[str]) -> int:
    from visform.sim import scenario

    if len(argv) != 2:
        print("usage: python -m visform.sim.floor_points SCENARIO OUT", file=sys.stderr)
        return 2
    s = scenario.load(argv[0])
    tables = floor_calibration(s)
    write_table(Path(argv[1]), "cameras", tables)
    for t in tables:
        print(f"camera {t['id']}: {t['points']} points, RMS {t['reprojection_rms_px']:.3f} px, "
              f"{t['reprojection_rms_mm']:.2f} mm ({t['source']})")
    print(f"wrote [[cameras]] to {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
