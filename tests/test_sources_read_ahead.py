"""read_ahead: a source's items decoded in a reader thread come out in order and
identical to the sequential iteration; a source's error comes after every item
before it; a consumer that stops early stops the reader and releases the source."""

from __future__ import annotations

import sys
import threading

import cv2
import numpy as np
import pytest

from visform.io.read_ahead import READER_NICE, read_ahead
from visform.io.sources import VideoFile
from visform.vision import synthetic as sy

SIZE = (160, 120)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("ra") / "v.mkv"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, SIZE)
    rng = np.random.default_rng(3)
    for k in range(40):
        f = sy.floor(SIZE, texture=4.0, rng=rng)
        sy.draw_robots(f, np.array([[20.0 + 2 * k, 60.0]]), np.array([0.3]), [((220, 40, 40), (40, 90, 220))])
        w.write(f)
    w.release()
    return VideoFile.open(path)


def test_video_frames_in_order_and_bit_identical(video):
    seq = list(video)
    ahead = list(read_ahead(video, depth=3))
    assert [(k, t) for k, t, _ in ahead] == [(k, t) for k, t, _ in seq]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(ahead, seq))
    assert len(seq) == 40


def test_error_after_every_item_before_it():
    def source():
        yield from range(5)
        raise ValueError("broken at 5")
    got = []
    with pytest.raises(ValueError, match="broken at 5"):
        for x in read_ahead(source(), depth=2):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]


def test_early_stop_ends_the_reader_and_closes_the_source():
    closed = threading.Event()

    def source():
        try:
            yield from range(10**9)
        finally:
            closed.set()
    it = read_ahead(source(), depth=4)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()
    assert closed.wait(5.0)
    assert not any(t.name == "read-ahead" for t in threading.enumerate())


def test_depth_must_be_positive():
    with pytest.raises(ValueError):
        next(read_ahead(range(3), depth=0))


def test_decoded_into_a_ring_is_the_same_frames_in_reused_arrays(video):
    seq = list(video)
    got, arrays = [], set()
    for k, t, frame in video.decoded(ring=3):
        got.append((k, t, frame.copy()))
        arrays.add(id(frame))
    assert [(k, t) for k, t, _ in got] == [(k, t) for k, t, _ in seq]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(got, seq))
    assert len(arrays) == 3


def test_decoding_threads_do_not_change_the_frames(video):
    from dataclasses import replace
    one = list(replace(video, threads=1))
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(one, video))
    assert [(k, t) for k, t, _ in one] == [(k, t) for k, t, _ in video]


def test_reused_frame_stays_valid_until_the_next_is_taken(video):
    """The reader runs as far ahead as it can (the consumer waits before taking
    the next item), and the frame the consumer holds is never overwritten."""
    import time
    seq = list(video)
    n = 0
    for (k, t, frame), (k0, t0, frame0) in zip(read_ahead(video, depth=2, reuse=True), seq):
        time.sleep(0.004)                   # the reader fills the queue and decodes the next one
        assert (k, t) == (k0, t0) and np.array_equal(frame, frame0), f"frame {k} overwritten"
        n += 1
    assert n == len(seq)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_low_priority_lowers_the_reader_and_its_threads_not_the_consumer(video):
    """With low_priority the source runs READER_NICE steps of niceness above
    the consumer (capped at 19), and so does a thread it starts (as FFmpeg's
    decoding threads are started by the capture the reader opens); the
    consumer's own niceness stays; the frames are the ones of the plain path."""
    import os

    def nice() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    mine = nice()
    seen = {}

    def source():
        seen["reader"] = nice()
        child = threading.Thread(target=lambda: seen.__setitem__("child", nice()))
        child.start()
        child.join()
        yield from range(3)

    assert list(read_ahead(source(), depth=2, low_priority=True)) == [0, 1, 2]
    assert seen == {"reader": min(19, mine + READER_NICE), "child": min(19, mine + READER_NICE)}
    assert nice() == mine
    plain = list(read_ahead(source(), depth=2))
    assert plain == [0, 1, 2] and seen["reader"] == mine
    low = list(read_ahead(video, depth=2, low_priority=True))
    assert [(k, t) for k, t, _ in low] == [(k, t) for k, t, _ in video]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(low, video))


def test_reuse_leaves_other_sources_as_they_are():
    items = [object() for _ in range(5)]
    assert list(read_ahead(items, depth=2, reuse=True)) == items


def test_an_interrupt_at_any_moment_of_the_consumer_ends_the_reader():
    """KeyboardInterrupt raised in the consuming thread at 300 seeded random
    moments while it takes items (a timer signal): every time the reader thread ends and releases
    the source it began within a second (no lock left held by the interrupt)."""
    import signal
    import time

    def handler(signum, frame):
        raise KeyboardInterrupt

    opened, closed = [], []

    def source():
        opened.append(True)
        try:
            for k in range(10 ** 6):
                yield k
        finally:
            closed.append(True)

    def readers():
        return [t for t in threading.enumerate() if t.name == "read-ahead" and t.is_alive()]

    rng = np.random.default_rng(11)
    old = signal.signal(signal.SIGALRM, handler)
    try:
        for _ in range(300):
            ahead = read_ahead(source(), depth=2)
            next(ahead)                   # the reader runs (an interrupt inside Thread.start is CPython's)
            try:
                signal.setitimer(signal.ITIMER_REAL, float(rng.uniform(1e-5, 2e-3)))
                for _ in ahead:
                    pass
            except KeyboardInterrupt:
                pass
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0.0)
            t0 = time.monotonic()
            ahead.close()
            while readers() and time.monotonic() - t0 < 1.0:
                time.sleep(0.001)
            assert not readers(), "the reader thread outlived its consumer"
    finally:
        signal.signal(signal.SIGALRM, old)
    assert len(closed) == len(opened) == 300     # every source released
