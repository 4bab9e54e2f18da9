"""The workbench's back end on a rendered wide-lens rig with touching-dots
(vss-dots) markers, as the page would drive it but without a browser: floor
points, floor lines and rough robot clicks put in the store give one
calibration file (lens, homography, colours), with which `visform track
--calibration` finds every visible robot at its true floor position, and
labels put in the store score with `visform eval` near the rendered truth."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.workbench import actions
from visform.apps.workbench.frames import FrameStore
from visform.apps.workbench.store import Store
from visform.camera.homography import project
from visform.io.dataset import read_dataset
from visform.sim import scenario

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "datasets" / "specs" / "vss-dots.toml"
FRAMES = 20
LENS = 'distortion = [-0.3, 0.1, 0.0, 0.0, 0.0]\nlens_model = "standard"\n'


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """vss-dots' field and robots (no opponents, no hand) through a k1 = -0.3
    lens: rendered frames (an image folder, as a lab's recording gives them),
    a markers file with the dots model, and the renderer's truth."""
    root = tmp_path_factory.mktemp("rig")
    text = SPEC.read_text().replace("height = 1.6\n", "height = 1.6\n" + LENS).replace("opponents = 3", "opponents = 0")
    text = text.split("[[effects.occluders]]")[0] + "[controller]" + text.split("[controller]")[1]
    spec = root / "wide-dots.toml"
    spec.write_text(text)
    assert main(["dataset", "make", str(spec), "--frames", str(FRAMES), "--out", str(root / "truth")]) == 0
    meta = json.loads((root / "truth" / "meta.json").read_text())
    markers = root / "markers.json"
    markers.write_text(json.dumps({"marker": meta["marker"], "robots": meta["robots"]}))
    return scenario.load(str(spec)), root / "truth", markers, read_dataset(root / "truth")


@pytest.mark.slow
def test_clicks_give_a_calibration_that_tracks_within_2_mm(rig, tmp_path):
    s, truth, markers, ds = rig
    frames = FrameStore.open(str(truth / "frames"), tmp_path / "out", markers=markers)
    store = Store.of(frames, tmp_path / "out")
    H, lens = s.camera.homography(), s.camera.lens()
    rng = np.random.default_rng(29)
    raw = lambda xy: lens.distort(project(H, np.asarray(xy, float)))  # noqa: E731
    # floor points on a grid over the field (the page: click, type x, y); 0.3 px clicks
    world = np.array([[x, y] for x in np.linspace(-0.7, 0.7, 5) for y in np.linspace(-0.6, 0.6, 4)])
    for (x, y), (u, v) in zip(world, raw(world) + rng.normal(0.0, 0.3, world.shape)):
        store.apply("floor", {"op": "add", "item": {"frame": 0, "x": float(x), "y": float(y), "u": float(u),
                                                    "v": float(v)}})
    # the field's border and its halfway line, 9 clicks along each
    for k, (a, b) in enumerate([((-0.72, -0.62), (0.72, -0.62)), ((-0.72, 0.62), (0.72, 0.62)),
                                ((-0.72, -0.62), (-0.72, 0.62)), ((0.72, -0.62), (0.72, 0.62)),
                                ((0.0, -0.62), (0.0, 0.62))]):
        t = np.linspace(0.0, 1.0, 9)[:, None]
        for u, v in raw(np.array(a) + t * (np.subtract(b, a))) + rng.normal(0.0, 0.3, (9, 2)):
            store.apply("lines", {"op": "add", "item": {"frame": 0, "line": k, "u": float(u), "v": float(v)}})
    # rough robot clicks (labels + 1.5 px) on three frames
    for f in (0, 8, 16):
        rows = ds.labels.rows(f)
        for r, u, v, seen in zip(ds.labels.robot[rows], ds.labels.u[rows], ds.labels.v[rows], ds.labels.visible[rows]):
            if seen:
                du, dv = rng.normal(0.0, 1.5, 2)
                store.apply("robots", {"op": "add", "item": {"frame": f, "robot": int(r), "u": float(u + du),
                                                              "v": float(v + dv)}})
    lens_fit = actions.calibrate(store, frames, "lens")
    # 0.3 px clicks on 20 points: RMS 1.13 mm on the floor (1 px = 2 mm at 500 px/m)
    assert lens_fit["note"] is None and lens_fit["homography"]["rms_mm"] < 1.5
    colours = actions.calibrate(store, frames, "colours")
    assert colours["found"]["learned"] == colours["found"]["of"]
    assert colours["tables"] == ["camera", "colours", "markers"]
    # `visform track --calibration` with that one file
    out = tmp_path / "track"
    assert main(["track", str(truth / "frames"), "--markers", str(markers), "--calibration", str(store.calibration),
                 "--out", str(out)]) == 0
    ids = [r.id for r in ds.robots]
    visible = errors = found = 0
    for row in csv.DictReader((out / "poses.csv").open()):
        k = ds.labels.rows(int(row["frame"])).start + ids.index(int(row["robot"]))
        if not ds.labels.visible[k]:
            continue
        visible += 1
        if row["detected"] == "1":
            found += 1
            errors = max(errors, math.hypot(float(row["x"]) - ds.labels.x[k], float(row["y"]) - ds.labels.y[k]))
    # the bounds: recall >= 99.5 %, world positions within 2 mm of the truth
    # (measured: 60 of 60 visible robots found, largest error 1.18 mm)
    assert found / visible >= 0.995 and errors < 0.002, (found, visible, errors)
    # the page's check gives the same through the same calibration
    checked = actions.check(frames, {"calibration": str(store.calibration), "markers": str(markers)},
                            list(range(FRAMES)), store)
    assert checked["colours"] == "calibrated" and checked["lens"] and checked["found"] == found


@pytest.mark.slow
def test_labels_made_on_ten_frames_score_within_half_a_pixel(rig, tmp_path):
    s, truth, markers, ds = rig
    frames = FrameStore.open(str(truth / "frames"), tmp_path / "out", markers=markers)
    store = Store.of(frames, tmp_path / "out")
    rng = np.random.default_rng(3)
    for f in range(5, 15):              # the marks' centres clicked to 0.2 px
        rows = ds.labels.rows(f)
        for r, u, v, h, seen in zip(ds.labels.robot[rows], ds.labels.u[rows], ds.labels.v[rows],
                                    ds.labels.heading[rows], ds.labels.visible[rows]):
            d = 8.0 * np.array([math.cos(h), math.sin(h)])           # dots 16 px apart
            back, front = np.array([u, v]) - d + rng.normal(0, 0.2, 2), np.array([u, v]) + d + rng.normal(0, 0.2, 2)
            store.apply("labels", {"op": "add", "item": {"frame": f, "robot": int(r), "visible": int(seen),
                                                          "back": back.tolist(), "front": front.tolist()}})
    written = read_dataset(store.labels_dir)             # the labels as written: near the truth
    for k, f in enumerate(range(5, 15)):
        mine, theirs = written.labels.rows(k), ds.labels.rows(f)
        seen = ds.labels.visible[theirs]
        err = np.hypot(written.labels.u[mine] - ds.labels.u[theirs], written.labels.v[mine] - ds.labels.v[theirs])
        assert err[seen].max() < 0.5                       # 0.2 px clicks: the midpoint within 0.14 px (rms)
    m = actions.evaluate_labels(store)                   # `visform eval` of them
    assert m["frames"] == 10 and m["recall"] >= 0.995 and m["false_detections"] == 0
    assert m["pos_err_px"]["median"] < 0.5               # (measured 0.19 px, p95 0.41 px)
