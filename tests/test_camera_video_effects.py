"""The effects that make renders look like recorded video (camera/effects.py,
camera/raster.py, camera/poles.py, camera/render.py): a colour-temperature
tint ramp, a white veil growing to the edges, turned occluders (poles), and
poles that follow robots touching their marks."""

from dataclasses import replace

import numpy as np
import pytest

from visform.camera import effects as fx
from visform.camera import homography as hg
from visform.camera.poles import CLEARANCE_PX, GAP_PX, mark_outlines, pushing_poles
from visform.camera.raster import band_coverage, mark_samples
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec, Occluder
from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table

CAMERA = CameraSpec()                      # 640 x 480, 400 px/m
MARKERS = MarkerGeometry()
FLOOR = (100, 110, 120)                    # RGB, mid grey-blue: room for gain and veil
RED, YELLOW = (220, 40, 40), (235, 215, 40)
POSES = np.array([[-0.3, -0.2, 0.3], [0.2, 0.15, 2.0]])


def _renderer(effects, colours=((RED, YELLOW), (RED, YELLOW))):
    return Renderer(CAMERA, MARKERS, list(colours), replace(effects, floor_colour=FLOOR), seed=3)


def test_tint_ramps_red_against_blue_across_the_frame():
    """Closed form: floor * (1 + tint s) in red, * (1 - tint s) in blue, s = -1/2 .. +1/2
    along the ramp; green unchanged. The ramp's direction is random: read it back from
    the red/blue ratio's extremes, which must sit at opposite frame sides."""
    tint = 0.4
    frame = _renderer(EffectsSpec(tint=tint)).render(np.zeros((0, 3)), 0.0).astype(float)
    b, g, r = frame[..., 0], frame[..., 1], frame[..., 2]
    assert np.all(np.abs(g - FLOOR[1]) <= 0.5)                    # green: no gain at all
    s_red = (r / FLOOR[0] - 1) / tint                             # = s where it is red
    s_blue = (1 - b / FLOOR[2]) / tint                            # = s again from blue
    # rounding to whole levels: 0.5 / (100 * 0.4) = 0.0125 in s
    assert np.abs(s_red - s_blue).max() < 0.03
    assert s_red.min() == pytest.approx(-0.5, abs=0.02) and s_red.max() == pytest.approx(0.5, abs=0.02)


def test_veil_adds_white_growing_to_the_edges_over_floor_and_marks():
    """Closed form: + 255 veil e grey levels, e = mean of (2u/W)^2 and (2v/H)^2 from
    the centre (0 there, 1/2 at mid-edges, 1 at corners); a mark's fully covered pixel
    gets the same veil as the floor beside it (the veil lies over everything)."""
    veil = 0.3
    r = _renderer(EffectsSpec(veil=veil))
    frame = r.render(POSES, 0.0).astype(float)
    floor = np.array(FLOOR[::-1], float)
    w, h = CAMERA.size
    # the pixels nearest the centre (e < 1e-5), the middle of the left edge (e ~ 1/2), two corners
    for (u, v), e in (((319, 239), 0.0), ((0, 239), 0.5), ((0, 0), 1.0), ((w - 1, h - 1), 1.0)):
        assert frame[v, u] == pytest.approx(np.minimum(floor + 255 * veil * e, 255), abs=0.6)
    # the front bar's centre pixel: its own colour plus the veil of its place
    H = CAMERA.homography()
    centre = hg.project(H, POSES[:1, :2] + MARKERS.bar_offset * np.array([[np.cos(0.3), np.sin(0.3)]]))[0]
    u, v = np.round(centre).astype(int)
    e = (((u - (w - 1) / 2) / ((w - 1) / 2)) ** 2 + ((v - (h - 1) / 2) / ((h - 1) / 2)) ** 2) / 2
    want = np.minimum(np.array(RED[::-1], float) + 255 * veil * e, 255)
    assert frame[v, u] == pytest.approx(want, abs=1.0)


def test_veil_makes_marks_near_the_corners_paler():
    """Saturation (max - min) / max of a bar's centre pixel by a corner: red
    (220, 40, 40) is 0.82; under a veil, the closed form from the pixel's e
    (each channel + 255 veil e, clipped at 255), to 0.01."""
    poses = np.array([[-0.68, 0.48, 0.0]])
    def saturation(effects):
        f = Renderer(CAMERA, MARKERS, [(RED, YELLOW)], replace(effects, floor_colour=FLOOR), seed=3)
        frame = f.render(poses, 0.0).astype(float)
        c = hg.project(CAMERA.homography(), poses[:, :2] + [[MARKERS.bar_offset, 0.0]])
        u, v = np.round(c[0]).astype(int)
        px = frame[v, u]
        return (px.max() - px.min()) / px.max(), u, v
    assert saturation(EffectsSpec())[0] == pytest.approx(180 / 220, abs=0.01)
    got, u, v = saturation(EffectsSpec(veil=0.4))
    w, h = CAMERA.size
    e = (((u - (w - 1) / 2) / ((w - 1) / 2)) ** 2 + ((v - (h - 1) / 2) / ((h - 1) / 2)) ** 2) / 2
    assert e > 0.6                                             # it is by the corner
    want = np.minimum(np.array(RED, float) + 255 * 0.4 * e, 255)
    assert got == pytest.approx((want.max() - want.min()) / want.max(), abs=0.01)
    assert got < 0.65


