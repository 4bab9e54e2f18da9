"""Colours that hold across the field and clutter that is thin: the light's
colour measured on the floor and divided out, pale classes told from white
and grey by their hue, and long thin things (poles) touching a tag left out of
the isolation test. Seeded synthetic frames from the renderer, post-processed
with a known light ramp and a drawn pole."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.specs import MarkerGeometry
from visform.vision.colours import ColourClasses, MarkerColours, classify, estimate_light
from visform.vision.tracker import Tracker, TrackerParams
from visform.vision.tracker_setup import tracker_options

CAMERA = CameraSpec(width=640, height_px=480, focal_px=800.0, height=1.6)    # 500 px/m
HALVES = MarkerGeometry(model="halves", body_length=0.075, body_width=0.075, tag_length=0.065,
                        tag_width=0.065, heading_offset=-90.0)
PALE_YELLOW, LIGHT_CYAN, MAGENTA = (245, 238, 165), (150, 225, 235), (225, 60, 200)
COLOURS = [(PALE_YELLOW, LIGHT_CYAN), (MAGENTA, LIGHT_CYAN)]
FIELD = EffectsSpec(field="vss", floor_colour=(20, 45, 50))      # dark blue-green, white lines, a ball
ROBOTS = [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(COLOURS)]


def ramp_gains(size, warm, dim):
    """BGR gains (h, w, 3) of a light warm at the left edge and cool at the right
    (red x 1 + warm/2 .. 1 - warm/2, blue the other way) that also dims from 1 to
    1 - dim left to right."""
    w, h = size
    t = np.broadcast_to((np.arange(w) / (w - 1) - 0.5)[None, :], (h, w))
    bright = 1.0 - dim * (t + 0.5)
    return np.stack([bright * (1 + warm * t), bright, bright * (1 - warm * t)], axis=-1)


def lit(frame, gains):
    return np.clip(frame * gains, 0, 255).astype(np.uint8)


def scene(seed):
    """Two robots at seeded random poses on the field: renderer, frame, labels."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.4, 0.4, 2), rng.uniform(-3, 3, 2)])
    r = Renderer(CAMERA, HALVES, COLOURS, FIELD, seed, arena=[-0.7, 0.7, -0.5, 0.5])
    frame = r.render(poses, 0.0).copy()
    uv, _, _ = r.labels(poses)
    return frame, uv, rng


def tracker(**params):
    return Tracker(ROBOTS, CAMERA.size, params=TrackerParams(**params),
                   **tracker_options(HALVES, CAMERA.homography(), CAMERA.size))


def score(frames_and_labels, tol=1.0, **params):
    """Found within `tol` px of the label (default: the datasets' position bar,
    1 px), and detections farther off."""
    found = wrong = total = 0
    for frame, uv in frames_and_labels:
        d = tracker(**params).update(frame)
        err = np.hypot(*(d.uv - uv).T)
        found += int(np.count_nonzero(d.detected & (err <= tol)))
        wrong += int(np.count_nonzero(d.detected & ~(err <= tol)))
        total += len(uv)
    return found / total, wrong


def test_light_field_measures_a_colour_temperature_ramp_on_the_floor():
    # the field under a warm-to-cool ramp (+/-20 % red and blue) dimming 2:1; the measured
    # correction times the applied gains is the same colour everywhere (the applied ramp,
    # relative to its mean): within 3 % per channel over the field
    frame, _, _ = scene(0)
    gains = ramp_gains(CAMERA.size, 0.4, 0.5)
    light = estimate_light(lit(frame, gains))
    assert light is not None
    u, v = np.meshgrid(np.arange(60, 580, 40.0), np.arange(40, 440, 40.0))
    at = np.column_stack([u.ravel(), v.ravel()])
    applied = gains[at[:, 1].astype(int), at[:, 0].astype(int)]
    chroma = applied / np.exp(np.log(applied).mean(axis=1, keepdims=True))     # brightness left alone
    balanced = chroma * np.exp(light.log_gain(at))
    np.testing.assert_allclose(balanced / balanced.mean(axis=0), 1.0, atol=0.03)


