"""`calibrate camera --board`: views that cannot fix the focal length (a
board square-on to the camera: flat on the floor under it) are detected from
the fit itself (the profile of the fit, visform.calibrate.camera.focal_sd),
warned about in one line with the numbers, and the focal length is held
(--focal-px, else the image's larger side) with the floor homography fitted
free; tilted views fit it without a warning. Rendered boards, a 840 px lens."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps import cli
from visform.apps.dataset_make import board_view_poses
from visform.calibrate.camera import FOCAL_SD, calibrate_lens, find_board, focal_sd
from visform.calibrate.file import read_calibration
from visform.camera.board import BoardSpec, corners_world, render_board, render_board_view
from visform.camera.homography import project, unproject
from visform.camera.lens import intrinsics
from visform.common.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
from floor_helpers import two_camera_scenario  # noqa: E402

SIZE = (1280, 720)
F_TRUE = 840.0
K_TRUE = intrinsics(F_TRUE, ((SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2))
HANDHELD = BoardSpec(9, 6, 0.035)                       # small enough to stay in view when tilted
FLOOR = BoardSpec(9, 6, 0.08, origin=(-0.4, -0.3), angle_deg=3.0)
FLOOR_TOML = "cols = 9\nrows = 6\nsquare = 0.08\norigin = [-0.4, -0.3]\nangle_deg = 3.0\n"


def _tilted_views(n, seed):
    corners = []
    for r, t in board_view_poses(n, HANDHELD, np.random.default_rng(seed)):
        try:
            corners.append(find_board(render_board_view(HANDHELD, K_TRUE, r, t, SIZE), HANDHELD))
        except InputError:
            pass            # a board leaving the frame is skipped, as the command does
    return corners


def test_the_reported_flat_view_warns_holds_f_and_keeps_the_floor_right(tmp_path, capsys):
    """The case found before: one picture of a board flat on the floor from a
    camera 2 m up, tilted 2 deg (the two-camera rig's camera 2), fitted
    fx = 188 px (truth 840) with no word. Now: one warning line with the
    fitted value, its sd and the views' tilt; f held at 1280 px (the image's
    larger side) and said so in `fixed`; the free floor homography maps the
    board's surroundings (+-0.2 m) within 1 mm of the true camera."""
    cam = two_camera_scenario().cameras[1]
    cv2.imwrite(str(tmp_path / "floor.png"), render_board(FLOOR, cam.homography(), cam.size))
    (tmp_path / "board.toml").write_text(FLOOR_TOML)
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--board", str(tmp_path / "floor.png"), "--board-spec",
                     str(tmp_path / "board.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().err
    warnings = [line for line in printed.splitlines() if line.startswith("visform: warning: ")]
    assert len(warnings) == 1 and printed.strip() == warnings[0], printed
    m = re.search(r"the focal length is undetermined by these 1 view\(s\) \(fitted ([0-9.]+) px, sd ([0-9.e+]+) px, "
                  r"over 2% of it; boards tilted ([0-9.]+) deg from square-on at most\): held at 1280 px, a guess "
                  r"\(--focal-px F gives the lens's\); add 3 or more views", warnings[0])
    assert m, warnings[0]
    assert float(m.group(2)) > FOCAL_SD * float(m.group(1)) and float(m.group(3)) < 5.0
    camera = read_calibration(out).camera
    assert "f = 1280 px" in camera.fixed and camera.lens.K[0, 0] == 1280.0
    gx, gy = np.meshgrid(np.linspace(-0.6, 0.44, 14), np.linspace(-0.5, 0.3, 11))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    seen = unproject(camera.homography, camera.lens.undistort(project(cam.homography(), xy)))
    assert np.linalg.norm(seen - xy, axis=1).max() <= 0.001
    # the lens's focal length given: held there
    assert cli.main(["calibrate", "camera", "--board", str(tmp_path / "floor.png"), "--board-spec",
                     str(tmp_path / "board.toml"), "--focal-px", "840", "--out", str(out)]) == 0
    assert "held at 840 px (--focal-px)" in capsys.readouterr().err
    camera = read_calibration(out).camera
    assert camera.lens.K[0, 0] == 840.0 and "f = 840 px" in camera.fixed


def test_several_square_on_views_hold_f_and_the_principal_point():
    """Four views square-on at 1.1-1.4 m (their corners projected through the
    true camera, 0.1 px seeded noise: the fit's logic, not the corner finder):
    the full model (>= 3 views) would fit anything for f and the principal
    point (free, they gave k2 ~ 2.6e4); the fit warns, holds both, says so."""
    rng = np.random.default_rng(7)
    obj = np.column_stack([corners_world(HANDHELD), np.zeros(HANDHELD.cols * HANDHELD.rows)])
    R = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]
    corners = []
    for dx, dy, z in ((-0.2, -0.1, 1.2), (0.2, 0.1, 1.3), (0.0, 0.15, 1.1), (0.1, -0.1, 1.4)):
        t = np.array([dx, dy, z]) - R @ np.array([4.0, 2.5, 0.0]) * HANDHELD.square
        uv = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K_TRUE, None)[0].reshape(-1, 2)
        corners.append(uv + rng.normal(0.0, 0.1, uv.shape))
    fit = calibrate_lens(corners, HANDHELD, SIZE)
    assert "focal length is undetermined by these 4 view(s)" in fit.warning
    assert {"principal point = image centre", "f = 1280 px"} <= set(fit.fixed) and "square-on" in fit.note
    assert max(fit.tilt_deg) < 5.0 and max(fit.view_rms_px) < 0.3


