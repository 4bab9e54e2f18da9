"""The tracker on frames drawn by the independent generator `visform.vision.synthetic`
(exact supersampled coverage, truth in pixels): the tracker's accuracy targets under
varied colours, sizes, lighting, noise and clutter; distractors, occlusion,
shared colours, the frame edge and re-acquisition."""

from __future__ import annotations

import numpy as np
import pytest

from visform.apps.evaluate import score, track_all
from visform.vision import synthetic as sy
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker, wrap

PALETTE = [(220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60), (230, 120, 30),
           (200, 50, 200), (40, 200, 210)]


def pick_colours(rng, n, shared_front=False):
    if shared_front:
        return [(PALETTE[0], PALETTE[1 + i]) for i in range(n)]
    return sy.colour_pairs(rng, PALETTE, n)


def robots(colours):
    return [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(colours)]


def run(seed, n=3, size=(640, 480), frames=40, look=sy.RobotLook(), shared_front=False,
        distractors=0, texture=0.0, **effects):
    rng = np.random.default_rng(seed)
    colours = pick_colours(rng, n, shared_front)
    uv, hd = sy.trajectories(rng, size, n, frames, border=look.body_length)
    background = sy.floor(size, texture=texture, rng=rng)
    if distractors:
        sy.draw_distractors(background, rng, distractors, PALETTE, look)
    frames_ = sy.render_sequence(uv, hd, colours, background, look, rng, **effects)
    d, u, h, _ = track_all(Tracker(robots(colours), size), frames_)
    return score(d, u, h, uv, hd, np.ones(d.shape, bool))


def check(m, pos_median, pos_p95, head_p95, head_median=None):
    assert m["recall"] >= 0.995
    assert m["false_detections"] == 0
    assert m["id_switches"] == 0
    assert m["pos_err_px"]["median"] <= pos_median
    assert m["pos_err_px"]["p95"] <= pos_p95
    assert m["heading_err_deg"]["p95"] <= head_p95
    if head_median is not None:
        assert m["heading_err_deg"]["median"] <= head_median


# The tracker's accuracy targets (README): clean median 0.15 px, p95 0.4 px, heading median 0.5 deg, p95 1.5 deg.
CLEAN = dict(pos_median=0.15, pos_p95=0.4, head_p95=1.5, head_median=0.5)
# ... noisy, compressed or cluttered: median 0.3 px, p95 1.0 px, heading p95 3 deg.
NOISY = dict(pos_median=0.3, pos_p95=1.0, head_p95=3.0)
# Single-frame checks on clean frames: every detection within 0.3 px and 1 deg,
# below the clean p95 targets (0.4 px, 1.5 deg); 3 px is the spec's match radius.
TIGHT_PX = 0.3
TIGHT_RAD = np.radians(1.0)
MATCH_PX = 3.0


@pytest.mark.parametrize("seed,kw", [
    (1, {}),
    (2, {"look": sy.RobotLook().scaled(0.6)}),                       # smaller robots (higher camera)
    (3, {"look": sy.RobotLook().scaled(1.8)}),                       # larger robots
    (4, {"gain": 0.55, "gradient": 0.35}),                           # dim light with a ramp
    (5, {"gain": 1.2}),                                              # bright light
    (6, {"texture": 15.0}),                                          # textured floor
    (8, {"n": 6, "tint": (1.12, 1.0, 0.85)}),                        # warm light, six robots
    (9, {"n": 6, "tint": (0.88, 1.0, 1.12), "gain": 0.8}),           # cool, dimmer light
], ids=["nominal", "small", "large", "dim-ramp", "bright", "texture", "warm", "cool"])
def test_clean_accuracy(seed, kw):
    check(run(seed, **kw), **CLEAN)


@pytest.mark.slow
def test_clean_accuracy_hd_ten_robots():
    check(run(7, n=10, size=(1280, 720), frames=25), **CLEAN)


@pytest.mark.parametrize("seed,kw", [
    (11, {"noise": 6.0, "blur": 0.8, "gradient": 0.3, "jpeg": 75}),
    (12, {"noise": 4.0, "jpeg": 60, "distractors": 40, "texture": 10.0}),
    (13, {"noise": 8.0, "gain": 0.7, "look": sy.RobotLook().scaled(0.8)}),
], ids=["noise-blur-ramp-jpeg", "jpeg-clutter", "strong-noise-dim"])
def test_noisy_accuracy(seed, kw):
    check(run(seed, **kw), **NOISY)


def test_shared_front_colours_close_together():
    # six robots with one front colour, driving in a tight group (grid cell ~ 45 px)
    size = (260, 180)
    rng = np.random.default_rng(21)
    colours = pick_colours(rng, 6, shared_front=True)
    uv, hd = sy.trajectories(rng, size, 6, 40, speed=1.0, border=30)
    frames = sy.render_sequence(uv, hd, colours, sy.floor(size))
    d, u, h, _ = track_all(Tracker(robots(colours), size), frames)
    check(score(d, u, h, uv, hd, np.ones(d.shape, bool)), **CLEAN)


