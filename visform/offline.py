"""`visform track SOURCE`: the tracker and the pose filter over recorded frames.

Sources are iterables of ``(frame_index, t seconds, BGR frame)`` with a `size`
(width, height) and an `fps`; this module opens image folders and
labelled-frames dataset folders (video files and cameras plug in as further
sources). Output: ``OUT/poses.csv`` as the spec fixes it, one row per frame and
robot, flushed as written; with ``--video``, ``OUT/annotated.mp4``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.errors import InputError
from visform.io.dataset import Dataset, read_dataset
from visform.io.tables import Table, load_json, load_toml
from visform.vision.colours import ColourClasses, MarkerColours, robots_from_json
from visform.vision.tracker import Detections, Tracker

Frame = NDArray[np.uint8]   # (H, W, 3) BGR

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
POSES_HEADER = ("frame", "t", "robot", "detected", "u", "v", "heading",
                "u_f", "v_f", "heading_f", "du", "dv", "dheading")


class FrameSource(Protocol):
    """What the tracker reads: frames in order with their index and time."""

    size: tuple[int, int]       # (width, height) px
    fps: float

    def __iter__(self) -> Iterator[tuple[int, float, Frame]]: ...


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
    fps: float = 30.0

    @classmethod
    def open(cls, folder: str | Path, fps: float = 30.0) -> "ImageFolder":
        folder = Path(folder)
        files = tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
        if not files:
            raise InputError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        first = read_image(files[0])
        return cls(files, (first.shape[1], first.shape[0]), fps)

    def __iter__(self) -> Iterator[tuple[int, float, Frame]]:
        for i, f in enumerate(self.files):
            yield i, i / self.fps, read_image(f, self.size)


@dataclass(frozen=True)
class DatasetFrames:
    """The frames of a labelled-frames dataset, read through its reader."""

    dataset: "Dataset"
    size: tuple[int, int]
    fps: float

    def __iter__(self) -> Iterator[tuple[int, float, Frame]]:
        for i, frame in enumerate(self.dataset):
            yield i, i / self.fps, frame


def open_dataset(folder: str | Path) -> tuple["Dataset", DatasetFrames, tuple[MarkerColours, ...]]:
    """A labelled-frames dataset, its frame source and its robots' colours."""
    ds = read_dataset(folder)
    robots = robots_from_json(ds.meta["robots"], f"{Path(folder) / 'meta.json'}: robots")
    return ds, DatasetFrames(ds, (ds.width, ds.height), ds.fps), robots


def open_source(text: str) -> tuple[FrameSource, tuple[MarkerColours, ...] | None]:
    """A source named on the command line, and the robots' colours if it carries them."""
    p = Path(text)
    if text.startswith("cam:"):
        raise InputError(f"{text}: live cameras are not supported by this build of visform track")
    if p.is_dir():
        if (p / "meta.json").is_file():
            _, frames, robots = open_dataset(p)
            return frames, robots
        return ImageFolder.open(p), None
    if p.is_file():
        raise InputError(f"{text}: video files are not supported by this build of visform track "
                         "(give an image folder or a labelled-frames dataset folder)")
    raise InputError(f"{text}: no such file or folder")


def load_markers(path: str | Path) -> tuple[MarkerColours, ...]:
    """The ``robots`` list of a --markers JSON file."""
    data = load_json(path)
    if not isinstance(data, dict) or "robots" not in data:
        raise InputError(f"{path}: robots: missing (expected {{\"robots\": [{{\"id\", \"front\", \"back\"}}, ...]}})")
    return robots_from_json(data["robots"], f"{path}: robots")


def load_colour_classes(path: str | Path) -> ColourClasses | None:
    """The ``[colours]`` table of a calibration file, if it has one."""
    data = load_toml(path)
    if "colours" not in data:
        return None
    return ColourClasses.from_table(Table(data["colours"], f"{path}: colours"))


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.4f}"


class PosesWriter:
    """Writes poses.csv rows, flushing after every frame."""

    def __init__(self, path: Path, ids: Sequence[int]):
        self.fh = path.open("w", newline="", encoding="utf-8")
        self.csv = csv.writer(self.fh)
        self.csv.writerow(POSES_HEADER)
        self.ids = list(ids)

    def write(self, frame: int, t: float, det: Detections, pose_f: NDArray, rates: NDArray) -> None:
        for i, rid in enumerate(self.ids):
            d = bool(det.detected[i])
            raw = [_num(det.uv[i, 0]), _num(det.uv[i, 1]), _num(det.heading[i])] if d else ["", "", ""]
            self.csv.writerow([frame, f"{t:.6f}", rid, int(d), *raw,
                               *(_num(x) for x in pose_f[i]), *(_num(x) for x in rates[i])])
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


def _annotate(frame: Frame, det: Detections, ids: Sequence[int]) -> Frame:
    out = frame.copy()
    for i in np.flatnonzero(det.detected):
        u, v = det.uv[i]
        a = det.heading[i]
        c = (int(round(u)), int(round(v)))
        cv2.circle(out, c, 12, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.line(out, c, (int(round(u + 18 * np.cos(a))), int(round(v + 18 * np.sin(a)))),
                 (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(out, str(ids[i]), (c[0] + 12, c[1] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def track_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from visform.estimation.spec import EstimationSpec

    source, robots = open_source(args.source)
    if args.markers:
        robots = load_markers(args.markers)
    if robots is None:
        raise InputError(f"{args.source}: --markers FILE is needed (an image folder carries no colours)")
    classes = load_colour_classes(args.calibration) if args.calibration else None
    if args.formation:
        sys.stderr.write("visform: note: --formation is not drawn by this build of visform track\n")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tracker = Tracker(robots, source.size, colour_classes=classes)
    filt = EstimationSpec().pose_filter(len(robots), 1.0 / source.fps)
    writer = PosesWriter(out / "poses.csv", [r.id for r in robots])
    video = None
    if args.video:
        video = cv2.VideoWriter(str(out / "annotated.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                source.fps, source.size)
    frames = seen = 0
    try:
        for k, t, frame in tqdm(source, disable=not sys.stderr.isatty(), unit="frame", desc="track"):
            det = tracker.update(frame)
            f = filt.update(np.column_stack([det.uv, det.heading]), det.detected)
            writer.write(k, t, det, f.pose, f.rates)
            if video is not None:
                video.write(_annotate(frame, det, [r.id for r in robots]))
            frames += 1
            seen += int(det.detected.sum())
    finally:
        writer.close()
        if video is not None:
            video.release()
    print(f"tracked {frames} frames, {len(robots)} robots, {seen} detections -> {out / 'poses.csv'}")
    return 0
