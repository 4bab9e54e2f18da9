"""`workbench.seek_1280x720`: the workbench's random access to a 1280x720
video (visform.apps.workbench.frames), a frame at a random index against the
next frame (one decode), with the frame cache off so every request decodes;
and steps back with the cache on."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from visform.apps.bench.harness import QUICK, Budget, Figure, Skipped, Target, case
from visform.apps.bench.cases.shared import tracker_sequence

SEEK_SCENE = (1280, 720, 10)     # width, height, robots
SEEK_PERIODS = 4                 # the tracker sequence's period, repeated in the file
SEEK_TARGET_MS = 100.0           # a frame of a 1280x720 video answers within this (the workbench issue)


def _requests(frames, indices) -> tuple[list[float], list[float]]:
    """Wall and CPU ms of `frames.frame(i)` for each index in turn."""
    wall, cpu = [], []
    for i in indices:
        w0, c0 = time.perf_counter(), time.process_time()
        frames.frame(int(i))
        cpu.append(1e3 * (time.process_time() - c0))
        wall.append(1e3 * (time.perf_counter() - w0))
    return wall, cpu


def _encode_ms(frame, ext: str, params: list[int], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        w0 = time.perf_counter()
        cv2.imencode(ext, frame, params)
        out.append(1e3 * (time.perf_counter() - w0))
    return out


@case("workbench.seek_1280x720")
def _seek(b: Budget) -> list[Figure | Skipped]:
    from visform.apps.workbench.frames import BACK_RUN, FrameStore

    w, h, n = SEEK_SCENE
    frames_in, _, _ = tracker_sequence(w, h, n, b.frames)
    frames_in = frames_in * SEEK_PERIODS
    count = len(frames_in)
    repeats = 15 if b is QUICK else 41
    rng = np.random.default_rng(29)
    jumps = rng.integers(0, count, repeats)
    figures: list[Figure | Skipped] = []
    with tempfile.TemporaryDirectory() as d:
        files = {"mp4v": Path(d) / "recording.mp4"}
        writer = cv2.VideoWriter(str(files["mp4v"]), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
        for f in frames_in:
            writer.write(f)
        writer.release()
        try:
            from visform.camera.codec import write_video

            files["h264"] = Path(d) / "recording-h264.mp4"
            write_video(frames_in, files["h264"], "h264", fps=30.0, preset="veryfast")
        except ImportError as exc:
            figures.append(Skipped("workbench.seek_1280x720.h264", f"no PyAV to write H.264: {exc}"))
        for label, path in files.items():
            frames = FrameStore.open(str(path), Path(d) / "out", cache_frames=0)   # every request decodes
            frames.frame(0)                      # warm-up: the decoder's first frame
            seek_wall, seek_cpu = _requests(frames, jumps)
            start = int(rng.integers(0, count - repeats - 1))
            frames.frame(start)
            step_wall, step_cpu = _requests(frames, range(start + 1, start + 1 + repeats))
            frame = np.array(frames.frame(count // 2))
            frames.close()
            frames = FrameStore.open(str(path), Path(d) / "out")      # the cache on, as the workbench runs
            top = int(rng.integers(repeats + 1, count))
            frames.frame(top)
            back_wall, back_cpu = _requests(frames, range(top - 1, top - 1 - repeats, -1))
            frames.close()
            name = "workbench.seek_1280x720" + ("" if label == "mp4v" else f".{label}")
            gop = "a keyframe every 12 frames (OpenCV's writer)" if label == "mp4v" else \
                "one keyframe in the file (x264's default interval of 250 is longer than the file)"
            figures += [
                Figure(name, "ms", tuple(seek_cpu), target=Target("<=", SEEK_TARGET_MS) if label == "mp4v" else None,
                       baseline=f"{name}.step", wall=tuple(seek_wall),
                       note=f"FrameStore.frame(i) at {repeats} random i of a {count}-frame {w}x{h} {label} file, "
                            f"{gop}, no cache; CPU time of all threads (the decoder's too: on an idle machine the "
                            "page waits no longer), wall clock beside it"),
                Figure(f"{name}.step", "ms", tuple(step_cpu), wall=tuple(step_wall),
                       note=f"the next frame, {repeats} in a row: one decode"),
                Figure(f"{name}.step_back", "ms", tuple(back_cpu), wall=tuple(back_wall),
                       note=f"the frame before, {repeats} in a row from a random frame, the cache on: the first "
                            f"step back decodes the {BACK_RUN} frames before in one pass (largest "
                            f"{max(back_cpu):.0f} ms CPU), the next come from the cache"),
            ]
            if label == "mp4v":
                figures += [
                    Figure(f"{name}.jpeg_q90", "ms", tuple(_encode_ms(frame, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90],
                                                                      repeats)),
                           note="cv2.imencode of that frame as JPEG q90 (what a server adds to send it)"),
                    Figure(f"{name}.png_level1", "ms", tuple(_encode_ms(frame, ".png",
                                                                        [cv2.IMWRITE_PNG_COMPRESSION, 1], repeats)),
                           note="cv2.imencode of that frame as PNG, compression level 1 (lossless: exact pixels)"),
                    Figure(f"{name}.bmp", "ms", tuple(_encode_ms(frame, ".bmp", [], repeats)),
                           note="cv2.imencode of that frame as BMP (lossless, uncompressed: what a browser shows "
                                "with exact pixels at the least cost)"),
                ]
    return figures
