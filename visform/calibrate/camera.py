"""`visform calibrate camera`: the world-to-image homography of the floor from
point correspondences (CSV ``x,y,u,v``, metres and pixels) or from an image of
a chessboard lying on the floor at a known place (see board.py).

Several cameras over one floor: one --points CSV (or --board with --floor,
or --lines) per camera, all in one floor frame (the points' surveyed x, y;
the board's pose on the floor, for a board seen by two cameras at once),
each camera fitted on its own; written as the file's ``[[cameras]]`` list
(ids 1, 2, ... or ``--ids``), with each pair's overlap on the floor and their
disagreement (mm) on the floor points both saw (visform.calibrate.floor).

The fit is OpenCV's ``findHomography`` with RANSAC (its inliers refined by
Levenberg-Marquardt). Each point's residual is reported in pixels (measured
minus projected) and on the floor in millimetres (unprojected measurement minus
the known position); the RMS over the inliers goes into ``[camera]``.

In steps: a camera's table is a lens part and a homography part
(PART_KEYS); a step replaces the parts it fits and keeps the others, and
refuses a new lens alone over a homography fitted through another lens.
"""

from __future__ import annotations

import sys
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
    warning: str = ""                  # the views could not fix the focal length: the numbers, what to add
    focal_sd_px: float = 0.0           # the focal length's standard deviation over the views (inf: none)
    tilt_deg: tuple[float, ...] = ()   # per view: the board's tilt from square-on (deg), as fitted


MIN_VIEWS_FULL = 3     # views that determine the principal point and tangential terms
FOCAL_SD = 0.02        # focal length undetermined: its standard deviation over 2 % of it
FOCAL_NONE = 0.25      # not determined at all (sd over 25 %): held at --focal-px, else the image's larger side
PROFILE_STEP = 0.05    # the focal length held at (1 -+ 5 %) of the fit's to measure that
NOISE_FLOOR_PX = 0.05  # corner noise per coordinate assumed at least (rendered corners are cleaner)


def focal_sd(fit, flags: int, K, rms: float, corners: int,
             hold: int = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH) -> float:
    """The focal length's standard deviation (px) over the views, from the
    profile of the fit: refitted with f held at (1 -+ PROFILE_STEP) f, the
    rise of the sum of squared residuals over sigma^2 (sigma: the fit's
    per-coordinate residual, rms / sqrt 2, at least NOISE_FLOOR_PX) is
    (step / sd)^2 for a quadratic profile. The profile re-optimises every
    other parameter, so it holds where OpenCV's linearised
    stdDeviationsIntrinsics do not (square-on views, where the focal length
    trades off against the board's distance and tilt: there it gave 4e-6 px
    for a fit 4.5x off). `fit(flags, K)`: calibrateCameraExtended's result;
    `rms`: the fit's (OpenCV's: sqrt(sum of squared 2-D residuals / corners));
    `hold`: the flags that hold f at K's (cv2.fisheye's for that model)."""
    f = float(K[0, 0])
    sigma2 = max(rms / np.sqrt(2.0), NOISE_FLOOR_PX) ** 2
    rises = []
    for step in (-PROFILE_STEP, PROFILE_STEP):
        Kh = K.copy()
        Kh[0, 0] *= 1 + step
        Kh[1, 1] *= 1 + step
        held = fit(flags | hold, Kh)[0]
        rises.append(corners * max(held ** 2 - rms ** 2, 0.0) / sigma2)
    rise = float(np.mean(rises))
    return PROFILE_STEP * f / np.sqrt(rise) if rise > 0 else float("inf")


def _focal_warning(where: str, n: int, f1: float, sd: float, tilts, f0: float, focal_px, hold: bool) -> str:
    """The one line that says the views do not fix the focal length: the numbers, what was done, what to add."""
    return (f"{where}: the focal length is undetermined by these {n} view(s) (fitted {f1:.1f} px, sd {sd:.3g} px, "
            f"over {FOCAL_SD:.0%} of it; boards tilted {max(tilts):.1f} deg from square-on at most): "
            + (f"held at {f0:g} px (--focal-px)" if focal_px else
               f"held at {f0:g} px, a guess (--focal-px F gives the lens's)" if hold else
               "kept, uncertain (--focal-px F holds the lens's)")
            + f"; add {MIN_VIEWS_FULL} or more views of the board tilted 20-45 deg to fit it")


