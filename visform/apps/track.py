"""`visform track SOURCE`: the tracker and the pose filter over recorded frames.

Sources (visform.io.sources) are iterables of ``(frame_index, t seconds, BGR
frame)`` with a `size` (width, height) and a nominal `fps`: video files, image
folders, labelled-frames dataset folders and live cameras (``cam:N``).

Outputs, written in whole frames and flushed at least every FLUSH_S seconds
and at the end, so that a fault or an interrupt keeps every frame tracked
before it:

- ``OUT/poses.csv`` as the spec fixes it, one row per frame and robot; with a
  homography (``--calibration``'s ``[camera]``, else a dataset's meta.json) the
  world pose follows the spec's columns: ``x,y,theta`` from the raw
  measurement and ``x_f,y_f,theta_f`` from the filtered one (m, rad); with
  a lens model (``--calibration``'s ``[camera]``, else the dataset's) every
  pixel column is in ideal (undistorted) pixels and the world poses are
  corrected for the distortion;
- with ``--video``, ``OUT/annotated.mp4``;
- with ``--explain``, for each robot not found in a frame the stage that lost
  it (visform.vision.explain, run only for those robots): a ``lost`` column
  last in poses.csv (``stage`` or ``stage:mark``, empty when found),
  ``OUT/explain.csv`` (``frame,t,robot,stage,mark,detail``) and a summary per
  robot printed at the end;
- with ``--formation FILE`` (visform.apps.formation_file), ``OUT/errors.csv``
  (``frame,t,e1..e{2n}``, seed eq. (2) order, in the formation's units: the
  filtered image positions for px, their world positions for m; against each
  robot's slot of the formation's plan, assigned as its ``assignment`` says),
  ``OUT/errors.png`` and ``OUT/trajectories.png``, as the seed's Figs. 10-11.

Frames are decoded in a reader thread running ahead of the tracker
(visform.io.read_ahead), in order, so decoding overlaps tracking; a video
file's frames are decoded into reused arrays (each is used only until the
next frame is taken).
The filter steps at the nominal frame period; when a frame's time says frames
were dropped, it coasts over the missing periods first, so its rates stay true.
Exit status: a truncated or corrupt file is an InputError (2) raised after the
frames decoded before the fault are written; a camera that stops delivering
ends cleanly (0) with a note; Ctrl-C keeps the outputs and returns 130.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.tables import Table, load_csv_rows, load_toml
from visform.common.types import Frame
from visform.io.markers import calibration_marker, calibration_roi, read_markers, read_roi
from visform.io.read_ahead import read_ahead
from visform.io.sources import Source, VideoFile, open_dataset, open_source  # noqa: F401  (open_dataset: eval)
from visform.vision import chroma
from visform.vision.colours import ColourClasses
from visform.vision.explain import explain
from visform.vision.tracker import Detections


POSES_HEADER = ("frame", "t", "robot", "detected", "u", "v", "heading",
                "u_f", "v_f", "heading_f", "du", "dv", "dheading")
WORLD_COLUMNS = ("x", "y", "theta", "x_f", "y_f", "theta_f")
FLUSH_S = 0.5   # wall seconds between flushes of the CSV outputs (a flush can cost more than a frame)


def load_colour_classes(path: str | Path) -> ColourClasses | None:
    """The ``[colours]`` table of a calibration file, if it has one."""
    data = load_toml(path)
    if "colours" not in data:
        return None
    return ColourClasses.from_table(Table(data["colours"], f"{path}: colours"))


def _texts(values: NDArray, digits: int) -> list[str]:
    """`values` with `digits` decimals, "" where not finite (one format per value,
    no per-value test: a non-finite value formats as nan, inf or -inf)."""
    fmt = f"%.{digits}f"
    return [t if t[-1] not in "nf" else "" for t in map(fmt.__mod__, values.ravel().tolist())]


class _Flushing:
    """A CSV file flushed at most every FLUSH_S seconds, and when closed."""

    def __init__(self, path: Path):
        self.fh = path.open("w", newline="", encoding="utf-8")
        self.csv = csv.writer(self.fh)
        self._flushed = time.monotonic()

    def _written(self) -> None:
        now = time.monotonic()
        if now - self._flushed > FLUSH_S:
            self.fh.flush()
            self._flushed = now

    def close(self) -> None:
        self.fh.close()


class PosesWriter(_Flushing):
    """Writes poses.csv rows, a whole frame at a time (the text of csv.writer,
    formatted a frame at once); `world` adds the WORLD_COLUMNS after the spec's."""

    def __init__(self, path: Path, ids: Sequence[int], world: bool = False, lost: bool = False):
        super().__init__(path)
        self.csv.writerow(POSES_HEADER + (WORLD_COLUMNS if world else ()) + (("lost",) if lost else ()))
        self.fh.flush()
        self.ids = list(ids)

    def write(self, frame: int, t: float, det: Detections, pose_f: NDArray, rates: NDArray,
              world: NDArray | None = None, measured: NDArray | None = None,
              lost: Sequence[str] | None = None) -> None:
        """One frame's rows; `measured` (n, 3) the measurement the filter
        took (default: the detections), `world` (n, 6) measured and filtered
        world poses, `lost` (n,) the stage that lost each robot ("" when found)."""
        z = np.column_stack([det.uv, det.heading]) if measured is None else measured
        z = np.where(det.detected[:, None], z, np.nan)      # no raw columns for a robot not seen
        cells = _texts(np.concatenate([z, pose_f, rates], axis=1), 4)
        k = len(cells) // len(self.ids)
        extra = None if world is None else _texts(world, 6)
        head = f"{frame},{t:.6f},"
        lines = []
        for i, (rid, d) in enumerate(zip(self.ids, det.detected.tolist())):
            row = cells[i * k:(i + 1) * k]
            if extra is not None:
                row += extra[i * 6:(i + 1) * 6]
            if lost is not None:
                row.append(lost[i])
            lines.append(f"{head}{rid},{int(d)},{','.join(row)}\r\n")
        self.fh.write("".join(lines))   # one call: an interrupt never leaves half a frame
        self._written()


