"""A scenario's [board] table lays a chessboard on the synthetic floor, so the
whole camera calibration runs from the command line."""

import json

import numpy as np

from visform.apps.cli import main
from visform.calibrate.file import read_calibration
from visform.camera.homography import project
from visform.sim import scenario


def test_board_scenario_renders_a_board_that_calibrates_the_camera(tmp_path):
    spec = scenario.builtin_path("paper-experiment").read_text()
    board_toml = (scenario.builtin_path("paper-experiment").parents[2] / "calibration" / "board.toml")
    text = spec + "\n[board]\n" + "\n".join(
        line for line in board_toml.read_text().splitlines() if not line.startswith("#")) + "\n"
    path = tmp_path / "rig.toml"
    path.write_text(text)
    s = scenario.load(str(path))
    assert s.board is not None and (s.board.cols, s.board.rows) == (9, 6)
    assert main(["dataset", "make", str(path), "--out", str(tmp_path / "ds"), "--frames", "1"]) == 0
    frame = tmp_path / "ds" / "frames" / "000000.png"
    assert main(["calibrate", "camera", "--board", str(frame), "--board-spec", str(board_toml),
                 "--out", str(tmp_path / "cal.toml")]) == 0
    H = read_calibration(tmp_path / "cal.toml").camera.homography
    truth = s.camera.homography()
    # Reference: the scenario's own camera. Tolerance 0.5 px over the view.
    xy = np.random.default_rng(0).uniform([-0.5, -0.4], [0.5, 0.4], size=(50, 2))
    assert np.max(np.linalg.norm(project(H, xy) - project(truth, xy), axis=1)) < 0.5
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    assert meta["width"] == 640
