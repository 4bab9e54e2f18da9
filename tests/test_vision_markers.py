"""Marker models (bars, dots, halves): the spec, the renderer drawing each and
the tracker finding each, touching marks, a shared team colour, heading
offsets, clutter (another design's tags, a ball) and the region of interest."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.camera.homography import project_heading
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table
from visform.io.markers import read_markers
from visform.vision.colours import MarkerColours
from visform.vision.tracker import wrap
from visform.vision.tracker_setup import make_tracker, px_per_unit

TEAM, CYAN, RED, GREEN = (170, 220, 30), (40, 200, 220), (240, 70, 40), (40, 190, 70)
CAMERA = CameraSpec(width=640, height_px=480, focal_px=800.0, height=1.6)    # 500 px/m
DOTS = MarkerGeometry(model="dots", body_length=0.075, body_width=0.075, front_radius=0.016,
                      back_radius=0.016, heading_offset=90.0, body_colour=(22, 22, 24))
HALVES = MarkerGeometry(model="halves", body_length=0.075, body_width=0.075, tag_length=0.065,
                        tag_width=0.065, heading_offset=-90.0)
APART = MarkerGeometry(model="dots", front_radius=0.009, back_radius=0.012, spacing=0.045,
                       body_colour=(228, 228, 222))
# accuracy bound on these clean synthetic frames (the datasets' bar is 1 px, 3 deg)
POS_PX, HEAD_DEG = 0.3, 1.5


def _table(d: dict) -> Table:
    return Table(d, "m.json: marker")


@pytest.mark.parametrize("table, field", [
    ({"model": "disc"}, "marker.model"),
    ({"model": "dots", "front_radius": -0.01}, "marker.front_radius"),
    ({"model": "dots", "bar_length": 0.05}, "marker.bar_length: unknown key"),
    ({"model": "dots", "front_radius": 0.02, "back_radius": 0.02, "spacing": 0.03}, "marker.spacing"),
    ({"model": "halves", "units": "inch"}, "marker.units"),
    ({"model": "bars", "heading_offset": "left"}, "marker.heading_offset"),
])
def test_bad_marker_model_names_the_field(table, field):
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        MarkerGeometry.from_table(_table(table))


@pytest.mark.parametrize("m", [MarkerGeometry(), DOTS, HALVES, APART])
def test_marker_model_round_trips(m):
    assert MarkerGeometry.from_table(_table(m.to_table())) == m


def test_mark_geometry_of_each_model():
    # touching dots: centres r_f + r_b apart; halves: a quarter tag off the centre
    assert DOTS.touching and DOTS.mark_spacing == pytest.approx(0.032)
    assert not APART.touching and APART.mark_spacing == 0.045
    f, b = HALVES.marks
    assert (f.offset, b.offset, f.area) == pytest.approx((0.01625, -0.01625, 0.0325 * 0.065))
    assert MarkerGeometry().marks[0].area == pytest.approx(0.05 * 0.016)


def test_markers_file_model_and_bad_input(tmp_path):
    path = tmp_path / "m.json"
    robots = [{"id": 1, "front": list(CYAN), "back": list(TEAM)}, {"id": 2, "front": list(RED), "back": list(TEAM)}]
    path.write_text(json.dumps({"marker": {"model": "dots", "units": "px", "front_radius": 8,
                                           "back_radius": 8}, "robots": robots}))
    m = read_markers(path)
    assert m.model.model == "dots" and m.model.units == "px" and len(m.robots) == 2
    assert px_per_unit("px", None, (640, 480)) == 1.0
    path.write_text(json.dumps({"marker": {"model": "squares"}, "robots": robots}))
    with pytest.raises(InputError, match="marker.model"):
        read_markers(path)
    path.write_text(json.dumps({"marker": {"model": "dots", "back_radius": -3}, "robots": robots}))
    with pytest.raises(InputError, match="marker.back_radius"):
        read_markers(path)
    path.write_text(json.dumps({"robots": robots + [{"id": 3, "front": list(CYAN), "back": list(TEAM)}]}))
    with pytest.raises(InputError, match=r"robots\[2\]"):
        read_markers(path)


def _scene(model: MarkerGeometry, poses, colours, effects=EffectsSpec(), seed=0):
    r = Renderer(CAMERA, model, colours, effects, seed, arena=[-0.7, 0.7, -0.5, 0.5])
    poses = np.asarray(poses, float)
    return r, r.render(poses, 0.0).copy(), r.labels(poses)


def _robots(colours):
    return [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(colours)]


def _check(model, poses, colours, px=True, frames=3):
    """Track a few frames of robots that move a little; every robot found at
    its label, heading the image direction of the robot's forward axis."""
    tracker = make_tracker(_robots(colours), CAMERA.size, model, CAMERA.homography() if px else None)
    poses = np.asarray(poses, float)
    for k in range(frames):
        p = poses + k * np.array([0.004, -0.003, 0.05])
        r, frame, (uv, heading, visible) = _scene(model, p, colours)
        d = tracker.update(frame)
        assert d.detected.all(), (k, d)
        assert np.hypot(*(d.uv - uv).T).max() < POS_PX
        forward = project_heading(CAMERA.homography(), p[:, :2], p[:, 2])
        assert np.degrees(np.abs(wrap(d.heading - forward))).max() < HEAD_DEG