def _tilts(rvecs) -> tuple[float, ...]:
    """Each view's board tilt from square-on (deg): the angle between its normal and the optical axis."""
    return tuple(float(np.degrees(np.arccos(min(1.0, abs(cv2.Rodrigues(r)[0][2, 2]))))) for r in rvecs)


def calibrate_lens(views: list[Points], spec: BoardSpec, size: tuple[int, int], model: str = "standard",
                   where: str = "board", focal_px: float | None = None) -> LensFit:
    """Intrinsics and distortion from the board's inner corners (raw px, one
    array per view, ordered as :func:`corners_world` of the board's own frame)
    with cv2.calibrateCamera (or cv2.fisheye.calibrate). One view of a plane
    cannot determine the principal point, the aspect ratio, the tangential
    terms or k3 alongside the focal length: they are fixed (image centre,
    square pixels, zero) and the fit says so. k3 stays 0 (over a board its
    effect trades off against k1 and k2). Views square-on to the camera (a
    board flat on the floor under it; any number of them) cannot fix the focal
    length either (:func:`focal_sd` over FOCAL_SD of it): the fit warns with
    the numbers and holds it at `focal_px` if given; without, it keeps the
    fitted value when that is merely uncertain, and holds the image's larger
    side when the views do not fix it at all (sd over FOCAL_NONE of it). The
    distortion is then fitted for that focal length. The fisheye model does
    the same (holding the principal point too); OpenCV's fisheye fit cannot
    start from square-on views at all, or fits absurd coefficients: refused,
    naming what helps."""
    local = BoardSpec(spec.cols, spec.rows, spec.square)
    obj = np.column_stack([corners_world(local), np.zeros(spec.cols * spec.rows)]).astype(np.float32)
    img = [v.reshape(-1, 1, 2).astype(np.float32) for v in views]
    w, h = size
    f0 = float(focal_px) if focal_px else float(max(w, h))
    K0 = np.array([[f0, 0.0, (w - 1) / 2], [0.0, f0, (h - 1) / 2], [0.0, 0.0, 1.0]])
    n = len(views)
    warning, sd, tilts = "", 0.0, ()
    if model == "fisheye":
        if n < MIN_VIEWS_FULL:
            raise InputError(f"{where}: {n} view(s): the fisheye model needs at least "
                             f"{MIN_VIEWS_FULL} views of the board")
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        objs = [obj.reshape(-1, 1, 3)] * n

        def fit(fl, K=K0):
            try:
                return cv2.fisheye.calibrate(objs, img, size, K.copy(), np.zeros(4), flags=fl, criteria=crit)
            except cv2.error as exc:
                raise InputError(f"{where}: the fisheye fit failed ({str(exc).strip().splitlines()[-1].strip('> ')}): "
                                 "views of the board tilted 20-45 deg, all over the frame, help") from None

        first, first_flags = fit(flags), flags
        f1, fixed, note = float(first[1][0, 0]), (), ""
        sd = focal_sd(fit, flags, first[1], first[0], n * len(obj),
                      cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | cv2.fisheye.CALIB_FIX_FOCAL_LENGTH)
        if not np.isfinite(sd) or sd > FOCAL_SD * abs(f1):
            tilts = _tilts(first[3])
            hold = bool(focal_px) or not np.isfinite(sd) or sd > FOCAL_NONE * abs(f1)
            flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | cv2.fisheye.CALIB_FIX_PRINCIPAL_POINT
            fixed = ("principal point = image centre",)
            if hold:
                flags |= cv2.fisheye.CALIB_FIX_FOCAL_LENGTH
                fixed += (f"f = {f0:g} px",)
            warning = _focal_warning(where, n, f1, sd, tilts, f0, focal_px, hold)
            note = f"{n} views of a plane nearly square-on cannot determine {', '.join(fixed)}: held so"
        _, K, D, rvecs, tvecs = first if flags == first_flags else fit(flags)
        coefficients = D.ravel()
        tilts = tilts or _tilts(rvecs)
        project = lambda k: cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvecs[k], tvecs[k], K, D)[0]  # noqa: E731
    else:
        flags = cv2.CALIB_FIX_K3
        fixed: tuple[str, ...] = ("k3 = 0",)
        note = "k3 held at 0 (over a board it trades off against k1, k2)"
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        fit = lambda fl, K=K0: cv2.calibrateCameraExtended([obj] * n, img, size, K.copy(),  # noqa: E731
                                                           np.zeros(5), flags=fl, criteria=crit)
        restrict = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
                    | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST)
        restricted = n < MIN_VIEWS_FULL
        if restricted:
            flags |= restrict
            fixed += ("principal point = image centre", "fx = fy", "p1 = p2 = 0")
        # the focal length, from the profile of the fit (any number of views);
        # views that cannot fix it cannot fix the principal point either
        first, first_flags = fit(flags), flags
        f1 = float(first[1][0, 0])
        sd = focal_sd(fit, flags, first[1], first[0], n * len(obj))
        if (not np.isfinite(sd) or sd > FOCAL_SD * abs(f1)) and not restricted:
            flags |= restrict
            fixed += ("principal point = image centre", "fx = fy", "p1 = p2 = 0")
            restricted = True
            first, first_flags = fit(flags), flags
            f1 = float(first[1][0, 0])
            sd = focal_sd(fit, flags, first[1], first[0], n * len(obj))
        if not np.isfinite(sd) or sd > FOCAL_SD * abs(f1):
            tilts = _tilts(first[3])
            hold = bool(focal_px) or not np.isfinite(sd) or sd > FOCAL_NONE * abs(f1)
            if hold:
                flags |= cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH
                fixed += (f"f = {f0:g} px",)
            warning = _focal_warning(where, n, f1, sd, tilts, f0, focal_px, hold)
        if restricted:
            # what the views still leave undetermined (the standard deviation of
            # its effect at the frame's corners over 0.5 px) is held too: k2
            # (then k1) of a small board
            r = float(np.hypot(w, h)) / 2 / K0[0, 0]
            for flag, name, k, effect in ((cv2.CALIB_FIX_K2, "k2 = 0", 5, 5), (cv2.CALIB_FIX_K1, "k1 = 0", 4, 3)):
                std = fit(flags)[5].ravel()
                spread = std[k] * K0[0, 0] * r ** effect
                if not np.isfinite(spread) or spread > 0.5:
                    flags |= flag
                    fixed += (name,)
        if len(fixed) > 1:
            note = (f"{n} view(s) of a plane{' nearly square-on' if warning else ''} cannot determine "
                    f"{', '.join(fixed[1:])}: held so (give {MIN_VIEWS_FULL} or more tilted views to fit them); "
                    "k3 held at 0")
        _, K, D, rvecs, tvecs = (first if flags == first_flags else fit(flags))[:5]   # the first fit if final
        tilts = tilts or _tilts(rvecs)
        coefficients = D.ravel()[:5]
        project = lambda k: cv2.projectPoints(obj, rvecs[k], tvecs[k], K, D)[0]  # noqa: E731
    per_view = []
    for k in range(n):
        r = project(k).reshape(-1, 2) - views[k]
        per_view.append(float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))))
    try:
        lens = lens_from_values(K, coefficients, model, size, f"{where}: fitted lens")
    except InputError as exc:          # what the views leave open ran off
        raise InputError(f"{exc}: views of the board tilted 20-45 deg, all over the frame, help") from None
    total = float(np.sqrt(np.mean(np.square(per_view))))
    return LensFit(lens, tuple(per_view), total, fixed, note, warning, sd, tilts)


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


