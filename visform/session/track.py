"""Tracking recorded or live frames as a library function: :func:`track`
runs a frame source through the perception of a resolved rig (the tracker,
the lens, the pose filter, the world mapping) and writes what `visform
track` writes (poses.csv; with a formation errors.csv and the figures; with
`video` annotated.mp4; with `explain` explain.csv and poses.csv's ``lost``
column), in whole frames and flushed at least every FLUSH_S seconds, so a
fault or an interrupt keeps every frame tracked before it.

Frames are decoded in a reader thread running ahead of the tracker
(visform.io.read_ahead), in order; a video file's frames are decoded into
reused arrays, by threads running below the tracker's priority (the tracker
is the stage that must not wait for a core). The filter steps at the nominal
frame period; when a frame's time says frames were dropped, it coasts over
the missing periods first.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError
from visform.common.rig import Rig
from visform.common.types import Frame
from visform.estimation.spec import EstimationSpec
from visform.io.read_ahead import read_ahead
from visform.io.sources import VideoFile
from visform.sim.perception import Perception, world_poses
from visform.vision import chroma
from visform.vision.explain import explain
from visform.vision.tracker import Detections

if TYPE_CHECKING:
    from visform.io.sources import Source

POSES_HEADER = ("frame", "t", "robot", "detected", "u", "v", "heading",
                "u_f", "v_f", "heading_f", "du", "dv", "dheading")
WORLD_COLUMNS = ("x", "y", "theta", "x_f", "y_f", "theta_f")
FLUSH_S = 0.5   # wall seconds between flushes of the CSV outputs (a flush can cost more than a frame)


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


def _write_figures(out: Path, form, slots, t: NDArray, poses: NDArray, errors: NDArray, name: str) -> None:
    """Figures of the run; `slots` the assignment of robots to the formation's slots it made."""
    from visform.report.figures import errors_figure, trajectories_figure

    image = form.units == "px"
    links = ([(r["t"] + form.t0, slots.at(r["t"])[0]) for r in slots.records]
             if form.plan.assignment == "optimal" else None)
    trajectories_figure(out / "trajectories.png", t, poses, lambda tk: slots.at(tk - form.t0)[0], form.units,
                        f"{name}: formation evolution", image_plane=image, moving=form.moving, links=links)
    errors_figure(out / "errors.png", t, errors, form.units, f"{name}: formation error")


class PoseStream:
    """Each tracked frame's poses out to `spec`: ``udp://HOST:PORT``, one JSON
    line (visform.io.pose_publisher), or ``ssl://HOST:PORT``, an SSL-Vision
    packet (visform.io.ssl_vision: the measured floor poses in mm, the raw
    pixels, the robots' teams from `rig`; the field is the region of
    interest's extent on the floor). SSL packets need a homography."""

    def __init__(self, spec: str, rig: Rig):
        cam = rig.camera
        self.ssl = spec.startswith("ssl:")
        if self.ssl:
            from visform.io.ssl_vision import SslPublisher, field_size_mm

            if cam.homography is None:
                raise InputError(f"publish {spec}: SSL-Vision packets carry floor positions in mm: a homography "
                                 "is needed (a calibration file's [camera] homography, or a dataset's)", "publish")
            self.out = SslPublisher(spec, rig.ids, rig.teams, field_size_mm(cam.homography, cam.lens, cam.size,
                                                                             cam.roi))
            self._t0 = time.time()          # the protocol's clock (Unix s) at the source's t = 0
            self.H = cam.homography
        else:
            from visform.io.pose_publisher import PosePublisher

            self.out = PosePublisher(spec, rig.ids)

    def send(self, frame: int, t: float, est, wall: float | None = None) -> None:
        """Frame `frame` at source time `t` (s), read at monotonic time `wall`
        if known (a live camera's: the packet's capture time), and its estimate
        (visform.sim.perception.Estimate; without world poses, the measured
        ones are mapped here)."""
        det, f = est.detections, est.filtered
        if self.ssl:
            world = est.world[:, :3] if est.world is not None else world_poses(self.H, est.measured)
            t_capture = self._t0 + t if wall is None else self.out.unix_time(wall)
            self.out.send(frame, t_capture, det.detected, det.uv, world)
        else:
            self.out.send(frame, t, det.detected, est.measured, np.column_stack([f.pose, f.rates]), est.world)

    def close(self) -> None:
        self.out.close()


@dataclass(frozen=True)
class TrackResult:
    """What a track did: frames tracked, robot detections over them, the
    chroma note, why the source stopped (None: it ended or was interrupted),
    the explain summary (with `explain`), and the wall time."""

    frames: int
    robots: int
    detections: int
    wall_s: float
    interrupted: bool = False
    stop_reason: str | None = None
    chroma_note: str = ""
    explained: str | None = None
    out: Path | None = None

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.wall_s / max(self.frames, 1)


