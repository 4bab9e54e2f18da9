"""The calibration file (TOML): read and validated once; each `calibrate`
subcommand adds or replaces its own table and keeps the others (`calibrate
camera` within a camera's table: the lens keys or the homography keys it
fits, keeping the others; visform.calibrate.camera.PART_KEYS).

```toml
[camera]                        # visform calibrate camera
homography = [[...], [...], [...]]   # world metres -> (ideal) image pixels
reprojection_rms_px = 0.21
reprojection_rms_mm = 0.4       # optional: the same residuals on the floor
points = 54                     # optional: correspondences used (inliers)
source = "board.png"            # optional
# a lens model, optional (visform.camera.lens); the homography then maps to
# ideal pixels (the raw ones undistorted); homography optional with a lens
camera_matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
distortion = [k1, k2, p1, p2, k3]    # or k1..k4 with lens_model = "fisheye"
lens_model = "standard"
image_size = [1280, 720]        # the frames the lens (or, without one, the homography) was calibrated on (w, h)
view_rms_px = [0.1, 0.12]       # optional: reprojection RMS per board view
line_rms_px = [0.3, 0.4]        # optional: straightness per line after a --lines fit
fixed = ["principal point"]     # optional: what the fit held fixed, and why in `note`
note = "..."                    # optional

# several cameras over one floor: a [[cameras]] list instead of [camera], each
# with the keys above plus its `id` (unique; matched with a scenario's
# [[cameras]] ids and, for live sources, given in this order), homographies in
# one common floor frame. One [camera] is a list of one camera, id 1.
# [[cameras]]
# id = 1
# homography = [[...], [...], [...]]
# image_size = [1280, 720]      # the view's extent: the overlaps and the floor left unseen follow

[colours]                       # visform calibrate colours (layout owned by the tracker)

[markers]                       # optional: the marker model (keys as a scenario's [markers])

[roi]                           # optional: region of interest, nothing is searched outside it
polygon = [[40, 20], [1240, 20], [1240, 700], [40, 700]]   # image points, px

[teams]                         # optional: each robot's team in SSL-Vision packets (default yellow)
2 = "blue"

[robots.1]                      # visform calibrate dynamics: seed eq. (6), SI
Kv = 0.0119                     # m/(s V)
Tv = 0.132                      # s
Kphi = 0.17                     # rad/(s V)
Tphi = 0.365                    # s

[dynamics]                      # optional: how [robots] was fitted (standard errors...)

[link]                          # optional: the robot link
key_file = "lab.key"            # the link key (32 bytes, mode 600), relative to this file
```

The writer is our own (tomllib only reads): numbers, booleans, strings, lists
(nested lists for matrices) and nested tables, written so that tomllib reads
back exactly what was written. Comments in a rewritten file are not kept.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from visform.camera.lens import Lens, lens_from_values
from visform.common.errors import InputError
from visform.common.specs import MotorModel
from visform.common.tables import Table, load_toml
from visform.common.types import Matrix3


_HEADER = "# visform calibration file: written by `visform calibrate`; comments are not kept.\n"
_RAW_TABLES = ("colours", "markers", "dynamics", "roi", "teams")   # validated by their owners


@dataclass(frozen=True)
class CameraCalibration:
    homography: Matrix3 | None          # world metres -> ideal image pixels (None: lens only)
    reprojection_rms_px: float | None = None
    reprojection_rms_mm: float | None = None
    points: int | None = None
    source: str | None = None
    lens: Lens | None = None            # the lens model, if calibrated
    image_size: tuple[int, int] | None = None
    view_rms_px: tuple[float, ...] | None = None
    fixed: tuple[str, ...] | None = None
    note: str | None = None
    id: int = 1                         # the camera's id among several ([[cameras]])


@dataclass(frozen=True)
class Calibration:
    path: str
    cameras: tuple[CameraCalibration, ...] = ()   # [camera] (one) or [[cameras]], ids unique
    robots: dict[int, MotorModel] = field(default_factory=dict)
    colours: dict | None = None         # raw: the tracker validates its own layout
    markers: dict | None = None
    dynamics: dict | None = None
    roi: dict | None = None             # raw: ``polygon = [[u, v], ...]`` px, read by `visform track`
    teams: dict | None = None           # raw: robot id -> "yellow" | "blue" (SSL-Vision packets)
    key_file: str | None = None         # [link] key_file, resolved against the file's folder

    @property
    def camera(self) -> CameraCalibration | None:
        """The first camera (the only one of a one-camera rig), None without any."""
        return self.cameras[0] if self.cameras else None

    def camera_of(self, camera_id: int) -> CameraCalibration | None:
        """The camera with id `camera_id`, None if the file has none."""
        return next((c for c in self.cameras if c.id == camera_id), None)

    def motor(self, robot_id: int) -> MotorModel:
        """The motor model of robot `robot_id`; InputError if the file has none."""
        if robot_id not in self.robots:
            raise InputError(f"{self.path}: robots.{robot_id}: missing (run `visform calibrate dynamics`)")
        return self.robots[robot_id]


def read_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file; errors name the file and field."""
    path = Path(path)
    top = Table(load_toml(path), f"{path}:")
    cameras = _read_cameras(top, path)
    robots: dict[int, MotorModel] = {}
    if top.has("robots"):
        rt = top.table("robots")
        for key in list(rt.data):
            if not re.fullmatch(r"[1-9][0-9]*", str(key)):
                raise InputError(f"{rt.where}.{key}: robot ids are positive integers ([robots.1], ...)")
            robots[int(key)] = MotorModel.from_table(rt.table(key))
        rt.done()
    raw = {}
    for name in _RAW_TABLES:
        raw[name] = Table(top.raw(name), f"{path}: {name}").data if top.has(name) else None
    key_file = None
    if top.has("link"):
        lt = top.table("link")
        key_file = lt.str("key_file", None)
        lt.done()
        if key_file is not None:
            key_file = str(path.parent / Path(key_file).expanduser())
    top.done()
    return Calibration(str(path), cameras, robots, **raw, key_file=key_file)


