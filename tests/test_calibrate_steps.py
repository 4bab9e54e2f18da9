"""`visform calibrate camera` in steps: each step replaces the parts of the
camera's table it fits (the lens: camera_matrix, distortion, ..., line_rms_px,
fixed, note; the homography: homography, reprojection_rms_*, points, source)
and keeps the others, and says which; a new lens alone over a homography
fitted through another lens is refused (it would be wrong through the new
one). One [camera] and a [[cameras]] list (--ids) alike."""

from __future__ import annotations

import numpy as np
import pytest

from visform.apps import cli
from visform.calibrate.camera import PART_KEYS
from visform.calibrate.file import read_calibration
from visform.camera.homography import project, unproject
from visform.common.tables import load_toml
from visform.sim import scenario

S = scenario.load("wide-lens")                  # 1280x720, k1 = -0.3, k2 = 0.1, f = 800 px
TRUTH, H_TRUE = S.camera.lens(), S.camera.homography()
CORNERS = np.array([[20.0, 20.0], [1260.0, 20.0], [20.0, 700.0], [1260.0, 700.0]])


def _files(tmp_path, seed=5):
    """lines.csv (4 floor lines near the view's edges) and pts.csv (12 floor
    points), raw px with 0.3 px click noise, from the true wide-lens camera."""
    rng = np.random.default_rng(seed)
    segs = [((-1.3, 0.6), (1.3, 0.6)), ((-1.3, -0.62), (1.3, -0.62)), ((-1.3, -0.7), (-1.3, 0.7)),
            ((1.25, -0.7), (1.25, 0.7))]
    rows = []
    for i, (a, b) in enumerate(segs):
        t = np.linspace(0, 1, 12)[:, None]
        raw = TRUTH.distort(project(H_TRUE, np.array(a) * (1 - t) + np.array(b) * t)) + rng.normal(0, 0.3, (12, 2))
        ok = (raw[:, 0] > 0) & (raw[:, 0] < 1279) & (raw[:, 1] > 0) & (raw[:, 1] < 719)
        rows += [f"{i + 1},{u:.3f},{v:.3f}\n" for u, v in raw[ok]]
    (tmp_path / "lines.csv").write_text("line,u,v\n" + "".join(rows))
    xy = np.array([[x, y] for x in (-1.0, -0.3, 0.3, 1.0) for y in (-0.5, 0.0, 0.5)])
    uv = TRUTH.distort(project(H_TRUE, xy)) + rng.normal(0, 0.3, (len(xy), 2))
    (tmp_path / "pts.csv").write_text("x,y,u,v\n" + "".join(f"{a},{b},{u:.3f},{v:.3f}\n"
                                                            for (a, b), (u, v) in zip(xy, uv)))
    return str(tmp_path / "lines.csv"), str(tmp_path / "pts.csv")


LINES = ["--image-size", "1280", "720", "--focal-px", "800"]


def _corner_error_m(cam) -> float:
    """The calibration's floor point of the frame's corners against the true camera's (m)."""
    truth = unproject(H_TRUE, TRUTH.undistort(CORNERS))
    return float(np.linalg.norm(unproject(cam.homography, cam.lens.undistort(CORNERS)) - truth, axis=1).max())


def _lens_keys(table: dict) -> dict:
    return {k: v for k, v in table.items() if k in PART_KEYS["lens"]}


def test_lines_then_points_keeps_the_plumb_line_fit(tmp_path, capsys):
    """--lines alone, then --points (with --distortion OUT, or without: the
    file's lens is kept and the points are undistorted through it): the lens's
    keys come through unchanged, line_rms_px, fixed and note included, and
    the two ways give the same homography; the frame's corners within 5 mm of
    the truth (the one-step --lines --points bound of test_calibrate_lens)."""
    lines, pts = _files(tmp_path)
    out = tmp_path / "cal.toml"
    out.write_text("[roi]\npolygon = [[0, 0], [1279, 0], [1279, 719], [0, 719]]\n")
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--out", str(out)]) == 0
    assert "added the lens; no homography: add --points CSV for one" in capsys.readouterr().out
    lens_only = load_toml(out)["camera"]
    assert {"line_rms_px", "fixed", "note"} <= set(lens_only)
    written = {}
    for how in ("with", "without"):
        out2 = tmp_path / f"cal-{how}.toml"
        out2.write_text(out.read_text())
        extra = ["--distortion", str(out2)] if how == "with" else []
        assert cli.main(["calibrate", "camera", "--points", pts, *extra, "--out", str(out2)]) == 0
        printed = capsys.readouterr().out
        assert "added the homography; kept the lens (camera_matrix, distortion, lens_model, image_size, " \
               "line_rms_px, fixed, note), the points undistorted through it" in printed, printed
        data = load_toml(out2)
        assert _lens_keys(data["camera"]) == _lens_keys(lens_only) and "roi" in data
        assert data["camera"]["source"] == pts
        written[how] = read_calibration(out2).camera
        assert _corner_error_m(written[how]) <= 0.005
    assert np.array_equal(written["with"].homography, written["without"].homography)


