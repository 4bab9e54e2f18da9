"""The 4:2:0 codec round trip (visform.camera.codec): frames come back whole,
and colour is displaced by the chroma siting as the closed form says.

Closed form used below: OpenCV's FFmpeg decoder upsamples 4:2:0 chroma by
repeating each sample over its 2x2 block of pixels. A sample sited on the
even column ("left": [1 2 1]/4 around column 2k) is then shown on columns
2k and 2k+1: colour moves +0.5 px horizontally. Sited at the block's centre
("center": the 2x2 mean), it stays where it was. "topleft" moves it +0.5 px
both ways. Luma is kept at full resolution and does not move.
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from visform.camera import codec
from visform.common.errors import InputError

W, H, R = 192, 144, 8.0                        # a 4 x 3 grid of discs, 48 px apart
BODY_RGB, CYAN_RGB = (35, 37, 40), (40, 200, 220)


def discs(centres: np.ndarray, rgb, ss: int = 8) -> np.ndarray:
    """Anti-aliased discs (8x8 supersampled coverage) on the dark body colour."""
    yy, xx = np.mgrid[0:H * ss, 0:W * ss]
    x, y = (xx + 0.5) / ss - 0.5, (yy + 0.5) / ss - 0.5
    inside = np.zeros(xx.shape, bool)
    for cx, cy in centres:
        inside |= (x - cx) ** 2 + (y - cy) ** 2 <= R * R
    cov = inside.reshape(H, ss, W, ss).mean(axis=(1, 3))[..., None]
    fg, bg = np.array(rgb[::-1], float), np.array(BODY_RGB[::-1], float)
    return np.rint(bg + cov * (fg - bg)).astype(np.uint8)


def grid_centres(rng: np.random.Generator) -> np.ndarray:
    g = np.array([(24 + 48 * i, 24 + 48 * j) for j in range(3) for i in range(4)], float)
    return g + rng.uniform(-1.0, 1.0, g.shape)


def centroid_bias(frames, centres_per_frame):
    """Mean (dx, dy) of the chroma-weighted and the luma-weighted centroid of
    every disc minus its true centre (weights: the pixel's distance from the
    body colour in Cb, Cr, resp. Y, above 10 % of the largest)."""
    body = codec.to_ycc(np.array([[BODY_RGB[::-1]]], np.uint8))[0, 0]
    yy, xx = np.mgrid[0:H, 0:W]
    out = {"chroma": [], "luma": []}
    for img, centres in zip(frames, centres_per_frame):
        d = codec.to_ycc(img) - body
        for name, w in (("chroma", np.hypot(d[..., 1], d[..., 2])), ("luma", np.abs(d[..., 0]))):
            for cx, cy in centres:
                near = (np.abs(xx - cx) < 2 * R) & (np.abs(yy - cy) < 2 * R)
                ww = np.where(near & (w > 0.1 * w[near].max()), w, 0.0)
                out[name].append(((ww * xx).sum() / ww.sum() - cx, (ww * yy).sum() / ww.sum() - cy))
    return {k: np.mean(v, axis=0) for k, v in out.items()}


@pytest.fixture(scope="module")
def disc_frames():
    rng = np.random.default_rng(26)
    centres = [grid_centres(rng) for _ in range(3)]
    return [discs(c, CYAN_RGB) for c in centres], centres


# expected chroma shift (dx, dy), px, from the closed form in the module docstring
SITING = {"left": (0.5, 0.0), "center": (0.0, 0.0), "topleft": (0.5, 0.5)}


@pytest.mark.parametrize("codec_name", ["h264", "hevc"])
@pytest.mark.parametrize("site", list(SITING))
def test_chroma_moves_by_its_siting_and_luma_stays(disc_frames, codec_name, site):
    pytest.importorskip("av")
    frames, centres = disc_frames
    out = codec.round_trip(frames, codec_name, crf=18, chroma_location=site)
    bias = centroid_bias(out, centres)
    # tolerance 0.15 px: codec quantisation moves single discs by ~0.1 px (36 discs averaged)
    assert bias["chroma"] == pytest.approx(SITING[site], abs=0.15)
    assert bias["luma"] == pytest.approx((0.0, 0.0), abs=0.1)


def test_mp4v_through_opencv_keeps_colour_in_place(disc_frames):
    """swscale's BGR -> yuv420p averages each 2x2 block (centre siting): no shift."""
    frames, centres = disc_frames
    out = codec.round_trip(frames, "mp4v")
    bias = centroid_bias(out, centres)
    assert bias["chroma"] == pytest.approx((0.0, 0.0), abs=0.15)
    assert bias["luma"] == pytest.approx((0.0, 0.0), abs=0.1)


@pytest.mark.parametrize("codec_name", ["h264", "hevc", "mp4v"])
def test_every_frame_comes_back_close_to_what_went_in(codec_name):
    if codec_name != "mp4v":
        pytest.importorskip("av")
    rng = np.random.default_rng(3)
    n = cv2.GaussianBlur(rng.normal(0, 1, (H, W, 3)).astype(np.float32), (0, 0), 4.0)
    base = np.clip(128 + 40 * n / n.std(), 0, 255).astype(np.uint8)        # smooth colour blobs
    frames = [np.roll(base, 3 * k, axis=1) for k in range(5)]          # a pan, 3 px a frame
    out = codec.round_trip(frames, codec_name)
    assert len(out) == len(frames)
    assert all(b.shape == frames[0].shape and b.dtype == np.uint8 for b in out)
    err = np.array([[np.abs(codec.to_ycc(a) - codec.to_ycc(b)).mean(axis=(0, 1)) for a in frames]
                    for b in out])                                      # (decoded, sent, Y/Cb/Cr)
    assert (err[..., 0].argmin(axis=1) == np.arange(len(frames))).all()   # in order, none lost
    mine = err[np.arange(len(frames)), np.arange(len(frames))]
    # measured at the default CRFs: luma 1.4-1.8 levels, chroma 2.6-3.4 (it is at half resolution)
    assert (mine[:, 0] < 3.0).all() and (mine[:, 1:] < 6.0).all()


def test_to_i420_of_a_flat_colour_is_its_bt601_code():
    """BT.601 limited range (ITU-R BT.601-7): white -> (235, 128, 128), black -> 16."""
    img = np.zeros((4, 6, 3), np.uint8)
    img[:2] = 255
    yuv = codec.to_i420(img, "center")
    assert (yuv[:2] == 235).all() and (yuv[2:4] == 16).all()
    assert (np.abs(yuv[4:].astype(int) - 128) <= 1).all()


@pytest.mark.parametrize("kwargs, words", [
    ({"codec": "vp9"}, "unknown codec"),
    ({"codec": "mp4v", "crf": 20}, "mp4v"),
    ({"codec": "h264", "crf": 60}, "crf"),
    ({"codec": "h264", "chroma_location": "bottom"}, "chroma_location"),
])
def test_bad_options_are_one_line(kwargs, words):
    with pytest.raises(InputError, match=words):
        codec.round_trip([np.zeros((16, 16, 3), np.uint8)], **kwargs)


def test_odd_size_is_refused():
    pytest.importorskip("av")
    with pytest.raises(InputError, match="even frame size"):
        codec.round_trip([np.zeros((15, 16, 3), np.uint8)], "h264")


def test_missing_pyav_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)          # import av -> ImportError
    with pytest.raises(InputError, match=r"visform\[video\]"):
        codec.round_trip([np.zeros((16, 16, 3), np.uint8)], "h264")
