"""ProcessDecoder: a video file decoded in a forked child into shared memory
gives the frames of the sequential iteration, in order and bit for bit; a frame
stays valid until the next is taken; a truncated file's error comes after every
frame before it; a consumer that stops early, or an interrupt, ends the child;
a child that dies is an InputError."""

from __future__ import annotations

import os
import signal
import threading
import time

import cv2
import numpy as np
import pytest

from visform.common.errors import InputError
from visform.io.decode_process import ProcessDecoder, cores, use_process
from visform.io.sources import ImageFolder, VideoFile
from visform.vision import synthetic as sy

SIZE = (160, 120)
N = 40


def write_video(path, fourcc="FFV1", n=N):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30.0, SIZE)
    rng = np.random.default_rng(3)
    for k in range(n):
        f = sy.floor(SIZE, texture=4.0, rng=rng)
        sy.draw_robots(f, np.array([[20.0 + 2 * k, 60.0]]), np.array([0.3]), [((220, 40, 40), (40, 90, 220))])
        w.write(f)
    w.release()
    return VideoFile.open(path)


@pytest.fixture(scope="module", params=[("FFV1", ".mkv"), ("mp4v", ".mp4")], ids=["ffv1", "mp4v"])
def video(request, tmp_path_factory):
    fourcc, ext = request.param
    return write_video(tmp_path_factory.mktemp("dp") / f"v{ext}", fourcc)


def open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_frames_in_order_and_bit_identical(video):
    seq = list(video)
    got = [(k, t, f.copy()) for k, t, f in ProcessDecoder(video, depth=3)]
    assert [(k, t) for k, t, _ in got] == [(k, t) for k, t, _ in seq]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(got, seq))
    assert len(seq) == N


def test_frame_stays_valid_until_the_next_is_taken(video):
    """The child runs as far ahead as the ring lets it (the consumer waits
    before taking the next frame), and never writes the frame the consumer holds."""
    seq = list(video)
    n = 0
    for (k, t, frame), (k0, t0, frame0) in zip(ProcessDecoder(video, depth=2), seq):
        time.sleep(0.004)
        assert (k, t) == (k0, t0) and np.array_equal(frame, frame0), f"frame {k} overwritten"
        n += 1
    assert n == len(seq)


def test_truncated_file_error_after_every_frame_before_it(tmp_path):
    """(Matroska: an MP4 cut short does not open at all, its index being at the end.)"""
    video = write_video(tmp_path / "v.mkv")
    cut = tmp_path / "cut.mkv"
    data = video.path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    cut_video = VideoFile.open(cut)
    seq = []
    with pytest.raises(InputError) as want:
        for k, t, f in cut_video:
            seq.append((k, t, f.copy()))
    got = []
    with pytest.raises(InputError) as err:
        for k, t, f in ProcessDecoder(cut_video):
            got.append((k, t, f.copy()))
    assert str(err.value) == str(want.value) and "truncated or corrupt" in str(err.value)
    assert 0 < len(got) == len(seq) < N
    assert all(a[:2] == b[:2] and np.array_equal(a[2], b[2]) for a, b in zip(got, seq))


def test_early_stop_ends_the_child_and_leaves_no_descriptor(video):
    before = open_fds()
    decoder = ProcessDecoder(video, depth=2)
    it = iter(decoder)
    assert [next(it)[0] for _ in range(3)] == [0, 1, 2]
    it.close()
    assert decoder.exitcode == 0            # it ended by itself when its pipe closed
    assert open_fds() == before


def test_closing_before_iterating_ends_the_child(video):
    decoder = ProcessDecoder(video)
    decoder.close()
    assert decoder.exitcode == 0


def test_child_that_dies_is_an_input_error(video):
    decoder = ProcessDecoder(video, depth=2)
    it = iter(decoder)
    next(it)
    os.kill(decoder.pid, signal.SIGKILL)
    with pytest.raises(InputError, match=r"decoding process ended \(exit code -9\)"):
        for _ in it:
            pass


def test_ctrl_c_to_the_process_group_leaves_the_child_to_the_consumer(video):
    """SIGINT reaches the child too (a terminal's Ctrl-C goes to the whole
    group): it ignores it and goes on, so the consumer decides."""
    decoder = ProcessDecoder(video, depth=2)
    it = iter(decoder)
    next(it)
    os.kill(decoder.pid, signal.SIGINT)
    assert sum(1 for _ in it) == N - 1
    assert decoder.exitcode == 0


def test_concurrent_decoders_each_end_when_closed(video):
    """A second child inherits the first decoder's pipes at its fork, and
    closes them: the first child still sees its pipe close."""
    a = ProcessDecoder(video, depth=2)
    b = ProcessDecoder(video, depth=2)
    ita = iter(a)
    next(ita)
    ita.close()
    assert a.exitcode == 0
    assert sum(1 for _ in b) == N


def test_which_sources_decode_in_a_process(video, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), sy.floor(SIZE))
    images = ImageFolder.open(folder)
    assert use_process(video, "auto") is (cores() >= 2)
    assert use_process(video, "process") is True
    assert use_process(video, "thread") is False
    assert use_process(images, "auto") is False
    with pytest.raises(InputError, match="not a video file"):
        use_process(images, "process")
    from tqdm import tqdm
    bar = tqdm(range(3), disable=True)     # starts tqdm's monitor thread, idle: a fork is still safe
    assert use_process(video, "auto") is (cores() >= 2)
    bar.close()
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:                                   # another thread runs: no fork
        assert use_process(video, "auto") is False
        with pytest.raises(InputError, match="cannot fork"):
            use_process(video, "process")
    finally:
        stop.set()
        other.join()