class ErrorsWriter(_Flushing):
    """errors.csv: ``frame,t,e1..e{2n}``, a row per frame."""

    def __init__(self, path: Path, n: int):
        super().__init__(path)
        self.csv.writerow(["frame", "t", *(f"e{k}" for k in range(1, 2 * n + 1))])
        self.fh.flush()

    def write(self, frame: int, t: float, e: NDArray) -> None:
        self.csv.writerow([frame, f"{t:.6f}", *("" if not math.isfinite(x) else f"{x:.9g}" for x in e)])
        self._written()


class ExplainWriter(_Flushing):
    """explain.csv: ``frame,t,robot,stage,mark,detail``, a row per robot not
    found in a frame (visform.vision.explain), and the counts per robot and
    stage for the summary."""

    def __init__(self, path: Path, ids: Sequence[int]):
        super().__init__(path)
        self.csv.writerow(["frame", "t", "robot", "stage", "mark", "detail"])
        self.fh.flush()
        self.ids = list(ids)
        self.counts: dict[int, dict[str, int]] = {i: {} for i in self.ids}

    def write(self, frame: int, t: float, tracker, image: Frame, detected: NDArray) -> list[str]:
        """Explain the robots not `detected` in this frame; their codes (n,) ("" when found)."""
        lost = np.flatnonzero(~detected)
        codes = [""] * len(self.ids)
        for i, why in zip(lost, explain(tracker, image, lost)):
            rid = self.ids[i]
            codes[i] = why.code
            self.counts[rid][why.code] = self.counts[rid].get(why.code, 0) + 1
            self.csv.writerow([frame, f"{t:.6f}", rid, why.stage, why.mark or "", why.text])
        self._written()
        return codes

    def summary(self, frames: int) -> str:
        """Per robot, the frames it was lost in, by stage."""
        lines = [f"not found, by the stage that lost it ({frames} frames):"]
        for rid, c in self.counts.items():
            stages = ", ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))
            lines.append(f"  robot {rid}: {sum(c.values())} frames" + (f" ({stages})" if c else ""))
        return "\n".join(lines)


