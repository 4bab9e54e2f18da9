"""Scoring the tracker against labels: `visform eval DATASET [--json]`.

Rules (the spec's, made exact here):

- a detection is *correct* when it has the right id and lies within 3 px of
  that robot's label;
- recall = correct detections of visible robots / visible robots;
- a *false detection* is a detection that is not within 3 px of its own
  robot's label, whatever the robot's visibility (a fully hidden robot cannot
  be seen, so reporting it lands elsewhere; a partly hidden robot found where
  it is, is not penalised);
- an *id switch* is a detection that lies within 3 px of another robot's
  label and not of its own;
- position and heading errors are taken over the correct detections of
  visible robots; fps is the tracker's alone (frames decoded beforehand);
- the marker model is meta.json's ``marker`` (default bars); labels give the
  marks' back-to-front direction, so a model's heading offset is taken off
  the tracker's heading (the robot's forward direction) before comparing.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from numpy.typing import NDArray

from visform.vision import chroma
from visform.vision.tracker import Tracker, wrap
from visform.vision.tracker_setup import make_tracker

MATCH_PX = 3.0


def _stats(x: NDArray) -> dict:
    if len(x) == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}


def score(detected: NDArray, uv: NDArray, heading: NDArray, label_uv: NDArray,
          label_heading: NDArray, visible: NDArray) -> dict:
    """Metrics of detections (F, n), (F, n, 2), (F, n) against labels of the same shapes."""
    detected = np.asarray(detected, bool)
    visible = np.asarray(visible, bool)
    err = np.hypot(*(uv - label_uv).transpose(2, 0, 1))
    close = detected & (err <= MATCH_PX)
    correct = close & visible
    # distance of each detection to every robot's label in the same frame
    cross = np.hypot(*(uv[:, :, None, :] - label_uv[:, None, :, :]).transpose(3, 0, 1, 2))
    n = uv.shape[1]
    other = np.where(np.eye(n, dtype=bool)[None], np.inf, np.nan_to_num(cross, nan=np.inf)).min(axis=2)
    switches = detected & ~close & (other <= MATCH_PX)
    herr = np.degrees(np.abs(wrap(heading - label_heading)))
    n_visible = int(visible.sum())
    return {
        "frames": int(detected.shape[0]),
        "robots": int(n),
        "visible": n_visible,
        "recall": float(correct.sum() / n_visible) if n_visible else None,
        "false_detections": int((detected & ~close).sum()),
        "id_switches": int(switches.sum()),
        "pos_err_px": _stats(err[correct]),
        "heading_err_deg": _stats(herr[correct]),
    }


def label_arrays(labels, frames: int, ids) -> tuple[NDArray, NDArray, NDArray]:
    """A dataset's label rows as arrays in robot order: uv (F, n, 2), heading
    (F, n), visible (F, n) (NaN and not visible where a row is missing)."""
    col = {rid: i for i, rid in enumerate(ids)}
    uv = np.full((frames, len(ids), 2), np.nan)
    heading = np.full((frames, len(ids)), np.nan)
    visible = np.zeros((frames, len(ids)), bool)
    f = np.asarray(labels.frame)
    r = np.array([col[int(x)] for x in labels.robot], dtype=np.intp)
    uv[f, r, 0], uv[f, r, 1] = labels.u, labels.v
    heading[f, r] = labels.heading
    visible[f, r] = labels.visible
    return uv, heading, visible


def track_all(tracker: Tracker, frames) -> tuple[NDArray, NDArray, NDArray, float]:
    """Run `tracker` over an iterable of BGR frames: detected (F, n), uv (F, n, 2),
    heading (F, n), and the tracker's own frames per second (the CPU time of
    its ``update`` calls only, so neither decoding nor other work on the
    machine counts)."""
    det, uv, hd = [], [], []
    busy = 0.0
    for frame in frames:
        t0 = time.process_time()
        d = tracker.update(frame)
        busy += time.process_time() - t0
        det.append(d.detected)
        uv.append(d.uv)
        hd.append(d.heading)
    fps = len(det) / busy if busy > 0 else float("nan")
    return np.array(det), np.array(uv), np.array(hd), fps


def evaluate(folder) -> dict:
    """Track a labelled-frames dataset and score it against its labels."""
    from visform.io.sources import open_dataset

    from visform.session.resolver import resolve

    ds, source, _ = open_dataset(folder)
    rig = resolve(source=source)          # the dataset's robots, marker model and homography (meta.json)
    label_uv, label_heading, visible = label_arrays(ds.labels, ds.n_frames, rig.ids)
    tracker = make_tracker(rig.colours, rig.camera.size, rig.marker, rig.camera.homography)
    detected, uv, heading, fps = track_all(tracker, (frame for _, _, frame in source))
    if tracker.image_offset:        # labels give the marks' back-to-front direction
        heading = wrap(heading - tracker.image_offset)
    out = score(detected, uv, heading, label_uv, label_heading, visible)
    out["fps"] = fps
    out["chroma_shift_px"] = [float(x) for x in tracker.chroma_shift]     # what was taken off the centroids
    out["chroma_estimate_px"] = [float(x) for x in tracker.chroma.estimate]   # what was measured
    out["chroma_note"] = chroma.note(tracker.chroma)
    return out


def eval_command(args: argparse.Namespace) -> int:
    m = evaluate(args.dataset)
    if args.json:
        print(json.dumps(m))
        return 0
    p, h = m["pos_err_px"], m["heading_err_deg"]
    fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"frames {m['frames']}  robots {m['robots']}  visible {m['visible']}")
    print(f"recall {fmt(m['recall'])}  false detections {m['false_detections']}  id switches {m['id_switches']}")
    print(f"position error px   median {fmt(p['median'])}  p95 {fmt(p['p95'])}  max {fmt(p['max'])}")
    print(f"heading error deg   median {fmt(h['median'])}  p95 {fmt(h['p95'])}  max {fmt(h['max'])}")
    print(f"tracker {m['fps']:.0f} frames/s")
    print(m["chroma_note"])
    return 0
