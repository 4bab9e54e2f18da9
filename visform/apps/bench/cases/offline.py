"""`offline_tracking.FMT`: `visform track` of a 1280x720 file against
decoding it alone (measured with ``visform.apps.bench.offline``)."""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from visform.apps.bench.harness import QUICK, Budget, Figure, Skip, Skipped, Target, Timing, case, times_ms
from visform.apps.bench.cases.shared import tracker_sequence

def _write_video(path: Path, frames: list, fourcc: str, fps: float = 30.0) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    if not writer.isOpened():
        raise Skip(f"this OpenCV cannot write {fourcc} video")
    for f in frames:
        writer.write(f)
    writer.release()


# (name, file suffix, fourcc): mp4v, the usual lab recording; FFV1, what `visform
# run --record` writes (lossless, so noise makes it slow to decode: full suite only)
OFFLINE_FORMATS = (("mp4v", ".mp4", "mp4v"), ("ffv1", ".mkv", "FFV1"))
OFFLINE_SCENE = (1280, 720, 10)     # width, height, robots
OFFLINE_PERIODS = 4                 # the tracker sequence's period, repeated in the file
OFFLINE_ONE_THREAD = ("mp4v",)      # also measured on one FFmpeg thread (FFV1 needs its threads)
# whose decoding is cheaper than tracking, so no overlap hides the tracker: the target is the
# wall ratio within 1.05x of its CPU floor (FFV1's is the wall ratio itself, <= 1.15)
OFFLINE_FLOOR_TARGET = ("mp4v",)


def _offline_case(label: str, suffix: str, fourcc: str):
    name = f"offline_tracking.{label}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.offline import decode_beside_tracking, decode_seconds, visform_track_seconds
        from visform.io.sources import VideoFile
        if label == "ffv1" and b is QUICK:
            return [Skipped(name, "--quick: run in the full suite only")]
        w, h, n = OFFLINE_SCENE
        frames, _, pairs = tracker_sequence(w, h, n, b.frames)
        markers = {"robots": [{"id": i + 1, "front": list(f), "back": list(k)} for i, (f, k) in enumerate(pairs)]}
        with tempfile.TemporaryDirectory() as d:
            path, mfile = Path(d) / f"recording{suffix}", Path(d) / "markers.json"
            _write_video(path, frames * OFFLINE_PERIODS, fourcc)
            mfile.write_text(json.dumps(markers))
            video = VideoFile.open(path)
            out = Path(d) / "out"
            passes = {"decode": lambda: decode_seconds(video),
                      "track": lambda: visform_track_seconds(path, mfile, out)}
            if label in OFFLINE_ONE_THREAD:
                passes["decode1"] = lambda: decode_seconds(replace(video, threads=1))
                passes["track1"] = lambda: visform_track_seconds(path, mfile, out, decode_threads=1)
            for run_pass in passes.values():      # warm-up
                run_pass()
            got = {k: ([], []) for k in passes}   # (cpu, wall) seconds per frame
            for _ in range(max(3, b.loop_repeats)):   # the passes take turns
                for key, run_pass in passes.items():
                    c0 = time.process_time()
                    count, sec = run_pass()
                    got[key][0].append((time.process_time() - c0) / count)   # all threads: decoder's too
                    got[key][1].append(sec / count)
            if label in OFFLINE_ONE_THREAD:
                got["beside"] = tuple(map(list, zip(*decode_beside_tracking(
                    replace(video, threads=1), path, mfile, max(3, b.loop_repeats)))))
        base = f"{name}.decode_only"
        t = {k: Timing(*map(tuple, v)) for k, v in got.items()}
        dec_t, trk_t = t["decode"], t["track"]
        scene = f"{len(frames) * OFFLINE_PERIODS} frames, {w}x{h}, {n} robots, {fourcc} {suffix}"
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        wall_ratio = tuple(a / b for a, b in zip(trk_t.wall, dec_t.wall))
        floor = tuple(max(1.0, a / cores / b) for a, b in zip(trk_t.cpu, dec_t.wall))   # nor below decoding's wall
        figures = [times_ms(name, trk_t, baseline=base,
                            note="`visform track FILE --markers M`: read-ahead decoding, tracker, filter, poses.csv"),
                   times_ms(base, dec_t, note=f"{scene}, decoding alone (FFmpeg's threads: OpenCV's default)"),
                   Figure(f"{name}.wall_ratio", "x", wall_ratio,
                          target=None if label in OFFLINE_FLOOR_TARGET else Target("<=", 1.15),
                          note="wall time of visform track / wall time of decoding alone (2 threads overlap)"),
                   Figure(f"{name}.wall_ratio_floor", "x", floor,
                          note=f"CPU time of visform track spread over {cores} cores / wall time of decoding alone, "
                               "or 1 if less (it decodes too): no overlap does better at today's costs"),
                   Figure(f"{name}.wall_ratio_vs_floor", "x", tuple(a / f for a, f in zip(wall_ratio, floor)),
                          target=Target("<=", 1.05) if label in OFFLINE_FLOOR_TARGET else None,
                          note="the wall ratio over its CPU floor, repeat by repeat: how much of the overlap "
                               "the floor allows is lost"),
                   Figure(f"{name}.cpu_overhead", "%", tuple(100 * (a / b - 1) for a, b in zip(trk_t.cpu, dec_t.cpu)),
                          note="CPU time of tracking on top of decoding, both threads")]
        if "track1" in t:
            figures += [times_ms(f"{base}.one_thread", t["decode1"], baseline=base,
                                 note="decoding alone on one FFmpeg thread"),
                        times_ms(f"{name}.one_thread", t["track1"], baseline=name,
                                 note="`visform track ... --decode-threads 1`: the tracker has the other core"),
                        Figure(f"{name}.one_thread.wall_ratio", "x",
                               tuple(a / b for a, b in zip(t["track1"].wall, dec_t.wall)),
                               note="wall time of visform track --decode-threads 1 / wall time of decoding alone "
                                    "(OpenCV's default threads)"),
                        times_ms(f"{base}.beside_tracking", t["beside"], baseline=f"{base}.one_thread",
                                 note="decoding alone on one FFmpeg thread while another process tracks "
                                      "the scene on the other core (no GIL or queue shared)"),
                        Figure(f"{name}.contention_floor", "x",
                               tuple(a / float(np.median(dec_t.wall)) for a in t["beside"].wall),
                               note="decoding on one core beside a tracker on the other / decoding alone "
                                    "(OpenCV's default threads): the best split of this machine between the "
                                    "two, so the lowest wall ratio visform track can reach here")]
        return figures


for _fmt in OFFLINE_FORMATS:
    _offline_case(*_fmt)
