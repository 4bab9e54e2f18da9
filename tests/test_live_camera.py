"""Live frame sources: stream URLs through OpenCV, the newest-frame reader
and its pacing (visform.io.live_camera). Servers on 127.0.0.1 only."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.io.live_camera import LiveCamera
from visform.io.sources import STREAM_TIMEOUT_S, CameraSource, open_source
from visform.io.stream_server import StreamServer


@dataclass
class Timed:
    """A source whose frames come at given wall-clock offsets (s); frame k is
    filled with the value k."""

    offsets: list[float]
    name: str = "timed"
    size: tuple[int, int] = (8, 6)
    fps: float = 20.0

    def __iter__(self):
        start = time.monotonic()
        for k, off in enumerate(self.offsets):
            time.sleep(max(0.0, start + off - time.monotonic()))
            yield k, off, np.full((6, 8, 3), k, np.uint8)


def _drain(cam: LiveCamera, calls: int) -> list[int | None]:
    got = []
    for _ in range(calls):
        f = cam.capture(0.0)
        got.append(None if f is None else int(f[0, 0, 0]))
    return got


def test_frames_in_order_and_a_gap_is_coasted_period_by_period():
    dt = 0.05
    offsets = [0.2 + k * dt for k in range(6)] + [0.2 + (5 + 6) * dt + k * dt for k in range(4)]   # 5 lost
    cam = LiveCamera(Timed(offsets))
    try:
        cam.newest(timeout=5)
        got = _drain(cam, 16)
    finally:
        cam.close()
    frames = [g for g in got if g is not None]
    assert frames == list(range(len(frames))) and frames[-1] >= 8      # in order, none twice
    gap = got[got.index(5) + 1:got.index(6)]
    assert gap and all(g is None for g in gap) and 3 <= len(gap) <= 7   # ~5 periods coasted
    assert cam.skipped == 0                                            # a fast reader loses none


def test_a_slow_reader_gets_the_newest_frame_and_skips_are_counted():
    cam = LiveCamera(Timed([0.1 + 0.01 * k for k in range(20)], fps=100.0))
    try:
        assert cam.newest(timeout=5) is not None
        time.sleep(0.5)                                  # all 20 arrived meanwhile
        assert cam.capture(0.0)[0, 0, 0] == 19
        assert cam.skipped == 19 and cam.received == 20
        assert cam.capture(0.0) is None and cam.ended
    finally:
        cam.close()


def test_mjpeg_stream_url_is_a_camera():
    server = StreamServer(0)
    stop = threading.Event()

    def publish():
        k = 0
        while not stop.is_set():
            frame = np.zeros((120, 160, 3), np.uint8)
            frame[:, :, 2] = k % 200
            server.publish_frame(frame)
            k += 1
            time.sleep(1 / 30)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        src = open_source(f"{server.url}/stream.mjpg")
        assert isinstance(src, CameraSource) and src.size == (160, 120)
        cam = LiveCamera(src)
        frames = [f for f in _drain(cam, 20) if f is not None]
        assert len(frames) >= 10
        cam.close()
    finally:
        stop.set()
        thread.join()
        server.close()


def test_unreachable_stream_is_an_input_error_within_5_s():
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)                   # accepts, then never says a word
    port = listener.getsockname()[1]
    try:
        start = time.monotonic()
        with pytest.raises(InputError, match="cannot open the stream"):
            open_source(f"http://127.0.0.1:{port}/stream.mjpg")
        assert time.monotonic() - start < STREAM_TIMEOUT_S + 1.0 <= 5.0
    finally:
        listener.close()
    with pytest.raises(InputError, match="unreachable"):
        open_source(f"http://127.0.0.1:{port}/stream.mjpg")       # now refused: at once
