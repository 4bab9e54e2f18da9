"""Calibrate and check from the workbench, with the commands' own code, on the
files the store wrote; results are JSON-able, with what the page draws over
the frame in raw frame pixels.

:func:`calibrate` writes into the one calibration file ``OUT/calibration.toml``:

- ``colours``: `visform calibrate colours FRAMES --clicks OUT/clicks.csv`'s
  steps (read_clicks, calibrate_colours, colours_table; [colours], and
  [markers] when a marker model is known), with per class its pixels sampled,
  misclassified rates (learned and nominal classes) and a mask overlay PNG of
  a frame;
- ``homography``: `visform calibrate camera --points OUT/points.csv` (with
  ``--distortion OUT/calibration.toml`` when the file has a lens), run as the
  command, and per point its residual in px and mm;
- ``lens``: `visform calibrate camera --lines OUT/lines.csv --image-size W H`
  (with ``--points OUT/points.csv`` when the floor points determine a
  homography: the command's [camera] is replaced, so a homography of the old
  lens would not fit), and per line its points before and after undistortion
  with the straightness of each;
- ``roi``: the region of interest as ``[roi] polygon``.

:func:`check` tracks frames through the rig the resolver makes of the
calibration, markers and region (as `visform track` does), giving the
detections, the reason for each robot not found (visform.vision.explain) and,
against the store's labels, `visform eval`'s scores (evaluate.score); note
that the check uses the calibrated colours while `visform eval` of the labels
dataset (:func:`evaluate_labels`) uses the dataset's nominal ones.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import shutil
import threading
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from visform.apps.workbench.store import CALIBRATION, Store
from visform.common.errors import InputError

WHAT = ("colours", "homography", "lens", "roi")
MAX_CHECK_FRAMES = 300      # frames one check tracks at most
OVERLAY_ALPHA = 170         # a class mask's opacity in its overlay PNG
LINE_SAMPLES = 64           # points along each fitted straight line drawn back on the raw frame
_PRINTING = threading.Lock()     # the commands print: one captured at a time


def start_calibration(out: str | Path, given: str | Path | None) -> str | None:
    """Make ``OUT/calibration.toml`` the workbench's calibration: a copy of
    `given` (validated) when OUT has none yet; a note saying which is used,
    None when there is neither."""
    from visform.calibrate.file import read_calibration

    target = Path(out) / CALIBRATION
    if given is None:
        return f"calibration: {target}" if target.is_file() else None
    read_calibration(given)
    if target.is_file():
        if Path(given).resolve() == target.resolve():
            return f"calibration: {target}"
        return f"calibration: {target} (kept: it is this folder's own; {given} was not copied over it)"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(given, target)
    return f"calibration: {target} (a copy of {given})"


# -- calibrate ---------------------------------------------------------------------------------

def calibrate(store: Store, frames, what: str, markers: str | Path | None = None, *,
              at: int | None = None) -> dict:
    """Run the calibration `what` (one of WHAT) on the store's files and
    write its table(s) into ``OUT/calibration.toml``; `markers` a markers file
    (default the frames' own); `at` the frame of the colour masks (default
    the first clicked). InputError (nothing written) when the command would
    refuse the input."""
    if what not in WHAT:
        raise InputError(f"calibrate: {what!r}: expected one of {', '.join(WHAT)}")
    run = {"colours": _colours, "homography": _homography, "lens": _lens, "roi": _roi}[what]
    result = run(store, frames, markers=markers, at=at)
    if what in ("homography", "lens"):
        store.refresh_labels_meta()           # the labels dataset's homography and lens follow the file's
    from visform.common.tables import load_toml

    result.update(what=what, file=CALIBRATION, tables=sorted(load_toml(store.calibration)))
    return result


def _colours(store: Store, frames, markers=None, at=None) -> dict:
    from visform.calibrate.colours import (calibrate_colours, colours_table, few_pixels, read_clicks, report)
    from visform.calibrate.file import write_table

    robots, model = frames.robots, frames.marker
    markers = markers or frames.markers_path
    if markers is not None:
        from visform.io.markers import read_markers

        m = read_markers(markers)
        robots, model = m.robots, m.model or model
    if robots is None:
        raise InputError(f"{frames.name}: calibrate colours: a markers file is needed (these frames carry no "
                         "marker colours)")
    if not store.items["robots"]:
        raise InputError("calibrate colours: no robot clicked yet (Robots mode: click each robot's centre)")
    sightings = read_clicks(store.path("robots"), [r.id for r in robots], frames.size)
    images = {s.frame: np.array(frames.frame(s.frame)) for s in sightings}
    fit = calibrate_colours(images, sightings, robots, model, _floor_homography(store, frames))
    write_table(store.calibration, "colours", colours_table(fit, frames.command_source))
    if model is not None:               # `visform track --calibration` then knows the model too
        write_table(store.calibration, "markers", model.to_table())
    at = sightings[0].frame if at is None else at
    masks = class_overlays(frames.frame(at), fit.classes)
    classes = []
    for k, c in enumerate(fit.nominal.rgb, start=1):
        classes.append({"class": k, "nominal": list(c), "learned": list(fit.classes.rgb[k - 1]),
                        "pixels": int(fit.pixels[k]), "misclassified": float(fit.misclassified[k]),
                        "misclassified_nominal": float(fit.misclassified_nominal[k]),
                        "pixels_per_mark": None if fit.mark_pixels is None else float(fit.mark_pixels[k - 1]),
                        "robots": [f"{r.id} {m}" for r in robots for m in ("front", "back")
                                   if tuple(getattr(r, m)) == tuple(c)],
                        "overlay_png": masks[k - 1]})
    i, j, x = fit.worst()
    return {"report": report(fit), "warnings": few_pixels(fit), "frame": at, "classes": classes,
            "floor": {"pixels": int(fit.pixels[0]), "misclassified": float(fit.misclassified[0]),
                      "misclassified_nominal": float(fit.misclassified_nominal[0])},
            "worst": {"true": i, "given": j, "fraction": x},
            "radius": fit.classes.radius, "min_value": fit.classes.min_value,
            "found": None if fit.found is None else dict(zip(("nominal", "learned", "of"), fit.found)),
            "sightings": len(sightings), "frames": fit.frames}


def _floor_homography(store: Store, frames):
    """The homography that sizes a marker model in m, as `calibrate colours`
    takes it: the source's own (a dataset's), else the calibration file's [camera]."""
    if frames.homography is not None or not store.calibration.is_file():
        return frames.homography
    from visform.calibrate.file import read_calibration

    camera = read_calibration(store.calibration).camera
    return None if camera is None else camera.homography


