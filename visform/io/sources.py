"""Frame sources: video files, image folders, labelled-frames datasets and live
cameras and camera streams, all iterating ``(frame_index, t seconds, frame BGR uint8)``.

Every source has `name`, `size` (width, height) px, a nominal `fps`, `frames`
(the expected count, or None when unknown, e.g. a camera) and `robots` (the
markers' colours when the source carries them: datasets). :func:`open_source`
picks one from a command-line argument.

Timestamps. Video files give each frame its container time,
``CAP_PROP_POS_MSEC``, so a variable frame rate and dropped frames show as they
are; a time that is missing or nonsense (not finite, or not after the previous
frame's) falls back to the previous time plus one nominal period
(:func:`next_time`). Cameras take the driver's time the same way, falling back
to the monotonic clock. Image folders and datasets play at their nominal rate.

Faults. Opening an empty, unreadable or undecodable file (unknown container or
codec) raises :class:`InputError` at once. A file that stops decoding before the
end its container announces (truncated or corrupt) yields every frame it
decoded and then raises InputError, so a consumer that writes as it goes keeps
them. A camera that stops delivering frames ends the iteration and sets
`stop_reason`.

FFmpeg's own log lines are silenced (``OPENCV_FFMPEG_LOGLEVEL``, read when
OpenCV first opens a video; set here unless the user set it), as are OpenCV's
while a file is opened: our messages say what is wrong, in one line.
"""

from __future__ import annotations

import math
import os
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Protocol

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")   # AV_LOG_QUIET

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from visform.common.errors import InputError  # noqa: E402
from visform.common.types import Frame  # noqa: E402
from visform.vision.colours import MarkerColours, robots_from_json  # noqa: E402

if TYPE_CHECKING:
    from visform.io.dataset import Dataset

Item = tuple[int, float, Frame]     # frame index, t s, frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_FPS = 30.0                  # nominal rate when a source states none
CAMERA_PATIENCE = 5                 # failed reads in a row after which a camera has stopped
STREAM_TIMEOUT_S = 4.0              # a stream URL that says nothing for this long is unreachable
STREAM_READ_TIMEOUT_S = 1.0         # one read of an open stream gives up after this long
STREAM_SCHEMES = ("http://", "https://", "rtsp://", "rtsps://", "rtmp://", "udp://", "tcp://")


class Source(Protocol):
    """What the tracker reads: frames in order with their index and time."""

    name: str
    size: tuple[int, int]           # (width, height) px
    fps: float                      # nominal frames per second
    frames: int | None              # expected number of frames, if known
    robots: tuple[MarkerColours, ...] | None   # the markers' colours, if the source carries them
    homography: NDArray[np.float64] | None     # world m -> px, if the source carries one

    def __iter__(self) -> Iterator[Item]: ...


def next_time(prev: float | None, stamp: float, dt: float) -> float:
    """Time (s) of a frame whose container says `stamp` s, after a frame at
    `prev` (None for the first): `stamp` when it is finite and after `prev`
    (first frame: finite and >= 0), else ``prev + dt`` (first frame: 0)."""
    if prev is None:
        return stamp if math.isfinite(stamp) and stamp >= 0.0 else 0.0
    return stamp if math.isfinite(stamp) and stamp > prev else prev + dt


def nominal_fps(value: float) -> float:
    """A container's stated rate, or DEFAULT_FPS when it states none or nonsense."""
    return value if math.isfinite(value) and 0.0 < value <= 1000.0 else DEFAULT_FPS


# -- image folders and datasets ------------------------------------------------------------

