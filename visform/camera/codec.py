"""A real 4:2:0 video round trip: frames -> an encoded file -> the BGR frames a
user's `visform track` would see (decoded by OpenCV's FFmpeg VideoCapture, as
the tracker's video source does).

- "h264", "hevc": libx264 / libx265 through PyAV (the optional extra `video`).
  The BGR -> YCbCr conversion (BT.601, limited range: what OpenCV's decoder
  assumes) and the chroma subsampling are done here, so the chroma siting is
  known: "left" (H.264/HEVC/MPEG-2 default: chroma co-sited with the even
  luma column, centred between the two rows; [1 2 1]/4 horizontally),
  "center" (MPEG-1/JPEG: the mean of each 2x2 block) or "topleft" (co-sited
  with the even column and row; [1 2 1]/4 both ways). The siting is also
  written into the stream's VUI (x264/x265 `chromaloc`).
- "mp4v": MPEG-4 Part 2 through OpenCV's VideoWriter (core install); its
  conversion to 4:2:0 is FFmpeg's (swscale's), so `chroma_location` and
  `crf` do not apply.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.camera.spec import CHROMA_LOCATIONS, CODECS
from visform.common.errors import InputError
from visform.common.types import Frame


DEFAULT_CRF = {"h264": 23, "hevc": 28}                  # the encoders' own defaults
_ENCODER = {"h264": ("libx264", "x264-params"), "hevc": ("libx265", "x265-params")}
_CHROMALOC = {"left": 0, "center": 1, "topleft": 2}     # H.264/HEVC VUI chroma_sample_loc_type

# BT.601 limited range, rows Y, Cb, Cr over columns B, G, R (ITU-R BT.601-7, 8 bit)
_BGR_TO_YCC = np.array([[24.966, 128.553, 65.481],
                        [112.0, -74.203, -37.797],
                        [-18.214, -93.786, 112.0]], np.float32) / 255.0
_YCC_OFFSET = np.array([16.0, 128.0, 128.0], np.float32)


def check_options(codec: str, crf: int | None, chroma_location: str | None, field: str = "codec") -> None:
    """InputError (one line naming `field`) for an unknown codec, a CRF out of
    0..51, or a chroma siting the codec path cannot honour."""
    if codec not in CODECS:
        raise InputError(f"{field}: unknown codec {codec!r} (one of {', '.join(CODECS)})")
    if codec == "mp4v":
        if crf is not None or chroma_location is not None:
            raise InputError(f"{field}: mp4v goes through OpenCV's VideoWriter: "
                             "its quality and chroma siting are FFmpeg's (give no crf or chroma_location)")
        return
    if crf is not None and not (isinstance(crf, (int, np.integer)) and 0 <= crf <= 51):
        raise InputError(f"{field}: crf {crf!r} is not a whole number in 0..51")
    if chroma_location is not None and chroma_location not in CHROMA_LOCATIONS:
        raise InputError(f"{field}: unknown chroma_location {chroma_location!r} "
                         f"(one of {', '.join(CHROMA_LOCATIONS)})")


def _pyav():
    try:
        import av
    except ImportError:
        raise InputError("h264/hevc video needs PyAV: pip install 'visform[video]'") from None
    return av


def _121(a: NDArray[np.float32], axis: int) -> NDArray[np.float32]:
    """[1 2 1]/4 at the even samples along `axis` (edge sample repeated)."""
    a = np.moveaxis(a, axis, 0)
    left = np.concatenate([a[:1], a[1:-1:2]])             # sample 2k-1 (2k at the edge)
    out = 0.25 * left + 0.5 * a[0::2] + 0.25 * a[1::2]
    return np.moveaxis(out, 0, axis)


def subsample(c: NDArray[np.float32], chroma_location: str) -> NDArray[np.float32]:
    """A full-resolution chroma plane (h, w) at half resolution (h/2, w/2),
    each sample at its siting (see the module docstring)."""
    if chroma_location == "center":
        return 0.25 * (c[0::2, 0::2] + c[0::2, 1::2] + c[1::2, 0::2] + c[1::2, 1::2])
    h = _121(c, 1)
    if chroma_location == "left":
        return 0.5 * (h[0::2] + h[1::2])
    return _121(h, 0)


def to_ycc(img: Frame) -> NDArray[np.float32]:
    """BGR (..., 3) as BT.601 limited-range Y, Cb, Cr (..., 3), float."""
    return img.astype(np.float32) @ _BGR_TO_YCC.T + _YCC_OFFSET


def to_i420(img: Frame, chroma_location: str) -> NDArray[np.uint8]:
    """BGR (h, w, 3), h and w even, as planar Y, Cb, Cr 4:2:0 stacked into
    (3h/2, w) (the layout of FFmpeg's yuv420p)."""
    h, w = img.shape[:2]
    ycc = to_ycc(img)
    out = np.empty((h * 3 // 2, w), np.uint8)
    out[:h] = np.clip(np.rint(ycc[..., 0]), 0, 255)
    for k in (1, 2):
        plane = np.clip(np.rint(subsample(ycc[..., k], chroma_location)), 0, 255).astype(np.uint8)
        out[h + (k - 1) * h // 4:h + k * h // 4] = plane.reshape(h // 4, w)
    return out


def write_video(frames: Iterable[Frame], path: str | Path, codec: str = "h264", crf: int | None = None,
                chroma_location: str | None = None, fps: float = 15.0, preset: str = "medium") -> int:
    """Encode BGR `frames` (all one even size) into `path` (.mp4); the number
    of frames written. h264/hevc: `crf` (default the encoder's), `chroma_location`
    (default "left"), x264/x265 `preset`."""
    check_options(codec, crf, chroma_location)
    if codec == "mp4v":
        return _write_mp4v(frames, path, fps)
    av = _pyav()
    name, params = _ENCODER[codec]
    site = chroma_location or "left"
    count = 0
    with av.open(str(path), "w") as container:
        stream = None
        for img in frames:
            h, w = img.shape[:2]
            if stream is None:
                if h % 2 or w % 2:
                    raise InputError(f"codec {codec}: 4:2:0 video needs an even frame size, not {w}x{h}")
                stream = container.add_stream(name, rate=Fraction(fps).limit_denominator(1001))
                stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                cc = stream.codec_context
                cc.color_range, cc.colorspace = 1, 6          # limited range, SMPTE 170M (BT.601)
                stream.options = {"crf": str(DEFAULT_CRF[codec] if crf is None else int(crf)),
                                  "preset": preset,
                                  params: f"chromaloc={_CHROMALOC[site]}" + (":log-level=error" if codec == "hevc" else "")}
                size = (w, h)
            elif (w, h) != size:
                raise InputError(f"codec {codec}: frame {count} is {w}x{h}, the first was {size[0]}x{size[1]}")
            frame = av.VideoFrame.from_ndarray(to_i420(img, site), format="yuv420p")
            frame.color_range, frame.colorspace = 1, 6
            frame.pts = count
            container.mux(stream.encode(frame))
            count += 1
        if stream is not None:
            container.mux(stream.encode(None))
    return count


def _write_mp4v(frames: Iterable[Frame], path: str | Path, fps: float) -> int:
    writer = None
    count = 0
    for img in frames:
        if writer is None:
            h, w = img.shape[:2]
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
            if not writer.isOpened():
                raise InputError(f"{path}: this OpenCV cannot write mp4v video there")
        writer.write(img)
        count += 1
    if writer is not None:
        writer.release()
    return count


def read_video(path: str | Path) -> Iterator[Frame]:
    """The BGR frames of `path` as OpenCV's FFmpeg VideoCapture decodes them."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise InputError(f"{path}: OpenCV cannot open this video")
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            yield img
    finally:
        cap.release()


def round_trip(frames: Iterable[Frame], codec: str = "h264", crf: int | None = None,
               chroma_location: str | None = None, fps: float = 15.0, preset: str = "medium") -> list[Frame]:
    """`frames` through a real 4:2:0 encoder and back (a temporary .mp4):
    the decoded BGR frames, one per frame given."""
    with tempfile.TemporaryDirectory(prefix="visform-codec-") as tmp:
        path = Path(tmp) / "round-trip.mp4"
        n = write_video(frames, path, codec, crf, chroma_location, fps, preset)
        out = list(read_video(path))
    if len(out) != n:
        raise RuntimeError(f"codec {codec}: {n} frames encoded but {len(out)} decoded")
    return out
