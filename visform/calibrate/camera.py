"""`visform calibrate camera`: the world-to-image homography of the floor from
point correspondences (CSV ``x,y,u,v``, metres and pixels) or from an image of
a chessboard lying on the floor at a known place (see board.py).

The fit is OpenCV's ``findHomography`` with RANSAC (its inliers refined by
Levenberg-Marquardt). Each point's residual is reported in pixels (measured
minus projected) and on the floor in millimetres (unprojected measurement minus
the known position); the RMS over the inliers goes into ``[camera]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.calibrate.file import write_table
from visform.camera.board import BoardSpec, corners_world, square_centres_world
from visform.common.errors import InputError
from visform.common.tables import Table, load_csv_rows, load_toml

Points = NDArray[np.float64]   # (N, 2)
Matrix3 = NDArray[np.float64]  # (3, 3)


def _apply(H: Matrix3, p: Points) -> Points:
    q = np.asarray(p, dtype=float) @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:]


@dataclass(frozen=True)
class HomographyFit:
    H: Matrix3                     # world metres -> image pixels, H[2, 2] = 1
    inliers: NDArray[np.bool_]     # (N,)
    residual_px: Points            # (N, 2) measured uv - projected xy
    residual_mm: Points            # (N, 2) unprojected uv - xy, on the floor
    rms_px: float                  # over the inliers (root mean square of the 2-D residual length)
    rms_mm: float


def read_points_csv(path: str | Path) -> tuple[Points, Points]:
    """World points (N, 2) m and image points (N, 2) px from a CSV with header x,y,u,v."""
    path = Path(path)
    rows = load_csv_rows(path)
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path}: empty file, expected a header x,y,u,v")
    header = [c.strip() for c in rows[0]]
    if header != ["x", "y", "u", "v"]:
        raise InputError(f"{path}: header must be x,y,u,v, got {','.join(header)}")
    values = []
    for line, r in enumerate(rows[1:], start=2):
        if len(r) != 4:
            raise InputError(f"{path}: line {line}: expected 4 values, got {len(r)}")
        try:
            v = [float(c) for c in r]
        except ValueError:
            raise InputError(f"{path}: line {line}: not a number in {','.join(r)}") from None
        if not np.all(np.isfinite(v)):
            raise InputError(f"{path}: line {line}: values must be finite")
        values.append(v)
    a = np.array(values, dtype=float).reshape(-1, 4)
    return a[:, :2], a[:, 2:]


def _collinear(p: Points) -> bool:
    c = p - p.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[0] == 0 or s[1] <= 1e-3 * s[0])


def check_correspondences(world: Points, image: Points, where: str) -> None:
    """InputError unless there are at least 4 points and no line holds all but one
    of them (on the floor or in the image): the homography is then determined."""
    n = len(world)
    if n < 4:
        raise InputError(f"{where}: {n} points: a homography needs at least 4")
    for name, p in (("world (x, y)", world), ("image (u, v)", image)):
        if _collinear(p):
            raise InputError(f"{where}: the {name} points are collinear: the homography is undetermined")
        for i in range(n):
            if _collinear(np.delete(p, i, axis=0)):
                raise InputError(f"{where}: all {name} points but point {i + 1} are collinear: "
                                 "the homography is undetermined")


def fit_homography(world: Points, image: Points, ransac_px: float = 3.0,
                   where: str = "points") -> HomographyFit:
    """RANSAC homography world -> image with per-point residuals."""
    world, image = np.asarray(world, float), np.asarray(image, float)
    check_correspondences(world, image, where)
    H, mask = cv2.findHomography(world.reshape(-1, 1, 2), image.reshape(-1, 1, 2), cv2.RANSAC, ransac_px)
    if H is None or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise InputError(f"{where}: no homography fits these points (degenerate configuration)")
    H = H / H[2, 2]
    inliers = mask.ravel().astype(bool)
    if inliers.sum() < 4:
        raise InputError(f"{where}: only {inliers.sum()} points agree within {ransac_px:g} px")
    r_px = image - _apply(H, world)
    r_mm = (_apply(np.linalg.inv(H), image) - world) * 1000.0
    rms = lambda r: float(np.sqrt(np.mean(np.sum(r[inliers] ** 2, axis=1))))  # noqa: E731
    return HomographyFit(H, inliers, r_px, r_mm, rms(r_px), rms(r_mm))


def find_board(image: NDArray[np.uint8], spec: BoardSpec, where: str = "board") -> Points:
    """The board's inner corners in the image (cols * rows, 2), ordered as
    :func:`corners_world`. OpenCV may return the grid from any corner; of the
    four orderings, the camera looks down on the floor (so the map mirrors:
    world y up, image v down) and the board's black squares must come out dark."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, corners = cv2.findChessboardCornersSB(grey, (spec.cols, spec.rows), flags=flags)
    if not found:
        raise InputError(f"{where}: no {spec.cols} x {spec.rows} chessboard found in the image")
    grid = corners.reshape(spec.rows, spec.cols, 2).astype(float)
    world = corners_world(spec)
    centres, black = square_centres_world(spec)
    best, best_score = None, 0.0
    for cand in (grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]):
        pts = cand.reshape(-1, 2)
        H, _ = cv2.findHomography(world, pts, 0)
        if H is None:
            continue
        mid = world.mean(axis=0, keepdims=True)
        e = 1e-4
        d = [_apply(H, mid + [[e, 0.0]]) - _apply(H, mid), _apply(H, mid + [[0.0, e]]) - _apply(H, mid)]
        if d[0][0, 0] * d[1][0, 1] - d[0][0, 1] * d[1][0, 0] >= 0:   # not mirrored: not seen from above
            continue
        uv = np.rint(_apply(H, centres)).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < grey.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < grey.shape[0])
        g = grey[uv[ok, 1], uv[ok, 0]].astype(float)
        if not (black[ok].any() and (~black[ok]).any()):
            continue
        score = g[~black[ok]].mean() - g[black[ok]].mean()
        if score > best_score:
            best, best_score = pts, score
    if best is None:
        raise InputError(f"{where}: chessboard found but its orientation is ambiguous "
                         "(black squares not darker than white ones in any ordering)")
    return best


