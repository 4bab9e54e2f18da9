"""Tracking several synchronised recordings of one floor (one file per
camera, in the calibration's camera order) as a library function:
:func:`track_floor` matches their frames by capture time
(visform.io.frame_sync.matched_frames), runs each step's frames through the
fused floor perception (visform.sim.floor_perception) and writes:

- ``poses.csv``: the spec's header, the world columns and a ``cameras``
  column (the ids of the cameras that saw the robot, ``1+2``; empty: none,
  the robot coasted); one row per step and robot; the pixel columns are
  empty (several images, no one image plane) and ``x,y,theta`` are the
  fused measurement, ``x_f,y_f,theta_f`` the filtered floor pose;
- ``detections.csv``: ``frame,t,camera,source_frame,robot,u,v,heading,x,y,theta,weight``,
  one row per robot a camera detected (its raw pixels, its own floor pose
  and its weight in the fusion), so the cameras can be compared;
- with a formation (units m), ``errors.csv`` and the figures as `visform
  track` writes them; with `video`, ``annotated-<id>.mp4`` per camera; with
  `publish`, each step's floor poses as a pose stream (:class:`FloorPoseStream`).

Steps without a camera's frame are counted per camera; a file that ends
before the others is reported, and the robots only it saw coast (then stop
being estimated, as with one camera). Outputs are written in whole steps, so
a fault or an interrupt keeps every step tracked before it.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from visform.common.errors import InputError
from visform.common.rig import Rig
from visform.estimation.spec import EstimationSpec
from visform.io.frame_sync import matched_frames
from visform.io.read_ahead import read_ahead
from visform.session.track import POSES_HEADER, WORLD_COLUMNS, ErrorsWriter, _Flushing, _texts, _write_figures
from visform.sim.floor_perception import FloorPerception

DETECTIONS_HEADER = ("frame", "t", "camera", "source_frame", "robot", "u", "v", "heading", "x", "y", "theta",
                     "weight")


class FloorPosesWriter(_Flushing):
    """poses.csv of a floor track: the spec's columns (pixels empty), the
    world columns, then ``cameras``."""

    def __init__(self, path: Path, ids: Sequence[int], camera_ids: Sequence[int]):
        super().__init__(path)
        self.csv.writerow(POSES_HEADER + WORLD_COLUMNS + ("cameras",))
        self.fh.flush()
        self.ids, self.camera_ids = list(ids), [str(c) for c in camera_ids]

    def write(self, step: int, t: float, est) -> None:
        world = _texts(est.world, 6)
        seen = est.seen
        lines = []
        empty = "," * 8                     # u,v,heading,u_f,v_f,heading_f,du,dv,dheading: 9 empty cells
        for i, rid in enumerate(self.ids):
            by = "+".join(c for c, s in zip(self.camera_ids, seen[i]) if s)
            lines.append(f"{step},{t:.6f},{rid},{int(seen[i].any())},{empty},{','.join(world[i * 6:(i + 1) * 6])},"
                         f"{by}\r\n")
        self.fh.write("".join(lines))
        self._written()


class DetectionsWriter(_Flushing):
    """detections.csv: each camera's detections of each step."""

    def __init__(self, path: Path, ids: Sequence[int], camera_ids: Sequence[int]):
        super().__init__(path)
        self.csv.writerow(DETECTIONS_HEADER)
        self.fh.flush()
        self.ids, self.camera_ids = list(ids), list(camera_ids)

    def write(self, step: int, t: float, indices: Sequence[int], est) -> None:
        lines = []
        for c, (cid, det) in enumerate(zip(self.camera_ids, est.detections)):
            for i in np.flatnonzero(det.detected):
                u, v, h = _texts(np.array([det.uv[i, 0], det.uv[i, 1], det.heading[i]]), 4)
                x, y, th = _texts(est.camera_poses[c, i], 6)
                w = _texts(np.array([est.weights[i, c]]), 4)[0]
                lines.append(f"{step},{t:.6f},{cid},{indices[c]},{self.ids[i]},{u},{v},{h},{x},{y},{th},{w}\r\n")
        self.fh.write("".join(lines))
        self._written()


class FloorPoseStream:
    """Each step's fused floor poses out to `spec`: ``udp://HOST:PORT``, one
    JSON line as `visform track --publish` sends (the pixel keys null: no one
    image; ``x..theta_f`` the fused measured and filtered floor poses), or
    ``ssl://HOST:PORT``, an SSL-Vision packet (the fused floor poses in mm,
    each robot's pixels in the camera weighing most; the field: the extent
    of every calibrated view on the floor)."""

    def __init__(self, spec: str, rig: Rig):
        self.ssl = spec.startswith("ssl:")
        n = len(rig.ids)
        self._nan3, self._nan6 = np.full((n, 3), np.nan), np.full((n, 6), np.nan)
        if self.ssl:
            from visform.calibrate.floor import view_outline
            from visform.io.ssl_vision import SslPublisher

            floor = np.concatenate([view_outline(c.homography, c.size, c.lens, f"camera {c.id}")
                                    for c in rig.cameras]) * 1000.0
            extent = floor.max(axis=0) - floor.min(axis=0)
            self.out = SslPublisher(spec, rig.ids, rig.teams, (int(round(extent[0])), int(round(extent[1]))))
            self._t0 = time.time()          # the protocol's clock (Unix s) at the source's t = 0
        else:
            from visform.io.pose_publisher import PosePublisher

            self.out = PosePublisher(spec, rig.ids)

    def send(self, step: int, t: float, est, wall: float | None = None) -> None:
        """Step `step` at time `t` (s), its frames read at monotonic `wall` if live."""
        seen = est.seen.any(axis=1)
        if self.ssl:
            main = est.weights.argmax(axis=1)                  # each robot's camera weighing most
            uv = np.stack([d.uv for d in est.detections])[main, np.arange(len(main))]
            t_capture = self._t0 + t if wall is None else self.out.unix_time(wall)
            self.out.send(step, t_capture, seen, uv, est.world[:, :3])
        else:
            self.out.send(step, t, seen, self._nan3, self._nan6, est.world)

    def close(self) -> None:
        self.out.close()