def read_image(path: Path, size: tuple[int, int] | None = None) -> Frame:
    """A BGR frame from an image file; InputError if unreadable or not `size`."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot read as an image")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(f"{path}: frame is {img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}")
    return img


@dataclass(frozen=True)
class ImageFolder:
    """The images of a folder, in name order, at a nominal `fps`."""

    files: tuple[Path, ...]
    size: tuple[int, int]
    fps: float = DEFAULT_FPS
    name: str = ""
    robots: None = None
    homography: None = None

    @classmethod
    def open(cls, folder: str | Path, fps: float = DEFAULT_FPS) -> "ImageFolder":
        folder = Path(folder)
        files = tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
        if not files:
            raise InputError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        first = read_image(files[0])
        return cls(files, (first.shape[1], first.shape[0]), fps, str(folder))

    @property
    def frames(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[Item]:
        for i, f in enumerate(self.files):
            yield i, i / self.fps, read_image(f, self.size)


@dataclass(frozen=True)
class DatasetFrames:
    """The frames of a labelled-frames dataset (visform.io.dataset), at the
    dataset's nominal fps; `homography` is its meta.json's, if any."""

    dataset: "Dataset"
    size: tuple[int, int]
    fps: float
    name: str
    robots: tuple[MarkerColours, ...]
    frames: int
    homography: NDArray[np.float64] | None = None
    lens: Any = None             # the dataset's lens model, if its frames are distorted

    def __iter__(self) -> Iterator[Item]:
        for i, frame in enumerate(self.dataset):
            yield i, i / self.fps, frame


def open_dataset(folder: str | Path) -> tuple["Dataset", DatasetFrames, tuple[MarkerColours, ...]]:
    """A labelled-frames dataset, its frame source and its robots' colours."""
    from visform.io.dataset import read_dataset

    ds = read_dataset(folder)
    robots = robots_from_json(ds.meta["robots"], f"{Path(folder) / 'meta.json'}: robots")
    source = DatasetFrames(ds, (ds.width, ds.height), ds.fps, str(folder), robots, ds.n_frames,
                           ds.homography, ds.lens)
    return ds, source, robots


# -- video files ---------------------------------------------------------------------------

@contextmanager
def _quiet_opencv():
    """OpenCV's own log (open failures print ERROR lines) silenced for a block."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(level)


def fourcc_text(code: float) -> str:
    """A CAP_PROP_FOURCC value as its four characters ('' if none)."""
    c = int(code) & 0xFFFFFFFF
    if c in (0, 0xFFFFFFFF):
        return ""
    text = c.to_bytes(4, "little").decode("latin-1")
    return text if text.isprintable() else f"0x{c:08x}"


_CONTAINERS = ((b"\x1aE\xdf\xa3", "Matroska/WebM"), (b"RIFF", "AVI"), (b"ftyp", "MP4/MOV"),
               (b"moov", "MP4/MOV"), (b"mdat", "MP4/MOV"))


def _container(head: bytes) -> str | None:
    """The container whose magic bytes start `head` (a file's first bytes), if known."""
    return next((name for magic, name in _CONTAINERS if head.startswith(magic) or head[4:8] == magic), None)


def container_of(path: Path) -> str | None:
    """The container of a file, from its first 8 bytes (None if unknown)."""
    with path.open("rb") as fh:
        return _container(fh.read(8))


def sniff(path: Path) -> tuple[str | None, str | None]:
    """(container, codec) from a file's own headers, for error messages: the
    container from its magic bytes, the codec from an AVI stream header, a
    Matroska CodecID or an MP4 sample description; None where not found."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(1 << 16)
        fh.seek(max(0, size - (1 << 20)))
        tail = fh.read()
    container = _container(head)
    codec = None
    if container == "AVI":
        m = re.search(rb"strh.{4}vids(.{4})", head, re.S)
        codec = m and m.group(1).decode("latin-1")
    elif container == "Matroska/WebM":
        m = re.search(rb"\x86[\x81-\xff]([VAS]_[\x21-\x7e]+)", head)
        codec = m and m.group(1).decode("ascii")
    elif container == "MP4/MOV":
        both = head + tail
        i = both.find(b"stsd")
        codec = both[i + 16:i + 20].decode("latin-1") if i >= 0 else None
    if codec is not None and not codec.isprintable():
        codec = None
    return container, codec


def _vint(data: bytes, i: int) -> tuple[int | None, int]:
    """An EBML variable-length integer at `i`: (value, or None when all ones
    (unknown size), index after it)."""
    first = data[i]
    length = 9 - first.bit_length()
    if not 1 <= length <= 8 or i + length > len(data):
        raise ValueError("bad EBML length")
    value = first & (0xFF >> length)
    for b in data[i + 1:i + length]:
        value = (value << 8) | b
    return (None if value == (1 << (7 * length)) - 1 else value), i + length


def announced_size(path: Path, container: str) -> int | None:
    """The file size the container's own headers announce (None if they do not
    say): the RIFF size of an AVI, the end of the last top-level MP4 box, the
    end of a Matroska Segment. Larger than the file: it was cut short."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(64)
        try:
            if container == "AVI":
                return 8 + int.from_bytes(head[4:8], "little")
            if container == "Matroska/WebM":
                n, i = _vint(head, 4)
                i += n
                if head[i:i + 4] != b"\x18\x53\x80\x67":
                    return None
                n, j = _vint(head, i + 4)
                return None if n is None else j + n
            pos = 0
            while pos < size:
                fh.seek(pos)
                box = fh.read(16)
                if len(box) < 8:
                    return pos + 8
                n = int.from_bytes(box[:4], "big")
                if n == 1:
                    n = int.from_bytes(box[8:16], "big")
                if n == 0:
                    return size
                if n < 8:
                    return None
                pos += n
            return pos
        except (ValueError, IndexError):
            return None