def test_band_coverage_area_and_centroid_are_the_rectangle_s():
    """A 200 x 4 px rectangle at 0.4 rad, centre (100.3, 80.7): coverage sums to its area
    (within 0.5 %) and its centroid is the centre (within 0.02 px)."""
    cov = band_coverage((100.3, 80.7), 0.4, 200.0, 4.0, (0, 0, 200, 160)).astype(float)
    v, u = np.mgrid[0:160, 0:200]
    assert cov.sum() == pytest.approx(800.0, rel=5e-3)
    assert (cov * u).sum() / cov.sum() == pytest.approx(100.3, abs=0.02)
    assert (cov * v).sum() / cov.sum() == pytest.approx(80.7, abs=0.02)


def test_a_turned_occluder_is_the_axis_aligned_one_turned_by_90_degrees():
    """Occluder (60 x 20, angle 90) covers what (20 x 60, angle 0) covers: the same frame
    within 1 level (the band's coverage is exact on axis-aligned edges) and the same labels."""
    uv = hg.project(CAMERA.homography(), POSES[:1, :2])[0]
    box = Occluder(size=(20.0, 60.0), start=tuple(uv + (3.0, 0.0)), colour=(150, 150, 146))
    pole = replace(box, size=(60.0, 20.0), angle=90.0)
    a, b = _renderer(EffectsSpec(occluders=(box,))), _renderer(EffectsSpec(occluders=(pole,)))
    fa, fb = a.render(POSES, 0.0).astype(int), b.render(POSES, 0.0).astype(int)
    assert np.abs(fa - fb).max() <= 1
    assert np.array_equal(a.labels(POSES)[2], b.labels(POSES)[2])


def test_a_pole_along_the_marks_hides_the_robot_one_across_the_body_does_not():
    """Labels' 3/4 rule with a turned occluder: a 10-px-wide pole lying along both bars
    covers well over a quarter of them (visible 0); one as wide lying across the body
    behind the back bar, clear of the marks, leaves them whole (visible 1)."""
    H = CAMERA.homography()
    phi = POSES[0, 2]
    f = np.array([np.cos(phi), np.sin(phi)])
    uv = hg.project(H, POSES[:1, :2])[0]
    heading = np.degrees(np.arctan2(-f[1], f[0]))          # image v is down
    along = Occluder(size=(300.0, 10.0), start=tuple(uv), angle=heading)
    behind_m = POSES[0, :2] - f * (MARKERS.bar_offset + MARKERS.bar_width / 2 + 0.004)
    across = Occluder(size=(300.0, 0.002 * 400), start=tuple(hg.project(H, behind_m[None])[0]),
                      angle=heading + 90.0)
    assert not _renderer(EffectsSpec(occluders=(along,))).labels(POSES)[2][0]
    assert _renderer(EffectsSpec(occluders=(across,))).labels(POSES)[2][0]


def test_occluder_angle_reads_from_the_table_and_is_checked():
    t = {"occluders": [{"size": [300.0, 4.0], "start": [10.0, 10.0], "angle": 30.0}]}
    assert EffectsSpec.from_table(Table(t, "s.toml: effects")).occluders[0].angle == 30.0
    t["occluders"][0]["angle"] = 400.0
    with pytest.raises(InputError, match="angle"):
        EffectsSpec.from_table(Table(t, "s.toml: effects"))


@pytest.mark.parametrize("table, words", [
    ({"codec": "vp8"}, "codec"),
    ({"codec": "mp4v", "chroma_location": "left"}, "mp4v"),
    ({"codec": "h264", "codec_crf": 70}, "codec_crf"),
    ({"veil": 1.5}, "veil"),
    ({"tint": -2.0}, "tint"),
])
def test_bad_video_effects_are_one_line(table, words):
    with pytest.raises(InputError, match=words):
        EffectsSpec.from_table(Table(table, "s.toml: effects"))


# -- poles that follow robots ------------------------------------------------------

