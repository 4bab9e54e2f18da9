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
from visform.camera.lens import Lens, lens_from_values
from visform.common.errors import InputError
from visform.common.tables import Table, load_csv_rows, load_toml
from visform.common.types import Matrix3, Points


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


def floor_homography(world: Points, ideal: Points, K: Matrix3, where: str = "board") -> HomographyFit:
    """The floor homography K [r1 r2 t] from the camera's pose on the board's
    corners (cv2.solvePnP on ideal pixels, iterative): with K known, six
    numbers instead of eight, so a board in the middle of the view still
    gives the edges of a wide view right (a free homography extrapolates
    its perspective terms' noise there)."""
    world, ideal = np.asarray(world, float), np.asarray(ideal, float)
    check_correspondences(world, ideal, where)
    obj = np.column_stack([world, np.zeros(len(world))])
    ok, rvec, tvec = cv2.solvePnP(obj, ideal, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InputError(f"{where}: no camera pose fits the board's corners")
    R = cv2.Rodrigues(rvec)[0]
    H = K @ np.column_stack([R[:, 0], R[:, 1], tvec.ravel()])
    H = H / H[2, 2]
    inliers = np.ones(len(world), bool)
    r_px = ideal - _apply(H, world)
    r_mm = (_apply(np.linalg.inv(H), ideal) - world) * 1000.0
    rms = lambda r: float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))  # noqa: E731
    return HomographyFit(H, inliers, r_px, r_mm, rms(r_px), rms(r_mm))


def find_board(image: NDArray[np.uint8], spec: BoardSpec, where: str = "board") -> Points:
    """The board's inner corners in the image (cols * rows, 2), ordered as
    :func:`corners_world`. OpenCV may return the grid from any corner; of the
    four orderings, the camera sees the board's face (so the map mirrors:
    board y up, image v down: on the floor or held anywhere) and the board's
    black squares must come out dark."""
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


@dataclass(frozen=True)
class LensFit:
    lens: Lens
    view_rms_px: tuple[float, ...]     # reprojection RMS per view (px)
    rms_px: float                      # over all views
    fixed: tuple[str, ...]             # what the fit held fixed
    note: str                          # why, in one line ("" when nothing was fixed)


MIN_VIEWS_FULL = 3     # views that determine the principal point and tangential terms


