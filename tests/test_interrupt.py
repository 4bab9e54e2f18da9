"""Interrupted runs: SIGINT or SIGTERM to a running `visform run` or
`visform track` subprocess leaves every output complete up to the last
finished step -- no half row, summary.json with ``"interrupted": true`` --
with exit status 130 and no traceback. An output directory that cannot be
written is reported before anything runs (exit 2)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.session.track import POSES_HEADER
from visform.io.runlog import log_header
from visform.vision import synthetic as sy

WAIT_S = 60.0    # generous: the child imports OpenCV, pymunk and matplotlib first


def _start(args: list[str]) -> subprocess.Popen:
    # A child started from a non-interactive shell may inherit SIGINT ignored
    # (POSIX background-job rule, which visform respects); restore the default
    # so that the child's Python turns SIGINT into KeyboardInterrupt.
    return subprocess.Popen([sys.executable, "-m", "visform.apps.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for_lines(proc: subprocess.Popen, path: Path, lines: int) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if path.exists() and path.read_bytes().count(b"\n") >= lines:
            return
        if proc.poll() is not None:
            pytest.fail(f"child ended early ({proc.returncode}): {proc.stderr.read()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail(f"{path} never reached {lines} lines")


def _interrupt(proc: subprocess.Popen, sig: int) -> tuple[int, str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=WAIT_S)
    return proc.returncode, out, err


def _complete_csv(path: Path, header: list[str]) -> list[list[str]]:
    """Every line of the file ends with a newline and has the header's fields."""
    raw = path.read_bytes()
    assert raw.endswith(b"\n"), "the last row is cut off"
    rows = list(csv.reader(raw.decode("utf-8").splitlines()))
    assert rows[0] == header
    assert all(len(r) == len(header) for r in rows[1:])
    return rows[1:]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_keeps_complete_outputs(tmp_path, sig):
    out = tmp_path / "out"
    proc = _start(["run", "paper-experiment", "--duration", "600", "--out", str(out)])
    _wait_for_lines(proc, out / "log.csv", 40)
    code, stdout, stderr = _interrupt(proc, sig)
    assert code == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr

    rows = _complete_csv(out / "log.csv", log_header(3))
    t = np.array([float(r[0]) for r in rows])
    np.testing.assert_allclose(np.diff(t), 1 / 30, atol=1e-6)      # one row per step, none missing
    for r in rows:                                                   # every field a number (or an
        [float(x) for x in r if x != ""]                             # empty unmeasured pose)
    summary = json.loads((out / "summary.json").read_text(), parse_constant=pytest.fail)   # strict JSON
    assert summary["interrupted"] is True
    assert summary["steps"] == len(rows) < 18000
    assert summary["frames"] == summary["steps"]
    assert not (out / "summary.json.tmp").exists()
    assert (out / "trajectories.png").stat().st_size > 0 and (out / "errors.png").stat().st_size > 0
    if sig == signal.SIGINT:      # the video was closed properly: it reads back, frame for frame
        cap = cv2.VideoCapture(str(out / "video.mp4"))
        count = 0
        while cap.read()[0]:
            count += 1
        cap.release()
        assert count == summary["steps"]


def test_interrupted_npz_run_is_a_complete_log(tmp_path):
    """log.npz is laid out for the planned 600 s; an interrupt after a few
    seconds compacts it to the steps done: numpy reads every column, one row a
    step, as many as the summary counts."""
    out = tmp_path / "out"
    proc = _start(["run", "paper-sim1", "--duration", "600", "--no-video", "--log-format", "npz",
                   "--out", str(out)])
    deadline = time.monotonic() + WAIT_S
    while not (out / "log.npz.part").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(1.0)                                                  # some blocks written
    code, _, stderr = _interrupt(proc, signal.SIGINT)
    assert code == 130, stderr
    assert not (out / "log.npz.part").exists()
    summary = json.loads((out / "summary.json").read_text())
    z = np.load(out / "log.npz")
    assert list(z.files) == log_header(3)
    t = z["t"]
    assert summary["interrupted"] is True and 0 < len(t) == summary["steps"]
    np.testing.assert_allclose(np.diff(t), summary["duration"] / summary["steps"], rtol=1e-9)


@pytest.fixture(scope="module")
def long_folder(tmp_path_factory):
    """An image folder of 4000 frames (hard links to 4 PNGs) and its markers file."""
    d = tmp_path_factory.mktemp("track")
    frames = d / "frames"
    frames.mkdir()
    colours = [((220, 40, 40), (235, 215, 40)), ((40, 90, 220), (40, 200, 60))]
    for k in range(4):
        f = sy.floor((320, 240))
        sy.draw_robots(f, np.array([[100.0 + 3 * k, 80.0], [200.0, 150.0]]), np.array([0.2, -1.0]), colours)
        cv2.imwrite(str(d / f"src_{k}.png"), f)
    for i in range(4000):
        os.link(d / f"src_{i % 4}.png", frames / f"img_{i:05d}.png")
    markers = d / "markers.json"
    robots = [{"id": rid, "front": list(f), "back": list(b)} for rid, (f, b) in zip((7, 9), colours)]
    markers.write_text(json.dumps({"robots": robots}))
    return frames, markers


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_track_keeps_whole_frames(tmp_path, long_folder, sig):
    frames, markers = long_folder
    out = tmp_path / "out"
    proc = _start(["track", str(frames), "--markers", str(markers), "--out", str(out)])
    _wait_for_lines(proc, out / "poses.csv", 60)
    code, _, stderr = _interrupt(proc, sig)
    assert code == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    rows = _complete_csv(out / "poses.csv", list(POSES_HEADER))
    assert len(rows) % 2 == 0 and len(rows) < 8000                   # whole frames (2 robots each)
    assert [int(r[0]) for r in rows] == [k // 2 for k in range(len(rows))]
    assert [r[2] for r in rows] == ["7", "9"] * (len(rows) // 2)


def test_unwritable_output_directory_is_reported_before_the_run(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    proc = subprocess.run([sys.executable, "-m", "visform.apps.cli", "run", "paper-sim1", "--no-video",
                           "--out", str(blocker / "out")], capture_output=True, text=True, timeout=WAIT_S)
    assert proc.returncode == 2
    assert proc.stderr.startswith("visform: error: --out ") and proc.stderr.count("\n") == 1
    assert "cannot write" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""                                          # nothing ran