def _read_cameras(top: Table, path: Path) -> tuple[CameraCalibration, ...]:
    """``[camera]`` (a list of one, id 1) or ``[[cameras]]`` (each with a unique ``id``)."""
    if top.has("camera") and top.has("cameras"):
        raise InputError(f"{path}: camera, cameras: give one [camera] or a [[cameras]] list, not both")
    if top.has("camera"):
        t = top.table("camera")
        camera = read_camera_table(t)
        t.done()
        return (camera,)
    if not top.has("cameras"):
        return ()
    cameras = []
    for t in top.tables("cameras"):
        cam = replace(read_camera_table(t), id=t.int("id", low=1, high=999))
        t.done()
        if any(c.id == cam.id for c in cameras):
            raise InputError(f"{t.where}.id: camera id {cam.id} is given twice (ids must be unique)")
        cameras.append(cam)
    return tuple(cameras)


def read_camera_table(t: Table) -> CameraCalibration:
    """A calibration file's ``[camera]`` or one of its ``[[cameras]]`` without
    its ``id`` (the caller reads that and calls ``t.done()``)."""
    lens = size = None
    if t.has("distortion") or t.has("camera_matrix"):
        K = t.matrix("camera_matrix", (3, 3))
        size = tuple(int(v) for v in t.vector("image_size", 2, positive=True))
        lens = lens_from_values(K, t.vector("distortion"), t.str("lens_model", "standard"), size,
                                t.where.rstrip(":"))
    elif t.has("image_size"):             # without a lens: the frames the homography refers to
        size = tuple(int(v) for v in t.vector("image_size", 2, positive=True))
    H = t.matrix("homography", (3, 3), None) if lens is not None else t.matrix("homography", (3, 3))
    if H is not None and (not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12):
        raise InputError(f"{t.where}.homography: singular matrix")
    views = t.vector("view_rms_px", None, None, nonnegative=True) if t.has("view_rms_px") else None
    if t.has("line_rms_px"):              # plumb-line fit: straightness per line, px (reported only)
        t.vector("line_rms_px", None, None, nonnegative=True)
    fixed = t.raw("fixed", None)
    if fixed is not None and not (isinstance(fixed, list) and all(isinstance(f, str) for f in fixed)):
        raise InputError(f"{t.where}.fixed: expected a list of strings")
    return CameraCalibration(
        homography=H,
        reprojection_rms_px=t.float("reprojection_rms_px", None, nonnegative=True),
        reprojection_rms_mm=t.float("reprojection_rms_mm", None, nonnegative=True),
        points=t.int("points", 0, low=0) if t.has("points") else None,
        source=t.str("source", None),
        lens=lens, image_size=size,
        view_rms_px=None if views is None else tuple(float(v) for v in views),
        fixed=None if fixed is None else tuple(fixed),
        note=t.str("note", None),
    )


