"""Homography maths: round trips, exact headings, J_v and J_phi (camera/homography.py)."""

import numpy as np
import pytest

from visform.camera import homography as hg
from visform.camera.spec import CameraSpec

# Camera poses: straight down, yawed, tilted, tilted and yawed off-centre, and a
# given matrix (a generic projective map).
CAMERAS = {
    "down": CameraSpec(),
    "yaw37": CameraSpec(yaw_deg=37.0),
    "tilt25": CameraSpec(tilt_deg=25.0, height=1.2),
    "tilt-40-yaw-120": CameraSpec(tilt_deg=-40.0, yaw_deg=-120.0, position=(0.3, -0.2), height=2.0,
                                  focal_px=800.0, principal=(300.0, 260.0)),
    "matrix": CameraSpec(matrix=np.array([[410.0, 25.0, 320.0], [-12.0, -395.0, 240.0], [0.05, 0.11, 1.0]])),
}


def _floor_points(H, rng, k=200):
    """Random world points seen inside the frame (640x480)."""
    uv = rng.uniform([0, 0], [639, 479], size=(k, 2))
    return hg.unproject(H, uv)


@pytest.mark.parametrize("name", CAMERAS)
def test_point_round_trip(name):
    H = CAMERAS[name].homography()
    rng = np.random.default_rng(1)
    xy = _floor_points(H, rng)
    # there and back: pure float arithmetic, 1e-9 m is the brief's bound
    assert np.max(np.abs(hg.unproject(H, hg.project(H, xy)) - xy)) < 1e-9
    uv = rng.uniform([0, 0], [639, 479], size=(200, 2))
    assert np.max(np.abs(hg.project(H, hg.unproject(H, uv)) - uv)) < 1e-9


@pytest.mark.parametrize("name", CAMERAS)
def test_heading_round_trip_and_finite_difference(name):
    H = CAMERAS[name].homography()
    rng = np.random.default_rng(2)
    xy = _floor_points(H, rng)
    phi = rng.uniform(-np.pi, np.pi, len(xy))
    heading = hg.project_heading(H, xy, phi)
    back = hg.unproject_heading(H, hg.project(H, xy), heading)
    assert np.max(np.abs(np.angle(np.exp(1j * (back - phi))))) < 1e-9
    # independent check: direction to the image of a point 1 um ahead (central
    # difference; its error is O(h^2) ~ 1e-12 rad)
    h = 1e-6
    step = h * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    d = hg.project(H, xy + step) - hg.project(H, xy - step)
    assert np.max(np.abs(np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - heading))))) < 1e-7
    assert np.all((heading > -np.pi) & (heading <= np.pi))


@pytest.mark.parametrize("name", CAMERAS)
def test_jacobians_match_finite_differences(name):
    H = CAMERAS[name].homography()
    rng = np.random.default_rng(3)
    xy = _floor_points(H, rng, 50)
    phi = rng.uniform(-np.pi, np.pi, len(xy))
    h = 1e-6
    t = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    # J_v: image distance per metre along the heading (central difference)
    jv = np.linalg.norm(hg.project(H, xy + h * t) - hg.project(H, xy - h * t), axis=1) / (2 * h)
    assert np.allclose(hg.local_scale(H, xy, phi), jv, rtol=1e-6)
    # J_phi: change of image heading per radian of world heading at a fixed point
    dphi = 1e-6
    a = hg.project_heading(H, xy, phi + dphi) - hg.project_heading(H, xy, phi - dphi)
    jphi = np.angle(np.exp(1j * a)) / (2 * dphi)
    assert np.allclose(hg.heading_rate_scale(H, xy, phi), jphi, rtol=1e-5)


def test_straight_down_camera_closed_forms():
    # f = 600 px at 1.5 m: 400 px/m everywhere; v runs along -y, so the image
    # heading is -phi and J_phi = -1 (closed form for a mirror-free scale map + flip).
    cam = CameraSpec(focal_px=600.0, height=1.5)
    H = cam.homography()
    xy = np.array([[0.0, 0.0], [0.3, -0.2]])
    phi = np.array([0.4, 2.0])
    assert np.allclose(hg.project(H, xy), [[319.5, 239.5], [319.5 + 120, 239.5 + 80]])
    assert np.allclose(hg.project_heading(H, xy, phi), -phi)
    assert np.allclose(hg.local_scale(H, xy, phi), 400.0)
    assert np.allclose(hg.heading_rate_scale(H, xy, phi), -1.0)


def test_heading_of_pi_is_folded_into_half_open_interval():
    H = CameraSpec().homography()
    # world heading 0 maps to image heading -0 -> 0; world pi maps to image -pi -> +pi
    out = hg.project_heading(H, np.zeros((2, 2)), np.array([0.0, np.pi]))
    assert out[0] == pytest.approx(0.0) and out[1] == pytest.approx(np.pi)
