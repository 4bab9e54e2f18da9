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

Several files (`visform track FILE FILE ... --calibration FILE`): the
synchronised recordings of several cameras over one floor, one per camera of
the calibration's ``[[cameras]]`` in its order, matched by their frames'
times and fused on the floor (visform.session.track_floor).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from visform.common.errors import InputError
from visform.io.sources import Source, VideoFile, open_dataset, open_source  # noqa: F401  (open_dataset: eval)
from visform.session.resolver import resolve
from visform.session.track import track


def with_decode_threads(source: Source, threads: int | None) -> Source:
    """`source` decoding on `threads` FFmpeg threads if it is a video file
    (None or 0: OpenCV's default, one per CPU); other sources as they are."""
    if threads is not None and threads < 0:
        raise InputError(f"--decode-threads: must be 0 (OpenCV's default) or more, got {threads}")
    if threads and isinstance(source, VideoFile):
        return replace(source, threads=threads)
    return source


def track_command(args: argparse.Namespace) -> int:
    from visform.apps.formation_file import read_formation

    sources = args.source if isinstance(args.source, list) else [args.source]
    if len(sources) > 1:
        return track_floor_command(args, sources)
    args = argparse.Namespace(**{**vars(args), "source": sources[0]})
    form = read_formation(args.formation) if args.formation else None
    source = with_decode_threads(open_source(args.source), getattr(args, "decode_threads", None))
    rig = resolve(source=source, calibration=args.calibration, markers=args.markers,
                  roi=getattr(args, "roi", None), robots=form.robots if form is not None else None)
    out = Path(args.out)
    result = track(source, rig, out, formation=form, video=args.video,
                   explain_lost=bool(getattr(args, "explain", False)), publish=getattr(args, "publish", None),
                   name=Path(args.source).name)
    print(f"tracked {result.frames} frames, {result.robots} robots, {result.detections} detections "
          f"-> {out / 'poses.csv'}")
    print(result.chroma_note)
    if result.explained is not None:
        print(result.explained)
        print(f"why each robot was not found, per frame -> {out / 'explain.csv'} (and poses.csv's lost column)")
    if result.stop_reason:
        sys.stderr.write(f"visform: note: {result.stop_reason}; outputs keep every frame tracked\n")
    if result.interrupted:
        sys.stderr.write("visform: interrupted; outputs keep every frame tracked\n")
        return 130
    return 0


def track_floor_command(args: argparse.Namespace, specs: list[str]) -> int:
    """`visform track FILE FILE ... --calibration FILE`: several synchronised
    recordings, one per camera of the calibration's [[cameras]] (in its order)."""
    from visform.apps.formation_file import read_formation
    from visform.session.track_floor import track_floor

    for flag, value in (("--explain", getattr(args, "explain", False)), ("--roi", getattr(args, "roi", None))):
        if value:
            raise InputError(f"{flag}: tracks one source; with {len(specs)} sources (one floor) it is not available")
    for spec in specs:
        if spec.startswith("cam:") or "://" in spec:
            raise InputError(f"{spec}: track of several sources reads recorded files (for live cameras: "
                             "visform live SOURCE SOURCE ...)")
    form = read_formation(args.formation) if args.formation else None
    sources = [with_decode_threads(open_source(spec), getattr(args, "decode_threads", None)) for spec in specs]
    rates = {round(src.fps, 3) for src in sources}
    if len(rates) > 1:
        raise InputError(f"{', '.join(specs)}: frame rates {', '.join(f'{src.fps:g}' for src in sources)} differ: "
                         "the files of one recording step together at one rate")
    rig = resolve(source=sources[0], calibration=args.calibration, markers=args.markers,
                  robots=form.robots if form is not None else None,
                  camera_sizes=[tuple(src.size) for src in sources], camera_fps=sources[0].fps)
    out = Path(args.out)
    result = track_floor(sources, rig, out, formation=form, video=args.video, publish=getattr(args, "publish", None),
                         name=Path(specs[0]).name)
    print(f"tracked {result.steps} steps of {len(sources)} cameras, {result.robots} robots, "
          f"{result.detections} robot-steps seen -> {out / 'poses.csv'} (each camera's detections: "
          f"{out / 'detections.csv'})")
    for c in result.cameras:
        line = (f"camera {c['id']} ({c['source']}): {c['frames']} frames, {c['detections']} detections, "
                f"{c['missing']} steps without its frame")
        if c["extra"]:
            line += f", {c['extra']} frames skipped (two in one step)"
        if c["ended_at"] is not None:
            line += f"; ended at t = {c['ended_at']:.3f} s, its robots coasted"
        print(line)
    if result.interrupted:
        sys.stderr.write("visform: interrupted; outputs keep every step tracked\n")
        return 130
    return 0
