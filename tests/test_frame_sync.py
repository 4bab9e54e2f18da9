"""Several cameras' frames matched by capture time: live cameras
(FrameSync: a silent camera reported and None for its steps, the others
matched within half a period) and recorded files (matched_frames: by the
frames' own times, a missing frame and an early end counted)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from visform.io.frame_sync import FrameSync, matched_frames
from visform.io.live_camera import LiveCamera

DT = 1 / 30


class Paced:
    """A live source: frame k (its pixels hold k) every DT from `phase` s,
    with no frame between `gap` (start, end) s; ends after `count` frames."""

    def __init__(self, name, phase=0.0, gap=(math.inf, math.inf), count=75):
        self.name, self.size, self.fps, self.frames, self.robots, self.homography = name, (8, 4), 30.0, None, None, None
        self.phase, self.gap, self.count = phase, gap, count
        self.start = threading.Event()

    def __iter__(self):
        self.start.wait(5)
        t0 = time.monotonic() + self.phase
        for k in range(self.count):
            due = t0 + k * DT
            if self.gap[0] <= k * DT < self.gap[1]:
                continue
            time.sleep(max(0.0, due - time.monotonic()))
            yield k, k * DT, np.full((4, 8, 3), k % 256, np.uint8)


def test_a_silent_camera_is_reported_its_steps_none_and_the_others_matched():
    a, b = Paced("a"), Paced("b", phase=0.012, gap=(0.8, 1.8))
    said: list[str] = []
    sync = FrameSync([LiveCamera(a), LiveCamera(b)], DT, say=said.append)
    a.start.set()
    b.start.set()
    steps = []
    try:
        while not sync.ended and len(steps) < 200:
            frames = sync.capture(0.0)
            steps.append(([None if f is None else int(f[0, 0, 0]) for f in frames], sync.walls))
    finally:
        sync.close()
    both = [(ks, w) for ks, w in steps if None not in ks]
    assert len(both) >= 30
    for ks, w in both:                           # matched frames: captured within half a period
        assert abs(w[0] - w[1]) <= 0.5 * DT + 1e-9
    silent_b = [ks for ks, _ in steps if ks[1] is None and ks[0] is not None]
    assert len(silent_b) >= 15                   # ~1 s of camera a alone: b's robots coast
    assert any(line.startswith("camera b: no frame for 0.5 s") for line in said), said
    assert any(line.startswith("camera b: frames again after") for line in said), said
    rep = sync.report()
    assert rep[1]["late_steps"] >= 15 and len(rep[1]["silent"]) == 1 and rep[1]["silent"][0][1] is not None
    assert rep[0]["frames_taken"] + rep[0]["frames_skipped"] >= rep[0]["frames_received"] - 1


class Recorded:
    def __init__(self, times, fps=30.0):
        self.times, self.fps = times, fps

    def __iter__(self):
        for k, t in enumerate(self.times):
            yield k, t, np.full((2, 2, 3), k, np.uint8)


def test_recorded_files_are_matched_by_their_own_times():
    a = Recorded([k * DT for k in range(10)])
    b = Recorded([k * DT + 0.004 for k in range(10) if k != 4][:7])       # frame 4 lost, ends after frame 7
    counts = [{}, {}]
    steps = list(matched_frames([a, b], counts))
    assert [m.indices for m in steps][3:6] == [(3, 3), (4, -1), (5, 4)]
    assert len(steps) == 10 and all(m.frames[1] is None for m in steps[8:])
    assert counts[0] == {"frames": 10, "missing": 0, "extra": 0, "ended_at": None}
    assert counts[1]["frames"] == 7 and counts[1]["missing"] == 3 and counts[1]["ended_at"] == 7 * DT