@pytest.mark.parametrize("start", [0.0, 0.7, 2.0])
def test_reversed_twins_are_resolved_by_forward_motion(start):
    # robot 1 (red, yellow) and robot 2 (yellow, red) look alike up to 180 deg in a
    # single frame; once they have driven forwards (2 px/frame, spacing 16 px) the
    # ids must be right and stay right, whatever the first guess was
    size = (320, 240)
    colours = [(PALETTE[0], PALETTE[1]), (PALETTE[1], PALETTE[0])]
    tracker = Tracker(robots(colours), size)
    hd = np.array([start, start + 2.5])
    uv = np.array([[70.0, 60.0], [250.0, 180.0]])     # far apart: 50 px of driving cannot join them
    for k in range(25):
        hd = hd + 0.01
        uv = uv + 2.0 * np.column_stack([np.cos(hd), np.sin(hd)])
        frame = sy.floor(size)
        sy.draw_robots(frame, uv, hd, colours)
        d = tracker.update(frame)
        assert d.detected.all()
        if k >= 6:
            assert np.hypot(*(d.uv - uv).T).max() < TIGHT_PX, k
            assert np.abs(wrap(d.heading - hd)).max() < TIGHT_RAD, k


def test_distractors_and_a_fake_pair_are_never_reported():
    # robot 1 is absent; its two colours lie on the floor as lone bars at the robot's
    # bar spacing (no dark body between) and among 60 random marker-coloured objects
    size = (640, 480)
    rng = np.random.default_rng(31)
    look = sy.RobotLook()
    colours = [(PALETTE[0], PALETTE[1]), (PALETTE[2], PALETTE[3]), (PALETTE[0], PALETTE[3])]
    background = sy.floor(size)
    sy.draw_distractors(background, rng, 60, PALETTE, look)
    f, b = sy.bar_centres(np.array([[320.0, 240.0]]), np.array([0.4]), look)
    sy.fill(background, [(sy.rectangle(f[0], look.bar_width, look.bar_length, 0.4), PALETTE[0]),
                         (sy.rectangle(b[0], look.bar_width, look.bar_length, 0.4), PALETTE[1])])
    uv, hd = sy.trajectories(rng, size, 2, 30)
    frames = sy.render_sequence(uv, hd, colours[1:], background, look)
    d, u, h, _ = track_all(Tracker(robots(colours), size), frames)
    assert not d[:, 0].any()
    m = score(d[:, 1:], u[:, 1:], h[:, 1:], uv, hd, np.ones((30, 2), bool))
    assert m["recall"] == 1.0 and m["false_detections"] == 0


def test_fully_occluded_robot_is_not_reported_and_comes_back():
    size = (400, 300)
    colours = [(PALETTE[0], PALETTE[1]), (PALETTE[2], PALETTE[3])]
    n_frames = 40
    uv = np.array([[[100.0 + 2 * k, 150.0], [300.0, 80.0 + k]] for k in range(n_frames)])
    hd = np.array([[0.0, 1.2] for _ in range(n_frames)])
    tracker = Tracker(robots(colours), size)
    hidden = range(15, 25)
    for k in range(n_frames):
        frame = sy.floor(size)
        sy.draw_robots(frame, uv[k], hd[k], colours)
        if k in hidden:       # a grey box over robot 1 only
            sy.fill(frame, [(sy.rectangle(uv[k, 0], 50, 50, 0.0), (90, 80, 70))])
        d = tracker.update(frame)
        assert d.detected[1]
        assert d.detected[0] == (k not in hidden), k
        if d.detected[0]:
            assert np.hypot(*(d.uv[0] - uv[k, 0])) < TIGHT_PX


@pytest.mark.parametrize("hidden_px", [4.0, 7.0])
def test_partly_occluded_bar_is_rebuilt_from_its_partner(hidden_px):
    # a grey box hides the end of the front bar (4 or 7 px of its 20 px); the
    # raw centroid would be off by about hidden_px / 4 and the heading by degrees
    size = (300, 200)
    colours = [(PALETTE[0], PALETTE[1])]
    tracker = Tracker(robots(colours), size)
    uv, hd = np.array([[150.0, 100.0]]), np.array([0.3])
    look = sy.RobotLook()
    for k in range(8):
        uv = uv + [1.0, 0.5]
        frame = sy.floor(size)
        sy.draw_robots(frame, uv, hd, colours)
        if k >= 4:
            f, _ = sy.bar_centres(uv, hd, look)
            n = np.array([-np.sin(hd[0]), np.cos(hd[0])])
            end = f[0] + n * (look.bar_length / 2 - hidden_px / 2 + 3)
            sy.fill(frame, [(sy.rectangle(end, 12, hidden_px + 6, hd[0]), (90, 80, 70))])
        d = tracker.update(frame)
        assert d.detected[0], k
        assert np.hypot(*(d.uv[0] - uv[0])) < TIGHT_PX, k
        assert abs(d.heading[0] - hd[0]) < TIGHT_RAD, k


