"""Random access to the frames of a workbench's source: whatever `visform
track` takes (visform.io.sources.open_source): a video file, an image folder,
a labelled-frames dataset, a camera ``cam:N`` or a stream URL.

- A video file seeks as OpenCV's FFmpeg back end does (to the keyframe
  before a point 16 frames before the frame, then decoding forward); a
  frame up to FORWARD_FRAMES ahead of the last one read is decoded to without
  a seek, so stepping costs one decode; a step back (a frame just before the
  last one asked for) decodes the BACK_RUN frames up to it in one pass, so
  the next steps back are kept already. The last CACHE_FRAMES frames decoded
  are kept (least recently used dropped first).
- An image folder or a dataset reads the one file (a dataset's video as the
  dataset module does).
- A live source runs a newest-frame reader (visform.io.live_camera) and
  `capture` writes its newest frame to ``OUT/frames/NNNNNN.png``; those
  frames are the source from then on (an image folder the commands read), so
  a reopened workbench finds them again.

Frames are BGR uint8 arrays (H, W, 3), read-only (a cached frame is shared).
One lock serialises the decoder: the server may ask from several threads.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.types import Frame
from visform.io.sources import (IMAGE_SUFFIXES, CameraSource, DatasetFrames, ImageFolder, VideoFile,
                                open_source, read_image)
from visform.vision.colours import MarkerColours

CACHE_FRAMES = 32          # decoded frames kept (1280x720: 2.8 MB each)
STEP_BACK = 4              # a frame at most this far before the last one asked for is a step back ...
BACK_RUN = 16              # ... for which this many frames up to it are decoded and kept in one pass
FORWARD_FRAMES = 16        # a frame this few ahead of the decoder is decoded to, not sought (a seek decodes
                           # from its keyframe on: up to a keyframe interval)
CAPTURE_WAIT_S = 2.0       # capture() waits this long for a frame newer than the last captured
CAPTURED = "frames"        # OUT/frames/NNNNNN.png: the captured frames of a live source
CAPTURE_PATTERN = "{:06d}.png"


@dataclass
class FrameStore:
    """The frames of one source (open it with :meth:`open`). `count` is the
    number of frames (a live source: the frames captured so far, None before
    the first); `robots` the markers' colours (a dataset's meta.json, or the
    markers file; None when neither gives them), `marker` the marker model
    they give; `homography` and `lens` a dataset's own; `kind` one of
    ``video``, ``folder``, ``dataset``, ``live``; `command_source` what to
    give the commands as SOURCE for these frames (a live source's captured
    frames folder)."""

    name: str
    kind: str
    size: tuple[int, int]
    fps: float
    robots: tuple[MarkerColours, ...] | None
    marker: MarkerGeometry | None
    command_source: str
    homography: Any = None
    lens: Any = None
    dataset: Any = None
    markers_path: str | None = None
    cache_frames: int = CACHE_FRAMES
    _reader: Any = field(default=None, repr=False)
    _files: list[Path] = field(default_factory=list, repr=False)
    _count: int | None = field(default=None, repr=False)
    _cache: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _live: Any = field(default=None, repr=False)
    _out: Path | None = field(default=None, repr=False)
    _last_arrival: int = field(default=-1, repr=False)
    _last: int = field(default=-1, repr=False)      # the frame asked for last

    # -- opening -----------------------------------------------------------------------------

    @classmethod
    def open(cls, source: str, out: str | Path, markers: str | Path | None = None,
             cache_frames: int = CACHE_FRAMES) -> "FrameStore":
        """The frames of `source` (as `visform track` takes it); `out` the
        workbench's folder (a live source's frames are captured into it);
        `markers` a markers file (visform.io.markers), whose robots and model
        replace a dataset's; `cache_frames` decoded frames kept (0: every
        request decodes)."""
        from visform.io.markers import read_markers

        out = Path(out)
        m = None if markers is None else read_markers(markers)      # before a camera is opened
        src = open_source(str(source))
        robots = getattr(src, "robots", None)
        dataset = getattr(src, "dataset", None)
        marker = dataset.marker if dataset is not None else None
        if m is not None:
            robots, marker = m.robots, m.model or marker
        common = dict(robots=robots, marker=marker, markers_path=None if markers is None else str(markers),
                      cache_frames=cache_frames)
        if isinstance(src, CameraSource):
            return cls._open_live(src, out, common)
        if isinstance(src, DatasetFrames):
            return cls(src.name, "dataset", tuple(src.size), float(src.fps), command_source=str(source),
                       homography=src.homography, lens=src.lens, dataset=dataset, _count=src.frames, **common)
        if isinstance(src, ImageFolder):
            return cls(src.name, "folder", tuple(src.size), float(src.fps), command_source=str(source),
                       _files=list(src.files), _count=len(src.files), **common)
        if isinstance(src, VideoFile):
            reader = VideoReader(src)
            return cls(src.name, "video", tuple(src.size), float(src.fps), command_source=str(source),
                       _reader=reader, _count=reader.count, **common)
        raise InputError(f"{source}: not a source the workbench can step through")

    @classmethod
    def _open_live(cls, src: CameraSource, out: Path, common: dict) -> "FrameStore":
        from visform.io.live_camera import LiveCamera

        folder = out / CAPTURED
        files = captured_frames(folder, tuple(src.size))
        store = cls(src.name, "live", tuple(src.size), float(src.fps), command_source=str(folder),
                    _files=files, _count=len(files) or None, _out=out, **common)
        store._live = LiveCamera(src)
        return store

    # -- frames ------------------------------------------------------------------------------

    @property
    def live(self) -> bool:
        """A camera or a stream (frames come by `capture`)."""
        return self.kind == "live"

    @property
    def count(self) -> int | None:
        """Frames there are (a live source: captured so far; None before the first)."""
        return self._count

    def frame(self, i: int) -> Frame:
        """Frame `i` (BGR, read-only); InputError when there is no such frame."""
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise InputError(f"frame: expected an integer index, got {i!r}")
        i = int(i)
        n = self._count
        if n is None or not 0 <= i < n:
            raise InputError(f"frame {i}: {self.name} has " +
                             ("no frames captured yet" if n is None else f"{n} frames (0-{n - 1})"))
        with self._lock:
            img = self._cache.get(i)
            if img is not None:
                self._cache.move_to_end(i)
                self._last = i
                return img
            back = self.kind == "video" and self.cache_frames > 0 and i < self._last <= i + STEP_BACK
            first = max(0, i - min(BACK_RUN, self.cache_frames) + 1) if back else i
            for k in range(first, i + 1):        # stepping back: the run before i too, in one pass
                img = self._read(k)
                img.flags.writeable = False
                if self.cache_frames > 0:
                    self._cache[k] = img
                    while len(self._cache) > self.cache_frames:
                        self._cache.popitem(last=False)
            self._last = i
            return img

    def _read(self, i: int) -> Frame:
        if self.kind == "video":
            return self._reader.frame(i)
        if self.kind == "dataset":
            return self.dataset.frame(i)
        return read_image(self._files[i], self.size)

    def capture(self) -> int:
        """Live sources: write the camera's newest frame (newer than the last
        captured, waiting up to CAPTURE_WAIT_S) to ``OUT/frames/NNNNNN.png``;
        its index. InputError for other sources, or when the camera gives none."""
        if self.kind != "live":
            raise InputError(f"{self.name}: capture: only a camera or a stream is captured (this is a "
                             f"{self.kind})")
        live = self._live
        end = time.monotonic() + CAPTURE_WAIT_S
        arrival = None
        while time.monotonic() < end:
            a = live.newest(max(0.0, end - time.monotonic()))
            if a is not None and a.index > self._last_arrival:
                arrival = a
                break
            if live.ended:
                break
            time.sleep(0.01)
        if arrival is None:
            why = live.stop_reason or f"no new frame within {CAPTURE_WAIT_S:g} s"
            raise InputError(f"{self.name}: capture: {why}")
        with self._lock:
            k = len(self._files)
            folder = self._out / CAPTURED
            path = folder / CAPTURE_PATTERN.format(k)
            write_png(path, arrival.frame)
            self._files.append(path)
            self._count = k + 1
            self._last_arrival = arrival.index
        return k

    def robots_json(self) -> list[dict] | None:
        """The robots as a markers file lists them: ``[{"id", "front", "back"}]`` (RGB)."""
        if self.robots is None:
            return None
        return [{"id": r.id, "front": list(r.front), "back": list(r.back)} for r in self.robots]

    def info(self) -> dict:
        """What the page shows of the source (JSON-able)."""
        return {"name": self.name, "kind": self.kind, "width": self.size[0], "height": self.size[1],
                "fps": self.fps, "count": self.count, "robots": self.robots_json(),
                "marker": None if self.marker is None else self.marker.to_table(),
                "command_source": self.command_source}

    def close(self) -> None:
        """Release the decoder and stop a live reader."""
        with self._lock:
            if self._reader is not None:
                self._reader.close()
            if self.dataset is not None:
                self.dataset.close()
            self._cache.clear()
        if self._live is not None:
            self._live.close()
            self._live = None


class VideoReader:
    """Random access to a video file's frames through one cv2.VideoCapture:
    a frame at or a little ahead of the position is decoded to, any other is
    sought (CAP_PROP_POS_FRAMES: OpenCV seeks to the keyframe before it and
    decodes forward). `count`: the container's frame count when it counts them
    (MP4, AVI), else the frames decoded once at opening."""

    def __init__(self, video: VideoFile, forward: int = FORWARD_FRAMES):
        self.path, self.size, self.forward = video.path, video.size, forward
        self._cap = cv2.VideoCapture(str(video.path), cv2.CAP_FFMPEG)     # VideoFile.open has opened it once
        if not self._cap.isOpened():
            raise InputError(f"{video.path}: cannot open the video")
        self._next = 0                  # the index the next read() decodes
        if video.frames is not None and video.exact_count:
            self.count = video.frames
        else:                           # an estimate (Matroska) or none: count by decoding once
            n = 0
            while self._cap.grab():
                n += 1
            if n == 0:
                raise InputError(f"{video.path}: no frame could be decoded")
            self.count = n
            self._seek(0)

    def _seek(self, i: int) -> None:
        self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        self._next = i

    def frame(self, i: int) -> Frame:
        if not (self._next <= i <= self._next + self.forward):
            self._seek(i)
        while self._next < i:
            if not self._cap.grab():
                break
            self._next += 1
        ok, img = self._cap.read() if self._next == i else (False, None)
        if not ok or img is None:
            self._seek(0)                       # a clean state for the next request
            raise InputError(f"{self.path}: frame {i}: cannot be decoded (the file may be cut short)")
        self._next = i + 1
        if (img.shape[1], img.shape[0]) != tuple(self.size):
            raise InputError(f"{self.path}: frame {i} is {img.shape[1]}x{img.shape[0]}, the stream started at "
                             f"{self.size[0]}x{self.size[1]}")
        return img

    def close(self) -> None:
        self._cap.release()


def captured_frames(folder: Path, size: tuple[int, int]) -> list[Path]:
    """The frames captured earlier into `folder` (000000.png, 000001.png, ...
    in a row), each checked to be of the camera's `size`."""
    files = []
    while (folder / CAPTURE_PATTERN.format(len(files))).is_file():
        files.append(folder / CAPTURE_PATTERN.format(len(files)))
    if files:
        first = read_image(files[0])
        if (first.shape[1], first.shape[0]) != tuple(size):
            raise InputError(f"{files[0]}: frame is {first.shape[1]}x{first.shape[0]}, the camera gives "
                             f"{size[0]}x{size[1]} (captured from another camera? choose another --out)")
    stray = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
                   and p not in files) if folder.is_dir() else []
    if stray:
        raise InputError(f"{folder / stray[0]}: not one of the captured frames 000000.png, 000001.png, ... "
                         "in a row (remove it or choose another --out)")
    return files


def write_png(path: Path, frame: Frame, level: int = 3) -> None:
    """Write `frame` as a PNG at `path`, atomically (a temporary file in the
    same folder, then renamed), so no reader sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", frame, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise InputError(f"{path}: cannot encode the frame as PNG")
    write_atomic(path, data.tobytes())


def write_atomic(path: Path, data: bytes) -> None:
    """`data` into `path` through a temporary file in its folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"{path}: cannot write: {exc}") from None
