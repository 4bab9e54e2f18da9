"""Annotated frames written off the loop's thread (video encoding, the live
view's stream), so the commands are never delayed by them."""

from __future__ import annotations

import queue
import threading

import numpy as np


class BackgroundFrames:
    """A video writer's `write`/`release` that hands each annotated frame to
    `sinks` (callables: an mp4 writer's write, the view's publish_frame) on a
    thread of its own, so encoding never delays the commands. A bounded queue:
    when the sinks fall more than `depth` frames behind, `write` waits (video
    frames are never dropped)."""

    def __init__(self, sinks, release=(), depth: int = 60):
        self.sinks, self._release = list(sinks), list(release)
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._drain, name="frames", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while (frame := self._queue.get()) is not None:
            for sink in self.sinks:
                sink(frame)

    def write(self, frame: np.ndarray) -> None:
        self._queue.put(frame)

    def release(self) -> None:
        self._queue.put(None)
        self._thread.join()
        for release in self._release:
            release()