def _open_failure(path: Path) -> InputError:
    """The clearest message we can give for a file OpenCV cannot open."""
    size = path.stat().st_size
    if size == 0:
        return InputError(f"{path}: empty file")
    container, codec = sniff(path)
    if container is None:
        return InputError(f"{path}: not a video file that OpenCV's FFmpeg back end can read "
                          "(no known container header)")
    announced = announced_size(path, container)
    if announced is not None and announced > size:
        return InputError(f"{path}: cut short: this {container} file has {size} bytes, its headers "
                          f"announce {announced}; nothing could be decoded")
    if codec:
        return InputError(f"{path}: cannot decode this {container} file with codec {codec!r}: this "
                          "OpenCV build has no decoder for it, or the file is damaged")
    return InputError(f"{path}: cannot open this {container} file: damaged")


@dataclass(frozen=True)
class VideoFile:
    """A video file decoded by OpenCV's FFmpeg back end, with container timestamps.
    `frames` is the container's frame count (None if it gives none); `codec`
    its FOURCC; `threads` FFmpeg's decoding threads (None: OpenCV's default,
    one per CPU; the frames are the same whatever the count).

    Iterating gives a fresh array per frame; :meth:`decoded` can decode into
    a ring of reused arrays instead."""

    path: Path
    size: tuple[int, int]
    fps: float
    frames: int | None
    codec: str
    name: str = ""
    robots: None = None
    homography: None = None
    exact_count: bool = False       # the container counts its frames (MP4, AVI), not estimates them
    threads: int | None = None

    @classmethod
    def open(cls, path: str | Path) -> "VideoFile":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        try:
            with path.open("rb"):
                pass
        except OSError as exc:
            raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
        cap = _capture(path)
        if not cap.isOpened():
            raise _open_failure(path)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = nominal_fps(cap.get(cv2.CAP_PROP_FPS))
        codec = fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
        cap.release()
        if w <= 0 or h <= 0:
            raise _open_failure(path)
        exact = container_of(path) in ("MP4/MOV", "AVI")
        return cls(path, (w, h), fps, count if count > 0 else None, codec, str(path), exact_count=exact)

    def __iter__(self) -> Iterator[Item]:
        return self.decoded()

    def decoded(self, ring: int = 0) -> Iterator[Item]:
        """The frames in order, each a fresh array; with `ring` >= 1, decoded
        into `ring` arrays taken in turn (OpenCV writes into them: no
        allocation per frame), so that a frame is overwritten `ring` frames
        later."""
        cap = _capture(self.path, self.threads)
        if not cap.isOpened():
            raise _open_failure(self.path)
        w, h = self.size
        buffers = [np.empty((h, w, 3), np.uint8) for _ in range(ring)]
        dt = 1.0 / self.fps
        t: float | None = None
        k = 0
        try:
            while True:
                ok, frame = cap.read(image=buffers[k % ring]) if ring else cap.read()
                if not ok or frame is None:
                    break
                if frame.ndim != 3 or (frame.shape[1], frame.shape[0]) != self.size:
                    raise InputError(f"{self.path}: frame {k} is {frame.shape[1]}x{frame.shape[0]}, "
                                     f"the stream started at {self.size[0]}x{self.size[1]}")
                t = next_time(t, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, dt)
                yield k, t, frame
                k += 1
        finally:
            cap.release()
        self._check_complete(k, t)

    def _check_complete(self, decoded: int, last_t: float | None) -> None:
        """InputError when decoding stopped before the announced end: fewer frames
        than the container counts (MP4, AVI); or, where the count is an estimate
        from the duration (Matroska), fewer frames and an end more than 1.5
        frame periods short of the duration, so that a variable-rate file is not
        taken for a truncated one."""
        if decoded == 0:
            raise InputError(f"{self.path}: no frame could be decoded (codec {self.codec or 'unknown'}): "
                             "damaged file")
        if self.frames is None or decoded >= self.frames:
            return
        duration = self.frames / self.fps
        if not self.exact_count and last_t is not None and last_t + 1.5 / self.fps >= duration:
            return
        raise InputError(f"{self.path}: truncated or corrupt: {decoded} of {self.frames} frames decoded "
                         f"(the last at t = {last_t:.3f} s of {duration:.3f} s)")


def _capture(path: Path, threads: int | None = None) -> cv2.VideoCapture:
    params = [] if threads is None else [cv2.CAP_PROP_N_THREADS, threads]
    with _quiet_opencv():
        return cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, params)