@pytest.mark.parametrize("model", [DOTS, HALVES, APART], ids=["dots", "halves", "dots-apart"])
def test_each_model_found_with_shared_team_colour(model):
    colours = [(CYAN, TEAM), (RED, TEAM), (GREEN, TEAM)]
    _check(model, [[-0.3, 0.1, 0.4], [0.05, -0.2, 2.0], [0.35, 0.2, -2.5]], colours)


def test_touching_robots_with_touching_marks_stay_apart():
    # two robots body to body (75 mm apart): four marks in a row, the team colour twice
    colours = [(CYAN, TEAM), (RED, TEAM)]
    _check(DOTS, [[0.0, 0.0, 0.0], [0.0, 0.0755, 0.0]], colours)
    _check(DOTS, [[0.0, 0.0, 0.0], [0.0, 0.0755, 0.0]], colours, px=False)


def test_model_sizes_unknown_are_learned():
    _check(HALVES, [[-0.2, 0.1, 1.0], [0.3, -0.1, -0.5]], [(CYAN, TEAM), (GREEN, TEAM)], px=False)


def test_other_designs_and_a_ball_are_not_robots():
    # a VSS field with its ball and six opponents whose square tags carry our
    # colours in pairs; robot 1 is on the field, robots 2 and 3 are not
    colours = [(CYAN, TEAM), (RED, TEAM), (GREEN, TEAM)]
    fx = EffectsSpec(field="vss", opponents=6, floor_colour=(28, 30, 30))
    for seed in range(3):
        r, frame, (uv, _, _) = _scene(DOTS, [[0.0, 0.0, 0.3]], colours, fx, seed)
        tracker = make_tracker(_robots(colours), CAMERA.size, DOTS, CAMERA.homography())
        for _ in range(2):
            d = tracker.update(frame)
        assert d.detected.tolist() == [True, False, False], seed
        assert np.hypot(*(d.uv[0] - uv[0])) < POS_PX


def test_nothing_outside_the_region_of_interest():
    colours = [(CYAN, TEAM), (RED, TEAM)]
    _, frame, (uv, _, _) = _scene(DOTS, [[-0.3, 0.0, 0.0], [0.3, 0.0, 1.0]], colours)
    roi = np.array([[0, 0], [320, 0], [320, 480], [0, 480]])        # the left half
    tracker = make_tracker(_robots(colours), CAMERA.size, DOTS, CAMERA.homography(), roi=roi)
    for _ in range(2):
        d = tracker.update(frame)
        assert d.detected.tolist() == [True, False]
    assert uv[0, 0] < 320 < uv[1, 0]