def _table(world: Points, image: Points, fit: HomographyFit) -> str:
    lines = ["  #        x        y         u         v    du_px    dv_px   |d|_px   |d|_mm  inlier"]
    for i, (w, p, rp, rm, ok) in enumerate(zip(world, image, fit.residual_px, fit.residual_mm, fit.inliers)):
        lines.append(f"{i + 1:3d} {w[0]:8.4f} {w[1]:8.4f} {p[0]:9.2f} {p[1]:9.2f} {rp[0]:8.3f} {rp[1]:8.3f} "
                     f"{np.hypot(*rp):8.3f} {np.hypot(*rm):8.2f}  {'yes' if ok else 'NO'}")
    return "\n".join(lines)


def calibrate_camera_command(args) -> int:
    """`visform calibrate camera (--points CSV | --board IMAGE --board-spec TOML) --out FILE`."""
    if args.points:
        world, image = read_points_csv(args.points)
        where, source = str(args.points), str(args.points)
    else:
        if not args.board_spec:
            raise InputError("--board: needs --board-spec TOML (inner corners, square size, pose)")
        spec = BoardSpec.from_table(Table(load_toml(args.board_spec), f"{args.board_spec}:"))
        frame = cv2.imread(str(args.board), cv2.IMREAD_COLOR)
        if frame is None:
            raise InputError(f"{args.board}: cannot read an image from this file")
        image = find_board(frame, spec, str(args.board))
        world = corners_world(spec)
        where, source = str(args.board), str(args.board)
    fit = fit_homography(world, image, where=where)
    print(_table(world, image, fit))
    print(f"{int(fit.inliers.sum())} of {len(world)} points inliers; reprojection RMS "
          f"{fit.rms_px:.3f} px, {fit.rms_mm:.2f} mm on the floor")
    write_table(args.out, "camera", {
        "homography": [[float(v) for v in row] for row in fit.H],
        "reprojection_rms_px": round(fit.rms_px, 4),
        "reprojection_rms_mm": round(fit.rms_mm, 3),
        "points": int(fit.inliers.sum()),
        "source": source,
    })
    print(f"wrote [camera] to {args.out}")
    return 0