@pytest.mark.slow
def test_tilted_views_fit_f_without_a_warning():
    """Eight rendered hand-held views (board_view_poses: tilts up to 0.5 rad
    about two axes; those leaving the frame skipped; slow: the corner finder
    takes 1-3 s per 1280x720 view): fx within 1.5 % of the truth (the
    fit's own sd is 3 px, 0.4 %; measured 0.7 % off), no warning, only k3 held."""
    corners = _tilted_views(8, seed=0)
    assert len(corners) >= 5
    fit = calibrate_lens(corners, HANDHELD, SIZE)
    assert fit.warning == "" and fit.fixed == ("k3 = 0",)
    assert abs(fit.lens.K[0, 0] / F_TRUE - 1) < 0.015 and abs(fit.lens.K[1, 1] / F_TRUE - 1) < 0.015
    assert fit.focal_sd_px < FOCAL_SD * F_TRUE and max(fit.tilt_deg) > 15.0


def test_focal_sd_matches_the_spread_of_noisy_refits():
    """The profile's sd against an independent computation: the spread of f
    over 40 refits of one view tilted 20 deg with 0.3 px Gaussian corner
    noise (seeded), the same model (principal point held, k1, k2 free).
    Measured: predicted median 10.6 px, spread 10.6 px; bound: within 35 %
    (the spread of 40 samples is itself known to about 11 %)."""
    R = cv2.Rodrigues(np.array([np.pi + 0.35, 0.25, 0.0]))[0]
    t = np.array([0.05, 0.02, 0.7]) - R @ np.array([4.0, 2.5, 0.0]) * HANDHELD.square
    clean = find_board(render_board_view(HANDHELD, K_TRUE, cv2.Rodrigues(R)[0].ravel(), t, SIZE), HANDHELD)
    obj = np.column_stack([corners_world(HANDHELD), np.zeros(len(clean))]).astype(np.float32)
    flags = (cv2.CALIB_FIX_K3 | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
             | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST)
    K0 = intrinsics(1280.0, K_TRUE[:2, 2])
    rng = np.random.default_rng(1)
    fs, sds = [], []
    for _ in range(40):
        img = [(clean + rng.normal(0.0, 0.3, clean.shape)).reshape(-1, 1, 2).astype(np.float32)]
        fit = lambda fl, K=K0, img=img: cv2.calibrateCameraExtended(  # noqa: E731
            [obj], img, SIZE, K.copy(), np.zeros(5), flags=fl, criteria=(3, 200, 1e-12))
        r = fit(flags)
        fs.append(r[1][0, 0])
        sds.append(focal_sd(fit, flags, r[1], r[0], len(obj)))
    assert np.median(sds) == pytest.approx(np.std(fs, ddof=1), rel=0.35)


def test_fisheye_tilted_views_fit_f_and_square_on_views_are_refused():
    """The fisheye model (corners projected through a 500 px fisheye lens,
    0.1 px seeded noise): six hand-held views fit f within 2 % (measured
    0.5 %) without a warning; four square-on views are refused in one line
    naming what helps (OpenCV's fisheye fit cannot start from them, or, a
    few degrees off, fits absurd coefficients)."""
    K = intrinsics(500.0, K_TRUE[:2, 2])
    D = np.array([0.05, 0.01, -0.002, 0.0005])
    obj = np.column_stack([corners_world(HANDHELD), np.zeros(HANDHELD.cols * HANDHELD.rows)]).reshape(-1, 1, 3)
    rng = np.random.default_rng(3)

    def seen(r, t):
        uv = cv2.fisheye.projectPoints(obj, np.reshape(r, (3, 1)), np.reshape(t, (3, 1)), K, D)[0].reshape(-1, 2)
        return uv + rng.normal(0.0, 0.1, uv.shape)

    fit = calibrate_lens([seen(r, t) for r, t in board_view_poses(6, HANDHELD, rng)], HANDHELD, SIZE, "fisheye")
    assert fit.warning == "" and fit.fixed == () and abs(fit.lens.K[0, 0] / 500.0 - 1) < 0.02
    R = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]
    flat = [seen(cv2.Rodrigues(R)[0].ravel(), np.array([dx, dy, z]) - R @ np.array([4.0, 2.5, 0.0]) * HANDHELD.square)
            for dx, dy, z in ((-0.2, -0.1, 1.2), (0.2, 0.1, 1.3), (0.0, 0.15, 1.1), (0.1, -0.1, 1.4))]
    for views in (flat, [v + rng.normal(0.0, 0.05, v.shape) for v in flat]):
        with pytest.raises(InputError, match="views of the board tilted 20-45 deg") as e:
            calibrate_lens(views, HANDHELD, SIZE, "fisheye")
        assert "\n" not in str(e.value)