@pytest.mark.parametrize("seed", range(3))
def test_even_light_and_a_two_coloured_floor_are_not_corrected(seed):
    # no ramp: nothing to correct; the field's green rail and its darker
    # surround (not the light) are not taken for one either
    frame, _, _ = scene(seed)
    assert estimate_light(frame) is None
    big = cv2.resize(frame, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    surround = np.full((480, 640, 3), (12, 14, 12), np.uint8)
    surround[20:460, 20:620] = (40, 180, 60)                   # rail
    surround[40:440, 40:600] = cv2.resize(big, (560, 400))     # field
    assert estimate_light(surround) is None


def test_pale_classes_are_told_from_white_and_grey_by_hue():
    cc = ColourClasses((PALE_YELLOW, LIGHT_CYAN, MAGENTA))
    lut = cc.lut(clutter=True)
    bgr = lambda c: np.array([np.clip(np.array(c[::-1], float), 0, 255)], np.uint8)   # noqa: E731
    white = np.array([235.0, 235.0, 235.0])
    for k, c in ((1, PALE_YELLOW), (2, LIGHT_CYAN)):
        for paleness in (0.0, 0.3, 0.5):               # the mark mixed with white: paler, same hue
            for gain in (0.5, 1.0):
                px = bgr(gain * ((1 - paleness) * np.array(c) + paleness * white))
                assert classify(px, lut)[0] == k, (c, paleness, gain)
    # white and grey under a tint of up to 5 % per channel (what the light correction
    # leaves), and tinted poles of other hues, are no mark class
    for grey in (240.0, 150.0):
        for tint in ((1.05, 1.0, 0.95), (0.95, 1.0, 1.05), (1.0, 1.05, 0.95), (1.05, 1.05, 0.95)):
            assert classify(bgr(grey * np.array(tint)), lut)[0] == 0, (grey, tint)
    for pole in ((170, 110, 60), (100, 100, 170), (60, 140, 60)):
        assert classify(bgr(pole), lut)[0] not in (1, 2, 3), pole


def test_pale_marks_under_a_tinted_ramp_are_found_and_white_lines_stay_white():
    # 12 seeded scenes: pale yellow and magenta tags sharing a light cyan half, on a
    # dark field with white lines, under a warm-to-cool ramp dimming 2:1. Without the
    # light correction robots are missed; with it every one is found within 1 px
    # and nothing else is reported
    gains = ramp_gains(CAMERA.size, 0.4, 0.5)
    shots = [(lit(f, gains), uv) for f, uv, _ in (scene(seed) for seed in range(12))]
    recall, wrong = score(shots)
    assert recall == 1.0 and wrong == 0
    assert score(shots, light_every=0)[0] < 0.9
    # the warm end's white lines: not pale yellow once the light is divided out
    frame, uv = shots[0]
    t = tracker()
    t.update(frame)
    plain = classify(frame, t.lut)
    seen = classify(t.light.correct(frame, 1), t.lut)
    lines = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) > 150
    far = np.ones(lines.shape, bool)
    for c in uv:
        cv2.circle(far.view(np.uint8), (int(c[0]), int(c[1])), 30, 0, -1)
    assert np.count_nonzero(plain[lines & far] == 1) > 100              # the test's premise
    assert np.count_nonzero(seen[lines & far] == 1) <= 5


def pole(frame, a, b, width, rgb):
    out = frame.copy()
    p = np.rint(np.array([a, b], float) * 16).astype(int)
    cv2.line(out, tuple(p[0]), tuple(p[1]), rgb[::-1], int(width), cv2.LINE_AA, 4)
    return out


def poled(seeds, width, off):
    """Scenes with a long orange pole (a bright colour of no class: CLUTTER) over robot
    1's body, along its tag's edge (`off` px from its centre, the tag is 32.5 px
    wide), at a seeded random angle."""
    out = []
    for seed in seeds:
        frame, uv, rng = scene(seed)
        a = rng.uniform(0, 2 * np.pi)
        f = np.array([np.cos(a), np.sin(a)])
        c = uv[0] + off * np.array([-f[1], f[0]])
        out.append((pole(frame, c - 400 * f, c + 400 * f, width, (220, 120, 40)), uv))
    return out


def test_a_pole_along_a_tag_is_not_another_robots_tag():
    # 20 seeded scenes, a 9-px pole over robot 1's body touching its tag's edge: counted as
    # clutter it rejects robot 1 in several scenes (measured: 6 of 20); as a thin thing, in
    # at most 3 (measured 3: the pole then hides part of the tag). Positions within 2.5 px
    # (measured at most 2.1 px: the pole's blurred edge hides a pixel's strip of the tag).
    # Without the rule, recall 34/40 with robots drawn at 4x supersampling, 35/40 at 2x:
    # the rule must still find more
    shots = poled(range(20), 9, 18)
    recall, wrong = score(shots, tol=2.5)
    assert recall >= 37 / 40 and wrong == 0
    off = score(shots, tol=2.5, thin_width=0.0)[0]
    assert off <= 35 / 40 and off < recall


def test_another_designs_compact_patch_still_fails_the_isolation_test():
    # a 22-px square of a colour of no class (CLUTTER: another design's third patch)
    # over the tag's side rejects the pair; a 5-px strip of about its area there does not
    frame, uv, _ = scene(0)
    t = tracker()
    t.update(frame)
    assert t.tracked.all()
    along = np.array([np.cos(t.pose[0, 2]), np.sin(t.pose[0, 2])])
    ci, cj = (t.pose[0, :2] + sign * t.geom[0, 0] / 2 * along for sign in (1.0, -1.0))
    ci, cj, k = ci[None], cj[None], t.cls[:1]
    assert t._isolated(frame, ci, cj, k[:, 0], k[:, 1])[0]
    centre = t.pose[0, :2] + 14 * np.array([-along[1], along[0]])      # on the tag's side
    turn = np.array([along, [-along[1], along[0]]])
    square = np.array([[-11, -11], [11, -11], [11, 11], [-11, 11]], float) @ turn
    patch = frame.copy()
    cv2.fillPoly(patch, [np.rint(centre + square).astype(np.int32)], (170, 100, 100))
    assert not t._isolated(patch, ci, cj, k[:, 0], k[:, 1])[0]
    strip = pole(frame, centre - 48 * along, centre + 48 * along, 5, (100, 100, 170))
    assert t._isolated(strip, ci, cj, k[:, 0], k[:, 1])[0]

