"""`visform run --record FILE.mkv`, then `visform track FILE.mkv`: the offline
pipeline reproduces the online measurements.

What "exactly" means here, and is asserted:

1. the recording is lossless: every decoded frame is bit-identical to the frame
   the loop's tracker was given (paper-experiment has no camera latency, so
   recorded frame k is the one measured at step k);
2. so the tracker, a deterministic function of its frame sequence, makes
   bit-identical measurements offline (detected flags, centres, headings);
3. poses.csv's raw columns are those measurements to the file's 4 decimals
   (the same strings as formatting the online values);
4. its filtered columns equal the log's mu, mv, mphi (the same filter and
   gains: the scenario's estimation table is the default one) to the
   formatting (4 decimals against the log's 9 digits: 5e-5);
5. errors.csv equals the log's e1..e6: relative components to the 9 digits
   both files write (the filter states are the same bits); centroid components within the desired formation's motion over Matroska's
   1 ms time ticks (|v| 0.5 ms = 12.9 px/s x 0.5 ms = 0.0064 px), since the
   file gives t to the millisecond and the log to the float.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

import visform.vision.tracker_setup as camera_loop   # where the loop's perception makes its tracker
from visform.apps.cli import main
from visform.io.sources import VideoFile
from visform.sim import scenario
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory):
    d = tmp_path_factory.mktemp("roundtrip")
    online = []

    class Recording(Tracker):          # the loop's tracker, keeping what it saw and measured
        def update(self, frame):
            det = super().update(frame)
            online.append((frame.copy(), det))
            return det

    mp = pytest.MonkeyPatch()
    mp.setattr(camera_loop, "Tracker", Recording)
    try:
        rec = d / "rec.mkv"
        assert main(["run", "paper-experiment", "--duration", "1.0", "--record", str(rec), "--no-video",
                     "--out", str(d / "run")]) == 0
    finally:
        mp.undo()
    assert main(["track", str(rec), "--formation", "paper-experiment", "--out", str(d / "trk")]) == 0
    return d, rec, online


def read_csv(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_recording_is_lossless_and_tracking_it_is_bit_identical(roundtrip):
    _, rec, online = roundtrip
    s = scenario.load("paper-experiment")
    assert s.camera.latency_frames == 0
    video = VideoFile.open(rec)
    assert video.codec == "ffv1" and video.fps == s.camera.fps and video.frames == len(online) == 30
    tracker = Tracker([MarkerColours(r.id, r.front, r.back) for r in s.robots], s.camera.size)   # a fresh one
    for (k, t, frame), (seen, det) in zip(video, online):
        assert np.array_equal(frame, seen), f"frame {k} differs"
        mine = tracker.update(frame)
        np.testing.assert_array_equal(mine.detected, det.detected)
        np.testing.assert_array_equal(mine.uv, det.uv)             # NaN where missed, same bits elsewhere
        np.testing.assert_array_equal(mine.heading, det.heading)
    assert all(d.detected.all() for _, d in online)                  # every robot, every frame


def test_poses_csv_holds_the_online_measurements(roundtrip):
    d, _, online = roundtrip
    rows = read_csv(d / "trk" / "poses.csv")
    log = read_csv(d / "run" / "log.csv")
    n = 3
    assert len(rows) == n * len(online) and len(log) == len(online)
    for k, (_, det) in enumerate(online):
        for i in range(n):
            r = rows[n * k + i]
            assert int(r["frame"]) == k and int(r["robot"]) == i + 1 and r["detected"] == "1"
            assert (r["u"], r["v"], r["heading"]) == tuple(f"{x:.4f}" for x in (*det.uv[i], det.heading[i]))
            for col, lcol in (("u_f", "mu"), ("v_f", "mv"), ("heading_f", "mphi")):
                assert abs(float(r[col]) - float(log[k][f"{lcol}{i + 1}"])) <= 5.1e-5
        assert abs(float(rows[n * k]["t"]) - float(log[k]["t"])) <= 0.5e-3 + 1e-9


def test_errors_csv_matches_the_log(roundtrip):
    d, _, online = roundtrip
    errs = read_csv(d / "trk" / "errors.csv")
    log = read_csv(d / "run" / "log.csv")
    assert len(errs) == len(log)
    for e, row in zip(errs, log):
        got = np.array([float(e[f"e{j}"]) for j in range(1, 7)])
        ref = np.array([float(row[f"e{j}"]) for j in range(1, 7)])
        np.testing.assert_allclose(got[:4], ref[:4], rtol=1e-8, atol=1e-9)   # both written with 9 digits
        np.testing.assert_allclose(got[4:], ref[4:], atol=0.0064)
    for name in ("errors.png", "trajectories.png"):
        assert (d / "trk" / name).stat().st_size > 0
