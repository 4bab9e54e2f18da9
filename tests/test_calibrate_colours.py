"""Colour calibration: on the `noisy` dataset the learned classes track at
least as well as the nominal colours, and beat them under a strong lighting change;
`visform calibrate colours` writes [colours] (keeping other tables) that `visform
track --calibration` uses; every degenerate input exits 2 naming it."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.evaluate import label_arrays, score, track_all
from visform.calibrate import colours as cc
from visform.calibrate.file import read_calibration, write_table
from visform.common.errors import InputError
from visform.common.tables import Table
from visform.io.sources import open_dataset
from visform.vision.colours import ColourClasses, classify
from visform.vision.tracker import Tracker

NOISY = Path(__file__).resolve().parents[1] / "datasets" / "noisy"
CALIBRATE_ON = 5          # frames 0-4 calibrate, frames 5-29 evaluate


@pytest.fixture(scope="module")
def noisy():
    ds, source, robots = open_dataset(NOISY)
    frames = [f for _, _, f in source]
    labels = label_arrays(ds.labels, ds.n_frames, [r.id for r in robots])
    sightings = cc.sightings_from_labels(ds.labels, "noisy")
    return ds, source.size, robots, frames, labels, sightings


def _lit(frames, rgb_gain):
    """Frames under another light: per-channel gains (R, G, B), saturating as a sensor does."""
    gain = np.array(rgb_gain[::-1], np.float32)
    return [np.clip(np.rint(f * gain), 0, 255).astype(np.uint8) for f in frames]


def _score(robots, size, frames, labels, classes=None):
    detected, uv, heading, _ = track_all(Tracker(robots, size, colour_classes=classes), frames)
    return score(detected, uv, heading, *labels)


def test_noisy_calibrated_tracks_at_least_as_well_as_nominal(noisy):
    # Issue 7: calibration on `noisy` (all its labelled frames, as the CLI does)
    # brings the tracker at least to its accuracy with the nominal colours. The
    # reference is the nominal run on the same frames (measured: recall 1.0, no
    # false detections, median 0.098 px, p95 0.32 px; calibrated 0.078 / 0.20 px).
    _, size, robots, frames, labels, sightings = noisy
    fit = cc.calibrate_colours(dict(enumerate(frames)), sightings, robots)
    nominal = _score(robots, size, frames, labels)
    calibrated = _score(robots, size, frames, labels, fit.classes)
    assert calibrated["recall"] >= nominal["recall"]
    assert calibrated["false_detections"] <= nominal["false_detections"]
    assert calibrated["id_switches"] <= nominal["id_switches"]
    for key in ("median", "p95"):     # 0.01 px: far below the 0.02 px the two runs differ by
        assert calibrated["pos_err_px"][key] <= nominal["pos_err_px"][key] + 0.01
        assert calibrated["heading_err_deg"][key] <= nominal["heading_err_deg"][key] + 0.05
    # separation (measured: at most 1.6 % of a class's core pixels misclassified, none of the floor)
    assert fit.misclassified.max() < 0.03 and fit.misclassified[0] < 1e-3
    assert fit.bars == len(sightings) == 120


LIGHTS = [
    # (R, G, B) gains; whether the nominal colours lose recall there (measured on frames 5-29:
    # warm 0.50, cool 0.25 with 24 false detections, +40 % 0.94, -40 % 1.00)
    ((1.25, 1.0, 0.7), True),
    ((0.7, 1.0, 1.3), True),
    ((1.4, 1.4, 1.4), True),
    ((0.6, 0.6, 0.6), False),
]


@pytest.mark.parametrize("gain,nominal_loses", LIGHTS, ids=["warm", "cool", "bright+40%", "dim-40%"])
def test_calibrated_classes_beat_nominal_under_a_lighting_change(noisy, gain, nominal_loses):
    # Issue 7: under a strong change of light, classes calibrated on a few frames
    # of it (0-4) beat the nominal ones on the others (5-29).
    _, size, robots, frames, labels, sightings = noisy
    lit = _lit(frames, gain)
    few = [s for s in sightings if s.frame < CALIBRATE_ON]
    fit = cc.calibrate_colours({k: lit[k] for k in range(CALIBRATE_ON)}, few, robots)
    test = [a[CALIBRATE_ON:] for a in labels]
    nominal = _score(robots, size, lit[CALIBRATE_ON:], test)
    calibrated = _score(robots, size, lit[CALIBRATE_ON:], test, fit.classes)
    if nominal_loses:
        assert nominal["recall"] < 0.97               # the lighting change is strong
    assert calibrated["recall"] >= max(nominal["recall"], 0.99)
    assert calibrated["false_detections"] == 0 and calibrated["id_switches"] == 0
    # accuracy as in normal light (measured median 0.07-0.09 px, p95 0.19-0.24 px)
    assert calibrated["pos_err_px"]["median"] < 0.15 and calibrated["pos_err_px"]["p95"] < 0.4
    assert fit.misclassified.max() < 0.05


def test_background_colour_competes_as_no_class():
    # A reddish floor under warm light lies within a wide radius of red: its
    # chromaticity is 0.19 from red's and 0.30 from grey (by hand: (210, 80, 75) / 365),
    # so nearest-centre puts it in the red class unless the floor colour is a
    # "no class" competitor.
    red, floor = (220, 40, 40), (210, 80, 75)
    pixel = np.array([[floor[::-1]]], np.uint8)
    plain = ColourClasses((red,), radius=0.3)
    aware = ColourClasses((red,), radius=0.3, background=(floor,))
    assert classify(pixel, plain.lut())[0, 0] == 1
    assert classify(pixel, aware.lut())[0, 0] == 0
    assert classify(np.array([[red[::-1]]], np.uint8), aware.lut())[0, 0] == 1


def test_table_round_trip():
    classes = ColourClasses(((250, 60, 50), (240, 230, 70)), 0.21, 45, ((220, 40, 40), (235, 215, 40)),
                            ((160, 150, 120),))
    table = classes.to_table()
    table["fit"] = {"frames": 3}                      # informational sub-table is accepted
    assert ColourClasses.from_table(Table(table, "cal.toml: colours")) == classes
    with pytest.raises(InputError, match=r"cal.toml: colours.background\[0\]"):
        ColourClasses.from_table(Table({"classes": [[1, 2, 3]], "background": [[1, 2]]}, "cal.toml: colours"))


# -- the command -----------------------------------------------------------------------------

def _folder(tmp_path, frames, n):
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(n):
        cv2.imwrite(str(d / f"f{k:03d}.png"), frames[k])
    return d


def _markers(tmp_path, robots):
    p = tmp_path / "markers.json"
    p.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                        for r in robots]}))
    return p


def _clicks(tmp_path, rows, name="clicks.csv"):
    p = tmp_path / name
    p.write_text("frame,robot,u,v\n" + "".join(f"{f},{r},{u:.1f},{v:.1f}\n" for f, r, u, v in rows))
    return p


def _rough_clicks(ds, frames, seed=4, sigma=2.0):
    """The labels of `frames`, visible robots, moved by N(0, sigma) px: a hand's clicks."""
    rng = np.random.default_rng(seed)
    L = ds.labels
    keep = L.visible & np.isin(L.frame, frames)
    uv = np.column_stack([L.u[keep], L.v[keep]]) + rng.normal(0.0, sigma, (int(keep.sum()), 2))
    return [(int(f), int(r), u, v) for f, r, (u, v) in zip(L.frame[keep], L.robot[keep], uv)]