def calibrate_lens(views: list[Points], spec: BoardSpec, size: tuple[int, int], model: str = "standard",
                   where: str = "board") -> LensFit:
    """Intrinsics and distortion from the board's inner corners (raw px, one
    array per view, ordered as :func:`corners_world` of the board's own frame)
    with cv2.calibrateCamera (or cv2.fisheye.calibrate). One view of a plane
    cannot determine the principal point, the aspect ratio, the tangential
    terms or k3 alongside the focal length: they are fixed (image centre,
    square pixels, zero) and the fit says so. k3 stays 0 (over a board its
    effect trades off against k1 and k2)."""
    local = BoardSpec(spec.cols, spec.rows, spec.square)
    obj = np.column_stack([corners_world(local), np.zeros(spec.cols * spec.rows)]).astype(np.float32)
    img = [v.reshape(-1, 1, 2).astype(np.float32) for v in views]
    w, h = size
    K0 = np.array([[max(w, h), 0.0, (w - 1) / 2], [0.0, max(w, h), (h - 1) / 2], [0.0, 0.0, 1.0]])
    n = len(views)
    if model == "fisheye":
        if n < MIN_VIEWS_FULL:
            raise InputError(f"{where}: {n} view(s): the fisheye model needs at least "
                             f"{MIN_VIEWS_FULL} views of the board")
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        try:
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate([o.reshape(-1, 1, 3) for o in [obj] * n], img,
                                                          size, K0.copy(), np.zeros(4), flags=flags,
                                                          criteria=crit)
        except cv2.error as exc:
            raise InputError(f"{where}: the fisheye fit failed ({str(exc).strip().splitlines()[-1]})") from None
        coefficients, fixed, note = D.ravel(), (), ""
        project = lambda k: cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvecs[k], tvecs[k], K, D)[0]  # noqa: E731
    else:
        flags = cv2.CALIB_FIX_K3
        fixed: tuple[str, ...] = ("k3 = 0",)
        note = "k3 held at 0 (over a board it trades off against k1, k2)"
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        fit = lambda fl: cv2.calibrateCameraExtended([obj] * n, img, size, K0.copy(), np.zeros(5),  # noqa: E731
                                                     flags=fl, criteria=crit)
        if n < MIN_VIEWS_FULL:
            flags |= (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
                      | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST)
            fixed += ("principal point = image centre", "fx = fy", "p1 = p2 = 0")
            # what the view still leaves undetermined (the standard deviation of
            # its effect at the frame's corners over 0.5 px) is held too: the
            # focal length of a board seen square-on, k2 (then k1) of a small board
            r = float(np.hypot(w, h)) / 2 / K0[0, 0]
            for flag, name, k, effect in ((cv2.CALIB_FIX_FOCAL_LENGTH, f"f = {K0[0, 0]:g} px", 0, None),
                                          (cv2.CALIB_FIX_K2, "k2 = 0", 5, 5),
                                          (cv2.CALIB_FIX_K1, "k1 = 0", 4, 3)):
                std = fit(flags)[5].ravel()
                spread = max(std[0], std[1]) * r if effect is None else std[k] * K0[0, 0] * r ** effect
                if not np.isfinite(spread) or spread > 0.5:
                    flags |= flag
                    fixed += (name,)
            note = (f"{n} view(s) of a plane cannot determine {', '.join(fixed[1:])}: held so (give "
                    f"{MIN_VIEWS_FULL} or more tilted views to fit them); k3 held at 0")
        _, K, D, rvecs, tvecs = fit(flags)[:5]
        coefficients = D.ravel()[:5]
        project = lambda k: cv2.projectPoints(obj, rvecs[k], tvecs[k], K, D)[0]  # noqa: E731
    per_view = []
    for k in range(n):
        r = project(k).reshape(-1, 2) - views[k]
        per_view.append(float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))))
    lens = lens_from_values(K, coefficients, model, size, f"{where}: fitted lens")
    total = float(np.sqrt(np.mean(np.square(per_view))))
    return LensFit(lens, tuple(per_view), total, fixed, note)


def board_views(source: str, limit: int = 40) -> list[tuple[str, NDArray[np.uint8]]]:
    """(name, BGR frame) of an image file, an image folder or a video (at most
    `limit` frames, evenly spaced)."""
    from visform.io.sources import IMAGE_SUFFIXES, open_source

    p = Path(source)
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        frame = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if frame is None:
            raise InputError(f"{p}: cannot read an image from this file")
        return [(p.name, frame)]
    frames = [(f"{p.name}[{k}]" if not p.is_dir() else f"{k}", f) for k, _, f in open_source(source)]
    if len(frames) > limit:
        frames = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, limit)]
    return frames


def _read_lens_file(path: str):
    from visform.calibrate.file import read_calibration

    cal = read_calibration(path)
    if cal.camera is None or cal.camera.lens is None:
        raise InputError(f"{path}: camera.distortion: missing (no lens model in this file)")
    return cal.camera.lens, cal.camera.image_size


def _lens_keys(lens: Lens, size: tuple[int, int]) -> dict:
    return {"camera_matrix": [[float(v) for v in row] for row in lens.K],
            "distortion": [float(v) for v in lens.coefficients], "lens_model": lens.model,
            "image_size": [int(size[0]), int(size[1])]}


