"""Labelled-frames datasets (`visform-labelled-frames/1`, see the interfaces
spec): a folder with meta.json, labels.csv and the frames, as PNG files named by
`frame_pattern` or one lossless video named by `video`.

`read_dataset` validates everything it can without decoding the frames (PNG
sizes come from the file headers) and raises InputError naming the file and the
key, column or line at fault.  Unknown meta keys and label columns are ignored.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import string
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table, check_rgb, load_json
from visform.common.types import Frame
from visform.vision.colours import MarkerColours

FORMAT = "visform-labelled-frames/1"
DEFAULT_PATTERN = "frames/{frame:06d}.png"
LABEL_COLUMNS = ("frame", "robot", "u", "v", "heading", "visible")
POSE_COLUMNS = ("x", "y", "theta")
PNG_LEVEL = 9                     # zlib level of the PNG frames written (lossless either way)


@dataclass(frozen=True)
class Labels:
    """One row per (frame, robot), sorted by frame then robot id: image centre
    u, v (px), image heading (rad), visible, and optionally the world pose x, y
    (m), theta (rad).  Unknown values (empty in the file) are NaN."""

    frame: NDArray[np.int64]
    robot: NDArray[np.int64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    heading: NDArray[np.float64]
    visible: NDArray[np.bool_]
    x: NDArray[np.float64] | None = None
    y: NDArray[np.float64] | None = None
    theta: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def rows(self, frame: int) -> slice:
        """The rows of one frame, as a slice (rows are sorted by frame)."""
        return slice(int(np.searchsorted(self.frame, frame, "left")),
                     int(np.searchsorted(self.frame, frame, "right")))

    def sorted(self) -> "Labels":
        order = np.lexsort((self.robot, self.frame))
        return Labels(**{k: None if a is None else np.asarray(a)[order] for k, a in self._columns().items()})

    def _columns(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class Dataset:
    """An opened dataset.  `frame(i)` decodes frame i (BGR); iterating yields
    the frames in order.  `meta` is the parsed meta.json, unknown keys included."""

    path: Path
    meta: dict
    width: int
    height: int
    fps: float
    robots: tuple[MarkerColours, ...]
    homography: NDArray[np.float64] | None
    labels: Labels
    n_frames: int
    frame_pattern: str | None
    video: str | None
    marker: MarkerGeometry | None = None       # meta.json's optional marker model
    lens: Any = None     # visform.camera.lens.Lens of distorted frames (meta.json's camera_matrix, distortion)
    _capture: Any = field(default=None, repr=False)
    _next: int = field(default=0, repr=False)

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self.n_frames):
            yield self.frame(i)

    def frame_path(self, i: int) -> Path:
        return self.path / self.frame_pattern.format(frame=i)

    def frame(self, i: int) -> Frame:
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} of {self.n_frames}")
        if self.video is None:
            path = self.frame_path(i)
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise InputError(f"{path}: not a readable image")
        else:
            img = self._video_frame(i)
            path = self.path / self.video
        if img.shape[:2] != (self.height, self.width):
            raise InputError(f"{path}: frame {i} is {img.shape[1]}x{img.shape[0]}, "
                             f"meta.json says {self.width}x{self.height}")
        return img

    def _video_frame(self, i: int) -> Frame:
        if self._capture is None or i != self._next:
            if self._capture is None:
                self._capture = _open_video(self.path / self.video)
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, img = self._capture.read()
        if not ok:
            raise InputError(f"{self.path / self.video}: cannot decode frame {i}")
        self._next = i + 1
        return img

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


# -- reading -------------------------------------------------------------------

def read_dataset(path: str | Path) -> Dataset:
    """Open and validate a dataset folder."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: not a dataset folder (no such directory)")
    meta_path = root / "meta.json"
    meta = load_json(meta_path)
    m = _parse_meta(meta, f"{meta_path}:")
    labels = read_labels(root / "labels.csv", {r.id for r in m["robots"]})
    if m["video"] is not None:
        n_frames = _check_video(root / m["video"], m["width"], m["height"], f"{meta_path}: video")
    else:
        n_frames = _count_frames(root, m["frame_pattern"], m["width"], m["height"])
    if len(labels) and labels.frame[-1] >= n_frames:
        missing = root / m["video"] if m["video"] else root / m["frame_pattern"].format(frame=n_frames)
        what = f"has {n_frames} frames" if m["video"] else "missing"
        raise InputError(f"{missing}: {what} (labels.csv names frame {int(labels.frame[-1])})")
    return Dataset(root, meta, m["width"], m["height"], m["fps"], m["robots"], m["homography"],
                   labels, n_frames, m["frame_pattern"], m["video"], m["marker"], lens=m["lens"])


