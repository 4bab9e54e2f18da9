"""`visform track` on image folders: poses.csv exactly as the spec fixes it, and
exit-2 errors for malformed sources and marker files."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.session.track import POSES_HEADER
from visform.vision import synthetic as sy

RED, YELLOW, BLUE, GREEN = (220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60)
COLOURS = [(RED, YELLOW), (BLUE, GREEN)]
MARKERS = {"robots": [{"id": 7, "front": list(RED), "back": list(YELLOW)},
                      {"id": 9, "front": list(BLUE), "back": list(GREEN)}]}


@pytest.fixture()
def folder(tmp_path):
    """Eight PNG frames: robot 7 moving right, robot 9 only in frames 0-3."""
    d = tmp_path / "frames"
    d.mkdir()
    truth = []
    for k in range(8):
        uv = np.array([[60.0 + 3 * k, 80.0], [150.0, 60.0]])
        hd = np.array([0.2, -1.0])
        f = sy.floor((200, 150))
        n = 2 if k < 4 else 1
        sy.draw_robots(f, uv[:n], hd[:n], COLOURS[:n])
        cv2.imwrite(str(d / f"img_{k:03d}.png"), f)
        truth.append((uv, hd))
    return d, truth


def write_markers(tmp_path, data):
    p = tmp_path / "markers.json"
    p.write_text(json.dumps(data))
    return p


def test_track_image_folder_writes_poses_csv(folder, tmp_path, capsys):
    d, truth = folder
    out = tmp_path / "out"
    assert main(["track", str(d), "--markers", str(write_markers(tmp_path, MARKERS)), "--out", str(out)]) == 0
    with (out / "poses.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == POSES_HEADER
    body = rows[1:]
    assert len(body) == 8 * 2
    for k in range(8):
        r7, r9 = body[2 * k], body[2 * k + 1]
        assert (r7[0], r7[2], r9[2]) == (str(k), "7", "9")
        assert float(r7[1]) == pytest.approx(k / 30.0, abs=1e-6)   # image folders play at 30 frames/s
        uv, hd = truth[k]
        assert r7[3] == "1"
        assert abs(float(r7[4]) - uv[0, 0]) < 0.2 and abs(float(r7[5]) - uv[0, 1]) < 0.2  # < clean p95 0.4 px
        assert abs(float(r7[6]) - hd[0]) < np.radians(1.0)        # clean frames: tracker target p95 1.5 deg
        assert all(x != "" for x in r7[7:])                 # filtered estimate and rates
        if k < 4:
            assert r9[3] == "1"
        else:                                               # gone: raw columns empty
            assert r9[3] == "0" and r9[4:7] == ["", "", ""]


def test_track_video_flag_writes_annotated_video(folder, tmp_path):
    d, _ = folder
    out = tmp_path / "out"
    assert main(["track", str(d), "--markers", str(write_markers(tmp_path, MARKERS)),
                 "--out", str(out), "--video"]) == 0
    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8


def run_err(argv, capsys):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_image_folder_needs_markers(folder, capsys):
    d, _ = folder
    assert "--markers" in run_err(["track", str(d)], capsys)


@pytest.mark.parametrize("data,field", [
    ({"robot": []}, "robots: missing"),
    ({"robots": [{"id": 1, "front": [1, 2, 3]}]}, "robots[0].back: missing"),
    ({"robots": [{"id": 1, "front": [1, 2], "back": [3, 2, 1]}]}, "robots[0].front"),
])
def test_bad_markers_file_names_file_and_field(folder, tmp_path, capsys, data, field):
    d, _ = folder
    m = write_markers(tmp_path, data)
    err = run_err(["track", str(d), "--markers", str(m), "--out", str(tmp_path / "o")], capsys)
    assert str(m) in err and field in err


def test_malformed_json_markers(folder, tmp_path, capsys):
    d, _ = folder
    m = tmp_path / "markers.json"
    m.write_text("{not json")
    assert "malformed JSON" in run_err(["track", str(d), "--markers", str(m)], capsys)


def test_corrupt_and_odd_sized_frames(folder, tmp_path, capsys):
    d, _ = folder
    m = str(write_markers(tmp_path, MARKERS))
    (d / "img_004.png").write_bytes(b"not a png")
    assert "img_004.png: cannot read" in run_err(["track", str(d), "--markers", m, "--out", str(tmp_path / "o")],
                                                  capsys)
    cv2.imwrite(str(d / "img_004.png"), np.zeros((10, 10, 3), np.uint8))
    assert "expected 200x150" in run_err(["track", str(d), "--markers", m, "--out", str(tmp_path / "o")], capsys)


def test_missing_and_empty_sources(tmp_path, capsys):
    assert "no such file or folder" in run_err(["track", str(tmp_path / "nope")], capsys)
    (tmp_path / "empty").mkdir()
    assert "no images" in run_err(["track", str(tmp_path / "empty")], capsys)