@pytest.mark.parametrize("model", [DOTS, HALVES], ids=["dots", "halves"])
def test_colours_learned_from_rough_clicks(model):
    # touching marks and a shared team colour: clicks up to 6 px off the centre,
    # under a warm cast the nominal classes miss; the learned ones find every robot
    from visform.calibrate.colours import Sighting, calibrate_colours

    colours = [(CYAN, TEAM), (RED, TEAM), (GREEN, TEAM)]
    poses = [[-0.3, 0.1, 0.4], [0.05, -0.2, 2.0], [0.35, 0.2, -2.5]]
    _, frame, (uv, _, _) = _scene(model, poses, colours)
    warm = np.clip(frame * np.array([0.75, 0.95, 1.25]), 0, 255).astype(np.uint8)     # BGR gains
    rng = np.random.default_rng(4)
    clicks = [Sighting(0, i + 1, tuple(p + rng.uniform(-6, 6, 2))) for i, p in enumerate(uv)]
    nominal = make_tracker(_robots(colours), CAMERA.size, model, CAMERA.homography())
    assert not nominal.update(warm).detected.any()
    fit = calibrate_colours({0: warm}, clicks, _robots(colours), model)
    assert fit.misclassified[1:].max() < 0.05
    tracker = make_tracker(_robots(colours), CAMERA.size, model, CAMERA.homography(), fit.classes)
    d = tracker.update(warm)
    assert d.detected.all() and np.hypot(*(d.uv - uv).T).max() < POS_PX