def _read_lens_file(path: str, camera_id: int | None = None):
    """The lens of a calibration file's camera (`camera_id`: of its [[cameras]]
    list; None: its only camera)."""
    from visform.calibrate.file import read_calibration

    cal = read_calibration(path)
    if camera_id is not None and len(cal.cameras) > 1:
        cam = cal.camera_of(camera_id)
        if cam is None:
            raise InputError(f"{path}: cameras: no camera {camera_id} (the file has "
                             f"{', '.join(str(c.id) for c in cal.cameras)})")
        where = f"{path}: cameras (id {camera_id}).distortion"
    else:
        cam, where = cal.camera, f"{path}: camera.distortion"
    if cam is None or cam.lens is None:
        raise InputError(f"{where}: missing (no lens model in this file)")
    return cam.lens, cam.image_size


def _image_size(args) -> tuple[int, int] | None:
    """--image-size W H, if given (the frames the points were clicked on)."""
    if not getattr(args, "image_size", None):
        return None
    w, h = args.image_size
    if w < 16 or h < 16:
        raise InputError(f"--image-size: {w} x {h}: too small")
    return int(w), int(h)


@dataclass(frozen=True)
class CameraResult:
    """One camera's calibration: the keys of the parts it fitted (`parts`:
    "lens", "homography"; a lens kept from the file is used, not in `keys`),
    and (with a homography) the floor points and ideal pixels it was fitted
    on, the homography, the frames' size (if known) and its lens (if any)."""

    keys: dict
    world: Points | None = None
    ideal: Points | None = None
    H: Matrix3 | None = None
    size: tuple[int, int] | None = None
    lens: Lens | None = None
    parts: tuple[str, ...] = ()
    lens_from: str = ""             # where a lens not fitted here came from ("" fitted)


