"""Several cameras calibrated into one floor frame (`visform calibrate camera`
with one --points CSV per camera): the [[cameras]] list, the overlap and
disagreement report, the two cameras' estimates of the same robots across
their overlap, and the bad input of several cameras."""

from __future__ import annotations

import re

import numpy as np
import pytest
from floor_helpers import SIZE, clicked_points, two_camera_scenario

from visform.apps import cli
from visform.calibrate.file import read_calibration, write_table
from visform.calibrate.floor import overlap_area, view_outline
from visform.camera.homography import project
from visform.camera.render import Renderer
from visform.common.tables import load_toml
from visform.estimation.spec import EstimationSpec
from visform.session.resolver import resolve
from visform.sim.perception import Perception


def test_two_cameras_calibrated_into_one_floor_agree_within_3_mm_across_their_overlap(tmp_path, capsys):
    s = two_camera_scenario()
    csvs = clicked_points(s, tmp_path)
    out = tmp_path / "cal.toml"
    argv = ["calibrate", "camera", "--points", csvs[0], "--points", csvs[1], "--image-size", "1280", "720",
            "--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    cal = read_calibration(out)
    assert [c.id for c in cal.cameras] == [1, 2] and all(c.image_size == SIZE for c in cal.cameras)
    # the report: the overlap's area, the shared floor marks' disagreement
    m = re.search(r"cameras 1 and 2: overlap ([0-9.]+) m\^2; (\d+) floor points seen by both: "
                  r"disagreement RMS ([0-9.]+) mm, max ([0-9.]+) mm", printed)
    assert m, printed
    true_outlines = [view_outline(c.homography(), c.size) for c in s.cameras]
    assert float(m.group(1)) == pytest.approx(overlap_area(*true_outlines), abs=0.02)   # the true views'
    # the shared marks' disagreement holds both cameras' click noise: 0.3 px at ~2.4 mm/px each, a
    # difference of 0.3 * 2.4 * 2 = 1.44 mm RMS (2-D) from the clicks alone; bound 2 mm
    assert int(m.group(2)) >= 8 and float(m.group(3)) <= 2.0

    # robots across the overlap, rendered by each true camera and tracked through each calibration
    rig = resolve(s, calibration=out)
    colours = [(r.front, r.back) for r in s.robots]
    rng = np.random.default_rng(7)
    truth = [np.column_stack([np.linspace(-0.55, 0.55, 3) + 0.05 * k - 0.12,
                              np.array([-0.55, 0.05, 0.6]) - 0.1 * (k % 3),
                              rng.uniform(-np.pi, np.pi, 3)]) for k in range(6)]   # 18 robots in the overlap
    seen = []
    for i, cam in enumerate(s.cameras):
        renderer = Renderer(cam, s.markers, colours, s.effects, s.seed, arena=s.arena)
        perception = Perception.of_rig(rig, 1 / 30, EstimationSpec(), camera=i, world=True)
        world = []
        for poses in truth:
            est = perception.update(renderer.render(poses, 0.0))
            assert est.detections.detected.all()
            world.append(est.world[:, :2].copy())              # measured (not filtered) floor positions
        seen.append(np.concatenate(world))
    gap = np.linalg.norm(seen[0] - seen[1], axis=1) * 1000.0
    assert gap.max() <= 3.0, gap                                      # the bound
    for xy in seen:                                                   # and each near the truth
        assert np.linalg.norm(xy - np.concatenate(truth)[:, :2], axis=1).max() <= 0.003


def test_view_outlines_and_areas_against_closed_forms():
    """A camera looking straight down sees a rectangle: (w/f h) x (h_px/f h);
    areas counted on the 2 mm raster hold within a cell's width along the
    edges that cross the floor (3 m long: 0.006 m^2 a cell; bound 0.01 per
    two such edges)."""
    from visform.camera.spec import CameraSpec

    cam = CameraSpec(width=800, height_px=600, focal_px=400.0, height=2.0, position=(0.5, 0.0))
    outline = view_outline(cam.homography(), cam.size)
    assert outline[:, 0].min() == pytest.approx(0.5 - 2.0, abs=1e-9) and outline[:, 1].max() == pytest.approx(1.5)
    other = view_outline(CameraSpec(width=800, height_px=600, focal_px=400.0, height=2.0,
                                    position=(2.5, 0.0)).homography(), cam.size)
    assert overlap_area(outline, other) == pytest.approx(2.0 * 3.0, abs=0.01)     # x in [0.5, 2.5], y in +-1.5
    assert overlap_area(outline, outline) == pytest.approx(4.0 * 3.0, abs=0.02)


def test_one_camera_at_a_time_into_the_list_keeps_the_others(tmp_path, capsys):
    s = two_camera_scenario()
    csvs = clicked_points(s, tmp_path)
    out = tmp_path / "cal.toml"
    write_table(out, "robots.1", {"Kv": 0.0119, "Tv": 0.132, "Kphi": 0.17, "Tphi": 0.365})
    assert cli.main(["calibrate", "camera", "--points", csvs[0], "--image-size", "1280", "720",
                     "--out", str(out)]) == 0                      # the one-camera command: [camera]
    assert "camera" in load_toml(out)
    assert cli.main(["calibrate", "camera", "--points", csvs[1], "--ids", "2", "--image-size", "1280", "720",
                     "--out", str(out)]) == 0                      # camera 2 added: [camera] becomes camera 1
    data = load_toml(out)
    assert "camera" not in data and [c["id"] for c in data["cameras"]] == [1, 2] and "robots" in data
    assert "disagreement not measured" in capsys.readouterr().out   # camera 1's points are not in this run
    first = read_calibration(out).camera_of(1).homography.copy()
    assert cli.main(["calibrate", "camera", "--points", csvs[1], "--ids", "2", "--out", str(out)]) == 0
    cal = read_calibration(out)
    assert [c.id for c in cal.cameras] == [1, 2]
    np.testing.assert_array_equal(cal.camera_of(1).homography, first)


@pytest.mark.parametrize("extra, message", [
    (["--ids", "1", "1"], "--ids: camera id 1 is given twice"),
    (["--ids", "1"], "--ids: 1 ids for 2 cameras"),
    (["--image-size", "1280", "720", "--image-size", "640", "480", "--image-size", "1", "1"],
     "--image-size: given 3 times for 2 cameras"),
    (["--distortion", "a.toml", "--distortion", "b.toml", "--distortion", "c.toml"],
     "--distortion: given 3 times for 2 cameras"),
])
def test_bad_several_camera_input_is_one_line_exit_2(tmp_path, capsys, extra, message):
    s = two_camera_scenario()
    csvs = clicked_points(s, tmp_path)
    code = cli.main(["calibrate", "camera", "--points", csvs[0], "--points", csvs[1], *extra,
                     "--out", str(tmp_path / "o.toml")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1


def test_the_one_camera_command_into_a_camera_list_asks_for_its_id(tmp_path, capsys):
    s = two_camera_scenario()
    csvs = clicked_points(s, tmp_path)
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--points", *csvs[:1], "--points", csvs[1], "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli.main(["calibrate", "camera", "--points", csvs[0], "--out", str(out)]) == 2
    assert "has a [[cameras]] list (ids 1, 2): give --ids N" in capsys.readouterr().err


def test_a_board_seen_by_both_cameras_at_once_puts_them_in_one_floor_frame(tmp_path, capsys):
    """One picture per camera of a board lying in their overlap at a known
    pose: both homographies in the board's floor frame; the cameras agree
    within 3 mm over the board and 0.2 m around it (further away, one view
    of a board extrapolates: floor points spread over each view do better)."""
    import cv2

    from visform.camera.board import BoardSpec, render_board
    from visform.camera.homography import unproject

    s = two_camera_scenario()
    spec = BoardSpec(9, 6, 0.08, origin=(-0.4, -0.3), angle_deg=3.0)
    (tmp_path / "board.toml").write_text("cols = 9\nrows = 6\nsquare = 0.08\norigin = [-0.4, -0.3]\n"
                                         "angle_deg = 3.0\n")
    views = []
    for cam in s.cameras:
        cv2.imwrite(str(tmp_path / f"board{cam.id}.png"), render_board(spec, cam.homography(), cam.size))
        views.append(str(tmp_path / f"board{cam.id}.png"))
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--board", views[0], "--floor", views[0], "--board", views[1],
                     "--floor", views[1], "--board-spec", str(tmp_path / "board.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    m = re.search(r"cameras 1 and 2: overlap [0-9.]+ m\^2; 54 floor points seen by both: disagreement RMS "
                  r"([0-9.]+) mm", printed)
    assert m and float(m.group(1)) <= 3.0, printed
    cal = read_calibration(out)
    gx, gy = np.meshgrid(np.linspace(-0.6, 0.44, 14), np.linspace(-0.5, 0.3, 11))     # the corners +- 0.2 m
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    seen = [unproject(c.homography, c.lens.undistort(project(true.homography(), xy)))
            for c, true in zip(cal.cameras, s.cameras)]
    assert np.linalg.norm(seen[0] - seen[1], axis=1).max() <= 0.003
