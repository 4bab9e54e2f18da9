"""What tracking adds on top of decoding, measured on one video file in one run.

Two passes over the same file take turns: decoding alone (iterating the
source), and decoding plus the tracker and the pose filter (what `visform
track` does per frame, less writing poses.csv). The overhead is their ratio
less one; each figure is the median over `repeats` turns.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

import numpy as np

from visform.io.sources import VideoFile
from visform.sim.perception import Perception
from visform.vision.colours import MarkerColours


def decode_seconds(video: VideoFile) -> tuple[int, float]:
    """(frames, seconds) of one decoding pass, as fast as decoding alone goes
    (into one reused array: no allocation per frame)."""
    t0 = time.perf_counter()
    frames = sum(1 for _ in video.decoded(ring=1))
    return frames, time.perf_counter() - t0


def visform_track_seconds(path: Path, markers: Path, out: Path,
                          decode_threads: int | None = None) -> tuple[int, float]:
    """(frames, wall seconds) of one `visform track FILE --markers M --out OUT
    [--decode-threads N]` (the command itself: reader thread, tracker, filter, poses.csv)."""
    import argparse
    import contextlib
    import io

    from visform.apps.track import track_command
    args = argparse.Namespace(source=str(path), markers=str(markers), calibration=None, formation=None,
                              out=str(out), video=False, decode_threads=decode_threads)
    printed = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(printed):
        code = track_command(args)
    sec = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"visform track exited {code}")
    return int(printed.getvalue().split()[1]), sec     # "tracked N frames, ..."


def track_seconds(video: VideoFile, robots: Sequence[MarkerColours]) -> tuple[int, float, int]:
    """(frames, seconds, detections) of one pass decoding, tracking and filtering."""
    t0 = time.perf_counter()
    perception = Perception(robots, video.size, 1.0 / video.fps)
    frames = seen = 0
    for _, _, frame in video:
        seen += int(perception.update(frame).detections.detected.sum())
        frames += 1
    return frames, time.perf_counter() - t0, seen


def tracking_overhead(path: str | Path, robots: Sequence[MarkerColours], repeats: int = 5) -> dict:
    """Decode-only and decode+track seconds per frame of the file at `path`
    (medians over `repeats` alternating passes, after one warm-up of each), and
    ``overhead`` = track / decode - 1 (0.3 is the 30 % target)."""
    video = VideoFile.open(path)
    decode_seconds(video)
    track_seconds(video, robots)
    dec, trk = [], []
    frames = seen = 0
    for _ in range(repeats):
        frames, s = decode_seconds(video)
        dec.append(s / frames)
        frames, s, seen = track_seconds(video, robots)
        trk.append(s / frames)
    d, t = float(np.median(dec)), float(np.median(trk))
    return {"file": str(path), "codec": video.codec, "size": list(video.size), "frames": frames,
            "detections": seen, "decode_ms_per_frame": 1e3 * d, "track_ms_per_frame": 1e3 * t,
            "tracking_ms_per_frame": 1e3 * (t - d), "overhead": t / d - 1.0,
            "overhead_per_repeat": [b / a - 1.0 for a, b in zip(dec, trk)]}
