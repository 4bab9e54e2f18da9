"""`visform track --explain`: for each robot the tracker did not report, the
stage that lost it (visform.vision.explain), each reason produced on purpose
on a synthetic frame; and the command's lost column, explain.csv and summary."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.specs import MarkerGeometry
from visform.vision.colours import MarkerColours, classify
from visform.vision.explain import explain
from visform.vision.tracker_setup import make_tracker

TEAM, CYAN, RED = (170, 220, 30), (40, 200, 220), (240, 70, 40)
BODY = (22, 22, 24)
CAMERA = CameraSpec(width=640, height_px=480, focal_px=800.0, height=1.6)    # 500 px/m
DOTS = MarkerGeometry(model="dots", body_length=0.075, body_width=0.075, front_radius=0.016,
                      back_radius=0.016, heading_offset=90.0, body_colour=BODY)   # 8 px dots, 16 px apart
BARS = MarkerGeometry()
COLOURS = [(CYAN, TEAM), (RED, TEAM)]
POSES = [[-0.3, 0.1, 0.0], [0.25, -0.1, 0.0]]     # heading 0: the marks one above the other in the image
ROBOTS = [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(COLOURS)]


def _frame(model=DOTS, poses=POSES, seed=0):
    r = Renderer(CAMERA, model, COLOURS, EffectsSpec(), seed, arena=[-0.7, 0.7, -0.5, 0.5])
    return r.render(np.asarray(poses, float), 0.0).copy()


def _tracker(model=DOTS, **kw):
    return make_tracker(ROBOTS, CAMERA.size, model, CAMERA.homography(), **kw)


def _mark(tracker, frame, robot, k):
    """Pixels (mask) and centroid of robot `robot`'s mark k (0 front, 1 back) near its robot."""
    cls = classify(frame, tracker.lut) == tracker.cls[robot, k]
    n, lab, _, cen = cv2.connectedComponentsWithStats(cls.astype(np.uint8))
    centre = np.array(CAMERA.homography() @ [*POSES[robot][:2], 1.0])
    centre = centre[:2] / centre[2]
    best = 1 + np.argmin(np.hypot(*(cen[1:] - centre).T))
    return lab == best, cen[best]


def _why(tracker, frame, robot=1):
    """The tracker's verdict on `frame` and explain's for `robot`."""
    d = tracker.update(frame)
    assert not d.detected[robot]
    return explain(tracker, frame, [robot])[0]


def test_every_robot_found_on_the_plain_frame():
    assert _tracker().update(_frame()).detected.all()


def _paint(frame, mask, rgb=BODY):
    frame[mask] = rgb[::-1]


def _disc(frame, centre, radius, rgb):
    cv2.circle(frame, tuple(int(round(c * 16)) for c in centre), int(round(radius * 16)), rgb[::-1], -1,
               cv2.LINE_AA, 4)


def _front_erased():
    """The tracker, a frame with robot 1's front mark painted over with the body
    (and its blurred rim), and where that mark's centroid was."""
    t, frame = _tracker(), _frame()
    mask, c = _mark(t, frame, 1, 0)
    _paint(frame, cv2.dilate(mask.astype(np.uint8), np.ones((5, 5))).astype(bool))
    return t, frame, c


def test_no_pixels_of_its_colour():
    t, frame, _ = _front_erased()
    why = _why(t, frame)
    assert (why.stage, why.mark) == ("colour", "front") and "[240, 70, 40]" in why.text
    assert why.code == "colour:front"


def test_wrong_size():
    # the red dot redrawn with radius 3 px: 28 px, under 0.35 x the model's 201 px
    t, frame, c = _front_erased()
    _disc(frame, c, 3.0, RED)
    why = _why(t, frame)
    assert (why.stage, why.mark) == ("size", "front"), why


def test_wrong_shape():
    # the red dot redrawn as a 40 x 5 px bar (200 px, a dot's area, not round)
    t, frame, c = _front_erased()
    x, y = int(round(c[0])), int(round(c[1]))
    frame[y - 2:y + 3, x - 20:x + 20] = RED[::-1]
    why = _why(t, frame)
    assert (why.stage, why.mark) == ("shape", "front"), why


def test_pairing_spacing():
    # the red dot moved 40 px away from its team dot (the model's 16 px)
    t, frame, c = _front_erased()
    _disc(frame, c + [40.0, 0.0], 8.0, RED)
    why = _why(t, frame)
    assert why.stage == "pairing" and "spacing" in why.text, why


def test_wrong_area_ratio():
    # a 5 px red dot touching the 8 px team dot: areas 79 / 201 px, outside the model's
    # 1:1 x/÷ 1.8 (the spacing, 13 px, within 16 px x/÷ 1.35; 79 px above 0.35 x 201)
    t, frame = _tracker(), _frame()
    mask, c = _mark(t, frame, 1, 0)
    _, team = _mark(t, frame, 1, 1)
    _paint(frame, mask)
    axis = (c - team) / np.hypot(*(c - team))
    _disc(frame, team + 13.0 * axis, 5.0, RED)
    why = _why(t, frame)
    assert why.stage == "area-ratio", why


