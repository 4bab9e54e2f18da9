"""The workbench's clicks, mode by mode, each written on every change as the
file its command reads, inside the workbench's folder OUT:

- robots: frame, robot, u, v (a robot's centre) -> clicks.csv ``frame,robot,u,v``
  (`calibrate colours --clicks`);
- floor: x, y (m), u, v (a floor point and where it is seen) -> points.csv
  ``x,y,u,v`` (`calibrate camera --points`);
- lines: line, u, v (points along lines straight on the floor) -> lines.csv
  ``line,u,v`` (`calibrate camera --lines`);
- roi: u, v (the region's corners in order) -> roi.csv ``u,v`` (`track --roi`);
- labels: frame, robot, visible, back and front marks -> labels/, a
  labelled-frames dataset (`eval`).

Pixels are raw frame pixels (the frames as the source gives them). A change
is ``{"op": "add", "item": ITEM}``, ``{"op": "set", "index": k, "item":
ITEM}``, ``{"op": "delete", "index": k}`` or ``{"op": "clear"}``; an "add" of
a robot click or a label whose (frame, robot) is there already replaces it.
Labels are kept in labels.csv's order (by frame, then robot); the other
modes in the order given.
Every change is validated first (InputError, one line, nothing written) and
every file is replaced atomically (a temporary file, then a rename).

The labels dataset holds the labelled frames in source order (its frame k is
the k-th labelled source frame; meta.json's ``source_frames`` lists them),
meta.json the markers (robots, marker model) and, when known, the floor
homography and lens (the calibration file's, else the source's own);
labels.csv the spec's columns plus ``back_u, back_v, front_u, front_v``, the
two marks clicked (readers ignore unknown columns). A label's centre is the
marks' midpoint and its heading the direction from the back mark to the front.

The files are the state: a reopened store reads them back (validated as a
change is), so hand edits count too. What the command files cannot hold (the
frame a floor or line point was clicked on) is kept in ``workbench.json``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

from visform.apps.workbench.frames import write_atomic, write_png
from visform.common.angles import wrap_angle
from visform.common.errors import InputError
from visform.common.tables import load_csv_rows
from visform.io.dataset import DEFAULT_PATTERN, FORMAT as DATASET_FORMAT

MODES = ("robots", "floor", "lines", "roi", "labels")
FILES = {"robots": "clicks.csv", "floor": "points.csv", "lines": "lines.csv", "roi": "roi.csv",
         "labels": "labels"}
HEADERS = {"robots": ("frame", "robot", "u", "v"), "floor": ("x", "y", "u", "v"), "lines": ("line", "u", "v"),
           "roi": ("u", "v")}
LABEL_HEADER = ("frame", "robot", "u", "v", "heading", "visible", "back_u", "back_v", "front_u", "front_v")
SIDECAR = "workbench.json"
CALIBRATION = "calibration.toml"      # the one calibration file the workbench's actions write
SIDECAR_FORMAT = "visform-workbench/1"
KEYS = {                              # required, optional keys of an item
    "robots": (("frame", "robot", "u", "v"), ()),
    "floor": (("x", "y", "u", "v"), ("frame",)),
    "lines": (("line", "u", "v"), ("frame",)),
    "roi": (("u", "v"), ()),
    "labels": (("frame", "robot", "visible"), ("back", "front", "u", "v", "heading")),
}
OPS = {"add": ("item",), "set": ("index", "item"), "delete": ("index",), "clear": ()}
PX_DIGITS = 4                         # pixels are kept (and written) to 1e-4 px
HEADING_DIGITS = 6
WORLD_DIGITS = 10                     # significant digits of world coordinates
WORLD_BOUND = 1e4                     # m: world coordinates beyond this are a typing slip
MARK_GAP_PX = 1.0                     # a label's back and front marks at least this far apart
AGREE_PX, AGREE_RAD = 0.01, 1e-3      # a label's given centre and heading agree with its marks this well
MIN_POINTS = {"floor": 4, "lines": 3, "roi": 3}
PNG_LEVEL = 3                         # the labelled frames' PNG compression (lossless at any level)


class Store:
    """The clicks of every mode for frames of `size` (w, h); `count` the
    frames there are (or a callable giving it: a live source's grows), None
    when none yet; `robot_ids` the robots' ids (None: no markers known, so
    robot clicks and labels are refused). For the labels dataset: `frame(i)`
    the source's frame i (BGR), `robots` its markers' colours, `marker` the
    marker model, `fps`, the source's own `homography` and `lens` (the
    calibration file's in OUT win), `source_name`."""

    def __init__(self, out: str | Path, size: tuple[int, int], count: int | None | Callable[[], int | None],
                 robot_ids, *, frame: Callable[[int], np.ndarray] | None = None, robots=None, marker=None,
                 fps: float = 30.0, homography=None, lens=None, source_name: str = ""):
        self.out = Path(out)
        self.size = (int(size[0]), int(size[1]))
        self._count = count
        self.robot_ids = None if robot_ids is None else tuple(int(r) for r in robot_ids)
        self._frame, self.robots, self.marker, self.fps = frame, robots, marker, float(fps)
        self.homography, self.lens, self.source_name = homography, lens, source_name
        self.items: dict[str, list[dict]] = {m: [] for m in MODES}
        self._label_frames: list[int] = []          # source frames of the labels dataset on disk, in order
        self._lock = threading.Lock()
        self._load()

    @classmethod
    def of(cls, frames, out: str | Path) -> "Store":
        """The store of a :class:`visform.apps.workbench.frames.FrameStore`'s frames."""
        return cls(out, frames.size, lambda: frames.count,
                   None if frames.robots is None else [r.id for r in frames.robots],
                   frame=frames.frame, robots=frames.robots, marker=frames.marker, fps=frames.fps,
                   homography=frames.homography, lens=frames.lens, source_name=frames.name)

    @property
    def count(self) -> int | None:
        return self._count() if callable(self._count) else self._count

    def path(self, mode: str) -> Path:
        """The file (labels: the folder) that `mode` writes."""
        return self.out / FILES[mode]

    @property
    def labels_dir(self) -> Path:
        return self.out / FILES["labels"]

    @property
    def calibration(self) -> Path:
        return self.out / CALIBRATION

    def label_frames(self) -> list[int]:
        """The source frames the labels dataset holds, in its order."""
        return sorted({it["frame"] for it in self.items["labels"]})

    # -- the state ---------------------------------------------------------------------------

    def state(self) -> dict:
        """Every item of every mode (JSON-able, in index order), the files
        they are written to (names inside OUT) and, per mode, what a command
        would still refuse (one line each)."""
        with self._lock:
            return {**{m: [dict(it) for it in self.items[m]] for m in MODES},
                    "files": dict(FILES), "problems": {m: self._problems(m) for m in MODES}}

    def apply(self, mode: str, change: Any) -> dict:
        """Validate `change` to `mode`, write the mode's file and return
        :meth:`state`; InputError (nothing written) when the change is bad."""
        if mode not in MODES:
            raise InputError(f"mode: {mode!r}: expected one of {', '.join(MODES)}")
        if not isinstance(change, dict):
            raise InputError(f"{mode}: change: expected an object with an op, got {type(change).__name__}")
        op = change.get("op")
        if op not in OPS:
            raise InputError(f"{mode}: op: {op!r}: expected one of {', '.join(OPS)}")
        extra = sorted(set(change) - {"op", *OPS[op]})
        missing = [k for k in OPS[op] if k not in change]
        if extra or missing:
            raise InputError(f"{mode} {op}: " + (f"unknown key {extra[0]!r}" if extra else f"{missing[0]}: missing"))
        where = f"{mode} {op}"
        with self._lock:
            items = list(self.items[mode])
            index = None
            if "index" in change:
                index = _integer(change["index"], f"{where}: index")
                if not 0 <= index < len(items):
                    raise InputError(f"{where}: index {index}: {mode} has {len(items)} items")
            if op == "clear":
                items = []
            elif op == "delete":
                del items[index]
            else:
                item = self._item(mode, change["item"], f"{where}: item")
                key = _key(mode, item)
                same = [k for k, it in enumerate(items) if key is not None and _key(mode, it) == key]
                if op == "add":
                    if same:
                        items[same[0]] = item
                    else:
                        items.append(item)
                else:
                    if any(k != index for k in same):
                        raise InputError(f"{where}: frame {item['frame']}, robot {item['robot']}: already "
                                         f"{'clicked' if mode == 'robots' else 'labelled'} (item {same[0]})")
                    items[index] = item
            if mode == "labels":                 # kept as labels.csv has them: by frame, then robot
                items.sort(key=lambda it: (it["frame"], it["robot"]))
            self._write(mode, items)
            self.items[mode] = items
        return self.state()

    # -- validation ----------------------------------------------------------------------------

    def _item(self, mode: str, item: Any, where: str) -> dict:
        """One item of `mode` checked and normalised (numbers rounded as written)."""
        if not isinstance(item, dict):
            raise InputError(f"{where}: expected an object, got {type(item).__name__}")
        required, optional = KEYS[mode]
        extra = sorted(set(item) - set(required) - set(optional))
        if extra:
            raise InputError(f"{where}: unknown key {extra[0]!r} (a {mode} item has "
                             f"{', '.join(required + optional)})")
        missing = [k for k in required if k not in item]
        if missing:
            raise InputError(f"{where}: {missing[0]}: missing")
        if mode == "labels":
            return self._label(item, where)
        out: dict[str, Any] = {}
        if "frame" in required or item.get("frame") is not None:
            out["frame"] = self._frame_index(item["frame"], where)
        elif "frame" in optional:
            out["frame"] = None
        if mode == "robots":
            out["robot"] = self._robot(item["robot"], where)
        if mode == "floor":
            for k in ("x", "y"):
                x = _number(item[k], f"{where}: {k}")
                if abs(x) > WORLD_BOUND:
                    raise InputError(f"{where}: {k}: {x:g} m lies beyond {WORLD_BOUND:g} m (metres, not mm?)")
                out[k] = float(f"{x:.{WORLD_DIGITS}g}")
        if mode == "lines":
            out["line"] = _integer(item["line"], f"{where}: line")
            if out["line"] < 0:
                raise InputError(f"{where}: line: {out['line']}: line numbers are 0, 1, ...")
        out["u"], out["v"] = self._pixel(item["u"], item["v"], where)
        return out

    def _label(self, item: dict, where: str) -> dict:
        frame = self._frame_index(item["frame"], where)
        robot = self._robot(item["robot"], where)
        visible = item["visible"]
        if visible not in (0, 1) or (isinstance(visible, float)):
            raise InputError(f"{where}: visible: expected 1 (seen) or 0 (hidden), got {visible!r}")
        visible = int(visible)
        where = f"{where} (frame {frame}, robot {robot})"
        marks = [item.get(k) for k in ("back", "front")]
        given = {k: item.get(k) for k in ("u", "v", "heading") if item.get(k) is not None}
        back = front = None
        if any(m is not None for m in marks):
            if any(m is None for m in marks):
                raise InputError(f"{where}: give both marks, back and front, or neither")
            back, front = (self._mark(m, f"{where}: {k}") for m, k in zip(marks, ("back", "front")))
            d = np.subtract(front, back)
            if math.hypot(*d) < MARK_GAP_PX:
                raise InputError(f"{where}: back and front marks {math.hypot(*d):.2f} px apart: click the two "
                                 f"marks' centres (at least {MARK_GAP_PX:g} px apart)")
            u, v = (back[0] + front[0]) / 2, (back[1] + front[1]) / 2
            heading = float(wrap_angle(math.atan2(d[1], d[0])))
            for k, x, tol in (("u", u, AGREE_PX), ("v", v, AGREE_PX)):
                if k in given and abs(_number(given[k], f"{where}: {k}") - x) > tol:
                    raise InputError(f"{where}: {k}: {given[k]} disagrees with the marks' midpoint {x:.4f}")
            if "heading" in given and abs(float(wrap_angle(_number(given["heading"], f"{where}: heading")
                                                           - heading))) > AGREE_RAD:
                raise InputError(f"{where}: heading: {given['heading']} disagrees with the marks' direction "
                                 f"{heading:.6f}")
        else:
            if visible and len(given) < 3:
                raise InputError(f"{where}: a visible robot needs its back and front marks (or u, v and heading)")
            if ("u" in given) != ("v" in given):
                raise InputError(f"{where}: give u and v together")
            u = v = heading = None
            if "u" in given:
                u, v = self._pixel(given["u"], given["v"], where)
            if "heading" in given:
                heading = float(wrap_angle(_number(given["heading"], f"{where}: heading")))
        r = lambda x, n: None if x is None else round(float(x), n)  # noqa: E731
        return {"frame": frame, "robot": robot, "visible": visible, "back": back, "front": front,
                "u": r(u, PX_DIGITS), "v": r(v, PX_DIGITS), "heading": r(heading, HEADING_DIGITS)}

    def _mark(self, value: Any, where: str) -> list[float]:
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise InputError(f"{where}: expected [u, v], got {value!r}")
        return list(self._pixel(value[0], value[1], where))

    def _pixel(self, u: Any, v: Any, where: str) -> tuple[float, float]:
        u, v = _number(u, f"{where}: u"), _number(v, f"{where}: v")
        w, h = self.size
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            raise InputError(f"{where}: ({u:g}, {v:g}) is off the {w}x{h} frame")
        return round(u, PX_DIGITS), round(v, PX_DIGITS)

    def _frame_index(self, value: Any, where: str) -> int:
        i = _integer(value, f"{where}: frame")
        n = self.count
        if n is None or not 0 <= i < n:
            raise InputError(f"{where}: frame {i}: " +
                             ("no frame captured yet" if n is None else f"the source has {n} frames (0-{n - 1})"))
        return i

    def _robot(self, value: Any, where: str) -> int:
        rid = _integer(value, f"{where}: robot")
        if self.robot_ids is None:
            raise InputError(f"{where}: robot {rid}: these frames carry no marker colours (give the workbench "
                             "--markers FILE)")
        if rid not in self.robot_ids:
            raise InputError(f"{where}: robot {rid}: unknown (the markers name robots "
                             f"{', '.join(map(str, self.robot_ids))})")
        return rid

    # -- problems: what the commands would refuse ------------------------------------------------

    def _problems(self, mode: str) -> list[str]:
        items = self.items[mode]
        if mode == "robots":
            if self.robot_ids is None:
                return ["these frames carry no marker colours: give the workbench --markers FILE"]
            if self.robots is None:
                return []
            clicked = {it["robot"] for it in items}
            seen = {c for r in self.robots if r.id in clicked for c in (tuple(r.front), tuple(r.back))}
            return [f"colour {list(c)}: no robot wearing it clicked yet (calibrate colours needs one)"
                    for c in dict.fromkeys(c for r in self.robots for c in (tuple(r.front), tuple(r.back)))
                    if c not in seen]
        if mode == "floor":
            if len(items) < MIN_POINTS["floor"]:
                return [f"{len(items)} points: a homography needs at least {MIN_POINTS['floor']}"]
            from visform.calibrate.camera import check_correspondences

            try:
                check_correspondences(np.array([[it["x"], it["y"]] for it in items]),
                                      np.array([[it["u"], it["v"]] for it in items]), "floor points")
            except InputError as exc:
                return [str(exc)]
            return []
        if mode == "lines":
            lines: dict[int, int] = {}
            for it in items:
                lines[it["line"]] = lines.get(it["line"], 0) + 1
            out = [f"line {k}: {n} point(s), a line needs at least {MIN_POINTS['lines']}"
                   for k, n in sorted(lines.items()) if n < MIN_POINTS["lines"]]
            if sum(max(n - 2, 0) for n in lines.values()) < 3:
                out.append(f"{len(lines)} line(s), {len(items)} points: too few to fit k1 and k2 (more lines, "
                           "away from the image centre)")
            return out
        if mode == "roi":
            if len(items) < MIN_POINTS["roi"]:
                return [f"{len(items)} corners: a region needs at least {MIN_POINTS['roi']}"] if items else []
            from visform.io.markers import read_roi

            try:
                read_roi([[it["u"], it["v"]] for it in items], "roi", self.size)
            except InputError as exc:
                return [str(exc)]
            return []
        out = []
        if self.robot_ids is None:
            return ["these frames carry no marker colours: give the workbench --markers FILE"]
        for f in self.label_frames():
            done = {it["robot"] for it in items if it["frame"] == f}
            left = [r for r in self.robot_ids if r not in done]
            if left:
                out.append(f"frame {f}: robot{'s' if len(left) > 1 else ''} {', '.join(map(str, left))} not "
                           "labelled (eval counts a detection of an unlabelled robot as false)")
        return out

    # -- writing -------------------------------------------------------------------------------

    def _write(self, mode: str, items: list[dict]) -> None:
        if mode == "labels":
            self._write_labels(items)
            return
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(HEADERS[mode])
        for it in items:
            w.writerow([_text(k, it[k]) for k in HEADERS[mode]])
        write_atomic(self.path(mode), buf.getvalue().encode("utf-8"))
        if mode in ("floor", "lines"):
            frames = {m: [it.get("frame") for it in (items if m == mode else self.items[m])]
                      for m in ("floor", "lines")}
            side = {"format": SIDECAR_FORMAT, "source": self.source_name,
                    "floor_frames": frames["floor"], "lines_frames": frames["lines"]}
            write_atomic(self.out / SIDECAR, (json.dumps(side) + "\n").encode("utf-8"))

    def _write_labels(self, items: list[dict]) -> None:
        """The labels dataset for `items`: frames moved, removed and added so
        that frame k is the k-th labelled source frame, then labels.csv and
        meta.json. The new frames are read before anything is touched."""
        root = self.labels_dir
        wanted = sorted({it["frame"] for it in items})
        old = self._label_frames
        fresh = [f for f in wanted if f not in old]
        if fresh and self._frame is None:
            raise InputError("labels: the store has no frames to copy into the labels dataset")
        pixels = {f: self._frame(f) for f in fresh}
        meta = self._meta(wanted) if wanted else None
        name = lambda k: root / DEFAULT_PATTERN.format(frame=k)  # noqa: E731
        moving = [(old.index(f), k) for k, f in enumerate(wanted) if f in old and old.index(f) != k]
        for k, f in enumerate(old):
            if f not in wanted:
                name(k).unlink(missing_ok=True)
        for o, _ in moving:                      # through temporary names: a move may land on another's place
            name(o).rename(name(o).with_name(f".move-{o:06d}.png"))
        for o, k in moving:
            name(o).with_name(f".move-{o:06d}.png").rename(name(k))
        for k, f in enumerate(wanted):
            if f in pixels:
                write_png(name(k), pixels[f], PNG_LEVEL)
        if not wanted:
            for p in (root / "labels.csv", root / "meta.json"):
                p.unlink(missing_ok=True)
            for d in (name(0).parent, root):
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
            self._label_frames = []
            return
        order = {f: k for k, f in enumerate(wanted)}
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(LABEL_HEADER)
        for it in sorted(items, key=lambda it: (it["frame"], it["robot"])):
            back, front = it["back"] or (None, None), it["front"] or (None, None)
            w.writerow([order[it["frame"]], it["robot"], _px(it["u"]), _px(it["v"]),
                        "" if it["heading"] is None else f"{it['heading']:.{HEADING_DIGITS}f}", it["visible"],
                        _px(back[0]), _px(back[1]), _px(front[0]), _px(front[1])])
        write_atomic(root / "labels.csv", buf.getvalue().encode("utf-8"))
        write_atomic(root / "meta.json", (json.dumps(meta, indent=2) + "\n").encode("utf-8"))
        self._label_frames = wanted

    def refresh_labels_meta(self) -> None:
        """Rewrite the labels dataset's meta.json (after a calibration gave a
        homography or a lens: `visform eval` sizes a marker model in m by it)."""
        with self._lock:
            if self._label_frames:
                meta = self._meta(self._label_frames)
                write_atomic(self.labels_dir / "meta.json", (json.dumps(meta, indent=2) + "\n").encode("utf-8"))

    def _meta(self, frames: list[int]) -> dict:
        """meta.json of the labels dataset."""
        if self.robots is None:
            raise InputError("labels: these frames carry no marker colours (give the workbench --markers FILE)")
        w, h = self.size
        meta: dict[str, Any] = {"format": DATASET_FORMAT, "width": w, "height": h, "fps": self.fps,
                                "frame_pattern": DEFAULT_PATTERN, "video": None, "world_units": "m",
                                "robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                           for r in self.robots]}
        if self.marker is not None:
            meta["marker"] = self.marker.to_table()
        H, lens = self.homography, self.lens
        if self.calibration.is_file():
            from visform.calibrate.file import read_calibration

            cam = read_calibration(self.calibration).camera
            if cam is not None and (cam.lens is None or tuple(cam.image_size) == self.size):
                H = cam.homography if cam.homography is not None else (H if cam.lens is None else None)
                lens = cam.lens if cam.lens is not None else lens
        if H is not None:
            meta["homography"] = np.asarray(H, float).tolist()
        if lens is not None:
            meta.update(camera_matrix=np.asarray(lens.K, float).tolist(),
                        distortion=[float(c) for c in lens.coefficients], lens_model=lens.model)
        meta["source"] = self.source_name
        meta["source_frames"] = list(frames)
        return meta

    # -- reading back ----------------------------------------------------------------------------

    def _load(self) -> None:
        """The items of every mode from the files in OUT (each row validated as a change)."""
        side = self._sidecar()
        for mode in ("robots", "floor", "lines", "roi"):
            path = self.path(mode)
            if not path.is_file():
                continue
            rows = [r for r in load_csv_rows(path) if any(c.strip() for c in r)]
            if not rows:
                continue
            header = tuple(c.strip() for c in rows[0])
            if header != HEADERS[mode]:
                raise InputError(f"{path}: header must be {','.join(HEADERS[mode])}, got {','.join(header)}")
            frames = side.get(f"{mode}_frames") if mode in ("floor", "lines") else None
            if frames is not None and len(frames) != len(rows) - 1:
                frames = None                      # the CSV was edited by hand: the frames are unknown
            items = []
            for k, r in enumerate(rows[1:]):
                where = f"{path}: line {k + 2}"
                if len(r) != len(HEADERS[mode]):
                    raise InputError(f"{where}: expected {len(HEADERS[mode])} values, got {len(r)}")
                item = {c: _parse(c, x, where) for c, x in zip(HEADERS[mode], r)}
                f = frames[k] if frames is not None else None
                if isinstance(f, int) and not isinstance(f, bool) and 0 <= f < (self.count or 0):
                    item["frame"] = f                # (a frame no longer in the source is forgotten)
                items.append(self._item(mode, item, where))
            self.items[mode] = _unique(mode, items, path)
        self._load_labels()

    def _sidecar(self) -> dict:
        path = self.out / SIDECAR
        if not path.is_file():
            return {}
        from visform.common.tables import load_json

        data = load_json(path)
        if not isinstance(data, dict) or data.get("format") != SIDECAR_FORMAT:
            raise InputError(f"{path}: format: expected {SIDECAR_FORMAT!r} (not a workbench's file?)")
        return data

    def _load_labels(self) -> None:
        root = self.labels_dir
        if not (root / "meta.json").is_file():
            return
        from visform.common.tables import load_json
        from visform.io.dataset import read_dataset

        ds = read_dataset(root)
        frames = load_json(root / "meta.json").get("source_frames")
        if (not isinstance(frames, list) or len(frames) != ds.n_frames
                or not all(isinstance(f, int) and not isinstance(f, bool) for f in frames)
                or frames != sorted(set(frames))):
            raise InputError(f"{root / 'meta.json'}: source_frames: missing or not one increasing source frame "
                             f"per dataset frame ({ds.n_frames}): not a workbench's labels (choose another --out)")
        items = []
        with (root / "labels.csv").open(newline="", encoding="utf-8") as fh:
            for k, row in enumerate(csv.DictReader(fh)):
                where = f"{root / 'labels.csv'}: line {k + 2}"
                get = lambda c: (row.get(c) or "").strip()  # noqa: E731
                num = lambda c: _parse(c, get(c), where) if get(c) else None  # noqa: E731
                item = {"frame": frames[int(get("frame"))], "robot": int(get("robot")), "visible": int(get("visible"))}
                if get("back_u"):
                    item["back"] = [num("back_u"), num("back_v")]
                    item["front"] = [num("front_u"), num("front_v")]
                item.update({c: num(c) for c in ("u", "v", "heading") if get(c)})
                items.append(self._item("labels", item, where))
        self.items["labels"] = items
        self._label_frames = list(frames)


def _key(mode: str, item: dict) -> tuple[int, int] | None:
    """The (frame, robot) an item of `mode` may have once only (robots, labels)."""
    return (item["frame"], item["robot"]) if mode in ("robots", "labels") else None


def _unique(mode: str, items: list[dict], path: Path) -> list[dict]:
    keys = [_key(mode, it) for it in items]
    for k, key in enumerate(keys):
        if key is not None and key in keys[:k]:
            raise InputError(f"{path}: line {k + 2}: robot {key[1]} clicked twice in frame {key[0]}")
    return items


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{where}: expected an integer, got {value!r}")
    return int(value)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"{where}: must be finite, got {value!r}")
    return x


def _parse(column: str, text: str, where: str) -> Any:
    """A CSV cell read back: integers for frame, robot, line; numbers otherwise."""
    text = text.strip()
    try:
        return int(text) if column in ("frame", "robot", "line") else float(text)
    except ValueError:
        kind = "an integer" if column in ("frame", "robot", "line") else "a number"
        raise InputError(f"{where}: {column}: expected {kind}, got {text!r}") from None


def _px(x: float | None) -> str:
    return "" if x is None else f"{x:.{PX_DIGITS}f}"


def _text(column: str, value: Any) -> str:
    if column in ("frame", "robot", "line"):
        return str(int(value))
    if column in ("x", "y"):
        return f"{value:.{WORLD_DIGITS}g}"
    return _px(value)

