"""The tracker on frames of the project's renderer (`visform.camera.render`), in
scenes no one tuned on: camera poses, resolutions, lighting, noise and JPEG,
clutter and occluders. Truth is the renderer's labels (projected centre and
heading, visibility); bounds are the tracker's accuracy targets."""

from __future__ import annotations

import numpy as np
import pytest

from visform.apps.evaluate import score, track_all
from visform.camera import homography as hg
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec, Occluder
from visform.common.specs import MarkerGeometry
from visform.vision import synthetic as sy
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker

PALETTE = [(220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60), (230, 120, 30),
           (200, 50, 200), (40, 200, 210)]

# tracker accuracy targets (see tests/test_vision_tracker.py)
CLEAN = dict(pos_median=0.15, pos_p95=0.4, head_median=0.5, head_p95=1.5)
NOISY = dict(pos_median=0.3, pos_p95=1.0, head_median=None, head_p95=3.0)


def world_motion(rng, camera: CameraSpec, n: int, frames: int, speed: float = 0.003,
                 turn: float = 0.03):
    """Poses (F, n, 3): robots start on a jittered grid of image points well inside
    the view (so they stay apart), drive at `speed` m/frame, turning at up to
    `turn` rad/frame."""
    w, h = camera.size
    cols = int(np.ceil(np.sqrt(n * w / h)))
    rows = int(np.ceil(n / cols))
    gu = (np.arange(cols) + 0.5) / cols * 0.8 * w + 0.1 * w
    gv = (np.arange(rows) + 0.5) / rows * 0.8 * h + 0.1 * h
    uv = np.array([(u, v) for v in gv for u in gu])[:n]
    xy = hg.unproject(camera.homography(), uv + rng.uniform(-0.05, 0.05, (n, 2)) * [w / cols, h / rows])
    phi = rng.uniform(-np.pi, np.pi, n)
    rate = rng.uniform(-turn, turn, n)
    out = np.empty((frames, n, 3))
    for k in range(frames):
        out[k] = np.column_stack([xy, phi])
        phi = phi + rate
        xy = xy + speed * np.column_stack([np.cos(phi), np.sin(phi)])
    return out


def run(seed, camera=CameraSpec(), effects=EffectsSpec(), n=3, frames=40, markers=MarkerGeometry(),
        fps=30.0):
    rng = np.random.default_rng(seed)
    colours = sy.colour_pairs(rng, PALETTE, n)
    poses = world_motion(rng, camera, n, frames)
    r = Renderer(camera, markers, colours, effects, seed)
    images = [r.render(p, k / fps).copy() for k, p in enumerate(poses)]
    labels = [r.labels(p, k / fps) for k, p in enumerate(poses)]
    uv, hd, vis = (np.array([lab[i] for lab in labels]) for i in range(3))
    tracker = Tracker([MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(colours)], camera.size)
    d, u, h, _ = track_all(tracker, images)
    return score(d, u, h, uv, hd, vis)


def check(m, pos_median, pos_p95, head_median, head_p95):
    assert m["visible"] > 0
    assert m["recall"] >= 0.995, m
    assert m["false_detections"] == 0, m
    assert m["id_switches"] == 0, m
    assert m["pos_err_px"]["median"] <= pos_median, m
    assert m["pos_err_px"]["p95"] <= pos_p95, m
    assert m["heading_err_deg"]["p95"] <= head_p95, m
    if head_median is not None:
        assert m["heading_err_deg"]["median"] <= head_median, m


@pytest.mark.parametrize("seed,camera", [
    (1, CameraSpec()),
    (2, CameraSpec(tilt_deg=20.0, yaw_deg=35.0, position=(0.1, -0.3))),
    (3, CameraSpec(width=320, height_px=240, focal_px=320.0, yaw_deg=-70.0)),
    (4, CameraSpec(height=2.2, yaw_deg=180.0)),
], ids=["nominal", "tilted-yawed", "low-res", "high-turned"])
def test_clean_renderer_frames(seed, camera):
    check(run(seed, camera), **CLEAN)


@pytest.mark.slow
def test_clean_hd_ten_robots():
    check(run(5, CameraSpec(width=1280, height_px=720, focal_px=1000.0, tilt_deg=10.0), n=10, frames=25),
          **CLEAN)


def test_other_marker_geometry():
    # wider, shorter bars further apart than the default the acquisition prior comes from
    m = MarkerGeometry(body_length=0.09, body_width=0.07, bar_length=0.04, bar_width=0.02, bar_offset=0.027)
    check(run(6, markers=m), **CLEAN)


@pytest.mark.parametrize("seed,effects", [
    (11, EffectsSpec(noise_sigma=5.0, blur_sigma=0.8, gradient=0.3, vignette=0.3, jpeg_quality=70)),
    (12, EffectsSpec(brightness_amplitude=0.3, brightness_period=1.0, gradient=-0.4, noise_sigma=3.0)),
    (13, EffectsSpec(distractors=40, floor="texture", noise_sigma=3.0, jpeg_quality=80)),
], ids=["noise-blur-light-jpeg", "flicker-ramp", "clutter-texture"])
def test_noisy_renderer_frames(seed, effects):
    check(run(seed, effects=effects), **NOISY)


def test_occluders_hide_robots_without_false_detections():
    occ = (Occluder(size=(140.0, 140.0), start=(-140.0, 60.0), velocity=(500.0, 120.0)),
           Occluder(size=(90.0, 200.0), start=(640.0, 150.0), velocity=(-400.0, 0.0)))
    m = run(21, effects=EffectsSpec(occluders=occ), frames=45)
    assert m["visible"] < 3 * 45             # the occluders did hide robots
    check(m, **CLEAN)