def _wander(n_frames=40, seed=0):
    """Three robots on smooth random paths (600 px/m camera at 640 x 480)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 15.0
    start = rng.uniform([-0.3, -0.2, -np.pi], [0.3, 0.2, np.pi], (3, 3))
    speed = rng.uniform(0.05, 0.2, 3)
    turn = rng.uniform(-1.0, 1.0, 3)
    phi = start[:, 2] + turn * t[:, None]
    x = start[:, 0] + np.cumsum(speed * np.cos(phi) / 15.0, axis=0)
    y = start[:, 1] + np.cumsum(speed * np.sin(phi) / 15.0, axis=0)
    return t, np.stack([x, y, phi], axis=-1)


@pytest.mark.parametrize("markers", [
    MarkerGeometry(),
    MarkerGeometry(model="dots", front_radius=0.016, back_radius=0.016, heading_offset=90.0),
    MarkerGeometry(model="halves", tag_length=0.065, tag_width=0.062, heading_offset=-90.0),
], ids=["bars", "dots", "halves"])
def test_poles_touch_their_robot_s_marks_and_cover_no_mark(markers):
    """Independent of the placement's outline points: the marks' area samples
    (raster.mark_samples) are outside every pole, so the labels' fraction is whole;
    the pole's nearest own-mark sample is within the gap range plus the samples'
    spacing; no other robot's sample is within CLEARANCE_PX."""
    H = CAMERA.homography()
    times, poses = _wander()
    poles = pushing_poles(H, markers, poses, times, 8, CAMERA.size, np.random.default_rng(7))
    assert len(poles) >= 40                                   # 8 episodes of 8-20 frames, few dropped
    local = mark_samples(markers, (16, 32)).reshape(-1, 2)    # (along, across), back-to-front frame
    axis_off = np.radians(markers.heading_offset)
    renderer = Renderer(CAMERA, markers, [(RED, YELLOW)] * 3, EffectsSpec(occluders=poles), seed=1)
    touching = 0
    for k, t in enumerate(times):
        on = [o for o in poles if o.t_on <= t < o.t_off]
        if not on:
            continue
        a = poses[k, :, 2] - axis_off
        c, s = np.cos(a)[:, None], np.sin(a)[:, None]
        world = poses[k, :, None, :2] + np.stack([c * local[:, 0] - s * local[:, 1],
                                                  s * local[:, 0] + c * local[:, 1]], axis=-1)
        uv = hg.project(H, world.reshape(-1, 2)).reshape(3, -1, 2)
        for o in on:
            assert not fx.occluder_covers(o, t, uv.reshape(-1, 2)).any()
            d = _distance_to_pole(o, t, uv)                   # (3,) nearest sample per robot
            own = int(np.argmin(d))
            assert np.sort(d)[1] >= CLEARANCE_PX - 0.05
            # samples lie up to half a spacing (~0.3 px here) inside the outline
            touching += d[own] <= GAP_PX[1] + 0.6
        assert renderer.labels(poses[k], t)[2].all() or not _in_view(uv)
    assert touching >= 0.9 * len(poles)


def _distance_to_pole(o, t, uv):
    c = fx.occluder_centre(o, t)
    a = np.radians(o.angle)
    d = uv - np.asarray(c)
    along = np.abs(d[..., 0] * np.cos(a) + d[..., 1] * np.sin(a)) - o.size[0] / 2
    across = np.abs(-d[..., 0] * np.sin(a) + d[..., 1] * np.cos(a)) - o.size[1] / 2
    return np.hypot(np.maximum(along, 0), np.maximum(across, 0)).min(axis=-1)


def _in_view(uv):
    w, h = CAMERA.size
    return bool(np.all((uv[..., 0] > 2) & (uv[..., 0] < w - 3) & (uv[..., 1] > 2) & (uv[..., 1] < h - 3)))


def test_poles_are_seeded_and_reach_beyond_the_frame():
    H = CAMERA.homography()
    times, poses = _wander()
    a = pushing_poles(H, MARKERS, poses, times, 5, CAMERA.size, np.random.default_rng(2))
    b = pushing_poles(H, MARKERS, poses, times, 5, CAMERA.size, np.random.default_rng(2))
    assert a == b and a != pushing_poles(H, MARKERS, poses, times, 5, CAMERA.size, np.random.default_rng(3))
    w, h = CAMERA.size
    for o in a:
        far = np.asarray(o.start) + o.size[0] / 2 * np.array([np.cos(np.radians(o.angle)),
                                                              np.sin(np.radians(o.angle))])
        assert not (0 <= far[0] < w and 0 <= far[1] < h)      # the held end is out of view
        assert 3.0 <= o.size[1] <= 6.0


def test_mark_outlines_lie_on_the_marks_edges():
    """Bars: every outline point is on an edge of a bar (|along| = L/2 or |across| = W/2
    within 1e-9 m, seen at 400 px/m)."""
    H = CAMERA.homography()
    pts = mark_outlines(H, MARKERS, np.zeros((1, 3)))[0]
    world = hg.unproject(H, pts)
    x = np.abs(np.abs(world[:, 0]) - MARKERS.bar_offset)      # along the robot's x from each bar centre
    y = np.abs(world[:, 1])
    on_edge = np.isclose(x, MARKERS.bar_width / 2, atol=1e-9) | np.isclose(y, MARKERS.bar_length / 2, atol=1e-9)
    assert on_edge.all() and len(pts) > 100