def write_table(path: str | Path, name: str, table: dict) -> None:
    """Add or replace table `name` (dotted for a sub-table, e.g. ``robots.2``) in
    the TOML file at `path`, keeping every other table; creates the file."""
    path = Path(path)
    data = load_toml(path) if path.exists() else {}
    keys = name.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise InputError(f"{path}: {k}: is not a table, cannot write {name} into it")
    node[keys[-1]] = table
    _replace(path, _HEADER + dumps(data))


def _replace(path: Path, text: str) -> None:
    """Write `text` to `path` atomically (a temporary file renamed over it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)     # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"{path}: cannot write: {exc}") from None


def write_cameras(path: str | Path, entries: list[dict]) -> list[int]:
    """Add or replace cameras (each entry a ``[[cameras]]`` table with its
    ``id``) in the file at `path`, keeping the other cameras (in their order,
    new ids after them) and every other table; a ``[camera]`` table there
    becomes camera 1 of the list. Returns the ids of the file's cameras."""
    path = Path(path)
    data = load_toml(path) if path.exists() else {}
    old = data.get("cameras", [])
    if not isinstance(old, list) or not all(isinstance(c, dict) for c in old):
        raise InputError(f"{path}: cameras: is not an array of tables, cannot write cameras into it")
    cameras = [dict(c) for c in old]
    if isinstance(data.get("camera"), dict):
        cameras.insert(0, {"id": 1, **data["camera"]})
    ids = [c.get("id") for c in cameras]
    for entry in entries:
        if entry["id"] in ids:
            cameras[ids.index(entry["id"])] = entry
        else:
            cameras.append(entry)
            ids.append(entry["id"])
    rest = {k: v for k, v in data.items() if k not in ("camera", "cameras")}
    _replace(path, _HEADER + dumps({"cameras": cameras, **rest}))
    return ids


# --- a small TOML writer -------------------------------------------------------

_BARE = re.compile(r"[A-Za-z0-9_-]+")


def dumps(data: dict) -> str:
    """TOML text of a dict of numbers, booleans, strings, lists and tables."""
    lines: list[str] = []
    _emit(lines, [], data, array_item=False)
    return "\n".join(lines).lstrip("\n") + "\n"


def _key(k: Any) -> str:
    k = str(k)
    return k if _BARE.fullmatch(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch == '"' or ch == "\\":
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}.get(ch, f"\\u{ord(ch):04x}"))
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(v: Any, indent: str = "") -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        if v and all(isinstance(x, (list, tuple, np.ndarray)) for x in v):
            rows = ",\n".join(f"{indent}  {_value(x)}" for x in v)
            return f"[\n{rows},\n{indent}]"
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _emit(lines: list[str], path: list[str], table: dict, array_item: bool) -> None:
    plain = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    arrays = {k: v for k, v in table.items() if _is_table_array(v)}
    dotted = ".".join(_key(k) for k in path)
    if array_item:
        lines += ["", f"[[{dotted}]]"]
    elif path and (plain or not (subs or arrays)):
        lines += ["", f"[{dotted}]"]
    lines += [f"{_key(k)} = {_value(v)}" for k, v in plain.items()]
    for k, v in subs.items():
        _emit(lines, path + [k], v, array_item=False)
    for k, items in arrays.items():
        for item in items:
            _emit(lines, path + [k], item, array_item=True)
