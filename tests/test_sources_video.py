"""Frame sources (visform.io.sources): video files in the codecs this OpenCV
build writes, container timestamps and their fallback, the fault cases, the
live camera (with a stand-in capture device), image folders and datasets.

Codec probe of this build (opencv-python-headless 5.1, FFmpeg avcodec 63):
encoders mp4v, MJPG, XVID, FFV1, HFYU, VP90 open; avc1/H264/X264 and
hev1/hvc1/HEVC do not (no H.264 or HEVC encoder), though their decoders are
present -- test_sources_h264.py decodes a hand-made H.264 MP4.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from visform.common.errors import InputError
from visform.io import sources as src_mod
from visform.io.sources import (
    DEFAULT_FPS,
    CameraSource,
    DatasetFrames,
    ImageFolder,
    VideoFile,
    next_time,
    open_source,
)
from visform.vision import synthetic as sy

SIZE = (160, 120)
N = 24
FPS = 30.0


@pytest.fixture(scope="module")
def clip():
    """24 frames: one robot driving right over a lightly noisy floor (seeded)."""
    rng = np.random.default_rng(3)
    frames = []
    for k in range(N):
        f = sy.floor(SIZE)
        sy.draw_robots(f, np.array([[30.0 + 4 * k, 60.0]]), np.array([0.3]), [((220, 40, 40), (235, 215, 40))])
        frames.append(np.clip(f + rng.normal(0, 2.0, f.shape), 0, 255).astype(np.uint8))
    return frames


def write_video(path, frames, fourcc, fps=FPS):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (frames[0].shape[1], frames[0].shape[0]))
    assert w.isOpened(), f"this OpenCV build cannot write {fourcc}"
    for f in frames:
        w.write(f)
    w.release()
    return path


def psnr(a, b):
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


# -- decoding and timestamps ---------------------------------------------------------------

def test_ffv1_mkv_is_lossless_with_container_times(clip, tmp_path):
    src = open_source(str(write_video(tmp_path / "a.mkv", clip, "FFV1")))
    assert isinstance(src, VideoFile)
    assert (src.size, src.fps, src.frames, src.codec) == (SIZE, FPS, N, "ffv1")
    got = list(src)
    assert [k for k, _, _ in got] == list(range(N))
    for (_, _, f), ref in zip(got, clip):
        assert f.dtype == np.uint8 and np.array_equal(f, ref)       # bit-identical
    # Matroska stores times in 1 ms ticks: k/30 s rounded to the ms.
    np.testing.assert_allclose([t for _, t, _ in got], np.arange(N) / FPS, atol=0.5e-3 + 1e-9)
    assert list(src) and len(list(src)) == N                         # a file source iterates again


@pytest.mark.parametrize("fourcc,ext,min_psnr", [("mp4v", ".mp4", 30.0), ("MJPG", ".avi", 30.0),
                                                  ("FFV1", ".avi", None)])
def test_codecs_decode_every_frame_at_its_time(clip, tmp_path, fourcc, ext, min_psnr):
    # mp4v and MJPG are lossy: a PSNR of 30 dB is a loose floor (measured ~40 dB
    # here); FFV1 is lossless in any container (None: bit-identical).
    src = VideoFile.open(write_video(tmp_path / f"a{ext}", clip, fourcc))
    got = list(src)
    assert len(got) == N == src.frames
    np.testing.assert_allclose([t for _, t, _ in got], np.arange(N) / FPS, atol=1e-6)
    for (_, _, f), ref in zip(got, clip):
        assert np.array_equal(f, ref) if min_psnr is None else psnr(f, ref) >= min_psnr


def test_next_time_takes_container_times_and_falls_back_on_nonsense():
    dt = 0.04
    seq = [0.0, 0.05, 0.05, float("nan"), 0.30, 0.10, 0.35]
    t, out = None, []
    for s in seq:
        t = next_time(t, s, dt)
        out.append(t)
    # 0.05 repeats -> 0.05 + dt; NaN -> + dt; 0.30 accepted (a dropped frame);
    # 0.10 goes back -> 0.30 + dt; 0.35 is not after 0.34 -> accepted (0.35 > 0.34).
    np.testing.assert_allclose(out, [0.0, 0.05, 0.09, 0.13, 0.30, 0.34, 0.35])
    assert next_time(None, -3.0, dt) == 0.0 and next_time(None, float("inf"), dt) == 0.0


class FakeCapture:
    """A stand-in for cv2.VideoCapture: serves `frames`, then fails `fail`
    reads (-1: forever) and serves the rest; POS_MSEC from `stamps` (ms)."""

    def __init__(self, frames, stamps=None, fps=30.0, fail_after=None, fail=-1, opened=True):
        self.frames, self.stamps, self.fps = list(frames), stamps, fps
        self.fail_after, self.fail, self.opened = fail_after, fail, opened
        self.k = 0          # frames served
        self.reads = 0
        self.released = False

    def isOpened(self):
        return self.opened

    def read(self):
        self.reads += 1
        if self.fail_after is not None and self.k >= self.fail_after and self.fail != 0:
            self.fail -= 1
            return False, None
        if self.k >= len(self.frames):
            return False, None
        self.k += 1
        return True, self.frames[self.k - 1].copy()

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 0.0 if self.stamps is None or self.k == 0 else float(self.stamps[self.k - 1])
        if prop == cv2.CAP_PROP_FPS:
            return self.fps
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return self.frames[0].shape[1]
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return self.frames[0].shape[0]
        if prop == cv2.CAP_PROP_FRAME_COUNT:
            return len(self.frames)
        if prop == cv2.CAP_PROP_FOURCC:
            return float(cv2.VideoWriter_fourcc(*"FAKE"))
        return 0.0

    def release(self):
        self.released = True


def patch_capture(monkeypatch, make):
    monkeypatch.setattr(src_mod.cv2, "VideoCapture", lambda *a, **k: make())


def test_file_without_timestamps_plays_at_its_nominal_rate(clip, tmp_path, monkeypatch):
    # A container that gives POS_MSEC = 0 for every frame and no frame rate:
    # the fallback is DEFAULT_FPS, t = k / 30.
    path = tmp_path / "x.mkv"
    path.write_bytes(b"placeholder")
    patch_capture(monkeypatch, lambda: FakeCapture(clip[:6], stamps=None, fps=0.0))
    got = list(VideoFile.open(path))
    np.testing.assert_allclose([t for _, t, _ in got], np.arange(6) / DEFAULT_FPS)


# -- faults ----------------------------------------------------------------------------------

def test_truncated_mkv_yields_what_it_decoded_then_fails(clip, tmp_path):
    path = write_video(tmp_path / "a.mkv", clip, "FFV1")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 6 // 10])       # cut 40 % off the end
    src = VideoFile.open(path)
    got = []
    with pytest.raises(InputError, match=r"truncated or corrupt: \d+ of 24 frames decoded"):
        for item in src:
            got.append(item)
    assert 5 < len(got) < N
    for k, t, f in got:                                 # what was decoded is exact
        assert np.array_equal(f, clip[k])


@pytest.mark.parametrize("fourcc,ext", [("FFV1", ".mkv"), ("MJPG", ".avi"), ("mp4v", ".mp4")])
def test_corrupt_middle_ends_with_a_clear_error(clip, tmp_path, fourcc, ext):
    # 2000 random bytes over the middle break the container's structure, which
    # the demuxer reports by ending the stream early. (Damage that a decoder
    # conceals -- a few bytes inside one compressed frame -- cannot be seen
    # through OpenCV's API: such a frame decodes, garbled, and is tracked.)
    path = write_video(tmp_path / f"a{ext}", clip, fourcc)
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 2000] = np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    got = []
    with pytest.raises(InputError, match=r"truncated or corrupt: \d+ of 24 frames decoded"):
        for item in VideoFile.open(path):
            got.append(item)
    assert 0 < len(got) < N
    if fourcc == "FFV1":              # lossless: the frames before the damage are exact
        assert all(np.array_equal(f, clip[k]) for k, _, f in got[:len(got) // 2])


def test_mp4_cut_before_its_index_fails_at_open(clip, tmp_path):
    path = write_video(tmp_path / "a.mp4", clip, "mp4v")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 200])           # OpenCV's MP4 writer puts moov last
    with pytest.raises(InputError, match=r"cut short: this MP4/MOV file has \d+ bytes, its headers announce \d+"):
        open_source(str(path))


def test_empty_and_text_files(tmp_path):
    (tmp_path / "e.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="e.mp4: empty file"):
        open_source(str(tmp_path / "e.mp4"))
    (tmp_path / "t.mp4").write_text("this is not a video\n" * 50)
    with pytest.raises(InputError, match="t.mp4: not a video file"):
        open_source(str(tmp_path / "t.mp4"))


@pytest.mark.parametrize("fourcc,ext,old,new,named", [
    ("MJPG", ".avi", b"MJPG", b"QQQQ", "'QQQQ'"),          # AVI stream header and bitmap header
    ("FFV1", ".mkv", b"V_FFV1", b"V_QQQ1", "'V_QQQ1'"),     # Matroska CodecID
])
def test_unknown_codec_names_it(clip, tmp_path, fourcc, ext, old, new, named):
    path = write_video(tmp_path / f"a{ext}", clip[:4], fourcc)
    path.write_bytes(path.read_bytes().replace(old, new))
    with pytest.raises(InputError, match=f"codec {named}: this OpenCV build has no decoder"):
        open_source(str(path))


def test_missing_source_and_bad_camera_spec(tmp_path):
    with pytest.raises(InputError, match="no such file or folder"):
        open_source(str(tmp_path / "none.mkv"))
    with pytest.raises(InputError, match="cam:N"):
        open_source("cam:first")


# -- live camera -----------------------------------------------------------------------------

def test_camera_that_stops_delivering_ends_cleanly(clip, monkeypatch):
    fake = FakeCapture(clip, stamps=[1000.0 + 40.0 * k for k in range(N)], fail_after=10)
    patch_capture(monkeypatch, lambda: fake)
    src = open_source("cam:0")
    assert isinstance(src, CameraSource) and src.size == SIZE and src.frames is None
    got = list(src)                                     # no exception: the camera just stopped
    assert [k for k, _, _ in got] == list(range(10))
    for k, _, f in got:
        assert np.array_equal(f, clip[k])
    # driver times (1000 + 40 k ms) are taken relative to the first frame
    np.testing.assert_allclose([t for _, t, _ in got], 0.04 * np.arange(10))
    assert "stopped delivering frames after 10 frames" in src.stop_reason
    assert fake.released


def test_camera_rides_out_a_short_hiccup_and_uses_the_clock_without_driver_times(clip, monkeypatch):
    # Two failed reads after frame 4 (under the patience of 5), then frames
    # again until the device runs out; no driver times: the monotonic clock.
    fake = FakeCapture(clip[:8], stamps=None, fail_after=4, fail=2)
    patch_capture(monkeypatch, lambda: fake)
    src = CameraSource.open(0)
    got = list(src)
    assert [k for k, _, _ in got] == list(range(8))
    t = np.array([x for _, x, _ in got])
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert "after 8 frames" in src.stop_reason


def test_camera_that_cannot_open_or_gives_nothing(clip, monkeypatch):
    patch_capture(monkeypatch, lambda: FakeCapture(clip, opened=False))
    with pytest.raises(InputError, match="cam:3: cannot open camera 3"):
        open_source("cam:3")
    patch_capture(monkeypatch, lambda: FakeCapture([]))
    with pytest.raises(InputError, match="delivered no frame"):
        open_source("cam:0")


# -- folders ---------------------------------------------------------------------------------

def test_image_folder_and_dataset_folder(clip, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k, f in enumerate(clip[:5]):
        cv2.imwrite(str(folder / f"{k:03d}.png"), f)
    src = open_source(str(folder))
    assert isinstance(src, ImageFolder) and src.frames == 5
    assert [t for _, t, _ in src] == [k / DEFAULT_FPS for k in range(5)]

    ds = tmp_path / "ds"
    (ds / "frames").mkdir(parents=True)
    for k, f in enumerate(clip[:5]):
        cv2.imwrite(str(ds / "frames" / f"{k:06d}.png"), f)
    meta = {"format": "visform-labelled-frames/1", "width": SIZE[0], "height": SIZE[1], "fps": 25,
            "frame_pattern": "frames/{frame:06d}.png", "video": None,
            "robots": [{"id": 4, "front": [220, 40, 40], "back": [235, 215, 40]}]}
    (ds / "meta.json").write_text(json.dumps(meta))
    rows = "".join(f"{k},4,{30 + 4 * k},60,0.3,1\n" for k in range(5))
    (ds / "labels.csv").write_text("frame,robot,u,v,heading,visible\n" + rows)
    src = open_source(str(ds))
    assert isinstance(src, DatasetFrames) and src.frames == 5 and src.fps == 25
    assert [(r.id, r.front, r.back) for r in src.robots] == [(4, (220, 40, 40), (235, 215, 40))]
    got = list(src)
    assert [t for _, t, _ in got] == [k / 25 for k in range(5)]
    assert all(np.array_equal(f, clip[k]) for k, _, f in got)
