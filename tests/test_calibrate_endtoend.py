"""The calibration chain end to end: the synthetic world renders a
chessboard lying on the floor; `visform calibrate camera --board` finds the
homography, `visform calibrate colours` the colour classes from rough clicks,
`visform track --calibration` the robots, and their world positions agree with
the simulator's truth to within 5 mm. `visform run --calibration` hands the
[colours] to the closed loop's tracker."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.dataset_make import simulate
from visform.calibrate import colours as cc
from visform.calibrate.camera import find_board
from visform.calibrate.file import read_calibration, write_table
from visform.camera.board import BoardSpec, corners_world, render_board
from visform.camera.homography import project
from visform.camera.render import Renderer
from visform.camera.spec import EffectsSpec
from visform.sim import scenario
from visform.vision.colours import MarkerColours

SPEC = Path(__file__).resolve().parents[1] / "datasets" / "specs" / "noisy.toml"
BOARD = BoardSpec(9, 6, 0.05, origin=(-0.2, -0.125), angle_deg=10.0)
BOARD_TOML = "cols = 9\nrows = 6\nsquare = 0.05\norigin = [-0.2, -0.125]\nangle_deg = 10.0\n"
NO_ROBOTS = np.zeros((0, 3))


@pytest.fixture(scope="module")
def rig():
    """The `noisy` scenario: oblique camera (tilt 8, yaw 4 deg), textured floor,
    noise, blur, lighting ramp, vignetting, flicker and JPEG q75."""
    s = scenario.load(str(SPEC))
    return s, [(r.front, r.back) for r in s.robots]


def _footprint(H, shape):
    """Pixels near the board: the board with its one-square margin (local x from -2
    to cols + 1 squares, y from -2 to rows + 1), grown by 20 px (blur, JPEG blocks)."""
    local = np.array([[-2, -2], [BOARD.cols + 1, -2], [BOARD.cols + 1, BOARD.rows + 1],
                      [-2, BOARD.rows + 1]]) * BOARD.square
    M = BOARD.local_to_world()
    inside = np.zeros(shape[:2], np.uint8)
    cv2.fillConvexPoly(inside, np.rint(project(H, local @ M[:2, :2].T + M[:2, 2])).astype(np.int32), 1)
    return cv2.dilate(inside, np.ones((41, 41), np.uint8)).astype(bool)


def test_board_lies_on_the_floor_at_its_pose(rig):
    s, colours = rig
    H = s.camera.homography()
    # Effects off, plain floor: the renderer's board is calibrate.board.render_board's
    # (checked against the homography by test_calibrate_camera) over the floor colour.
    plain = Renderer(s.camera, s.markers, colours, EffectsSpec(), 5, arena=s.arena, board=BOARD)
    frame = plain.render(NO_ROBOTS, 0.0)
    inside = _footprint(H, frame.shape)
    assert 0.1 < inside.mean() < 0.5                        # the board covers a part of the view
    floor_bgr = EffectsSpec().floor_colour[::-1]
    reference = render_board(BOARD, H, s.camera.size, background=floor_bgr)
    assert np.abs(frame[inside].astype(int) - reference[inside]).max() <= 1     # rounding
    # All effects on: OpenCV finds the inner corners where the true homography puts
    # the spec's (measured: 0.30 px at most, detector noise under sensor noise and
    # JPEG), and the board changes nothing outside its footprint.
    with_board = Renderer(s.camera, s.markers, colours, s.effects, 5, arena=s.arena, board=BOARD)
    without = Renderer(s.camera, s.markers, colours, s.effects, 5, arena=s.arena)
    frame = with_board.render(NO_ROBOTS, 0.0).copy()
    err = np.linalg.norm(find_board(frame, BOARD) - project(H, corners_world(BOARD)), axis=1)
    assert err.max() < 0.5, err.max()
    bare = without.render(NO_ROBOTS, 0.0)
    assert np.array_equal(frame[~inside], bare[~inside])
    assert not np.array_equal(frame[inside], bare[inside])


@pytest.mark.slow
def test_render_calibrate_track_world_within_5mm(rig, tmp_path, capsys):
    s, colours = rig
    # 1. The board on the floor, robots away: calibrate the camera from its image.
    board_png, board_toml, cal = tmp_path / "board.png", tmp_path / "board.toml", tmp_path / "rig.toml"
    cv2.imwrite(str(board_png), Renderer(s.camera, s.markers, colours, s.effects, 5, arena=s.arena,
                                         board=BOARD).render(NO_ROBOTS, 0.0))
    board_toml.write_text(BOARD_TOML)
    assert main(["calibrate", "camera", "--board", str(board_png), "--board-spec", str(board_toml),
                 "--out", str(cal)]) == 0
    camera = read_calibration(cal).camera
    assert camera.reprojection_rms_px < 0.5                 # target (measured 0.10 px)
    # 2. Board taken away, the robots wander (pymunk world) for 2 s at 15 fps.
    frames = 30
    times, poses = simulate(s, frames, 7)
    cam = Renderer(s.camera, s.markers, colours, s.effects, 7, arena=s.arena)
    folder = tmp_path / "frames"
    folder.mkdir()
    visible = []
    for k in range(frames):
        cv2.imwrite(str(folder / f"{k:04d}.png"), cam.render(poses[k], times[k]))
        visible.append(cam.labels(poses[k], times[k])[2])
    visible = np.array(visible)
    # 3. Colours from rough clicks (truth + 2 px) on three frames.
    rng = np.random.default_rng(3)
    rows = []
    for k in range(3):
        uv = cam.labels(poses[k], times[k])[0] + rng.normal(0.0, 2.0, (s.n, 2))
        rows += [f"{k},{r.id},{u:.1f},{v:.1f}" for r, (u, v), seen in zip(s.robots, uv, visible[k]) if seen]
    clicks = tmp_path / "clicks.csv"
    clicks.write_text("frame,robot,u,v\n" + "\n".join(rows) + "\n")
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                              for r in s.robots]}))
    assert main(["calibrate", "colours", str(folder), "--clicks", str(clicks), "--markers", str(markers),
                 "--out", str(cal)]) == 0
    assert np.array_equal(read_calibration(cal).camera.homography, camera.homography)   # [camera] kept
    # 4. Track with the calibration; world positions from the calibrated homography.
    out = tmp_path / "out"
    assert main(["track", str(folder), "--markers", str(markers), "--calibration", str(cal),
                 "--out", str(out)]) == 0
    ids = [r.id for r in s.robots]
    err, missed = [], 0
    for row in csv.DictReader((out / "poses.csv").open()):
        k, i = int(row["frame"]), ids.index(int(row["robot"]))
        if not visible[k, i]:
            continue
        if row["detected"] != "1":
            missed += 1
            continue
        err.append(np.hypot(float(row["x"]) - poses[k, i, 0], float(row["y"]) - poses[k, i, 1]))
    err = np.array(err) * 1000.0
    # Issue 7: within 5 mm (measured: every visible robot found, median 0.65 mm, max 1.2 mm;
    # with the true homography the same detections give median 0.20 mm, so most of it is
    # the board homography's extrapolation beyond the board).
    assert missed == 0 and len(err) == visible.sum()
    assert err.max() < 5.0, err.max()


def test_run_hands_calibrated_colours_to_the_closed_loop(tmp_path, monkeypatch):
    # `visform run --calibration FILE` with [colours]: the loop's tracker gets those
    # classes (and without [colours], the nominal ones).
    s = scenario.load("paper-experiment")
    colours = [(r.front, r.back) for r in s.robots]
    cam = Renderer(s.camera, s.markers, colours, s.effects, 2, arena=s.arena)
    poses = np.array([r.pose for r in s.robots])
    frame = cam.render(poses, 0.0).copy()
    uv = cam.labels(poses)[0]
    robots = [MarkerColours(r.id, r.front, r.back) for r in s.robots]
    fit = cc.calibrate_colours({0: frame}, [cc.Sighting(0, r.id, tuple(p)) for r, p in zip(s.robots, uv)], robots)
    cal = tmp_path / "rig.toml"
    write_table(cal, "colours", fit.classes.to_table())
    import visform.vision.tracker_setup as camera_loop   # where the loop's perception makes its tracker

    seen = []
    real = camera_loop.Tracker

    def spy(*args, **kwargs):
        seen.append(kwargs.get("colour_classes"))
        return real(*args, **kwargs)

    monkeypatch.setattr(camera_loop, "Tracker", spy)
    assert main(["run", "paper-experiment", "--duration", "0.2", "--no-video", "--calibration", str(cal),
                 "--out", str(tmp_path / "run")]) == 0
    assert seen == [fit.classes]
    log = np.genfromtxt(tmp_path / "run" / "log.csv", delimiter=",", names=True)
    assert all(np.isfinite(log[f"mu{i}"]).all() for i in (1, 2, 3))       # every robot seen
    plain = tmp_path / "camera-only.toml"
    write_table(plain, "camera", {"homography": s.camera.homography().tolist()})
    assert main(["run", "paper-experiment", "--duration", "0.1", "--no-video", "--calibration", str(plain),
                 "--out", str(tmp_path / "run2")]) == 0
    assert seen[-1] is None
