"""Lens models (camera/lens.py) and the renderer's distorted frames and labels."""

import numpy as np
import pytest

from visform.camera import homography as hg
from visform.camera import lens as ln
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec, Occluder
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker

K = ln.intrinsics(900.0, (639.5, 359.5))
STANDARD = ("standard", np.array([-0.3, 0.1, 0.001, -0.0015, 0.0]))
FISHEYE = ("fisheye", np.array([0.05, 0.01, -0.002, 0.0005]))
SIZE = (1280, 720)
RED, YELLOW, BLUE, GREEN = (220, 40, 40), (235, 215, 40), (40, 90, 230), (40, 200, 60)
COLOURS = [(RED, YELLOW), (BLUE, YELLOW), (GREEN, YELLOW)]
WIDE = CameraSpec(width=1280, height_px=720, focal_px=900.0, height=1.6, distortion=(-0.3, 0.1, 0.001, -0.001, 0.0))
ALL = EffectsSpec(noise_sigma=3.0, blur_sigma=0.8, gradient=0.3, vignette=0.3, brightness_amplitude=0.1,
                  jpeg_quality=80, distractors=6,
                  occluders=(Occluder(size=(120.0, 90.0), start=(100.0, 300.0), velocity=(400.0, 0.0)),))


def _frame_points(rng, n=500):
    return rng.uniform([0, 0], [SIZE[0] - 1, SIZE[1] - 1], (n, 2))


@pytest.mark.parametrize("model,D", [STANDARD, FISHEYE], ids=["standard", "fisheye"])
def test_undistort_inverts_distort(model, D):
    """Raw -> ideal -> raw within 1e-6 px over the frame (the undistortion is
    iterated to convergence; OpenCV's default 5 steps are 0.13 px off here)."""
    raw = _frame_points(np.random.default_rng(1))
    back = ln.distort_points(K, D, model, ln.undistort_points(K, D, model, raw))
    assert np.abs(back - raw).max() < 1e-6


def test_standard_model_matches_the_formula():
    """Reference: OpenCV's documented radial-tangential formula, written out."""
    k1, k2, p1, p2, k3 = STANDARD[1]
    ideal = _frame_points(np.random.default_rng(2), 50)
    x, y = (ideal[:, 0] - K[0, 2]) / K[0, 0], (ideal[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    expected = np.column_stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])
    assert np.abs(ln.distort_points(K, STANDARD[1], "standard", ideal) - expected).max() < 1e-9


@pytest.mark.parametrize("model,D", [STANDARD, FISHEYE], ids=["standard", "fisheye"])
def test_poses_map_both_ways_and_headings_follow_lines(model, D):
    rng = np.random.default_rng(3)
    ideal = np.column_stack([_frame_points(rng, 200) * 0.8 + 120, rng.uniform(-np.pi, np.pi, 200)])
    raw = ln.distort_poses(K, D, model, ideal)
    back = ln.undistort_poses(K, D, model, raw)
    assert np.abs(back[:, :2] - ideal[:, :2]).max() < 1e-6
    assert np.abs(np.angle(np.exp(1j * (back[:, 2] - ideal[:, 2])))).max() < 1e-6
    # the raw heading is the tangent of the distorted image of the ideal line
    d = 1e-3 * np.column_stack([np.cos(ideal[:, 2]), np.sin(ideal[:, 2])])
    tangent = ln.distort_points(K, D, model, ideal[:, :2] + d) - ln.distort_points(K, D, model, ideal[:, :2] - d)
    assert np.abs(np.angle(np.exp(1j * (raw[:, 2] - np.arctan2(tangent[:, 1], tangent[:, 0]))))).max() < 1e-5


def test_pose_headings_are_in_minus_pi_to_pi_and_nan_rows_stay_nan():
    """Spec convention (-pi, pi]: a pose heading -pi on the principal row of a
    camera whose principal point is at v = 0 maps its -+ 0.5 px finite difference
    to (-1 px, -1.2e-16 px), whose atan2 is -pi; it must come back as +pi. A
    pose with a NaN stays NaN and leaves the others as they are alone."""
    K0, D0 = ln.intrinsics(900.0, (639.5, 0.0)), np.zeros(5)
    on_axis = np.array([[400.0, 0.0, -np.pi], [400.0, 0.0, np.pi]])
    for mapped in (ln.undistort_poses(K0, D0, "standard", on_axis), ln.distort_poses(K0, D0, "standard", on_axis)):
        assert np.all(mapped[:, 2] == np.pi)
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    poses = np.array([[300.0, 200.0, 0.3], [np.nan, 100.0, 0.0], [1000.0, 600.0, -2.0]])
    got = ln.undistort_poses(K, D, "standard", poses)
    assert np.isnan(got[1, :2]).all()
    assert np.array_equal(got[[0, 2]], ln.undistort_poses(K, D, "standard", poses[[0, 2]]))