@dataclass(frozen=True)
class FloorTrackResult:
    """What a floor track did: steps, robots, fused detections (robot-steps
    seen by any camera), per camera its counts (frames, missing steps, extra
    frames skipped, ended_at) and detections, the wall time."""

    steps: int
    robots: int
    detections: int
    cameras: list[dict]
    wall_s: float
    interrupted: bool = False
    out: Path | None = None


def track_floor(sources: Sequence, rig: Rig, out: str | Path, *, formation=None, video: bool = False,
                publish: str | None = None, progress: bool | None = None, name: str = "track") -> FloorTrackResult:
    """Track the synchronised `sources` (one per camera of `rig`, in its
    order) into `out` (see the module's doc); `publish`: each step's floor
    poses out there (:class:`FloorPoseStream`). A source failing mid-way
    raises InputError after the steps before it are written; Ctrl-C ends the
    track (``interrupted``)."""
    from visform.formation.error_model import formation_error
    from visform.report.overlay import draw_overlay, open_writer

    if len(sources) != len(rig.cameras):
        raise ValueError("track_floor: one source per rig camera")
    ids, camera_ids = rig.ids, [c.id for c in rig.cameras]
    if formation is not None:
        formation = formation.for_robots(ids)
        if formation.units != "m":
            raise InputError(f"{formation.source}: units = {formation.units!r}: several cameras track on the "
                             "floor: give the formation in m", "formation")
    publisher = FloorPoseStream(publish, rig) if publish else None     # before any output: a refusal writes nothing
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dt = 1.0 / sources[0].fps
    perception = FloorPerception.of_rig(rig, dt, EstimationSpec())
    writer = FloorPosesWriter(out / "poses.csv", ids, camera_ids)
    detections = DetectionsWriter(out / "detections.csv", ids, camera_ids)
    errors = ErrorsWriter(out / "errors.csv", len(ids)) if formation is not None else None
    slots = formation.assignment() if formation is not None else None
    videos = ([open_writer(out / f"annotated-{cid}.mp4", src.fps, src.size) for cid, src in zip(camera_ids, sources)]
              if video else [])
    lenses = [c.lens for c in rig.cameras]
    counts: list[dict] = [{} for _ in sources]
    decoded = [read_ahead(src, reuse=True, low_priority=True) for src in sources]   # each file in its own thread
    steps = seen = 0
    times, plane, errs = [], [], []
    fault: InputError | None = None
    interrupted = False
    bar = None
    if (sys.stderr.isatty() if progress is None else progress):
        from tqdm import tqdm

        bar = tqdm(total=sources[0].frames, unit="step", desc="track", leave=False)
    wall0 = time.perf_counter()
    try:
        for m in matched_frames([_Timed(d, src.fps) for d, src in zip(decoded, sources)], counts):
            est = perception.update(m.frames)
            writer.write(m.index, m.t, est)
            detections.write(m.index, m.t, m.indices, est)
            if publisher is not None:
                publisher.send(m.index, m.t, est)
            if formation is not None:
                pose = est.filtered.pose
                e = formation_error(pose[:, :2], slots.desired(m.t - formation.t0, pose[:, :2])[0])
                errors.write(m.index, m.t, e)
                times.append(m.t)
                plane.append(pose)
                errs.append(e)
            for c, (w, frame) in enumerate(zip(videos, m.frames)):
                if frame is not None:
                    det = est.detections[c]
                    lens = lenses[c]
                    w.write(draw_overlay(frame, ids, det.detected, det.uv, det.heading,
                                         distort=None if lens is None else lens.distort))
            steps += 1
            seen += int(est.seen.any(axis=1).sum())
            if bar is not None:
                bar.update()
    except InputError as exc:
        fault = exc
    except KeyboardInterrupt:
        interrupted = True
    finally:
        wall = time.perf_counter() - wall0
        for closing in (bar, *decoded, writer, detections, errors, publisher):
            if closing is not None:
                closing.close()
        for w in videos:
            w.release()
    if formation is not None and steps >= 2:
        _write_figures(out, formation, slots, np.array(times), np.array(plane), np.array(errs), name)
    if fault is not None:
        raise InputError(f"{fault}; {out / 'poses.csv'} keeps the {steps} steps tracked before it")
    report = perception.report()["cameras"]
    cameras = [dict(c, id=cid, source=getattr(src, "name", ""), detections=int(r.get("detections", 0)))
               for c, cid, src, r in zip(counts, camera_ids, sources, report)]
    return FloorTrackResult(steps, len(ids), seen, cameras, wall, interrupted, out)


class _Timed:
    """A read-ahead iterator with its source's nominal rate (what
    matched_frames steps by)."""

    def __init__(self, items, fps: float):
        self.items, self.fps = items, fps

    def __iter__(self):
        return iter(self.items)