def test_robot_leaving_and_reentering_the_frame():
    size = (320, 240)
    colours = [(PALETTE[0], PALETTE[1]), (PALETTE[2], PALETTE[4])]
    look = sy.RobotLook()
    us = np.concatenate([np.arange(250.0, 360.0, 3.0), np.arange(360.0, 250.0, -3.0)])
    tracker = Tracker(robots(colours), size)
    for k, u in enumerate(us):
        uv = np.array([[u, 120.0 + 0.3 * k], [80.0, 60.0]])
        hd = np.array([0.05, -1.0])
        frame = sy.floor(size)
        sy.draw_robots(frame, uv, hd, colours, look)
        d = tracker.update(frame)
        assert d.detected[1]
        body_in = u + look.body_length / 2 + 2 < size[0]
        body_out = u - look.body_length / 2 - 1 > size[0]
        if body_in:           # fully inside, also just after re-entering
            assert d.detected[0], (k, u)
            assert np.hypot(*(d.uv[0] - uv[0])) < TIGHT_PX
        if body_out:
            assert not d.detected[0], (k, u)
        if d.detected[0]:     # anything reported near the edge is still the right robot
            assert np.hypot(*(d.uv[0] - uv[0])) < MATCH_PX


@pytest.mark.parametrize("heading", [0.0, 0.6, np.pi / 2, 2.8])
def test_robot_first_seen_cut_by_the_edge(heading):
    # the front bar is partly outside the frame from the first frame on; the cut
    # bar is completed from its partner, and tracking goes on as it drives in
    size = (320, 240)
    colours = [(PALETTE[0], PALETTE[1])]
    look = sy.RobotLook()
    tracker = Tracker(robots(colours), size)
    f_dir = np.array([np.cos(heading), np.sin(heading)])
    centre = np.array([160.0, 120.0])
    # distance from the centre along the heading to the last pixel centre inside
    with np.errstate(divide="ignore"):
        t = np.where(f_dir > 1e-9, (np.array(size) - 1 - centre) / f_dir,
                     np.where(f_dir < -1e-9, -centre / f_dir, np.inf))
    start = centre + f_dir * (t.min() - look.spacing / 2)    # front bar centre on the edge
    for k in range(6):
        uv = (start - f_dir * 1.5 * k)[None]
        frame = sy.floor(size)
        sy.draw_robots(frame, uv, np.array([heading]), colours, look)
        d = tracker.update(frame)
        assert d.detected[0], k
        assert np.hypot(*(d.uv[0] - uv[0])) < TIGHT_PX, k
        assert abs(wrap(d.heading[0] - heading)) < TIGHT_RAD, k


def test_reacquisition_after_a_jump():
    size = (640, 480)
    colours = [(PALETTE[0], PALETTE[1]), (PALETTE[3], PALETTE[2])]
    tracker = Tracker(robots(colours), size)
    uv = np.array([[100.0, 100.0], [500.0, 380.0]])
    hd = np.array([0.3, 2.5])
    for k in range(6):
        if k == 3:            # robot 1 is lifted and put down far away, turned round
            uv[0], hd[0] = [480.0, 120.0], -2.0
        frame = sy.floor(size)
        sy.draw_robots(frame, uv, hd, colours)
        d = tracker.update(frame)
        assert d.detected.all(), k
        assert np.hypot(*(d.uv - uv).T).max() < TIGHT_PX


def test_detections_are_nan_where_not_detected_and_shapes():
    size = (200, 150)
    tracker = Tracker(robots([(PALETTE[0], PALETTE[1]), (PALETTE[2], PALETTE[3])]), size)
    frame = sy.floor(size)
    sy.draw_robots(frame, np.array([[100.0, 75.0]]), np.array([1.0]), [(PALETTE[0], PALETTE[1])])
    d = tracker.update(frame)
    assert d.detected.tolist() == [True, False]
    assert d.uv.shape == (2, 2) and d.heading.shape == (2,)
    assert np.isnan(d.uv[1]).all() and np.isnan(d.heading[1])
    assert abs(d.heading[0] - 1.0) < np.radians(0.5)


def test_rejects_bad_robot_lists_and_frames():
    with pytest.raises(ValueError):
        Tracker(robots([(PALETTE[0], PALETTE[1]), (PALETTE[0], PALETTE[1])]), (100, 100))
    with pytest.raises(ValueError):
        Tracker(robots([(PALETTE[0], PALETTE[0])]), (100, 100))
    t = Tracker(robots([(PALETTE[0], PALETTE[1])]), (100, 80))
    with pytest.raises(ValueError):
        t.update(np.zeros((100, 80, 3), np.uint8))


def test_same_frames_same_result():
    a, b = run(41, frames=10), run(41, frames=10)
    assert a == b