@pytest.mark.parametrize("coefficients,message", [
    ([float("nan"), 0, 0, 0, 0], "finite"),
    ([-0.3, 0.0, 0.0, 0.0, 0.0], "one-to-one"),      # r_d = r (1 - 0.3 r^2) folds before the corner
    ([1e5, 0, 0, 0, 0], "absurd"),
    ([0.1, 0.0, 0.0, 0.0], "5 coefficients"),
])
def test_bad_coefficients_are_input_errors(coefficients, message):
    t = Table({"width": 1280, "height_px": 720, "focal_px": 900.0, "distortion": coefficients}, "s.toml: camera")
    with pytest.raises(InputError, match=message):
        CameraSpec.from_table(t)


def test_no_distortion_is_the_pinhole_path():
    cam = CameraSpec.from_table(Table({"width": 640, "height_px": 480}, "s.toml: camera"))
    assert cam.lens() is None
    r = Renderer(cam, MarkerGeometry(), COLOURS, EffectsSpec(), 1)
    assert r._Hc is r.H and r._csize == r.size


@pytest.mark.parametrize("effects", [EffectsSpec(), ALL], ids=["clean", "all"])
def test_distorted_fast_frames_equal_the_full_frame_pipeline(effects):
    """The per-rectangle remap gives the same pixels as remapping the whole canvas."""
    rng = np.random.default_rng(4)
    fast = Renderer(WIDE, MarkerGeometry(), COLOURS, effects, 5, [-1.5, 1.5, -1.5, 1.5])
    ref = Renderer(WIDE, MarkerGeometry(), COLOURS, effects, 5, [-1.5, 1.5, -1.5, 1.5])
    H = WIDE.homography()
    for k in range(4):
        uv = rng.uniform([-100, -60], [1380, 780], (3, 2))       # some beyond the frame's edge
        pose = np.column_stack([hg.unproject(H, uv), rng.uniform(-np.pi, np.pi, 3)])
        a = fast.render(pose, k / 30)
        b = ref.render_reference(pose, k / 30)
        assert np.array_equal(a, b)


def test_tracker_finds_robots_at_their_distorted_labels():
    """Labels are the lens's image of the true centre and heading: the tracker,
    which knows nothing of the lens, finds the bars there (clean frames, robots
    all over a 1280x720 view whose corners move 190 px). Bounds: the clean
    tracker bounds of the datasets (median 0.15 px, 0.5 deg), p95 0.3 px."""
    rng = np.random.default_rng(5)
    r = Renderer(WIDE, MarkerGeometry(), COLOURS, EffectsSpec(), 1, [-1.5, 1.5, -1.5, 1.5])
    tracker = Tracker([MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(COLOURS)], WIDE.size)
    H = WIDE.homography()
    pos, head, shift = [], [], []
    for k in range(16):
        ideal = np.column_stack([rng.uniform(-120, 1400, 3), rng.uniform([-80, 200, 420], [300, 480, 800])])
        pose = np.column_stack([hg.unproject(H, ideal), rng.uniform(-np.pi, np.pi, 3)])
        uv, heading, visible = r.labels(pose, k / 30)
        det = tracker.update(r.render(pose, k / 30))
        ok = det.detected & visible
        pos += list(np.linalg.norm(det.uv[ok] - uv[ok], axis=1))
        head += list(np.abs(np.angle(np.exp(1j * (det.heading[ok] - heading[ok])))))
        shift += list(np.linalg.norm(uv[ok] - ideal[ok], axis=1))
    assert len(pos) > 30 and max(shift) > 60        # the check reaches strongly distorted places
    assert np.median(pos) < 0.15 and np.percentile(pos, 95) < 0.3
    assert np.degrees(np.median(head)) < 0.5