def _roi(args: argparse.Namespace, cal, size: tuple[int, int]) -> NDArray | None:
    """The region of interest: --roi's clicked points (CSV ``u,v``), else the
    calibration file's ``[roi] polygon``, else none."""
    if getattr(args, "roi", None):
        rows = [r for r in load_csv_rows(args.roi) if any(c.strip() for c in r)]
        if not rows or [c.strip() for c in rows[0]] != ["u", "v"]:
            raise InputError(f"{args.roi}: header must be u,v")
        pts = []
        for line, r in enumerate(rows[1:], start=2):
            try:
                pts.append([float(c) for c in r])
            except ValueError:
                raise InputError(f"{args.roi}: line {line}: u, v must be numbers, got {r!r}") from None
        return read_roi(pts, str(args.roi), size)
    return calibration_roi(cal, size)


def _homography(args: argparse.Namespace, source: Source) -> NDArray | None:
    """World-to-image homography: --calibration's [camera], else the source's own."""
    if args.calibration:
        from visform.calibrate.file import read_calibration

        cal = read_calibration(args.calibration)
        if cal.camera is not None:
            return cal.camera.homography
    return getattr(source, "homography", None)


def _lens(args: argparse.Namespace, source: Source):
    """The lens model: --calibration's [camera], else the source's own (a dataset's meta.json)."""
    if args.calibration:
        from visform.calibrate.file import read_calibration
        from visform.sim.camera_sensing import calibrated_lens

        lens = calibrated_lens(read_calibration(args.calibration), source.size, str(args.source))
        if lens is not None:
            return lens
    return getattr(source, "lens", None)


def _write_figures(out: Path, form, slots, t: NDArray, poses: NDArray, errors: NDArray, name: str) -> None:
    """Figures of the run; `slots` the assignment of robots to the formation's slots it made."""
    from visform.report.figures import errors_figure, trajectories_figure

    image = form.units == "px"
    links = ([(r["t"] + form.t0, slots.at(r["t"])[0]) for r in slots.records]
             if form.plan.assignment == "optimal" else None)
    trajectories_figure(out / "trajectories.png", t, poses, lambda tk: slots.at(tk - form.t0)[0], form.units,
                        f"{name}: formation evolution", image_plane=image, moving=form.moving, links=links)
    errors_figure(out / "errors.png", t, errors, form.units, f"{name}: formation error")


def with_decode_threads(source: Source, threads: int | None) -> Source:
    """`source` decoding on `threads` FFmpeg threads if it is a video file
    (None or 0: OpenCV's default, one per CPU); other sources as they are."""
    if threads is not None and threads < 0:
        raise InputError(f"--decode-threads: must be 0 (OpenCV's default) or more, got {threads}")
    if threads and isinstance(source, VideoFile):
        return replace(source, threads=threads)
    return source