def test_heading_offset_in_a_mirrored_view():
    # the same robots seen in a left-right mirror image (a camera under glass, a
    # flipped stream): the offset turns the other way in image angles
    H = CAMERA.homography()
    flip = np.array([[-1.0, 0.0, CAMERA.width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cam = CameraSpec(width=640, height_px=480, matrix=flip @ H)
    colours = [(CYAN, TEAM), (RED, TEAM)]
    poses = np.array([[-0.2, 0.1, 0.7], [0.25, -0.1, -2.0]])
    r = Renderer(cam, DOTS, colours, EffectsSpec(), 0, arena=[-0.7, 0.7, -0.5, 0.5])
    tracker = make_tracker(_robots(colours), cam.size, DOTS, cam.homography())
    assert tracker.image_offset == pytest.approx(np.pi / 2)
    d = tracker.update(r.render(poses, 0.0))
    forward = project_heading(cam.homography(), poses[:, :2], poses[:, 2])
    assert d.detected.all() and np.degrees(np.abs(wrap(d.heading - forward))).max() < HEAD_DEG


@pytest.mark.slow
def test_closed_loop_with_touching_dots(tmp_path):
    # paper-experiment with the robots wearing side-by-side touching dots: the
    # loop's measured headings are the robots' forward directions (to the
    # marks' 90-degree offset) and every robot is seen throughout
    from visform.apps.cli import main
    from visform.sim import scenario

    text = scenario.builtin_path("paper-experiment").read_text()
    path = tmp_path / "dots-loop.toml"
    path.write_text(text + '\n[markers]\nmodel = "dots"\nfront_radius = 0.012\nback_radius = 0.012\n'
                    'heading_offset = 90.0\n')
    assert main(["run", str(path), "--duration", "0.6", "--no-video", "--out", str(tmp_path / "run")]) == 0
    log = np.genfromtxt(tmp_path / "run" / "log.csv", delimiter=",", names=True)
    H = scenario.load(str(path)).camera.homography()
    for i in (1, 2, 3):
        xy = np.column_stack([log[f"x{i}"], log[f"y{i}"]])
        truth = project_heading(H, xy, log[f"phi{i}"])
        assert np.isfinite(log[f"mphi{i}"]).all()
        err = np.degrees(np.abs(wrap(log[f"mphi{i}"] - truth)))
        # the log holds the filtered measurement: it lags the truth by up to ~4.3 deg while the
        # robots turn at 12 V (measured); a wrong offset would be 180 deg off
        assert err.max() < 8.0 and np.median(err) < 4.0


@pytest.mark.parametrize("marker, field", [
    ({"model": "circles"}, "marker.model"),
    ({"model": "dots", "front_radius": -5, "units": "px"}, "marker.front_radius"),
])
def test_track_with_a_bad_markers_file_exits_2(tmp_path, capsys, marker, field):
    from visform.apps.cli import main

    path = tmp_path / "m.json"
    path.write_text(json.dumps({"marker": marker, "robots": [{"id": 1, "front": list(CYAN), "back": list(TEAM)}]}))
    clean = Path(__file__).resolve().parent.parent / "datasets" / "clean"
    assert main(["track", str(clean), "--markers", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and str(path) in err[0]


def test_a_ball_against_a_robot_is_not_the_robot_with_the_ball_colour():
    # an orange ball (its colour falls in the orange-red ID class) touching robot 1's
    # body all round; robot 2 (orange-red ID, the same team colour) is not on the floor
    from visform.camera.homography import project
    from visform.camera.scene import BALL_R, BALL_RGB

    colours = [(CYAN, TEAM), (RED, TEAM)]
    pose = np.array([[0.0, 0.0, 0.6]])
    _, frame, (uv, _, _) = _scene(DOTS, pose, colours)
    scale = 500.0                                                # px/m of CAMERA
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        at = pose[0, :2] + (0.0375 * np.sqrt(2) * 0.8 + BALL_R) * np.array([np.cos(a), np.sin(a)])
        img = frame.copy()
        c = project(CAMERA.homography(), at[None])[0]
        cv2.circle(img, (int(round(c[0] * 16)), int(round(c[1] * 16))), int(round(BALL_R * scale * 16)),
                   BALL_RGB[::-1], -1, cv2.LINE_AA, 4)
        for H in (CAMERA.homography(), None):
            tracker = make_tracker(_robots(colours), CAMERA.size, DOTS, H)
            d = tracker.update(img)
            assert d.detected.tolist() == [True, False], (a, H is None)
            assert np.hypot(*(d.uv[0] - uv[0])) < POS_PX


def test_track_takes_model_and_region_from_the_calibration_file(tmp_path):
    # frames of two dots robots; the markers file has colours only; the calibration
    # file's [markers] gives the model and its [roi] the left half
    from visform.apps.cli import main
    from visform.calibrate.file import write_table

    colours = [(CYAN, TEAM), (RED, TEAM)]
    _, frame, (uv, _, _) = _scene(DOTS, [[-0.3, 0.0, 0.0], [0.3, 0.0, 1.0]], colours)
    (tmp_path / "frames").mkdir()
    for k in range(3):
        cv2.imwrite(str(tmp_path / "frames" / f"{k:04d}.png"), frame)
    markers = tmp_path / "m.json"
    markers.write_text(json.dumps({"robots": [{"id": i + 1, "front": list(f), "back": list(b)}
                                              for i, (f, b) in enumerate(colours)]}))
    cal = tmp_path / "rig.toml"
    write_table(cal, "markers", DOTS.to_table())
    write_table(cal, "roi", {"polygon": [[0, 0], [320, 0], [320, 480], [0, 480]]})
    out = tmp_path / "out"
    assert main(["track", str(tmp_path / "frames"), "--markers", str(markers), "--calibration", str(cal),
                 "--out", str(out)]) == 0
    rows = [line.split(",") for line in (out / "poses.csv").read_text().splitlines()[1:]]
    assert [(r[2], r[3]) for r in rows] == [("1", "1"), ("2", "0")] * 3
    assert abs(float(rows[0][4]) - uv[0, 0]) < POS_PX


def test_bars_whose_gap_the_blur_closes_are_found():
    """Bars 2 px apart (a common two-patch tag): blur fills the gap, so no dark
    body between them can be seen, and a dark purple bar is about as dark as
    the body anyway. The tracker judges such a pair as touching marks (the
    isolation test): every robot found in every frame, within 0.3 px of the
    renderer's labels (lossless: the sub-pixel centroids of the project's
    other lossless tests hold to about 0.1 px)."""
    camera = CameraSpec(width=640, height_px=480, focal_px=800.0, height=1.6)      # 500 px/m
    model = MarkerGeometry(body_length=0.05, body_width=0.05, bar_length=0.044, bar_width=0.022,
                           bar_offset=0.013)                                       # gap 4 mm = 2 px
    team, purple = (170, 220, 30), (70, 40, 130)
    colours = [((40, 200, 220), team), ((240, 70, 40), purple), ((40, 190, 70), team)]
    r = Renderer(camera, model, colours, EffectsSpec(noise_sigma=1.0, blur_sigma=0.8), 0,
                 arena=[-0.7, 0.7, -0.5, 0.5])
    t = make_tracker([MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(colours)], camera.size, model,
                     camera.homography())
    assert not t.dark_body
    start = np.array([[-0.3, 0.1, 0.4], [0.05, -0.2, 2.0], [0.35, 0.2, -2.5]])
    for k in range(12):
        p = start + k * np.array([0.002, -0.0015, 0.03])
        d = t.update(r.render(p, k / 15))
        assert d.detected.all(), k
        assert np.hypot(*(d.uv - r.labels(p)[0]).T).max() <= 0.3
    wide = MarkerGeometry(bar_offset=0.02, bar_width=0.016)                         # gap 12 mm = 6 px
    assert make_tracker([MarkerColours(1, (40, 200, 220), team)], camera.size, wide, camera.homography()).dark_body


@pytest.mark.parametrize("rule", [True, False], ids=["merged-rule", "rule-off"])
def test_a_mark_merged_with_a_touching_blob_of_its_colour_is_rebuilt(rule):
    # a halves robot tracked on clean frames, then a 10 x 10 px square of its back
    # (team) colour -- another robot's half -- touching its back half's outer corner
    # (1 px overlap): the merged blob is ~1.2x the learned area. With the rule the
    # half is rebuilt from its partner (within the clean-frame bounds); without it
    # the square moves the centre 1.6 px (measured; heading 8.5 deg), so the test can fail.
    from visform.vision.tracker_setup import tracker_options
    from visform.vision.tracker import Tracker, TrackerParams
    colours = [(CYAN, TEAM)]
    params = TrackerParams(merged_fraction=1.1 if rule else np.inf)
    tracker = Tracker(_robots(colours), CAMERA.size, params=params,
                      **tracker_options(HALVES, CAMERA.homography(), CAMERA.size, None))
    pose = np.array([[0.05, -0.02, 0.7]])
    for k in range(4):
        p = pose + k * np.array([0.004, -0.003, 0.05])
        _, frame, (uv, heading, _) = _scene(HALVES, p, colours)
        d = tracker.update(frame)
        assert d.detected.all()
    back_to_front = tracker.pose[0, 2]
    along = np.array([np.cos(back_to_front), np.sin(back_to_front)])
    across = np.array([-along[1], along[0]])
    half_len, half_wid = 0.065 / 2 * 500, 0.065 / 2 * 500          # px, 500 px/m
    centre = tracker.pose[0, :2] + tracker.rate[0, :2]
    corner = centre - along * half_len + across * half_wid           # the back half's outer corner
    start = corner + (along - across) * 1.0                          # 1 px inside it
    square = np.array([start, start - along * 10, start - along * 10 + across * 10, start + across * 10])
    p = pose + 4 * np.array([0.004, -0.003, 0.05])
    _, frame, (uv, heading, _) = _scene(HALVES, p, colours)
    cv2.fillPoly(frame, [np.round(square * 16).astype(np.int32).reshape(-1, 1, 2)], TEAM[::-1],
                 lineType=cv2.LINE_AA, shift=4)
    d = tracker.update(frame)
    err = float(np.hypot(*(d.uv[0] - uv[0])))
    if rule:
        assert d.detected.all()
        forward = project_heading(CAMERA.homography(), p[:, :2], p[:, 2])
        assert err < POS_PX and np.degrees(abs(wrap(d.heading[0] - forward[0]))) < HEAD_DEG
    else:
        assert not d.detected[0] or err > 1.0