def track(source: "Source", rig: Rig, out: str | Path | None = None, *, formation=None, video: bool = False,
          explain_lost: bool = False, publish: str | None = None, progress: bool | None = None,
          name: str | None = None) -> TrackResult:
    """Track `source` (frames with a `size` and a nominal `fps`) through
    `rig` (:func:`visform.session.resolve`). `out`: where the outputs go
    (None: nothing is written, the result only); `formation`: a formation
    file's desired formation (its errors and figures); `video`: annotated.mp4;
    `explain_lost`: why each robot was lost; `publish`: a pose stream's
    address (:class:`PoseStream`); `progress` None: a bar when stderr
    is a terminal. A source failing mid-way raises InputError after the
    frames before it are written; Ctrl-C ends the track (``interrupted``)."""
    from visform.formation.error_model import formation_error
    from visform.report.overlay import draw_overlay, open_writer

    ids = rig.ids
    H, lens = rig.camera.homography, rig.camera.lens
    if formation is not None:
        formation = formation.for_robots(ids)
        if formation.units == "m" and H is None:
            raise InputError(f"{formation.source}: units = \"m\": a world formation needs a homography "
                             "(a calibration file with a [camera] table)")
    if out is None and (formation is not None or video or explain_lost):
        raise ValueError("track: errors, video and explanations are written into `out`")
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    publisher = PoseStream(publish, rig) if publish else None      # before any output: a refusal writes nothing
    dt = 1.0 / source.fps
    perception = Perception.of_rig(rig, dt, EstimationSpec(), world=True)
    writer = PosesWriter(out / "poses.csv", ids, world=H is not None, lost=explain_lost) if out else None
    explained = ExplainWriter(out / "explain.csv", ids) if explain_lost else None
    errors = ErrorsWriter(out / "errors.csv", len(ids)) if formation is not None else None
    slots = formation.assignment() if formation is not None else None
    annotated = open_writer(out / "annotated.mp4", source.fps, source.size) if video else None
    times, plane, errs = [], [], []
    frames = seen = 0
    fault: InputError | None = None
    interrupted = False
    # the next frames decode while this one is tracked; a file's decoder below the tracker's priority
    decoded = read_ahead(source, reuse=True, low_priority=isinstance(source, VideoFile))
    show = sys.stderr.isatty() if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=source.frames, unit="frame", desc="track", leave=False)
    wall0 = time.perf_counter()
    try:
        t_prev = None
        for k, t, frame in decoded:
            missing = 0 if t_prev is None else int(round((t - t_prev) / dt)) - 1   # frames dropped
            t_prev = t
            est = perception.update(frame, missing)
            det, f = est.detections, est.filtered
            lost = None if explained is None else explained.write(k, t, perception.tracker, frame, det.detected)
            if writer is not None:
                writer.write(k, t, det, f.pose, f.rates, est.world, est.measured, lost)
            if publisher is not None:
                publisher.send(k, t, est)
            drawn = (None, None)
            if formation is not None:
                pose = f.pose if formation.units == "px" else est.world[:, 3:]
                e = formation_error(pose[:, :2], slots.desired(t - formation.t0, pose[:, :2])[0])
                errors.write(k, t, e)
                times.append(t)
                plane.append(pose)
                errs.append(e)
                drawn = slots.drawn(t - formation.t0) if formation.units == "px" else (None, None)
            if annotated is not None:
                annotated.write(draw_overlay(frame, ids, det.detected, det.uv, det.heading, drawn[0],
                                             distort=None if lens is None else lens.distort, slot_of=drawn[1]))
            frames += 1
            seen += int(det.detected.sum())
            if bar is not None:
                bar.update()
    except InputError as exc:                           # the source failed mid-way
        fault = exc
    except KeyboardInterrupt:
        interrupted = True
    finally:
        wall = time.perf_counter() - wall0
        for closing in (bar, decoded, writer, explained, errors, publisher):
            if closing is not None:
                closing.close()
        if annotated is not None:
            annotated.release()
    if formation is not None and frames >= 2:
        _write_figures(out, formation, slots, np.array(times), np.array(plane), np.array(errs),
                       name or getattr(source, "name", "track"))
    if fault is not None:
        kept = f"{out / 'poses.csv'} keeps the {frames} frames tracked before it" if out else \
            f"{frames} frames were tracked before it"
        raise InputError(f"{fault}; {kept}")
    return TrackResult(frames, len(ids), seen, wall, interrupted, getattr(source, "stop_reason", None),
                       chroma.note(perception.tracker.chroma),
                       explained.summary(frames) if explained is not None else None, out)
