"""`calibrate colours` from rough clicks with the marker model's sizes in px:
the marks are found by the model's size and shape where the nominal colours
miss them (frames with half-resolution colour, a light that dims and whitens
across the field, a colour cast); the learned classes never find fewer of the
clicked robots than the nominal ones (or nothing is written, naming the
class); pixels per mark against the model's area; a click on no robot names
the click."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.evaluate import score, track_all
from visform.calibrate import colours as cc
from visform.calibrate.file import read_calibration
from visform.calibrate.marks import find_marks
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.vision.colours import ColourClasses, MarkerColours
from visform.vision.tracker_setup import make_tracker

TEAM, CYAN, RED, GREEN = (170, 220, 30), (40, 200, 220), (240, 70, 40), (40, 190, 70)
COLOURS = [(CYAN, TEAM), (RED, TEAM), (GREEN, TEAM)]
ROBOTS = [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(COLOURS)]
CAMERA = CameraSpec(width=640, height_px=480, focal_px=800.0, height=1.6)    # 500 px/m
K = 500.0
DOTS = MarkerGeometry(model="dots", body_length=0.075, body_width=0.075, front_radius=0.016,
                      back_radius=0.016, heading_offset=90.0, body_colour=(22, 22, 24))
HALVES = MarkerGeometry(model="halves", body_length=0.075, body_width=0.075, tag_length=0.065,
                        tag_width=0.065, heading_offset=-90.0, body_colour=(22, 22, 24))
EFFECTS = EffectsSpec(noise_sigma=1.0, blur_sigma=0.7, floor_colour=(28, 45, 42))   # a dark blue-green field
FRAMES, CLICKED = 12, (0, 4, 8)
CLICK_PX = 3.0


def _video_like(frame, cast=True):
    """What a real camera and codec do that the renders lack: a light that dims
    by half and washes out with white (up to +40 grey levels) towards the
    right, so marks there are paler and less saturated; a cool cast (blue
    x1.3, red x0.6); and colour at half resolution (4:2:0: Cr, Cb averaged
    over 2 x 2 blocks and repeated, as a decoder shows them)."""
    w = frame.shape[1]
    x = np.linspace(0.0, 1.0, w)[None, :, None]
    lit = frame * (1.0 - 0.5 * x) * np.array([0.6, 1.0, 1.3]) + 40.0 * x if cast else frame   # BGR
    ycc = cv2.cvtColor(np.clip(lit, 0, 255).astype(np.uint8), cv2.COLOR_BGR2YCrCb).astype(np.float32)
    h2, w2 = ycc.shape[0] // 2, ycc.shape[1] // 2
    c = ycc[:, :, 1:].reshape(h2, 2, w2, 2, 2).mean(axis=(1, 3))
    ycc[:, :, 1:] = np.repeat(np.repeat(c, 2, axis=0), 2, axis=1)
    return cv2.cvtColor(np.clip(np.rint(ycc), 0, 255).astype(np.uint8), cv2.COLOR_YCrCb2BGR)


def _scenes(model, seed=5, cast=True):
    """FRAMES video-like frames of the three robots at seeded random poses
    spread over the field, and their labels (uv (F, 3, 2), heading, visible)."""
    rng = np.random.default_rng(seed)
    r = Renderer(CAMERA, model, COLOURS, EFFECTS, seed, arena=[-0.7, 0.7, -0.5, 0.5])
    frames, uv, heading, visible = [], [], [], []
    for k in range(FRAMES):
        xs = rng.permutation([-0.45, 0.0, 0.45]) + rng.uniform(-0.1, 0.1, 3)
        poses = np.column_stack([xs, rng.uniform(-0.35, 0.35, 3), rng.uniform(-np.pi, np.pi, 3)])
        frames.append(_video_like(r.render(poses, k / 15.0), cast))
        u, h, v = r.labels(poses)
        uv.append(u), heading.append(h), visible.append(v)
    return frames, np.array(uv), np.array(heading), np.array(visible)


def _clicks(uv, seed=9):
    """Rough clicks on the CLICKED frames: the labels moved CLICK_PX in a random direction."""
    rng = np.random.default_rng(seed)
    out = []
    for f in CLICKED:
        a = rng.uniform(-np.pi, np.pi, len(ROBOTS))
        for i, r in enumerate(ROBOTS):
            out.append((f, r.id, *(uv[f, i] + CLICK_PX * np.array([np.cos(a[i]), np.sin(a[i])]))))
    return out


def _sightings(clicks):
    return [cc.Sighting(f, rid, (u, v), where=f"clicks.csv: line {k + 2} (frame {f}, robot {rid})")
            for k, (f, rid, u, v) in enumerate(clicks)]


def _recall(model, frames, uv, heading, visible, classes=None):
    """Scores of a fresh tracker on each frame (the robots jump between these
    frames: each is an acquisition)."""
    out = [track_all(make_tracker(ROBOTS, CAMERA.size, model, CAMERA.homography(), classes), [f])
           for f in frames]
    det, duv, dh = (np.concatenate([o[k] for o in out]) for k in range(3))
    return score(det, duv, dh, uv, heading, visible)


@pytest.fixture(scope="module", params=[DOTS, HALVES], ids=["dots", "halves"])
def scene(request):
    return request.param, *_scenes(request.param)


def test_marks_found_by_size_and_shape(scene):
    # every clicked robot's marks found 3 px off the click: centre within 1 px of the
    # label, front/back right, each mark 80-125 % of the model's area (dots 201 px,
    # halves 528 px: 0.016 m and 0.0325 x 0.065 m at 500 px/m)
    model, frames, uv, heading, visible = scene
    px = model.scaled(K, "px")
    for f, rid, u, v in _clicks(uv):
        i = rid - 1
        found = find_marks(frames[f], (u, v), px)
        assert found is not None
        assert np.hypot(*(np.array(found.centre) - uv[f, i])) <= 1.0
        s = cc.sample_marks(frames[f], cc.Sighting(f, rid, (u, v)), *COLOURS[i], px)
        assert np.hypot(*(s.centres.mean(axis=0) - uv[f, i])) <= 1.0
        d = s.centres[0] - s.centres[1]                 # back to front, as the labels' heading
        assert abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading[f, i])))) < np.radians(15)
        area = px.marks[0].area
        assert 0.8 * area <= min(s.areas) and max(s.areas) <= 1.25 * area, (s.areas, area)


def test_learned_classes_find_what_the_nominal_miss(scene):
    # the nominal classes lose robots on these frames (measured: dots 0.67, halves 0.67);
    # classes learned from rough clicks on 3 of them find every robot on all 12, none misplaced
    model, frames, uv, heading, visible = scene
    nominal = _recall(model, frames, uv, heading, visible)
    fit = cc.calibrate_colours({f: frames[f] for f in CLICKED}, _sightings(_clicks(uv)), ROBOTS, model,
                               CAMERA.homography())
    assert nominal["recall"] < 0.8
    learned = _recall(model, frames, uv, heading, visible, fit.classes)
    assert learned["recall"] >= max(nominal["recall"], 0.98)
    assert learned["false_detections"] == 0 and learned["id_switches"] == 0
    assert fit.found[1] == fit.found[2] == 9 and fit.found[0] < 9
    assert np.all(fit.mark_pixels >= 0.8 * fit.expected) and not cc.few_pixels(fit)


@pytest.mark.parametrize("model", [DOTS, HALVES], ids=["dots", "halves"])
def test_classes_that_find_fewer_are_refused_naming_the_class(model):
    # half-resolution colour only (no cast): the nominal classes find all 9 clicked robots;
    # learned classes whose red centre was moved onto the floor's colour lose robot 2 (no
    # red pixel left, or a few stray ones: the explanation is one of those two)
    frames, uv, _, _ = _scenes(model, cast=False)
    sub = {f: frames[f] for f in CLICKED}
    sightings = _sightings(_clicks(uv))
    fit = cc.calibrate_colours(sub, sightings, ROBOTS, model, CAMERA.homography())
    assert fit.found == (9, 9, 9)
    red = fit.nominal.index(RED)
    rgb = list(fit.classes.rgb)
    rgb[red - 1] = (60, 90, 85)
    bad = replace(fit, classes=replace(fit.classes, rgb=tuple(rgb)))
    samples = [cc.sample_marks(sub[s.frame], s, *COLOURS[s.robot - 1], model.scaled(K, "px")) for s in sightings]
    with pytest.raises(InputError, match=rf"^class {red} \[240, 70, 40\] \(robot 2 front\): the learned classes "
                                         r"find 6 of the 9 sampled robots \(0 misplaced\), the nominal ones 9 \(0\); "
                                         r"clicks.csv: line \d+ \(frame 0, robot 2\) is lost: no (pixel of its front "
                                         r"colour|front blob of \d+-\d+ px).*; nothing written$"):
        cc.check_classes(sub, samples, ROBOTS, bad, model, CAMERA.homography())


def test_warning_below_half_the_model_area(scene):
    # the warning's rule: pixels per mark under half the model's area (201 px for these dots)
    model, frames, uv, _, _ = scene
    fit = cc.calibrate_colours({f: frames[f] for f in CLICKED}, _sightings(_clicks(uv)), ROBOTS, model,
                               CAMERA.homography())
    area = model.scaled(K, "px").marks[0].area
    assert fit.expected == pytest.approx(np.full(4, area))
    few = replace(fit, mark_pixels=np.array([0.45, 0.55, 1.0, 1.0]) * area)
    assert cc.few_pixels(few) == [f"class 1 [40, 200, 220]: {0.45 * area:.0f} px per mark found, under half the "
                                  f"marker model's {area:.0f} px (clicks far off, another marker model, or marks "
                                  "blurred into their surround)"]


def _write(tmp_path, frames, clicks, model=DOTS):
    folder = tmp_path / "frames"
    folder.mkdir(exist_ok=True)
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:03d}.png"), f)
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"marker": model.scaled(K, "px").to_table(),
                                   "robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                              for r in ROBOTS]}))
    path = tmp_path / "clicks.csv"
    path.write_text("frame,robot,u,v\n" + "".join(f"{f},{r},{u:.1f},{v:.1f}\n" for f, r, u, v in clicks))
    return str(folder), str(markers), str(path)


def fit_nominal(text):
    """The nominal classes' count in the command's check line."""
    return int(re.search(r"the nominal ones (\d+)", text).group(1))


def test_cli_reports_pixels_per_mark_and_the_check(tmp_path, capsys):
    frames, uv, _, _ = _scenes(DOTS)
    folder, markers, clicks = _write(tmp_path, frames[:9], _clicks(uv))
    rig = tmp_path / "rig.toml"
    assert main(["calibrate", "colours", folder, "--clicks", clicks, "--markers", markers, "--out", str(rig)]) == 0
    out = capsys.readouterr()
    assert "px/mark" in out.out and re.search(r"the learned classes find 9 of the 9 robots, the nominal ones [0-8]\b",
                                              out.out)
    assert "warning" not in out.err
    classes = cc.classes_from_calibration(read_calibration(rig))
    assert classes.nominal == ColourClasses.from_robots(ROBOTS).rgb
    assert read_calibration(rig).colours["fit"]["found"] == {"nominal": fit_nominal(out.out), "learned": 9, "of": 9}


@pytest.mark.parametrize("where,message", [
    ((600.0, 40.0), r"clicks.csv: line 5 \(frame 4, robot 1\): no robot at \(600.0, 40.0\): nothing within "
                    r"16 px stands out as a dots marker"),
    ((700.0, 40.0), r"clicks.csv: line 5 \(frame 4, robot 1\): \(700, 40\) is off the 640x480 frame"),
])
def test_cli_click_on_no_robot_or_off_the_frame_names_it(tmp_path, capsys, where, message):
    frames, uv, _, _ = _scenes(DOTS)
    clicks = _clicks(uv)
    clicks[3] = (clicks[3][0], clicks[3][1], *where)
    folder, markers, path = _write(tmp_path, frames[:9], clicks)
    rig = tmp_path / "rig.toml"
    assert main(["calibrate", "colours", folder, "--clicks", path, "--markers", markers, "--out", str(rig)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err), err
    assert not rig.exists()


def test_labelled_robots_not_found_are_skipped_not_fatal(scene):
    # a label (unlike a click) may sit on a robot whose marks do not stand out (a pole
    # over the tag): it is skipped and counted; here one label moved onto the bare floor
    model, frames, uv, _, _ = scene
    sightings = [cc.Sighting(f, r.id, tuple(uv[f, i]), where=f"labels: frame {f}, robot {r.id}",
                             reach=cc.LABEL_REACH, required=False) for f in CLICKED for i, r in enumerate(ROBOTS)]
    sightings[0] = replace(sightings[0], uv=(20.0, 20.0))
    fit = cc.calibrate_colours({f: frames[f] for f in CLICKED}, sightings, ROBOTS, model, CAMERA.homography())
    assert fit.skipped == 1 and fit.bars == 8
    assert "1 labelled robots skipped" in cc.report(fit)


def test_a_narrower_radius_is_tried_when_the_wide_classes_fail_the_check(scene, monkeypatch):
    # the check (stood in for: it refuses any radius above the nominal 0.16) makes the
    # command fall back to the narrower radii the samples allow, widest first
    model, frames, uv, _, _ = scene
    sub, sightings = {f: frames[f] for f in CLICKED}, _sightings(_clicks(uv))
    wide = cc.calibrate_colours(sub, sightings, ROBOTS, model, CAMERA.homography(), check=False)
    assert wide.classes.radius > 0.16 and 0.16 in wide.narrower
    tried = []

    def check(frames, samples, robots, fit, model, homography):
        tried.append(fit.classes.radius)
        if fit.classes.radius > 0.16:
            raise InputError("too wide")
        return fit

    monkeypatch.setattr(cc, "check_classes", check)
    fit = cc.calibrate_colours(sub, sightings, ROBOTS, model, CAMERA.homography())
    assert tried == [wide.classes.radius] + [r for r in wide.narrower if r >= 0.16]
    assert fit.classes.radius == 0.16 and fit.widest == wide.classes.radius
    assert fit.classes.rgb == wide.classes.rgb and "radius narrowed from" in cc.report(fit)