def _parse_meta(meta: Any, where: str) -> dict:
    t = Table(meta, where)
    fmt = t.str("format")
    if fmt != FORMAT:
        raise InputError(f"{where} format: expected {FORMAT!r}, got {fmt!r}")
    out: dict[str, Any] = {
        "width": t.int("width", low=1, high=65535),
        "height": t.int("height", low=1, high=65535),
        "fps": t.float("fps", positive=True),
        "video": t.str("video", None),
        "homography": t.matrix("homography", (3, 3), None),
    }
    t.str("world_units", "m")
    if out["video"] is None:
        out["frame_pattern"] = t.str("frame_pattern")
        _check_pattern(out["frame_pattern"], f"{where} frame_pattern")
    else:                       # frames come from the video; a pattern is ignored
        out["frame_pattern"] = None
        _check_relative(out["video"], f"{where} video")
    H = out["homography"]
    if H is not None and abs(np.linalg.det(H)) < 1e-12:
        raise InputError(f"{where} homography: singular matrix")
    out["lens"] = None
    if t.has("distortion") or t.has("camera_matrix"):     # optional: frames through a lens
        from visform.camera.lens import lens_from_values

        out["lens"] = lens_from_values(t.matrix("camera_matrix", (3, 3)), t.vector("distortion"),
                                       t.str("lens_model", "standard"), (out["width"], out["height"]),
                                       where.rstrip(":"))
    robots = []
    for r in t.tables("robots"):
        robots.append(MarkerColours(r.int("id", low=1), check_rgb(r.raw("front"), f"{r.where}.front"),
                                   check_rgb(r.raw("back"), f"{r.where}.back")))
    ids = [r.id for r in robots]
    if len(set(ids)) != len(ids):
        raise InputError(f"{where} robots: duplicate id")
    if len({(r.front, r.back) for r in robots}) != len(robots):
        raise InputError(f"{where} robots: two robots share the same (front, back) colours")
    out["robots"] = tuple(robots)
    out["marker"] = MarkerGeometry.from_table(t.table("marker")) if t.has("marker") else None
    return out


def _check_relative(p: str, name: str) -> None:
    parts = PurePosixPath(p.replace("\\", "/"))
    if parts.is_absolute() or ".." in parts.parts or not p:
        raise InputError(f"{name}: must be a relative path inside the dataset folder, got {p!r}")


def _check_pattern(pattern: str, name: str) -> None:
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(pattern) if f is not None}
        ok = fields == {"frame"} and pattern.format(frame=0) != pattern.format(frame=1)
    except (ValueError, KeyError, IndexError, AttributeError):
        ok = False
    if not ok:
        raise InputError(f"{name}: expected a pattern with one {{frame}} field such as "
                         f"{DEFAULT_PATTERN!r}, got {pattern!r}")
    _check_relative(pattern, name)


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header, or None when the file is not a PNG."""
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def _count_frames(root: Path, pattern: str, width: int, height: int) -> int:
    """Frames 0, 1, ... present in a row; each PNG's header size checked."""
    n = 0
    while (root / pattern.format(frame=n)).is_file():
        path = root / pattern.format(frame=n)
        size = _png_size(path)
        if size is not None and size != (width, height):
            raise InputError(f"{path}: frame is {size[0]}x{size[1]}, meta.json says {width}x{height}")
        n += 1
    if n == 0:
        raise InputError(f"{root / pattern.format(frame=0)}: missing (the dataset has no frames)")
    return n


def _open_video(path: Path) -> Any:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open the video")
    return cap


def _check_video(path: Path, width: int, height: int, name: str) -> int:
    if not path.is_file():
        raise InputError(f"{name}: {path}: no such file")
    cap = _open_video(path)
    try:
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (w, h) != (width, height):
            raise InputError(f"{path}: frames are {w}x{h}, meta.json says {width}x{height}")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:                     # container without a count: count by decoding
            n = 0
            while cap.grab():
                n += 1
        return n
    finally:
        cap.release()