def test_points_then_lines_alone_is_refused_and_leaves_the_file(tmp_path, capsys):
    """A homography fitted on raw pixels, then --lines alone: refused in one
    line naming the file, the camera and the points to add; the file is left
    as it was. With --points again both are replaced, and rerunning the same
    --lines alone then keeps that homography (the same lens)."""
    lines, pts = _files(tmp_path)
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--points", pts, "--image-size", "1280", "720", "--out", str(out)]) == 0
    before = out.read_text()
    capsys.readouterr()
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and f"{out}: [camera]: its homography was fitted through no lens (raw " \
        f"pixels) and would be wrong through this one: give --points CSV too (the floor points it was fitted " \
        f"on, {pts})" in err
    assert out.read_text() == before
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--points", pts, "--out", str(out)]) == 0
    assert "replaced the homography" in capsys.readouterr().out
    both = load_toml(out)["camera"]
    assert _corner_error_m(read_calibration(out).camera) <= 0.005
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--out", str(out)]) == 0
    assert "replaced the lens; kept the homography (homography, reprojection_rms_px, reprojection_rms_mm, " \
           "points, source)" in capsys.readouterr().out
    assert load_toml(out)["camera"] == both


def test_distortion_from_another_file_brings_its_fit_keys(tmp_path, capsys):
    """--points --distortion OTHER: the lens and how it was fitted (note,
    fixed, line_rms_px) come from OTHER's camera, replacing the file's."""
    lines, pts = _files(tmp_path)
    other, out = tmp_path / "lens.toml", tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--out", str(other)]) == 0
    assert cli.main(["calibrate", "camera", "--points", pts, "--image-size", "1280", "720", "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli.main(["calibrate", "camera", "--points", pts, "--distortion", str(other), "--out", str(out)]) == 0
    assert f"added the lens (from {other}); replaced the homography" in capsys.readouterr().out
    assert _lens_keys(load_toml(out)["camera"]) == _lens_keys(load_toml(other)["camera"])


def test_several_cameras_merge_per_id(tmp_path, capsys):
    """[[cameras]]: camera 2's lens by --lines --ids 2, then its homography by
    --points --ids 2: camera 2 keeps its plumb-line keys, camera 1 (and its
    place in the list) is untouched; camera 2's lens alone over that
    homography fitted through it is kept, a different lens refused."""
    lines, pts = _files(tmp_path)
    (tmp_path / "b").mkdir()
    lines2, _ = _files(tmp_path / "b", seed=6)
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", "--points", pts, "--ids", "1", "--image-size", "1280", "720",
                     "--out", str(out)]) == 0
    camera1 = load_toml(out)["cameras"][0]
    assert cli.main(["calibrate", "camera", "--lines", lines, *LINES, "--ids", "2", "--out", str(out)]) == 0
    assert cli.main(["calibrate", "camera", "--points", pts, "--ids", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "camera 2: added the homography; kept the lens (" in printed
    cams = load_toml(out)["cameras"]
    assert [c["id"] for c in cams] == [1, 2] and cams[0] == camera1
    assert {"line_rms_px", "fixed", "note", "homography"} <= set(cams[1])
    assert _corner_error_m(read_calibration(out).camera_of(2)) <= 0.005
    assert cli.main(["calibrate", "camera", "--lines", lines2, *LINES, "--ids", "2", "--out", str(out)]) == 2
    assert f"{out}: camera 2: its homography was fitted through another lens" in capsys.readouterr().err
    assert load_toml(out)["cameras"] == cams


@pytest.mark.parametrize("first", ["points", "lines"])
def test_board_replaces_both_parts(tmp_path, capsys, first):
    """--board fits the lens and the homography: both replaced, whatever the file held."""
    import cv2

    from visform.camera.board import render_board_view
    from visform.apps.dataset_make import board_view_poses
    from visform.camera.render import Renderer
    from visform.camera.spec import EffectsSpec

    lines, pts = _files(tmp_path)
    out = tmp_path / "cal.toml"
    argv = ["--points", pts, "--image-size", "1280", "720"] if first == "points" else ["--lines", lines, *LINES]
    assert cli.main(["calibrate", "camera", *argv, "--out", str(out)]) == 0
    views = tmp_path / "views"
    views.mkdir()
    rng = np.random.default_rng(1)
    for k, (r, t) in enumerate(board_view_poses(6, S.board, rng)):
        cv2.imwrite(str(views / f"v{k}.png"), render_board_view(S.board, TRUTH.K, r, t, S.camera.size, TRUTH))
    floor = Renderer(S.camera, S.markers, [], EffectsSpec(), 1, arena=S.arena, board=S.board)
    cv2.imwrite(str(tmp_path / "floor.png"), floor.render(np.zeros((0, 3)), 0.0))
    spec = tmp_path / "board.toml"
    b = S.board
    spec.write_text(f"cols = {b.cols}\nrows = {b.rows}\nsquare = {b.square}\norigin = [{b.origin[0]}, "
                    f"{b.origin[1]}]\nangle_deg = {b.angle_deg}\n")
    capsys.readouterr()
    assert cli.main(["calibrate", "camera", "--board", str(views), "--floor", str(tmp_path / "floor.png"),
                     "--board-spec", str(spec), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    said = "added the lens; replaced the homography" if first == "points" else "replaced the lens; added the homography"
    assert f"wrote [camera] to {out}: {said}" in printed, printed
    camera = load_toml(out)["camera"]
    assert "line_rms_px" not in camera and "view_rms_px" in camera and camera["source"] == str(views)