# -- live cameras ---------------------------------------------------------------------------

@dataclass
class CameraSource:
    """A live camera ``cam:N`` (cv2.VideoCapture(N)) or a stream URL
    (``http://`` MJPEG, ``rtsp://``, ... through FFmpeg), iterated once. Times
    are the driver's (CAP_PROP_POS_MSEC, from the first frame) while they
    increase, else the monotonic clock since the first frame. The iteration
    ends when the camera fails `patience` reads in a row, and `stop_reason`
    says so. A stream that does not answer within STREAM_TIMEOUT_S is an
    InputError."""

    index: int | str                # device index, or the stream's URL
    size: tuple[int, int]
    fps: float
    name: str = ""
    frames: None = None
    robots: None = None
    homography: None = None
    patience: int = CAMERA_PATIENCE
    stop_reason: str | None = field(default=None, init=False)
    _cap: object = field(default=None, init=False, repr=False)
    _first: Frame | None = field(default=None, init=False, repr=False)
    _stop: bool = field(default=False, init=False, repr=False)

    def stop(self) -> None:
        """End the iteration after the read in progress (from another thread)."""
        self._stop = True

    @classmethod
    def open(cls, index: int | str, patience: int = CAMERA_PATIENCE) -> "CameraSource":
        url = isinstance(index, str)
        name = index if url else f"cam:{index}"
        with _quiet_opencv():
            cap = (cv2.VideoCapture(index, cv2.CAP_FFMPEG,
                                    [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(STREAM_TIMEOUT_S * 1000),
                                     cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(STREAM_READ_TIMEOUT_S * 1000)])
                   if url else cv2.VideoCapture(index))
        if not cap.isOpened():
            raise InputError(f"{name}: cannot open the stream (unreachable, refused, or not a video "
                             f"stream; waited at most {STREAM_TIMEOUT_S:g} s)" if url else
                             f"{name}: cannot open camera {index} (no such device, or it is busy)")
        ok, frame = cap.read()
        if not ok or frame is None:
            cap.release()
            raise InputError(f"{name}: the camera opened but delivered no frame")
        src = cls(index, (frame.shape[1], frame.shape[0]), nominal_fps(cap.get(cv2.CAP_PROP_FPS)),
                  name, patience=patience)
        src._cap, src._first = cap, frame
        return src

    def __iter__(self) -> Iterator[Item]:
        cap, frame = self._cap, self._first
        if cap is None:
            raise RuntimeError(f"{self.name}: a camera source iterates once")
        self._cap = self._first = None
        clock0 = time.monotonic()
        stamp0 = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        t = 0.0
        k = failures = 0
        try:
            while True:
                if frame is not None:
                    if k:
                        stamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 - stamp0
                        good = math.isfinite(stamp) and stamp > t
                        t = stamp if good else max(time.monotonic() - clock0, t + 1e-6)
                    yield k, t, frame
                    k += 1
                if self._stop:
                    return
                ok, frame = cap.read()
                if not ok or frame is None:
                    frame = None
                    failures += 1
                    if failures >= self.patience:
                        self.stop_reason = (f"{self.name}: the camera stopped delivering frames after "
                                            f"{k} frames ({self.patience} failed reads in a row)")
                        return
                elif (frame.shape[1], frame.shape[0]) != self.size:
                    self.stop_reason = (f"{self.name}: the camera changed its frame size to "
                                        f"{frame.shape[1]}x{frame.shape[0]} after {k} frames")
                    return
                else:
                    failures = 0
        finally:
            cap.release()


# -- choosing a source -----------------------------------------------------------------------

def _camera_index(spec: str) -> int:
    text = spec[4:]
    if not re.fullmatch(r"[0-9]+", text):
        raise InputError(f"{spec}: expected cam:N with N a camera index (0, 1, ...)")
    return int(text)


def open_source(spec: str) -> Source:
    """The source a command-line argument names: ``cam:N``, a stream URL
    (``http://HOST:PORT/stream.mjpg``, ``rtsp://...``), a labelled-frames
    dataset folder (it has meta.json), an image folder, or a video file."""
    if spec.startswith("cam:"):
        return CameraSource.open(_camera_index(spec))
    if spec.lower().startswith(STREAM_SCHEMES):
        return CameraSource.open(spec)
    p = Path(spec)
    if p.is_dir():
        if (p / "meta.json").is_file():
            return open_dataset(p)[1]
        return ImageFolder.open(p)
    if p.exists():
        return VideoFile.open(p)
    raise InputError(f"{spec}: no such file or folder")