# a camera table's keys by the part of the calibration they describe: a step
# replaces the parts it fits and keeps the others (image_size without a lens:
# the frames the homography refers to, replaced when the step knows them)
PART_KEYS = {
    "lens": ("camera_matrix", "distortion", "lens_model", "image_size", "view_rms_px", "line_rms_px",
             "fixed", "note"),
    "homography": ("homography", "reprojection_rms_px", "reprojection_rms_mm", "points", "source"),
}


def has_part(table: dict, part: str) -> bool:
    """Whether a camera table holds `part` ("lens": a lens model; "homography")."""
    return ("camera_matrix" in table or "distortion" in table) if part == "lens" else "homography" in table


def same_lens(table: dict, lens: Lens) -> bool:
    """Whether the file's camera table holds exactly `lens` (a step run again)."""
    try:
        return (table.get("lens_model", "standard") == lens.model
                and np.allclose(table["camera_matrix"], lens.K, rtol=1e-9, atol=0.0)
                and np.allclose(table["distortion"], lens.coefficients, rtol=1e-9, atol=0.0))
    except (KeyError, TypeError, ValueError):
        return False


def merge_camera(old: dict, result: CameraResult) -> tuple[dict, str]:
    """The camera's table after this step (`old`: the file's, {} for a new
    camera): the parts `result` fitted replace the file's, the others are
    kept; and what was replaced and kept, in words."""
    drop = {k for p in result.parts for k in PART_KEYS[p]}
    keys = dict(result.keys)
    if "homography" not in result.parts and has_part(old, "homography"):
        keys.pop("source", None)                    # `source` names the homography's points
    table = {**{k: v for k, v in old.items() if k not in drop}, **keys}
    said = []
    for part in result.parts:
        said.append(f"{'replaced' if has_part(old, part) else 'added'} the {part}"
                    + (f" ({result.lens_from})" if part == "lens" and result.lens_from else ""))
    for part in ("lens", "homography"):
        if part not in result.parts and has_part(old, part):
            kept = [k for k in old if k in PART_KEYS[part]]
            said.append(f"kept the {part} ({', '.join(kept)})"
                        + (", the points undistorted through it" if part == "lens" else ""))
    if not has_part(table, "homography"):
        said.append("no homography: add --points CSV for one")
    return table, "; ".join(said)


