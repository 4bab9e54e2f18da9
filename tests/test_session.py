"""The session layer: one resolver of the rig, one driver of a run.

- a scenario's ``calibration`` key and the same file passed as
  ``calibration=`` (``--calibration``) give the same run, and the file
  reaches every consumer: the controller's motor models and the safety
  filter's obstacles (the key alone used to reach only the camera's sensing);
- ``visform track`` reads its calibration file once;
- the resolver's precedence: explicit files over the calibration over the
  scenario or the source.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from visform.apps.cli import main
from visform.calibrate.file import dumps
from visform.camera.homography import project
from visform.common.errors import InputError
from visform.session.driver import run
from visform.session.resolver import resolve
from visform.sim import scenario
from visform.sim.loop import build_parts

EXAMPLE = Path(__file__).parents[1] / "calibration" / "example.toml"
DATASETS = Path(__file__).parents[1] / "datasets"


def _calibration(tmp_path: Path) -> Path:
    """The example calibration with motor models unlike the scenario's
    (Kv 30 % higher), so a run that reads them behaves differently."""
    data = tomllib.loads(EXAMPLE.read_text())
    for table in data["robots"].values():
        table["Kv"] *= 1.3
    path = tmp_path / "cal.toml"
    path.write_text(dumps(data))
    return path


def _with_key(tmp_path: Path, extra: dict | None = None) -> scenario.Scenario:
    data = tomllib.loads(scenario.builtin_path("paper-experiment").read_text())
    data.update({"calibration": "cal.toml", "duration": 2.0, **(extra or {})})
    path = tmp_path / "keyed.toml"
    path.write_text(dumps(data))
    return scenario.load(str(path))


def _errors(out: Path) -> np.ndarray:
    rows = np.genfromtxt(out / "log.csv", delimiter=",", names=True)
    return np.column_stack([rows[f"e{k}"] for k in range(1, 7)])


def test_a_scenarios_calibration_key_is_the_same_as_the_flag(tmp_path):
    _calibration(tmp_path)
    keyed = _with_key(tmp_path)
    plain = scenario.load("paper-experiment").with_overrides(duration=2.0)
    run(keyed, tmp_path / "key", video=False, figures=False, progress=False)
    run(plain, tmp_path / "flag", video=False, figures=False, progress=False, calibration=tmp_path / "cal.toml")
    run(plain, tmp_path / "none", video=False, figures=False, progress=False)
    key, flag, none = (_errors(tmp_path / d) for d in ("key", "flag", "none"))
    # the same computation in one process: equal to the log's 9 digits
    np.testing.assert_allclose(key, flag, rtol=1e-8, atol=1e-6)
    # and the file did something: the controller's belief changed the voltages, so the errors (px)
    assert np.nanmax(np.abs(key - none)) > 0.01


def test_the_key_reaches_the_safety_filter_and_the_motor_models(tmp_path):
    _calibration(tmp_path)
    obstacles = {"safety": {"enabled": True, "distance": 40.0, "margin": 10.0,
                            "obstacles": [{"shape": "circle", "centre": [0.6, 0.45], "radius": 0.03}]}}
    keyed = _with_key(tmp_path, obstacles)
    parts = build_parts(keyed, resolve(keyed), None, video=False, log_format=None)
    assert parts.safety is not None and parts.safety.obstacles.count == 1
    H = np.array(tomllib.loads(EXAMPLE.read_text())["camera"]["homography"])
    np.testing.assert_allclose(parts.safety.obstacles.circles[0], project(H, np.array([[0.6, 0.45]]))[0],
                               atol=1e-9)                       # placed through the file's homography
    assert parts.controller.laws.Kv[0] == pytest.approx(1.3 * 0.0119613)     # the file's, not the scenario's
    parts.sensing.close()
    unkeyed = scenario.parse({**tomllib.loads(scenario.builtin_path("paper-experiment").read_text()),
                              **obstacles}, "x.toml")
    with pytest.raises(InputError, match="needs a calibration file's homography"):
        build_parts(unkeyed, resolve(unkeyed), None, video=False, log_format=None)


def test_track_reads_the_calibration_once(tmp_path, monkeypatch):
    import visform.calibrate.file as calfile

    cal = tmp_path / "cal.toml"
    shutil.copy(EXAMPLE, cal)
    reads = []
    load = calfile.load_toml
    monkeypatch.setattr(calfile, "load_toml", lambda path: reads.append(Path(path)) or load(path))
    assert main(["track", str(DATASETS / "clean"), "--calibration", str(cal), "--out", str(tmp_path / "t")]) == 0
    assert reads == [cal]
    header = (tmp_path / "t" / "poses.csv").read_text().splitlines()[0]
    assert header.endswith("x,y,theta,x_f,y_f,theta_f")     # the calibration's homography was used


def test_precedence_markers_file_over_calibration_over_source(tmp_path):
    from visform.io.sources import open_source

    source = open_source(str(DATASETS / "vss-dots"))
    assert resolve(source=source).marker.model == "dots"                    # the dataset's meta.json
    cal = tmp_path / "cal.toml"
    cal.write_text(dumps({"markers": {"model": "halves", "units": "px", "tag_length": 20, "tag_width": 10}}))
    assert resolve(source=source, calibration=cal).marker.model == "halves"   # the file over the source
    markers = tmp_path / "markers.json"
    markers.write_text('{"marker": {"model": "bars", "units": "px", "bar_length": 20, "bar_width": 6, '
                       '"bar_offset": 10}, "robots": [{"id": 7, "front": [255, 0, 0], "back": [0, 0, 255]}]}')
    rig = resolve(source=source, calibration=cal, markers=markers)            # the flag over the file
    assert rig.marker.model == "bars" and rig.ids == [7]


def test_a_missing_markers_file_names_the_flag(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    import cv2

    cv2.imwrite(str(folder / "000.png"), np.zeros((48, 64, 3), np.uint8))
    assert main(["track", str(folder), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert "--markers: a markers file is needed" in err and "Traceback" not in err


def test_readme_track_example_runs(tmp_path):
    """The README's "Tracking as a function" example, on the shipped clean dataset."""
    import re
    import subprocess
    import sys

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme[readme.index("**Tracking as a function.**"):readme.index("## Scenario files")]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    (tmp_path / "datasets").symlink_to(DATASETS)
    p = subprocess.run([sys.executable, "-c", "import visform\n" + code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    frames, detections = (int(x) for x in re.findall(r"(\d+) (?:frames|detections)", p.stdout))
    rows = (tmp_path / "runs" / "clean-track" / "poses.csv").read_text().splitlines()[1:]
    assert len(rows) == 3 * frames and frames > 0, p.stdout                 # a row per frame and robot
    assert detections == sum(r.split(",")[3] == "1" for r in rows) > 0      # what it wrote, it counted
