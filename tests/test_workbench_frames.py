"""The workbench's frames: random access over every source kind `visform
track` takes gives the frame of that index (a video's frames carry their index
as a pattern of blocks, read back after the lossy codec), a live stream's
frames are captured into OUT/frames and found again on reopening, and a bad
index is one InputError line."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps.workbench.frames import CAPTURED, FrameStore
from visform.common.errors import InputError
from visform.io.dataset import read_dataset
from visform.io.stream_server import StreamServer

ROOT = Path(__file__).resolve().parents[1]
NOISY = ROOT / "datasets" / "noisy"
BITS, BLOCK = 7, 24          # a frame's index in 7 blocks of 24 px, white for 1


def _numbered(k: int, size=(320, 240), grey: int = 90) -> np.ndarray:
    """A frame showing the index `k` as BITS black/white blocks on a grey field,
    and a gradient so that codecs have texture to code."""
    w, h = size
    f = np.full((h, w, 3), grey, np.uint8)
    f[:, :, 0] = (np.arange(w) * 200 // w)[None, :].astype(np.uint8)
    for b in range(BITS):
        f[BLOCK:2 * BLOCK, (2 * b + 1) * BLOCK:(2 * b + 2) * BLOCK] = 255 if (k >> b) & 1 else 0
    return f


def _index(frame: np.ndarray) -> int:
    """The index a frame shows (each block's mean grey against mid-grey)."""
    grey = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_BGR2GRAY).astype(float)
    bits = [grey[BLOCK + 4:2 * BLOCK - 4, (2 * b + 1) * BLOCK + 4:(2 * b + 2) * BLOCK - 4].mean() > 128
            for b in range(BITS)]
    return sum(int(x) << b for b, x in enumerate(bits))


def _video(path: Path, n: int, fourcc: str = "mp4v") -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30.0, (320, 240))
    assert writer.isOpened()
    for k in range(n):
        writer.write(_numbered(k))
    writer.release()


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "numbered.mp4"
    _video(path, 90)                  # mp4v: a keyframe every 12 frames (OpenCV's writer)
    return path


@pytest.fixture(scope="module", params=["mp4v", "h264"])
def any_video(request, video, tmp_path_factory):
    if request.param == "mp4v":
        return video
    pytest.importorskip("av")
    from visform.camera.codec import write_video

    path = tmp_path_factory.mktemp("h264") / "numbered.mp4"
    # x264's defaults: B-frames (frames decoded out of order) and a keyframe interval of 250,
    # so the file's one keyframe is its first and every seek decodes forward from it
    write_video((_numbered(k) for k in range(90)), path, "h264", fps=30.0, preset="veryfast")
    return path


def test_video_random_access_gives_each_frame_its_own_index(any_video, tmp_path):
    video = any_video
    frames = FrameStore.open(str(video), tmp_path)
    assert (frames.kind, frames.size, frames.count, frames.fps) == ("video", (320, 240), 90, 30.0)
    sequential = [f.copy() for _, _, f in __import__("visform.io.sources", fromlist=["x"]).open_source(str(video))]
    assert [_index(f) for f in sequential] == list(range(90))         # the pattern survives the codec
    rng = np.random.default_rng(5)
    order = list(rng.permutation(90)) + [89, 0, 1, 2, 50, 49, 48, 60, 61]   # jumps, steps, steps back
    for i in order:
        got = frames.frame(int(i))
        assert _index(got) == i
        # the same decoder, from a keyframe on: the frame sequential decoding gives
        # (a mean difference under half a grey level allows a decoder's rounding)
        assert np.abs(got.astype(float) - sequential[i]).mean() < 0.5
    assert not frames.frame(3).flags.writeable                           # cached frames are shared
    assert frames.frame(3) is frames.frame(3)
    frames.close()