def _recall(poses_csv, ds, n_frames):
    """Correct detections (within 3 px, the eval rule) of visible robots / visible robots."""
    rows = {(int(r["frame"]), int(r["robot"])): r for r in csv.DictReader(poses_csv.open())}
    L = ds.labels
    hit = total = 0
    for f, rid, u, v, vis in zip(L.frame, L.robot, L.u, L.v, L.visible):
        if f >= n_frames or not vis:
            continue
        total += 1
        r = rows[(int(f), int(rid))]
        hit += r["detected"] == "1" and np.hypot(float(r["u"]) - u, float(r["v"]) - v) <= 3.0
    return hit / total


def test_cli_clicks_on_a_folder_then_track(noisy, tmp_path, capsys):
    # Warm light; three frames clicked roughly (2 px); the file's other tables stay;
    # `visform track --calibration` then finds every visible robot in all 10 frames,
    # where the nominal colours find about half (see LIGHTS).
    ds, _, robots, frames, _, _ = noisy
    lit = _lit(frames, (1.25, 1.0, 0.7))
    folder = _folder(tmp_path, lit, 10)
    markers = _markers(tmp_path, robots)
    clicks = _clicks(tmp_path, _rough_clicks(ds, [0, 4, 8]))
    rig = tmp_path / "rig.toml"
    write_table(rig, "camera", {"homography": ds.homography.tolist(), "reprojection_rms_px": 0.1})
    assert main(["calibrate", "colours", str(folder), "--clicks", str(clicks), "--markers", str(markers),
                 "--out", str(rig)]) == 0
    out = capsys.readouterr().out
    assert "worst-confused pair" in out and "misclassified" in out and "wrote [colours]" in out
    cal = read_calibration(rig)
    assert cal.camera is not None and np.allclose(cal.camera.homography, ds.homography)
    classes = cc.classes_from_calibration(cal)
    assert classes.nominal == ColourClasses.from_robots(robots).rgb
    assert cal.colours["fit"]["frames"] == 3 and cal.colours["fit"]["bars"] == 12
    for calibration, expect in ((None, lambda r: r < 0.7), (rig, lambda r: r == 1.0)):
        out_dir = tmp_path / ("nominal" if calibration is None else "calibrated")
        argv = ["track", str(folder), "--markers", str(markers), "--out", str(out_dir)]
        assert main(argv + (["--calibration", str(calibration)] if calibration else [])) == 0
        assert expect(_recall(out_dir / "poses.csv", ds, 10))