def track_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from visform.apps.formation_file import read_formation
    from visform.estimation.spec import EstimationSpec
    from visform.formation.error_model import formation_error
    from visform.report.overlay import draw_overlay, open_writer
    from visform.sim.perception import Perception

    form = read_formation(args.formation) if args.formation else None
    source = with_decode_threads(open_source(args.source), getattr(args, "decode_threads", None))
    robots = source.robots
    dataset = getattr(source, "dataset", None)
    model = dataset.marker if dataset is not None else None
    cal = None
    if args.calibration:
        from visform.calibrate.file import read_calibration

        cal = read_calibration(args.calibration)
        model = calibration_marker(cal) or model
    if args.markers:
        markers = read_markers(args.markers)
        robots, model = markers.robots, markers.model or model
    if robots is None and form is not None:
        robots = form.robots
    if robots is None:
        raise InputError(f"{args.source}: --markers FILE is needed (an image folder carries no colours)")
    ids = [r.id for r in robots]
    classes = load_colour_classes(args.calibration) if args.calibration else None
    H = _homography(args, source)
    lens = _lens(args, source)
    if form is not None:
        form = form.for_robots(ids)
        if form.units == "m" and H is None:
            raise InputError(f"{form.source}: units = \"m\": a world formation needs a homography "
                             "(--calibration FILE with a [camera] table)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dt = 1.0 / source.fps
    perception = Perception(robots, source.size, dt, EstimationSpec(), colour_classes=classes, homography=H,
                            marker=model, roi=_roi(args, cal, source.size), lens=lens)
    explaining = bool(getattr(args, "explain", False))
    writer = PosesWriter(out / "poses.csv", ids, world=H is not None, lost=explaining)
    explained = ExplainWriter(out / "explain.csv", ids) if explaining else None
    errors = ErrorsWriter(out / "errors.csv", len(robots)) if form is not None else None
    slots = form.assignment() if form is not None else None
    video = open_writer(out / "annotated.mp4", source.fps, source.size) if args.video else None
    publish = None
    if getattr(args, "publish", None):
        from visform.io.pose_publisher import PosePublisher

        publish = PosePublisher(args.publish, ids)
    times, plane, errs = [], [], []
    frames = seen = 0
    fault: InputError | None = None
    interrupted = False
    decoded = read_ahead(source, reuse=True)    # the next frames decode while this one is tracked
    bar = tqdm(decoded, total=source.frames, disable=not sys.stderr.isatty(), unit="frame", desc="track",
               leave=False)
    try:
        t_prev = None
        for k, t, frame in bar:
            missing = 0 if t_prev is None else int(round((t - t_prev) / dt)) - 1   # frames dropped
            t_prev = t
            est = perception.update(frame, missing)
            det, f = est.detections, est.filtered
            lost = None if explained is None else explained.write(k, t, perception.tracker, frame, det.detected)
            writer.write(k, t, det, f.pose, f.rates, est.world, est.measured, lost)
            if publish is not None:
                publish.send(k, t, det.detected, est.measured, np.column_stack([f.pose, f.rates]), est.world)
            drawn = (None, None)
            if form is not None:
                pose = f.pose if form.units == "px" else est.world[:, 3:]
                e = formation_error(pose[:, :2], slots.desired(t - form.t0, pose[:, :2])[0])
                errors.write(k, t, e)
                times.append(t)
                plane.append(pose)
                errs.append(e)
                drawn = slots.drawn(t - form.t0) if form.units == "px" else (None, None)
            if video is not None:
                video.write(draw_overlay(frame, ids, det.detected, det.uv, det.heading, drawn[0],
                                         distort=None if lens is None else lens.distort, slot_of=drawn[1]))
            frames += 1
            seen += int(det.detected.sum())
    except InputError as exc:                           # the source failed mid-way
        fault = exc
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        decoded.close()
        writer.close()
        if explained is not None:
            explained.close()
        if errors is not None:
            errors.close()
        if video is not None:
            video.release()
        if publish is not None:
            publish.close()
    if form is not None and frames >= 2:
        _write_figures(out, form, slots, np.array(times), np.array(plane), np.array(errs), Path(args.source).name)
    if fault is not None:
        raise InputError(f"{fault}; {out / 'poses.csv'} keeps the {frames} frames tracked before it")
    print(f"tracked {frames} frames, {len(robots)} robots, {seen} detections -> {out / 'poses.csv'}")
    print(chroma.note(perception.tracker.chroma))
    if explained is not None:
        print(explained.summary(frames))
        print(f"why each robot was not found, per frame -> {out / 'explain.csv'} (and poses.csv's lost column)")
    stopped = getattr(source, "stop_reason", None)
    if stopped:
        sys.stderr.write(f"visform: note: {stopped}; outputs keep every frame tracked\n")
    if interrupted:
        sys.stderr.write("visform: interrupted; outputs keep every frame tracked\n")
        return 130
    return 0