def _listed(value) -> list:
    """An option given once (a value), several times (a list) or not at all."""
    if value is None:
        return []
    return list(value) if isinstance(value, list) else [value]


def per_camera(args) -> tuple[list[int] | None, list]:
    """The cameras' ids (None: one camera, no --ids) and one namespace per
    camera with its own --points / --board / --floor / --lines /
    --distortion / --image-size (an option given once applies to each)."""
    import argparse

    lists = {k: _listed(getattr(args, k, None)) for k in ("points", "board", "lines", "floor", "distortion")}
    sizes = getattr(args, "image_size", None)
    sizes = [] if not sizes else ([sizes] if not isinstance(sizes[0], (list, tuple)) else list(sizes))
    k = max(len(lists["points"]), len(lists["board"]), len(lists["lines"]), 1)
    for name, values in (*lists.items(), ("image-size", sizes)):
        if len(values) not in (0, 1, k) or (len(values) == 1 and k > 1 and name in ("points", "board", "lines")):
            raise InputError(f"--{name}: given {len(values)} times for {k} cameras (once per camera"
                             + (", or once for all" if name in ("distortion", "image-size") else "") + ")")
        if len(values) == 1 and k > 1 and name == "floor":
            raise InputError(f"--floor: given once for {k} cameras (once per camera: each camera's view "
                             "of the board on the floor)")
    ids = getattr(args, "ids", None)
    if ids is not None:
        if len(ids) != k:
            raise InputError(f"--ids: {len(ids)} ids for {k} cameras (one per --points / --board / --lines)")
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise InputError(f"--ids: camera id {dup[0]} is given twice (ids must be unique)")
        bad = [i for i in ids if not 1 <= i <= 999]
        if bad:
            raise InputError(f"--ids: camera id {bad[0]} is outside [1, 999]")
    elif k > 1:
        ids = list(range(1, k + 1))
    one = lambda values, i: values[i] if len(values) == k else (values[0] if values else None)  # noqa: E731
    spaces = []
    for i in range(k):
        spaces.append(argparse.Namespace(**{**vars(args), **{name: one(values, i) for name, values in lists.items()},
                                            "image_size": one(sizes, i),
                                            "camera_id": None if ids is None else ids[i]}))
    return ids, spaces


def calibrate_camera_command(args) -> int:
    """`visform calibrate camera (--points CSV [--distortion FILE] | --board SOURCE
    --board-spec TOML [--floor IMAGE] | --lines CSV [--points CSV]) --out FILE`;
    each of --points, --board (with --floor), --lines once per camera for
    several cameras over one floor (ids 1, 2, ... or --ids), written as the
    file's [[cameras]] list with the cameras' overlaps and disagreement. Each
    camera's table keeps the parts (lens, homography) this step does not fit."""
    if not (args.points or args.board or args.lines):
        raise InputError("calibrate camera: give --points CSV, --board SOURCE or --lines CSV")
    ids, spaces = per_camera(args)
    if ids is None:
        existing = _existing_ids(args.out)
        if existing:
            raise InputError(f"{args.out}: has a [[cameras]] list (ids {', '.join(map(str, existing))}): "
                             "give --ids N to add or replace camera N in it")
        old = old_camera(args.out, None)
        result = _calibrate_one(spaces[0], old)
        table, said = merge_camera(old, result)
        write_table(args.out, "camera", table)
        print(f"wrote [camera] to {args.out}: {said}")
        return 0
    from visform.calibrate.file import write_cameras

    results, entries = {}, []
    for cid, ns in zip(ids, spaces):
        print(f"camera {cid}:")
        old = old_camera(args.out, cid)
        results[cid] = _calibrate_one(ns, old)
        table, said = merge_camera(old, results[cid])
        entries.append(({"id": cid, **{k: v for k, v in table.items() if k != "id"}}, said))
    listed = write_cameras(args.out, [entry for entry, _ in entries])
    print(f"wrote cameras {', '.join(map(str, ids))} into the [[cameras]] list of {args.out} "
          f"(cameras {', '.join(map(str, listed))})")
    for (entry, said) in entries:
        print(f"camera {entry['id']}: {said}")
    for line in overlap_report(args.out, results):
        print(line)
    return 0