def class_overlays(frame: np.ndarray, classes) -> list[str]:
    """Per colour class (in class order) a PNG of the frame's size, base64:
    the class's learned colour where the frame's pixels are given that class
    (the tracker's lookup table), transparent elsewhere."""
    from visform.vision.colours import classify

    labels = classify(frame, classes.lut())
    out = []
    for k, rgb in enumerate(classes.rgb, start=1):
        img = np.zeros(labels.shape + (4,), np.uint8)
        on = labels == k
        img[on] = (rgb[2], rgb[1], rgb[0], OVERLAY_ALPHA)
        ok, data = cv2.imencode(".png", img)
        out.append(base64.b64encode(data.tobytes()).decode("ascii"))
    return out


def _command(args: argparse.Namespace) -> str:
    """`visform calibrate camera` with `args`; what it printed."""
    from visform.calibrate.camera import calibrate_camera_command

    text = io.StringIO()
    with _PRINTING, contextlib.redirect_stdout(text):
        calibrate_camera_command(args)
    return text.getvalue()


def _camera_args(store: Store, frames, *, points: bool, lines: bool, distortion: bool) -> argparse.Namespace:
    return argparse.Namespace(
        points=str(store.path("floor")) if points else None, lines=str(store.path("lines")) if lines else None,
        image_size=list(frames.size) if lines else None, focal_px=None,
        distortion=str(store.calibration) if distortion else None,
        board=None, board_spec=None, floor=None, lens_model="standard", out=str(store.calibration))