def calibrate_camera_command(args) -> int:
    """`visform calibrate camera (--points CSV [--distortion FILE] | --board SOURCE
    --board-spec TOML [--floor IMAGE] | --lines CSV [--points CSV]) --out FILE`."""
    if not (args.points or args.board or args.lines):
        raise InputError("calibrate camera: give --points CSV, --board SOURCE or --lines CSV")
    lens, size, table = None, None, {}
    if args.lines:
        from visform.calibrate.plumbline import plumbline_command_part

        lens, size, table = plumbline_command_part(args)
        if args.distortion:
            raise InputError("--lines: estimates the distortion itself; drop --distortion")
    if args.points:
        if args.distortion:
            lens, size = _read_lens_file(args.distortion)
        world, image = read_points_csv(args.points)
        where, source = str(args.points), str(args.points)
        if lens is not None:
            off = (image < -0.5) | (image > np.array(size) - 0.5)
            if off.any():
                i = int(np.flatnonzero(off.any(axis=1))[0])
                raise InputError(f"{args.points}: line {i + 2}: ({image[i, 0]:g}, {image[i, 1]:g}) lies outside "
                                 f"the {size[0]}x{size[1]} frames the lens model was calibrated on")
            image = lens.undistort(image)
    elif args.board:
        if not args.board_spec:
            raise InputError("--board: needs --board-spec TOML (inner corners, square size, pose)")
        spec = BoardSpec.from_table(Table(load_toml(args.board_spec), f"{args.board_spec}:"))
        views = board_views(args.board)
        corners, names = [], []
        for name, frame in views:
            try:
                corners.append(find_board(frame, spec, name))
                names.append(name)
            except InputError as exc:
                print(f"skipped {exc}")
        if not corners:
            raise InputError(f"{args.board}: no {spec.cols} x {spec.rows} chessboard found in any of "
                             f"the {len(views)} view(s)")
        floor_corners = None
        if args.floor:                  # only for the homography: its small squares locate less well
            floor = cv2.imread(str(args.floor), cv2.IMREAD_COLOR)
            if floor is None:
                raise InputError(f"{args.floor}: cannot read an image from this file")
            floor_corners = find_board(floor, spec, str(args.floor))
        size = (views[0][1].shape[1], views[0][1].shape[0])
        fit = calibrate_lens(corners, spec, size, args.lens_model, str(args.board))
        lens = fit.lens
        for name, rms in zip(names, fit.view_rms_px):
            print(f"view {name}: reprojection RMS {rms:.3f} px")
        D = ", ".join(f"{c:.5g}" for c in lens.coefficients)
        print(f"{len(names)} view(s): fx {lens.K[0, 0]:.1f}, fy {lens.K[1, 1]:.1f}, centre "
              f"({lens.K[0, 2]:.1f}, {lens.K[1, 2]:.1f}) px, {lens.model} distortion [{D}], "
              f"RMS {fit.rms_px:.3f} px")
        if fit.note:
            print(f"note: {fit.note}")
        table = {"view_rms_px": [round(v, 4) for v in fit.view_rms_px], "fixed": list(fit.fixed),
                 **({"note": fit.note} if fit.note else {})}
        if floor_corners is not None:
            floor_name = args.floor
        else:
            floor_name, floor_corners = names[0], corners[0]
            if len(names) > 1:
                print(f"floor homography from the first view ({floor_name}); --floor IMAGE picks another")
        image = lens.undistort(floor_corners)
        world = corners_world(spec)
        where, source = str(floor_name), str(args.board)
        if any(f.startswith("f = ") for f in table["fixed"]):   # focal length a guess: a free homography
            fit = fit_homography(world, image, where=where)
        else:
            fit = floor_homography(world, image, lens.K, where)
    else:
        write_table(args.out, "camera", {**_lens_keys(lens, size), **table, "source": str(args.lines)})
        print(f"wrote [camera] (lens model, no homography: add --points CSV for one) to {args.out}")
        return 0
    if not args.board:
        fit = fit_homography(world, image, where=where)
    print(_table(world, image, fit))
    plane = "ideal (undistorted) " if lens is not None else ""
    print(f"{int(fit.inliers.sum())} of {len(world)} points inliers; {plane}reprojection RMS "
          f"{fit.rms_px:.3f} px, {fit.rms_mm:.2f} mm on the floor")
    write_table(args.out, "camera", {
        "homography": [[float(v) for v in row] for row in fit.H],
        "reprojection_rms_px": round(fit.rms_px, 4),
        "reprojection_rms_mm": round(fit.rms_mm, 3),
        "points": int(fit.inliers.sum()),
        "source": source,
        **({} if lens is None else {**_lens_keys(lens, size), **table}),
    })
    print(f"wrote [camera] to {args.out}")
    return 0
