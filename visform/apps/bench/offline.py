"""The passes of the offline-tracking benchmark, over one video file: decoding
alone (the baseline), `visform track` itself, and decoding while another
process tracks on the other core (what sharing the machine alone costs the
decoder: the bound of any overlap of decoding and tracking)."""

from __future__ import annotations

import itertools
import multiprocessing
import time
from pathlib import Path

from visform.io.sources import VideoFile, open_source
from visform.sim.perception import Perception


def decode_seconds(video: VideoFile) -> tuple[int, float]:
    """(frames, seconds) of one decoding pass, as fast as decoding alone goes
    (into one reused array: no allocation per frame)."""
    t0 = time.perf_counter()
    frames = sum(1 for _ in video.decoded(ring=1))
    return frames, time.perf_counter() - t0


def visform_track_seconds(path: Path, markers: Path, out: Path,
                          decode_threads: int | None = None) -> tuple[int, float]:
    """(frames, wall seconds) of what `visform track FILE --markers M --out OUT
    [--decode-threads N]` runs (opening the source, resolving the rig, the
    reader thread, tracker, filter, poses.csv)."""
    from visform.apps.track import with_decode_threads
    from visform.session.resolver import resolve
    from visform.session.track import track

    t0 = time.perf_counter()
    source = with_decode_threads(open_source(str(path)), decode_threads)
    result = track(source, resolve(source=source, markers=markers), out, progress=False)
    return result.frames, time.perf_counter() - t0


LOAD_FRAMES = 64       # frames the load process tracks over and over (its file's first)
LOAD_START_S = 60.0    # the load process must be tracking within this (spawn, imports, decoding)


def _track_forever(path: str, markers: str, ready, stop) -> None:
    """The load of `decode_beside_tracking`: track the file's first frames, in
    a loop, until `stop` is set (a child process: its own GIL and core)."""
    import cv2

    from visform.session.resolver import resolve
    cv2.setNumThreads(1)
    video = VideoFile.open(path)
    frames = [f.copy() for _, _, f in itertools.islice(video, LOAD_FRAMES)]
    perception = Perception.of_rig(resolve(source=video, markers=markers), 1.0 / video.fps)
    ready.set()
    while not stop.is_set():
        for f in frames:
            perception.update(f)


def decode_beside_tracking(video: VideoFile, path: Path, markers: Path,
                           repeats: int) -> list[tuple[float, float]]:
    """(CPU, wall) seconds per frame of `repeats` decoding passes of `video`
    while another process tracks the same scene on the other core: how fast
    the decoder goes when the machine is shared but nothing else is (no GIL,
    no queue), the bound of any decoder-tracker overlap on this machine."""
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    load = ctx.Process(target=_track_forever, args=(str(path), str(markers), ready, stop), daemon=True)
    load.start()
    try:
        if not ready.wait(LOAD_START_S):
            raise RuntimeError(f"the tracking load process did not start within {LOAD_START_S:g} s")
        out = []
        for _ in range(repeats):
            c0 = time.process_time()
            frames, sec = decode_seconds(video)
            out.append(((time.process_time() - c0) / frames, sec / frames))
        return out
    finally:
        stop.set()
        load.join(10.0)
        if load.is_alive():
            load.terminate()
            load.join()