def _current_lens(store: Store):
    if not store.calibration.is_file():
        return None
    from visform.calibrate.file import read_calibration

    camera = read_calibration(store.calibration).camera
    return None if camera is None else camera.lens


def _homography(store: Store, frames, markers=None, at=None) -> dict:
    if not store.items["floor"]:
        raise InputError("calibrate homography: no floor point yet (Floor mode: click a point, type its x, y)")
    lens = _current_lens(store)
    printed = _command(_camera_args(store, frames, points=True, lines=False, distortion=lens is not None))
    return {"report": printed, **_point_residuals(store, lens)}


def _point_residuals(store: Store, lens) -> dict:
    """Per floor point: where the fitted homography puts it (raw px), its
    residual in px (ideal plane) and mm, inlier or not, as the command fits it."""
    from visform.calibrate.camera import fit_homography, read_points_csv
    from visform.camera.homography import project

    world, image = read_points_csv(store.path("floor"))
    ideal = image if lens is None else lens.undistort(image)
    fit = fit_homography(world, ideal, where=str(store.path("floor")))
    projected = project(fit.H, world)
    raw = projected if lens is None else lens.distort(projected)
    points = [{"index": k, "x": float(w[0]), "y": float(w[1]), "u": float(p[0]), "v": float(p[1]),
               "projected": [float(q[0]), float(q[1])], "residual_px": [float(a) for a in rp],
               "error_px": float(np.hypot(*rp)), "residual_mm": [float(a) for a in rm],
               "error_mm": float(np.hypot(*rm)), "inlier": bool(ok)}
              for k, (w, p, q, rp, rm, ok) in enumerate(zip(world, image, raw, fit.residual_px, fit.residual_mm,
                                                             fit.inliers))]
    return {"homography": fit.H.tolist(), "rms_px": fit.rms_px, "rms_mm": fit.rms_mm,
            "inliers": int(fit.inliers.sum()), "lens": lens is not None, "points": points}


def _lens(store: Store, frames, markers=None, at=None) -> dict:
    from visform.calibrate.plumbline import fit_plumbline, read_lines_csv

    if not store.items["lines"]:
        raise InputError("calibrate lens: no line yet (Lines mode: click points along lines straight on the floor)")
    path = store.path("lines")
    lines = read_lines_csv(path)
    fit = fit_plumbline(lines, frames.size, None, str(path))
    note, printed, homography = None, None, None
    if store.items["floor"] and not store.state()["problems"]["floor"]:
        try:
            printed = _command(_camera_args(store, frames, points=True, lines=True, distortion=False))
            homography = _point_residuals(store, fit.lens)
        except InputError as exc:
            note = f"homography not fitted, lens only: {exc}"
    if printed is None:
        from visform.calibrate.camera import has_part, old_camera, same_lens

        old = old_camera(store.calibration, None)
        if has_part(old, "homography") and not same_lens(old, fit.lens):
            raise InputError("calibrate lens: the calibration's homography was fitted through "
                             + ("another lens" if has_part(old, "lens") else "no lens")
                             + " and would be wrong through this one: click the floor points (Floor mode) to "
                             "fit it again with the lens" + (f" ({note})" if note else ""))
        printed = _command(_camera_args(store, frames, points=False, lines=True, distortion=False))
    lens = fit.lens
    out = []
    for i, rb, mb, ra, ma in zip(fit.line_ids, fit.rms_before, fit.max_before, fit.rms_after, fit.max_after):
        raw = lines[i]
        ideal = lens.undistort(raw)
        out.append({"line": int(i), "raw": raw.tolist(), "undistorted": ideal.tolist(),
                    "straight_raw": _straight_line(ideal, lens).tolist(),
                    "rms_before_px": rb, "max_before_px": mb, "rms_after_px": ra, "max_after_px": ma})
    k1, k2 = lens.coefficients[:2]
    return {"report": printed, "note": note, "k1": float(k1), "k2": float(k2), "focal_px": float(lens.K[0, 0]),
            "lines": out, "homography": homography}