def read_labels(path: Path, robot_ids: set[int]) -> Labels:
    """Parse and validate labels.csv; errors name the file, line and column."""
    try:
        fh = path.open(newline="", encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError(f"{path}: empty file (expected the header {','.join(LABEL_COLUMNS)})") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: line 1: malformed CSV: {exc}") from None
        missing = [c for c in LABEL_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{path}: line 1: missing column {missing[0]!r} "
                             f"(header must name {','.join(LABEL_COLUMNS)})")
        if len(set(header)) != len(header):
            raise InputError(f"{path}: line 1: duplicate column name")
        col = {c: header.index(c) for c in header}
        poses = all(c in col for c in POSE_COLUMNS)
        rows: dict[str, list] = {c: [] for c in LABEL_COLUMNS + (POSE_COLUMNS if poses else ())}
        seen: set[tuple[int, int]] = set()
        try:
            for line, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != len(header):
                    raise InputError(f"{path}: line {line}: {len(row)} fields, the header has {len(header)}")
                get = lambda c: row[col[c]].strip()          # noqa: E731
                frame = _int(get("frame"), path, line, "frame", low=0)
                robot = _int(get("robot"), path, line, "robot", low=1)
                if robot not in robot_ids:
                    raise InputError(f"{path}: line {line}: robot: {robot} is not in meta.json robots "
                                     f"({', '.join(map(str, sorted(robot_ids)))})")
                if (frame, robot) in seen:
                    raise InputError(f"{path}: line {line}: frame {frame}, robot {robot} appears twice")
                seen.add((frame, robot))
                visible = get("visible")
                if visible not in ("0", "1"):
                    raise InputError(f"{path}: line {line}: visible: expected 0 or 1, got {visible!r}")
                rows["frame"].append(frame)
                rows["robot"].append(robot)
                rows["visible"].append(visible == "1")
                for c in ("u", "v", "heading"):
                    rows[c].append(_float(get(c), path, line, c, empty_ok=visible == "0"))
                for c in POSE_COLUMNS if poses else ():
                    rows[c].append(_float(get(c), path, line, c, empty_ok=True))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: line {reader.line_num}: malformed CSV: {exc}") from None
    arrays = {c: np.array(v, dtype=np.int64 if c in ("frame", "robot") else
                          bool if c == "visible" else np.float64) for c, v in rows.items()}
    return Labels(**arrays).sorted()


def _int(text: str, path: Path, line: int, name: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: {name}: expected an integer, got {text!r}") from None
    if value < low:
        raise InputError(f"{path}: line {line}: {name}: must be >= {low}, got {value}")
    return value


def _float(text: str, path: Path, line: int, name: str, empty_ok: bool) -> float:
    if not text:
        if empty_ok:
            return math.nan
        raise InputError(f"{path}: line {line}: {name}: empty (allowed only when visible is 0)")
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: {name}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{path}: line {line}: {name}: must be finite, got {text!r}")
    return value


# -- writing -------------------------------------------------------------------

def write_dataset(path: str | Path, meta: dict, frames: Iterable[Frame], labels: Labels) -> int:
    """Write a dataset folder: meta.json (`format` and `frame_pattern` filled
    in, `video` null), the frames as lossless PNGs, labels.csv (with x, y, theta
    when `labels` has them).  A folder that already holds a dataset is
    replaced; any other non-empty folder is refused.  Returns the frame count."""
    root = Path(path)
    meta = {"format": FORMAT, "frame_pattern": DEFAULT_PATTERN, **meta, "video": None}
    text = json.dumps(meta, indent=2, default=_jsonable) + "\n"
    m = _parse_meta(json.loads(text), "meta")                    # what we write must read back
    unknown = set(np.unique(labels.robot).tolist()) - {r.id for r in m["robots"]}
    if unknown:
        raise ValueError(f"write_dataset: labels name robots {sorted(unknown)} not in meta robots")
    _prepare(root)
    # meta.json first: an interrupted write leaves a folder that reads as
    # incomplete (missing frames) and that the next write may replace
    (root / "meta.json").write_text(text, encoding="utf-8")
    count = 0
    for count, img in enumerate(frames, start=1):
        if img.shape != (m["height"], m["width"], 3) or img.dtype != np.uint8:
            raise ValueError(f"write_dataset: frame {count - 1} is {img.shape} {img.dtype}, "
                             f"expected ({m['height']}, {m['width']}, 3) uint8")
        target = root / m["frame_pattern"].format(frame=count - 1)
        target.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(target), img, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL]):
            raise InputError(f"{target}: cannot write")
    _write_labels(root / "labels.csv", labels.sorted())
    return count


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _prepare(root: Path) -> None:
    """An empty folder to write into (an earlier dataset there is removed)."""
    if root.exists() and not root.is_dir():
        raise InputError(f"{root}: exists and is not a directory")
    if root.is_dir() and any(root.iterdir()):
        meta = root / "meta.json"
        try:
            ours = json.loads(meta.read_text(encoding="utf-8")).get("format") == FORMAT
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise InputError(f"{root}: exists, is not empty and holds no labelled-frames dataset; "
                             "choose another --out")
        for p in root.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    root.mkdir(parents=True, exist_ok=True)


def _write_labels(path: Path, labels: Labels) -> None:
    poses = labels.x is not None
    cols = LABEL_COLUMNS + (POSE_COLUMNS if poses else ())
    fmt = {"u": "{:.4f}", "v": "{:.4f}", "heading": "{:.6f}", "x": "{:.6f}", "y": "{:.6f}", "theta": "{:.6f}"}
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for k in range(len(labels)):
            row = [int(labels.frame[k]), int(labels.robot[k])]
            row += ["" if math.isnan(x) else fmt[c].format(x)
                    for c, x in ((c, float(getattr(labels, c)[k])) for c in ("u", "v", "heading"))]
            row.append(int(bool(labels.visible[k])))
            if poses:
                row += ["" if math.isnan(x) else fmt[c].format(x)
                        for c, x in ((c, float(getattr(labels, c)[k])) for c in POSE_COLUMNS)]
            w.writerow(row)
