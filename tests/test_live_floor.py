"""Several cameras on a live rig, all on 127.0.0.1 and bounded: `visform rig`
serving each camera of a two-camera scenario as its own MJPEG stream, and
`visform live URL URL` against it converging as `visform run` of the same
scenario does; bad input of several live sources is one line, exit 2."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import cv2
import numpy as np
import pytest
from floor_helpers import live_scenario
from rig_helpers import Rig, rows

from visform.apps import cli
from visform.io.runlog import settle_time
from visform.report.overlay import open_writer
from visform.sim import scenario


@pytest.mark.slow
def test_the_rig_serves_each_camera_as_its_own_stream(tmp_path):
    path = live_scenario(tmp_path)
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", duration=30, scenario=path)
    try:
        frames = []
        for url in rig.cameras:
            assert url.startswith("http://127.0.0.1:")
            cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG)
            ok, frame = cap.read()
            cap.release()
            assert ok and frame.shape == (360, 480, 3) and frame.std() > 5
            frames.append(frame.astype(float))
        # two views, not one stream twice: the robots start in camera 1's view only (x < -0.3 m)
        assert (np.abs(frames[0] - frames[1]).max(axis=2) > 60).sum() > 200
        st = [rig.status(0), rig.status(1)]
        assert all("owners" in x and len(x["frames_per_camera"]) == 2 for x in st)
        report = rig.stop()
    finally:
        rig.kill()
    assert len(report["frames_per_camera"]) == 2 and min(report["frames_per_camera"]) > 0
    assert len(report["streams"]) == 2


@pytest.mark.slow
def test_live_with_two_streams_converges_as_run_does(tmp_path):
    path = live_scenario(tmp_path)
    s = scenario.load(path)
    ref = subprocess.run([sys.executable, "-m", "visform", "run", path, "--no-video", "--out", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    run_summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", duration=90, scenario=path)
    poses = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)         # the published floor poses
    poses.bind(("127.0.0.1", 0))
    poses.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        proc = subprocess.run([sys.executable, "-m", "visform", "live", *rig.cameras, "--scenario", path,
                               "--link", rig.link, "--out", str(tmp_path / "live"), "--no-video",
                               "--publish", f"udp://127.0.0.1:{poses.getsockname()[1]}"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        rig.stop()
        poses.setblocking(False)
        published = []
        while True:
            try:
                published.append(json.loads(poses.recv(65536)))
            except BlockingIOError:
                break
    finally:
        poses.close()
        rig.kill()
    summary = json.loads((tmp_path / "live" / "summary.json").read_text())
    live = summary["live"]
    assert live["sources"] == rig.cameras and [c["id"] for c in live["cameras"]] == [1, 2]
    # both cameras fed most steps (on a loaded machine a frame now and then comes too late for its step)
    assert all(c["frames_taken"] > 0.6 * summary["steps"] for c in live["cameras"]), live["cameras"]
    assert len(published) >= 0.9 * summary["steps"] and all(len(m["robots"]) == s.n for m in published)
    log = rows(tmp_path / "live" / "log.csv")
    norms = np.linalg.norm(np.column_stack([log[f"e{k}"] for k in range(1, 2 * s.n + 1)]), axis=1)
    ref_log = rows(tmp_path / "run" / "log.csv")
    ref_norms = np.linalg.norm(np.column_stack([ref_log[f"e{k}"] for k in range(1, 2 * s.n + 1)]), axis=1)
    ref_settle = settle_time(ref_log["t"], ref_norms)
    assert ref_settle is not None and ref_settle == pytest.approx(run_summary["settle_time"])
    assert summary["settle_time"] is not None and summary["settle_time"] <= 1.3 * ref_settle, \
        (summary["settle_time"], ref_settle)
    assert np.nanmax(norms[log["t"] > log["t"][-1] - 2.0]) <= 0.005       # at the triangle within 5 mm
    truth = rig.truth()                                                   # the rig's truth: robots there too
    t_live = truth["wall"] - live["t0_monotonic"]
    last = (t_live > summary["duration"] - 1.0) & (t_live <= summary["duration"])
    goal = s.formation.at(summary["duration"])[0]
    for i in range(s.n):
        xy = np.column_stack([truth[f"x{i + 1}"][last], truth[f"y{i + 1}"][last]])
        assert np.linalg.norm(xy - goal[i], axis=1).max() <= 0.01


@pytest.mark.parametrize("extra, message", [
    (["--calibration", "one"], "2 sources but the calibration has one [camera]"),
    (["--scenario", "paper-experiment"], "the scenario must be world-plane"),
    (["ssl://127.0.0.1:10006"], "SSL-Vision packets are one source of floor poses: give it alone"),
])
def test_bad_several_live_source_input_is_one_line_exit_2(tmp_path, capsys, extra, message):
    path = live_scenario(tmp_path)
    one = tmp_path / "one.toml"
    assert cli.main(["calibrate", "camera", "--points", str(tmp_path / "live-cam1.csv"), "--out", str(one)]) == 0
    extra = [str(one) if e == "one" else e for e in extra]
    files = []
    for k in (1, 2):                       # two short recordings (their frames are never tracked here)
        writer = open_writer(tmp_path / f"c{k}.mkv", 30.0, (480, 360), "FFV1")
        for _ in range(3):
            writer.write(np.zeros((360, 480, 3), np.uint8))
        writer.release()
        files.append(str(tmp_path / f"c{k}.mkv"))
    if extra[0].startswith("ssl:"):                 # a third source
        files, extra = files + extra, []
    argv = ["live", *files, "--dry-run", "--out", str(tmp_path / "o")]
    if "--scenario" not in extra:
        argv += ["--scenario", path]
    capsys.readouterr()
    assert cli.main([*argv, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