def _straight_line(ideal: np.ndarray, lens) -> np.ndarray:
    """The straight line through a line's undistorted points (total least
    squares), over their extent and a tenth beyond, mapped back into the raw
    frame through the lens: where the clicks should lie."""
    c = ideal.mean(axis=0)
    d = np.linalg.svd(ideal - c, full_matrices=False)[2][0]
    t = (ideal - c) @ d
    span = t.max() - t.min()
    s = np.linspace(t.min() - 0.1 * span, t.max() + 0.1 * span, LINE_SAMPLES)
    return lens.distort(c + s[:, None] * d)


def _roi(store: Store, frames, markers=None, at=None) -> dict:
    from visform.calibrate.file import write_table
    from visform.session.resolver import read_roi_file

    if not store.items["roi"]:
        raise InputError("calibrate roi: no region drawn yet (Region mode: click its corners in order)")
    polygon = read_roi_file(store.path("roi"), frames.size)
    write_table(store.calibration, "roi", {"polygon": polygon.tolist()})
    return {"polygon": polygon.tolist()}


# -- check -------------------------------------------------------------------------------------

def check(frames, rig_args: dict | None, indices: Sequence[int], store: Store | None = None) -> dict:
    """Track `indices` (runs of consecutive frames with one tracker each, as a
    video is tracked; a fresh tracker after a gap) through the rig resolved
    from `rig_args` {"calibration", "markers", "roi"} (paths or None; without
    a "roi" key, the store's region when it is one) and the frames; with a
    `store` holding labels for checked frames, `visform eval`'s scores on them."""
    from visform.estimation.spec import EstimationSpec
    from visform.session.resolver import resolve
    from visform.sim.perception import Perception
    from visform.vision.explain import explain

    rig_args = dict(rig_args or {})
    unknown = sorted(set(rig_args) - {"calibration", "markers", "roi"})
    if unknown:
        raise InputError(f"check: unknown rig argument {unknown[0]!r}")
    idx = _indices(frames, indices)
    roi = rig_args.get("roi")
    if "roi" not in rig_args and store is not None and store.items["roi"] and not store.state()["problems"]["roi"]:
        roi = store.path("roi")
    rig = resolve(source=frames, calibration=rig_args.get("calibration"),
                  markers=rig_args.get("markers") or frames.markers_path, roi=roi)
    ids, cam = rig.ids, rig.camera
    n = len(ids)
    detected = np.zeros((len(idx), n), bool)
    uv = np.full((len(idx), n, 2), np.nan)
    marks_heading = np.full((len(idx), n), np.nan)
    results = []
    perception = None
    for k, i in enumerate(idx):
        if k == 0 or i != idx[k - 1] + 1:
            perception = Perception.of_rig(rig, 1.0 / frames.fps, EstimationSpec(), world=True)
        frame = frames.frame(i)
        est = perception.update(frame)
        det, tracker = est.detections, perception.tracker
        lost = np.flatnonzero(~det.detected)
        why = dict(zip(lost.tolist(), explain(tracker, frame, lost)))
        detected[k], uv[k] = det.detected, det.uv
        marks_heading[k] = det.heading - tracker.image_offset
        robots = []
        for r in range(n):
            item: dict[str, Any] = {"id": ids[r], "detected": bool(det.detected[r])}
            if det.detected[r]:
                item.update(u=float(det.uv[r, 0]), v=float(det.uv[r, 1]), heading=float(det.heading[r]),
                            marks_heading=float(_wrap(det.heading[r] - tracker.image_offset)))
                if est.world is not None:
                    item.update(x=float(est.world[r, 0]), y=float(est.world[r, 1]), theta=float(est.world[r, 2]))
            else:
                w = why[r]
                item["lost"] = {"stage": w.stage, "mark": w.mark, "text": w.text, "code": w.code}
            robots.append(item)
        results.append({"frame": i, "robots": robots})
    out = {"frames": results, "ids": ids, "world": cam.homography is not None, "lens": cam.lens is not None,
           "colours": "calibrated" if rig.colour_classes is not None else "nominal",
           "roi": None if cam.roi is None else cam.roi.tolist(), "calibration": rig.calibration,
           "found": int(detected.sum()), "of": int(detected.size)}
    out["labels"] = None if store is None else _score_labels(store, idx, ids, detected, uv, marks_heading)
    return out