def test_stepping_back_decodes_the_run_before_once(video, tmp_path, monkeypatch):
    frames = FrameStore.open(str(video), tmp_path)
    reads = []
    real = frames._reader.frame
    monkeypatch.setattr(frames._reader, "frame", lambda i: reads.append(i) or real(i))
    assert _index(frames.frame(60)) == 60 and reads == [60]
    assert _index(frames.frame(59)) == 59 and reads == [60] + list(range(44, 60))     # one pass: 44-59
    assert [_index(frames.frame(i)) for i in range(58, 43, -1)] == list(range(58, 43, -1))
    assert len(reads) == 17                                                        # all from the cache
    assert _index(frames.frame(20)) == 20 and reads[-1] == 20                      # a jump back: one frame


def test_an_uncached_store_still_steps_and_seeks(video, tmp_path):
    frames = FrameStore.open(str(video), tmp_path)
    frames.cache_frames = 0
    assert [_index(frames.frame(i)) for i in (10, 11, 12, 13, 70, 5, 5)] == [10, 11, 12, 13, 70, 5, 5]


@pytest.mark.parametrize("bad", [-1, 90, 10 ** 9, 2.0, "3", True])
def test_a_frame_not_there_is_one_input_error(video, tmp_path, bad):
    frames = FrameStore.open(str(video), tmp_path)
    with pytest.raises(InputError, match="frame") as e:
        frames.frame(bad)
    assert "\n" not in str(e.value)


def test_image_folder_and_dataset(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    for k in range(5):
        cv2.imwrite(str(folder / f"img{k:03d}.png"), _numbered(k))
    frames = FrameStore.open(str(folder), tmp_path / "out")
    assert (frames.kind, frames.count, frames.robots, frames.command_source) == ("folder", 5, None, str(folder))
    assert [_index(frames.frame(i)) for i in (4, 0, 2)] == [4, 0, 2]
    # a dataset: frames as the dataset module reads them, robots and homography from meta.json
    ds = read_dataset(NOISY)
    frames = FrameStore.open(str(NOISY), tmp_path / "out")
    assert (frames.kind, frames.count, frames.size) == ("dataset", ds.n_frames, (ds.width, ds.height))
    assert [r.id for r in frames.robots] == [1, 2, 3, 4]
    assert np.allclose(frames.homography, ds.homography)
    assert np.array_equal(frames.frame(7), ds.frame(7))        # PNG: lossless, the same pixels
    assert frames.robots_json()[0] == {"id": 1, "front": [220, 40, 40], "back": [235, 215, 40]}
    json.dumps(frames.info())
    # a markers file replaces the dataset's robots and gives the model
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"marker": {"model": "dots", "units": "px", "front_radius": 6,
                                              "back_radius": 6},
                                   "robots": [{"id": 9, "front": [220, 40, 40], "back": [40, 90, 230]}]}))
    frames = FrameStore.open(str(NOISY), tmp_path / "out", markers=markers)
    assert [r.id for r in frames.robots] == [9] and frames.marker.model == "dots"


def test_capture_is_for_live_sources_only(video, tmp_path):
    with pytest.raises(InputError, match="only a camera or a stream"):
        FrameStore.open(str(video), tmp_path).capture()


def test_live_stream_frames_are_captured_and_found_again(tmp_path):
    server = StreamServer(0)
    stop = threading.Event()

    def publish():
        k = 0
        while not stop.is_set():
            server.publish_frame(_numbered(k % 100))
            k += 1
            time.sleep(1 / 30)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    url = f"{server.url}/stream.mjpg"
    try:
        frames = FrameStore.open(url, tmp_path)
        assert (frames.kind, frames.count, frames.size) == ("live", None, (320, 240))
        with pytest.raises(InputError, match="no frames captured yet"):
            frames.frame(0)
        shown = []
        for k in range(3):
            assert frames.capture() == k
            shown.append(_index(frames.frame(k)))
        assert frames.count == 3
        assert shown == sorted(set(shown))                          # each capture a newer frame
        assert frames.command_source == str(tmp_path / CAPTURED)
        assert sorted(p.name for p in (tmp_path / CAPTURED).iterdir()) == ["000000.png", "000001.png", "000002.png"]
        first = frames.frame(0).copy()
        frames.close()
        again = FrameStore.open(url, tmp_path)                      # reopened: the captured frames are there
        assert again.count == 3 and np.array_equal(again.frame(0), first)
        assert again.capture() == 3
        again.close()
    finally:
        stop.set()
        thread.join()
        server.close()