def old_camera(path, camera_id: int | None) -> dict:
    """The file's table of the camera this step writes ({}: none yet): its
    [camera] (`camera_id` None, or 1 of a file whose [camera] becomes camera 1)
    or the [[cameras]] entry with that id."""
    if not Path(path).is_file():
        return {}
    data = load_toml(path)
    if isinstance(data.get("camera"), dict) and camera_id in (None, 1):
        return dict(data["camera"])
    cams = data.get("cameras")
    if camera_id is not None and isinstance(cams, list):
        return next((dict(c) for c in cams if isinstance(c, dict) and c.get("id") == camera_id), {})
    return {}


def _existing_ids(path) -> list[int]:
    """The ids of the [[cameras]] list in the calibration file at `path` (none: [])."""
    if not Path(path).is_file():
        return []
    data = load_toml(path)
    cams = data.get("cameras")
    return [c.get("id") for c in cams if isinstance(c, dict)] if isinstance(cams, list) else []


def overlap_report(path, results: dict[int, CameraResult]) -> list[str]:
    """Per pair of the file's cameras: the floor area both views cover (from
    the homographies and image sizes), and over the floor points both were
    calibrated on (this run's), how far apart the two cameras put them (mm)."""
    from visform.calibrate.file import read_calibration
    from visform.calibrate.floor import agreement, overlap_area, view_outline

    cal = read_calibration(path)
    outlines, lines = {}, []
    for c in cal.cameras:
        if c.homography is not None and c.image_size is not None:
            outlines[c.id] = view_outline(c.homography, c.image_size, c.lens, f"{path}: camera {c.id}")
    for a in range(len(cal.cameras)):
        for b in range(a + 1, len(cal.cameras)):
            ca, cb = cal.cameras[a], cal.cameras[b]
            if ca.homography is None or cb.homography is None:
                continue
            head = f"cameras {ca.id} and {cb.id}:"
            if ca.id in outlines and cb.id in outlines:
                area = overlap_area(outlines[ca.id], outlines[cb.id])
                if area == 0.0:
                    lines.append(f"{head} the views do not overlap")
                    continue
                head += f" overlap {area:.2f} m^2;"
            else:
                missing = [c.id for c in (ca, cb) if c.id not in outlines]
                head += f" overlap unknown (no image_size for camera {missing[0]}: --image-size W H);"
            ra, rb = results.get(ca.id), results.get(cb.id)
            if ra is None or rb is None or ra.world is None or rb.world is None:
                lines.append(f"{head} disagreement not measured (calibrate both in one run to compare "
                             "their points)")
                continue
            ag = agreement(ra.world, ra.ideal, ra.H, rb.world, rb.ideal, rb.H)
            if ag.points == 0:
                lines.append(f"{head} no floor point calibrated in both views: give a few points in the "
                             "overlap to both cameras' lists to measure their disagreement there")
            else:
                lines.append(f"{head} {ag.points} floor points seen by both: disagreement RMS "
                             f"{ag.rms_mm:.2f} mm, max {ag.max_mm:.2f} mm")
    return lines


def _lens_keys(lens: Lens, size: tuple[int, int]) -> dict:
    return {"camera_matrix": [[float(v) for v in row] for row in lens.K],
            "distortion": [float(v) for v in lens.coefficients], "lens_model": lens.model,
            "image_size": [int(size[0]), int(size[1])]}