def _indices(frames, indices) -> list[int]:
    if not isinstance(indices, (list, tuple)) or not indices:
        raise InputError("check: frames: expected a non-empty list of frame indices")
    if len(indices) > MAX_CHECK_FRAMES:
        raise InputError(f"check: {len(indices)} frames: at most {MAX_CHECK_FRAMES} at once")
    n = frames.count
    out = []
    for i in indices:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise InputError(f"check: frame {i!r}: expected an integer")
        if n is None or not 0 <= i < n:
            raise InputError(f"check: frame {i}: " + ("no frame captured yet" if n is None else
                                                      f"the source has {n} frames (0-{n - 1})"))
        out.append(int(i))
    if len(set(out)) != len(out):
        raise InputError("check: frames: an index appears twice")
    return sorted(out)


def _wrap(a: float) -> float:
    from visform.common.angles import wrap_angle

    return float(wrap_angle(a))


def _score_labels(store: Store, idx: list[int], ids: list[int], detected, uv, heading) -> dict | None:
    """`visform eval`'s scores (evaluate.score) of the checked frames that
    have labels, and per label its error."""
    from visform.apps.evaluate import score

    labels = [it for it in store.state()["labels"] if it["frame"] in idx]
    if not labels:
        return None
    frames = sorted({it["frame"] for it in labels})
    rows = [idx.index(f) for f in frames]
    col = {rid: r for r, rid in enumerate(ids)}
    luv = np.full((len(frames), len(ids), 2), np.nan)
    lh = np.full((len(frames), len(ids)), np.nan)
    vis = np.zeros((len(frames), len(ids)), bool)
    for it in labels:
        if it["robot"] not in col:
            continue
        f, r = frames.index(it["frame"]), col[it["robot"]]
        if it["u"] is not None:
            luv[f, r] = (it["u"], it["v"])
        if it["heading"] is not None:
            lh[f, r] = it["heading"]
        vis[f, r] = bool(it["visible"])
    out = score(detected[rows], uv[rows], heading[rows], luv, lh, vis)
    err = np.hypot(*(uv[rows] - luv).transpose(2, 0, 1))
    herr = np.degrees(np.abs(np.vectorize(_wrap)(heading[rows] - lh)))
    per = []
    for it in labels:
        if it["robot"] not in col:
            continue
        f, r = frames.index(it["frame"]), col[it["robot"]]
        e = float(err[f, r]) if detected[rows][f, r] and np.isfinite(err[f, r]) else None
        per.append({"frame": it["frame"], "robot": it["robot"], "visible": it["visible"],
                    "detected": bool(detected[rows][f, r]), "error_px": e,
                    "heading_err_deg": float(herr[f, r]) if e is not None and np.isfinite(herr[f, r]) else None})
    out["labelled_frames"] = frames
    out["per_label"] = per
    return out


def evaluate_labels(store: Store) -> dict:
    """`visform eval OUT/labels --json`'s numbers (its nominal colours)."""
    from visform.apps.evaluate import evaluate

    if not (store.labels_dir / "meta.json").is_file():
        raise InputError("eval: no labels yet (Labels mode: click each robot's back and front marks)")
    return evaluate(store.labels_dir)