def test_isolation():
    # a bright magenta patch (no class: clutter) beside the marks, as another design's tag
    t, frame = _tracker(), _frame()
    _, c = _mark(t, frame, 1, 0)
    _, team = _mark(t, frame, 1, 1)
    mid = (c + team) / 2
    axis = (c - team) / np.hypot(*(c - team))
    _disc(frame, mid + 16.0 * np.array([-axis[1], axis[0]]), 8.0, (230, 40, 220))
    why = _why(t, frame)
    assert why.stage == "isolation", why


def test_body_not_darker_than_the_bars():
    # bars: a white stripe on the body between them
    t, frame = _tracker(BARS), _frame(BARS)
    _, c = _mark(t, frame, 1, 0)
    _, back = _mark(t, frame, 1, 1)
    mid = np.rint((c + back) / 2).astype(int)
    frame[mid[1] - 2:mid[1] + 3, mid[0] - 10:mid[0] + 11] = (245, 245, 245)
    why = _why(t, frame)
    assert why.stage == "body", why


def test_outside_the_region_of_interest():
    roi = np.array([[0, 0], [320, 0], [320, 480], [0, 480]])        # the left half; robot 2 is right
    t, frame = _tracker(roi=roi), _frame()
    why = _why(t, frame)
    assert why.stage == "roi", why


def test_cut_by_the_frame_edge():
    # the frame moved so that robot 2's centre lies half a pixel inside the left edge:
    # both dots (one above the other) cut in half
    t, frame = _tracker(), _frame()
    _, c = _mark(t, frame, 1, 0)
    _, team = _mark(t, frame, 1, 1)
    dx = int(round((c[0] + team[0]) / 2))
    shifted = np.empty_like(frame)
    shifted[:, :-dx] = frame[:, dx:]
    shifted[:, -dx:] = frame[:1, :1]
    why = _why(t, shifted)
    assert why.stage == "edge", why


def test_partly_hidden():
    # tracked, then a grey pole over the outer 37 % of both dots (the part beyond 0.2 r
    # from their centres): each keeps 63 % of its area, under the 70 % that is reported
    t, frame = _tracker(), _frame()
    assert t.update(frame).detected.all()
    _, c = _mark(t, frame, 1, 0)
    _, team = _mark(t, frame, 1, 1)
    x = int(np.ceil((c[0] + team[0]) / 2 + 0.2 * 8.0))
    pole = frame.copy()
    pole[:, x:x + 12] = (128, 128, 128)
    why = _why(t, pole)
    assert why.stage == "hidden", why


def test_track_explain_writes_the_lost_column_explain_csv_and_a_summary(tmp_path, capsys):
    # three frames; in the second robot 2's red dot is painted over, in the third it is back
    from visform.apps.cli import main

    t, frame = _tracker(), _frame()
    mask, _ = _mark(t, frame, 1, 0)
    hidden = frame.copy()
    _paint(hidden, cv2.dilate(mask.astype(np.uint8), np.ones((5, 5))).astype(bool))
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, f in enumerate([frame, hidden, frame]):
        cv2.imwrite(str(folder / f"{k:03d}.png"), f)
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"marker": {**DOTS.scaled(500.0, "px").to_table()},
                                   "robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                              for r in ROBOTS]}))
    out = tmp_path / "out"
    assert main(["track", str(folder), "--markers", str(markers), "--out", str(out), "--explain"]) == 0
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert list(rows[0])[-1] == "lost"
    lost = {(int(r["frame"]), int(r["robot"])): r["lost"] for r in rows}
    assert lost == {(0, 1): "", (0, 2): "", (1, 1): "", (1, 2): "colour:front", (2, 1): "", (2, 2): ""}
    why = list(csv.DictReader((out / "explain.csv").open()))
    assert [(w["frame"], w["robot"], w["stage"], w["mark"]) for w in why] == [("1", "2", "colour", "front")]
    text = capsys.readouterr().out
    assert "robot 1: 0 frames" in text and "robot 2: 1 frames (colour:front 1)" in text


def test_track_without_explain_keeps_the_spec_columns(tmp_path):
    from visform.apps.cli import main
    from visform.session.track import POSES_HEADER

    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), _frame())
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)}
                                              for r in ROBOTS]}))
    assert main(["track", str(folder), "--markers", str(markers), "--out", str(tmp_path / "out")]) == 0
    header = next(csv.reader((tmp_path / "out" / "poses.csv").open()))
    assert tuple(header) == POSES_HEADER and not (tmp_path / "out" / "explain.csv").exists()