def _calibrate_one(args, old: dict | None = None) -> "CameraResult":
    """One camera's calibration from `args` (one --points, --board or --lines
    each): the keys of what it fits and the points its homography was fitted
    on. `old`: the camera's table in the --out file, whose lens --points alone
    fits through (kept), and whose homography a new lens alone would make
    wrong (refused: give --points too)."""
    old = old or {}
    label = "[camera]" if getattr(args, "camera_id", None) is None else f"camera {args.camera_id}"
    lens, size, table, lens_from = None, None, {}, ""
    if args.lines:
        from visform.calibrate.plumbline import plumbline_command_part

        lens, size, table = plumbline_command_part(args)
        if args.distortion:
            raise InputError("--lines: estimates the distortion itself; drop --distortion")
        if not args.points and has_part(old, "homography") and not same_lens(old, lens):
            through = "another lens" if has_part(old, "lens") else "no lens (raw pixels)"
            raise InputError(f"{args.out}: {label}: its homography was fitted through {through} and would be "
                             f"wrong through this one: give --points CSV too (the floor points it was fitted on"
                             + (f", {old['source']}" if isinstance(old.get("source"), str) else "")
                             + ") to fit it again through the new lens")
    if args.points:
        if args.distortion:
            lens, size = _read_lens_file(args.distortion, getattr(args, "camera_id", None))
            table, lens_from = _lens_table(args.distortion, getattr(args, "camera_id", None)), \
                f"from {args.distortion}"
            if Path(args.distortion).resolve() == Path(args.out).resolve() and same_lens(old, lens):
                lens_from = "kept"
        elif not args.lines and has_part(old, "lens"):
            lens, size = _read_lens_file(args.out, getattr(args, "camera_id", None))
            lens_from = "kept"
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
        fit = calibrate_lens(corners, spec, size, args.lens_model, str(args.board),
                             getattr(args, "focal_px", None))
        lens = fit.lens
        for name, rms in zip(names, fit.view_rms_px):
            print(f"view {name}: reprojection RMS {rms:.3f} px")
        D = ", ".join(f"{c:.5g}" for c in lens.coefficients)
        print(f"{len(names)} view(s): fx {lens.K[0, 0]:.1f}, fy {lens.K[1, 1]:.1f}, centre "
              f"({lens.K[0, 2]:.1f}, {lens.K[1, 2]:.1f}) px, {lens.model} distortion [{D}], "
              f"RMS {fit.rms_px:.3f} px")
        if fit.warning:
            sys.stderr.write(f"visform: warning: {fit.warning}\n")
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
        if fit.warning:                 # focal length undetermined by the views: a free homography
            fit = fit_homography(world, image, where=where)
        else:
            fit = floor_homography(world, image, lens.K, where)
    else:
        return CameraResult({**_lens_keys(lens, size), **table, "source": str(args.lines)}, parts=("lens",))
    if not args.board:
        fit = fit_homography(world, image, where=where)
    print(_table(world, image, fit))
    plane = "ideal (undistorted) " if lens is not None else ""
    print(f"{int(fit.inliers.sum())} of {len(world)} points inliers; {plane}reprojection RMS "
          f"{fit.rms_px:.3f} px, {fit.rms_mm:.2f} mm on the floor")
    size = size or _image_size(args)
    keys = {
        "homography": [[float(v) for v in row] for row in fit.H],
        "reprojection_rms_px": round(fit.rms_px, 4),
        "reprojection_rms_mm": round(fit.rms_mm, 3),
        "points": int(fit.inliers.sum()),
        "source": source,
    }
    if lens is None:
        parts = ("homography",)
        if size is not None:
            keys["image_size"] = [int(size[0]), int(size[1])]
    elif lens_from == "kept":
        parts = ("homography",)
    else:
        parts = ("lens", "homography")
        keys.update({**_lens_keys(lens, size), **table})
    return CameraResult(keys, world[fit.inliers], image[fit.inliers], fit.H, size, lens, parts, lens_from)


def _lens_table(path: str, camera_id: int | None) -> dict:
    """The lens keys (PART_KEYS["lens"]) of the camera of calibration file
    `path` that :func:`_read_lens_file` reads the lens of (validated there)."""
    data = load_toml(path)
    cams = data.get("cameras") if isinstance(data.get("cameras"), list) else []
    if camera_id is not None and len(cams) > 1:
        table = next(c for c in cams if c.get("id") == camera_id)
    else:
        table = data.get("camera") if isinstance(data.get("camera"), dict) else cams[0]
    return {k: table[k] for k in PART_KEYS["lens"] if k in table}
