"""Camera calibration: homography from a rendered chessboard and from noisy
correspondences reprojects within 0.5 px; degenerate input fails cleanly."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps import cli
from visform.calibrate.camera import (
    check_correspondences,
    find_board,
    fit_homography,
    read_points_csv,
)
from visform.calibrate.file import read_calibration
from visform.camera.board import BoardSpec, corners_world, render_board, texture
from visform.camera.spec import CameraSpec
from visform.common.errors import InputError
from visform.common.tables import Table

CALIBRATION = Path(__file__).resolve().parents[1] / "calibration"
SIZE = (640, 480)


def _project(H, xy):
    p = np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(H).T
    return p[:, :2] / p[:, 2:]


def _board_region(spec, k=15):
    """World points covering the board and its margin, for comparing homographies."""
    s, u = np.meshgrid(np.linspace(-1, spec.cols, k), np.linspace(-1, spec.rows, k))
    local = np.column_stack([s.ravel(), u.ravel()]) * spec.square
    M = spec.local_to_world()
    return local @ M[:2, :2].T + M[:2, 2]


CASES = [
    (BoardSpec(9, 6, 0.04, origin=(0.1, -0.95), angle_deg=25.0), CameraSpec(tilt_deg=30, yaw_deg=20)),
    (BoardSpec(7, 4, 0.05, origin=(-0.2, -0.1), angle_deg=-100.0), CameraSpec()),
    (BoardSpec(8, 5, 0.05, origin=(-0.1, -0.2), angle_deg=170.0), CameraSpec(tilt_deg=15, yaw_deg=-40)),
]


def test_texture_map_puts_corners_where_the_squares_meet():
    spec = BoardSpec(5, 4, 0.05, origin=(1.0, 2.0), angle_deg=30.0)
    img, T = texture(spec, px_per_square=20)
    # Inner corner (1, 1) in texture pixels: invert the map, then the four texels around it
    # alternate black / white (the chessboard's defining property).
    p = np.linalg.solve(T, [*corners_world(spec)[spec.cols + 1], 1.0])
    c, r = p[:2] / p[2]
    quad = [img[int(r - 3), int(c - 3)], img[int(r - 3), int(c + 3)], img[int(r + 3), int(c + 3)],
            img[int(r + 3), int(c - 3)]]
    assert quad[0] == quad[2] and quad[1] == quad[3] and quad[0] != quad[1]
    # Square (0, 0) (outside the inner grid, diagonal from the origin) is black.
    p = np.linalg.solve(T, [*(spec.local_to_world() @ [-0.025, -0.025, 1.0])[:2], 1.0])
    assert img[int(round(p[1] / p[2])), int(round(p[0] / p[2]))] < 50


@pytest.mark.parametrize("spec,cam", CASES, ids=["tilted", "top-down-rotated", "tilted-upside-down"])
def test_rendered_board_gives_the_homography(spec, cam):
    # Truth: the camera's own homography (CameraSpec); the board is drawn through it by
    # warping a chessboard texture (cv2.warpPerspective), with sensor noise added.
    H = cam.homography()
    frame = render_board(spec, H, SIZE).astype(float)
    frame += np.random.default_rng(1).normal(0, 2.0, frame.shape)
    frame = np.clip(frame, 0, 255).astype(np.uint8)
    corners = find_board(frame, spec)
    assert np.abs(corners - _project(H, corners_world(spec))).max() < 0.5   # ordering resolved
    fit = fit_homography(corners_world(spec), corners)
    region = _board_region(spec)
    err = np.linalg.norm(_project(fit.H, region) - _project(H, region), axis=1)
    assert err.max() < 0.5, err.max()
    assert fit.inliers.all() and fit.rms_px < 0.3


def test_noisy_correspondences_with_outliers():
    # 40 floor points seen by a tilted camera, 0.3 px click noise, 3 gross mistakes.
    H = CameraSpec(tilt_deg=25, yaw_deg=10).homography()
    rng = np.random.default_rng(7)
    uv_true = np.column_stack([rng.uniform(20, 620, 40), rng.uniform(20, 460, 40)])
    world = _project(np.linalg.inv(H), uv_true)
    uv = uv_true + rng.normal(0, 0.3, uv_true.shape)
    uv[[3, 17, 30]] += [[25.0, -10.0], [-40.0, 5.0], [0.0, 60.0]]
    fit = fit_homography(world, uv)
    assert fit.inliers.sum() == 37 and not fit.inliers[[3, 17, 30]].any()
    err = np.linalg.norm(_project(fit.H, world) - uv_true, axis=1)
    assert err.max() < 0.5, err.max()
    # 0.3 px per axis: the inlier RMS of the 2-D residual is about 0.3 sqrt(2) (less the fit's dof).
    assert 0.3 < fit.rms_px < 0.5


@pytest.mark.parametrize("world,message", [
    ([[0, 0], [1, 0], [0, 1]], "3 points"),
    ([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]], "collinear"),
    ([[0, 0], [1, 0], [2, 0], [0, 1]], "but point 4 are collinear"),
], ids=["three-points", "collinear", "three-of-four-collinear"])
def test_degenerate_correspondences(world, message):
    world = np.array(world, float)
    with pytest.raises(InputError, match=message):
        check_correspondences(world, world * 100 + 50, "pts.csv")


@pytest.mark.parametrize("text,message", [
    ("", "empty file"),
    ("a,b,c,d\n1,2,3,4\n", "header must be x,y,u,v"),
    ("x,y,u,v\n1,2,3\n", "line 2: expected 4 values"),
    ("x,y,u,v\n1,2,3,four\n", "line 2: not a number"),
    ("x,y,u,v\n1,2,3,nan\n", "line 2: values must be finite"),
], ids=["empty", "header", "count", "number", "nan"])
def test_malformed_csv(tmp_path, text, message):
    f = tmp_path / "pts.csv"
    f.write_text(text)
    with pytest.raises(InputError, match=message):
        read_points_csv(f)


def test_board_spec_validation():
    with pytest.raises(InputError, match="cols \\+ rows must be odd"):
        BoardSpec.from_table(Table({"cols": 6, "rows": 6, "square": 0.03}, "b.toml:"))
    with pytest.raises(InputError, match="b.toml: square"):
        BoardSpec.from_table(Table({"cols": 9, "rows": 6, "square": -1.0}, "b.toml:"))


def test_no_board_found():
    spec = BoardSpec(9, 6, 0.04)
    with pytest.raises(InputError, match="no 9 x 6 chessboard found"):
        find_board(np.full((480, 640, 3), 128, np.uint8), spec, "empty.png")


def _points_csv(path, world, uv):
    path.write_text("x,y,u,v\n" + "".join(f"{a:.6f},{b:.6f},{c:.3f},{d:.3f}\n"
                                          for (a, b), (c, d) in zip(world, uv)))


def test_cli_points_and_board(tmp_path, capsys):
    H = CameraSpec(tilt_deg=20, yaw_deg=30).homography()
    rng = np.random.default_rng(3)
    uv = np.column_stack([rng.uniform(40, 600, 12), rng.uniform(40, 440, 12)])
    _points_csv(tmp_path / "pts.csv", _project(np.linalg.inv(H), uv), uv + rng.normal(0, 0.2, uv.shape))
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--points", str(tmp_path / "pts.csv"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "|d|_mm" in text and "12 of 12 points inliers" in text
    cal = read_calibration(out)
    assert np.abs(_project(cal.camera.homography, _project(np.linalg.inv(H), uv)) - uv).max() < 0.5
    assert cal.camera.points == 12 and cal.camera.reprojection_rms_px < 0.5

    spec = BoardSpec(9, 6, 0.04, origin=(-0.1, -0.35), angle_deg=10.0)
    cv2.imwrite(str(tmp_path / "board.png"), render_board(spec, H, SIZE))
    (tmp_path / "board.toml").write_text("cols = 9\nrows = 6\nsquare = 0.04\norigin = [-0.1, -0.35]\n"
                                         "angle_deg = 10.0\n")
    (tmp_path / "cal.toml").write_text((tmp_path / "cal.toml").read_text() + "\n[robots.1]\nKv = 0.01\n"
                                       "Tv = 0.1\nKphi = 0.2\nTphi = 0.3\n")
    assert cli.main(["calibrate", "camera", "--board", str(tmp_path / "board.png"),
                     "--board-spec", str(tmp_path / "board.toml"), "--out", str(out)]) == 0
    cal = read_calibration(out)
    region = _board_region(spec)
    assert np.abs(_project(cal.camera.homography, region) - _project(H, region)).max() < 0.5
    assert cal.robots[1].Kv == 0.01          # the other tables are kept


@pytest.mark.parametrize("argv,message", [
    (["--points", "{d}/none.csv"], "none.csv: no such file"),
    (["--board", "{d}/board.png"], "needs --board-spec"),
    (["--board", "{d}/junk.png", "--board-spec", "{d}/board.toml"], "cannot read an image"),
    (["--board", "{d}/blank.png", "--board-spec", "{d}/board.toml"], "no 9 x 6 chessboard"),
    (["--points", "{d}/three.csv"], "3 points"),
], ids=["missing-csv", "no-spec", "junk-image", "no-board", "three-points"])
def test_cli_degenerate_input_exits_2(tmp_path, capsys, argv, message):
    (tmp_path / "board.toml").write_text("cols = 9\nrows = 6\nsquare = 0.04\n")
    (tmp_path / "junk.png").write_text("not an image")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640, 3), 128, np.uint8))
    (tmp_path / "three.csv").write_text("x,y,u,v\n0,0,1,1\n1,0,5,1\n0,1,1,5\n")
    argv = [a.format(d=tmp_path) for a in argv]
    assert cli.main(["calibrate", "camera", *argv, "--out", str(tmp_path / "o.toml")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_shipped_example_matches_the_example_rig():
    # calibration/example-points.csv was measured on the paper-experiment rig (CameraSpec
    # defaults: 600 px focal, 1.5 m, straight down); calibration/example.toml holds its fit.
    world, uv = read_points_csv(CALIBRATION / "example-points.csv")
    fit = fit_homography(world, uv)
    H = CameraSpec().homography()
    grid = np.column_stack([g.ravel() for g in np.meshgrid(np.linspace(-0.75, 0.75, 9), np.linspace(-0.55, 0.55, 7))])
    assert np.abs(_project(fit.H, grid) - _project(H, grid)).max() < 0.5
    cal = read_calibration(CALIBRATION / "example.toml")
    assert np.abs(_project(cal.camera.homography, grid) - _project(H, grid)).max() < 0.5
    # Its [robots] came from `visform run step-test` and `calibrate dynamics`: the seed's constants.
    assert cal.motor(3).Kv == pytest.approx(0.0128, rel=0.05) and cal.motor(1).Tphi == pytest.approx(0.365, rel=0.05)
    spec = BoardSpec.from_table(Table(__import__("tomllib").loads((CALIBRATION / "board.toml").read_text()),
                                      "board.toml:"))
    frame = cv2.imread(str(CALIBRATION / "example-board.png"))
    corners = find_board(frame, spec)
    assert np.abs(corners - _project(H, corners_world(spec))).max() < 0.5