def test_cli_dataset_source_uses_its_labels(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    assert main(["calibrate", "colours", str(NOISY), "--out", str(rig)]) == 0
    assert "120 bar pairs in 30 frames" in capsys.readouterr().out
    ColourClasses.from_table(Table(read_calibration(rig).colours, "colours"))


@pytest.fixture()
def bad(noisy, tmp_path):
    """Three noisy frames in a folder, the markers, the labels of frame 0 as clicks."""
    ds, _, robots, frames, _, _ = noisy
    L = ds.labels
    (tmp_path / "empty").mkdir()
    return SimpleNamespace(folder=str(_folder(tmp_path, frames, 3)), markers=str(_markers(tmp_path, robots)),
                           clicks=[(0, int(r), float(u), float(v)) for r, u, v in zip(L.robot[:4], L.u[:4], L.v[:4])],
                           tmp=tmp_path)


def _text(tmp_path, text):
    p = tmp_path / "clicks-text.csv"
    p.write_text(text)
    return str(p)


def _on_folder(clicks):
    """Arguments for the folder with clicks made by `clicks(b)`."""
    return lambda b: [b.folder, "--markers", b.markers, "--clicks", str(_clicks(b.tmp, clicks(b)))]


CASES = {
    "empty folder": (lambda b: [str(b.tmp / "empty"), "--markers", b.markers], "no images"),
    "no such source": (lambda b: [str(b.tmp / "nope"), "--markers", b.markers], "no such file or folder"),
    "no markers": (lambda b: [b.folder, "--clicks", str(_clicks(b.tmp, b.clicks))], "--markers FILE is needed"),
    "no clicks": (lambda b: [b.folder, "--markers", b.markers], "--clicks CSV is needed"),
    "unknown robot": (_on_folder(lambda b: b.clicks + [(1, 9, 100.0, 100.0)]), "line 6: robot 9: unknown"),
    "unknown frame": (_on_folder(lambda b: [(7, *c[1:]) for c in b.clicks]), "frame 7: the source has 3 frames"),
    "click off the frame": (_on_folder(lambda b: b.clicks[:3] + [(0, 4, 700.0, 20.0)]),
                            r"line 5 \(frame 0, robot 4\): \(700, 20\) is off the 640x480 frame"),
    "no bar near the click": (_on_folder(lambda b: b.clicks[:3] + [(1, 4, 600.0, 30.0)]),
                              r"line 5 \(frame 1, robot 4\): no \[245, 140, 30\] front and \[40, 90, 230\] "
                              r"back bar pair found near \(600.0, 30.0\)"),
    "clicked twice": (_on_folder(lambda b: b.clicks + b.clicks[:1]), "line 6: robot 1 clicked twice in frame 0"),
    "colour never sampled": (_on_folder(lambda b: b.clicks[:1]),
                             r"colour \[40, 90, 230\] \(robot 2 front, robot 4 back\): no bar of this colour"),
    "bad header": (lambda b: [b.folder, "--markers", b.markers, "--clicks", _text(b.tmp, "frame,id,u,v\n0,1,2,3\n")],
                   "header must be frame,robot,u,v"),
    "header only": (lambda b: [b.folder, "--markers", b.markers, "--clicks", _text(b.tmp, "frame,robot,u,v\n")],
                    "no clicks after the header"),
    "not a number": (lambda b: [b.folder, "--markers", b.markers, "--clicks",
                                _text(b.tmp, "frame,robot,u,v\n0,1,abc,3\n")], "line 2: u, v must be numbers"),
    "dataset, unknown robot": (lambda b: [str(NOISY), "--clicks", str(_clicks(b.tmp, [(0, 5, 10.0, 10.0)]))],
                               "robot 5: unknown"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_degenerate_input_exits_2_naming_it(bad, case, capsys):
    argv, message = CASES[case]
    rig = bad.tmp / "rig.toml"
    assert main(["calibrate", "colours", *argv(bad), "--out", str(rig)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("visform: error: "), err
    assert re.search(message, err), err
    assert not rig.exists()                                  # nothing written
