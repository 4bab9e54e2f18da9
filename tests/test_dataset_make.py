"""`visform dataset make` and the shipped datasets: labels agree with the frames
by an independent colour measurement (io/dataset_make.py, datasets/)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.dataset_make import Wander
from visform.camera import homography as hg
from visform.camera.effects import occluder_box, occluder_centre
from visform.camera.poles import pushing_poles
from visform.io.dataset import read_dataset
from visform.sim import scenario

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "datasets" / "specs"
SHIPPED = ["clean", "noisy", "shared-front", "occlusion", "distractors", "hd", "vss-dots", "vss-halves",
           "dots-apart", "vss-dots-video", "halves-poles"]
POLES = {"halves-poles": 10}       # `--poles N` of the set's command line (datasets/README.md)
# the colour's displacement by a 4:2:0 round trip decoded by OpenCV, px: a chroma
# sample sited on the even column shows over columns 2k and 2k+1 (+0.5 px)
CHROMA_SHIFT = {"left": (0.5, 0.0), "center": (0.0, 0.0), "topleft": (0.5, 0.5)}


_CHROMA = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.array([[np.sqrt(2)], [np.sqrt(6)]])


def bar_measurement(frame, uv, heading, scale, front_rgb, back_rgb, window=None, body_rgb=None):
    """Centre and heading of a robot measured from its two colour bars alone.
    Window: the inside of the robot's dark body (75 x 65 mm box inset by 1 mm),
    placed by the label and split across its heading into a front and a back
    half.  A pixel's amount of a bar colour is its chromatic part (RGB minus
    grey, a 2-vector) projected on that colour's: linear in the bar coverage,
    zero on the grey body, scaled but not turned by lighting gain, vignetting
    and brightness.  The amounts' centroids give the bar centres; their
    midpoint the centre, back to front the heading.  `window`: other half
    sizes (along, across) of the window, px.  With `body_rgb`, the amounts are
    unmixed instead: each pixel's chroma less the body's, solved for the
    front's and back's (a 2 x 2 system) over the whole window -- for marks
    whose chroma is not far from opposite (pale colours, where the
    projections would count one mark in the other)."""
    c, s = np.cos(heading), np.sin(heading)
    half_along, half_across = window or (0.0365 * scale, 0.0315 * scale)
    r = int(np.ceil(np.hypot(half_along, half_across))) + 1
    u0, v0 = int(round(uv[0])), int(round(uv[1]))
    h, w = frame.shape[:2]
    x0, y0, x1, y1 = max(u0 - r, 0), max(v0 - r, 0), min(u0 + r + 1, w), min(v0 + r + 1, h)
    v, u = np.mgrid[y0:y1, x0:x1].astype(float)
    along = (u - uv[0]) * c + (v - uv[1]) * s
    inside = (np.abs(along) <= half_along) & (np.abs(-(u - uv[0]) * s + (v - uv[1]) * c) <= half_across)
    chroma = frame[y0:y1, x0:x1, ::-1].astype(float) @ _CHROMA.T              # (h, w, 2)
    if body_rgb is not None:
        basis = np.column_stack([_CHROMA @ (np.array(c, float) - body_rgb) for c in (front_rgb, back_rgb)])
        mix = (chroma - _CHROMA @ np.array(body_rgb, float)) @ np.linalg.inv(basis).T      # (h, w, 2)
    centres = []
    for k, (rgb, half) in enumerate(((front_rgb, along > 0), (back_rgb, along < 0))):
        if body_rgb is not None:
            a = np.clip(mix[..., k], 0.0, None) * inside
        else:
            d = _CHROMA @ np.array(rgb, float)
            a = np.clip(chroma @ d / (d @ d), 0.0, None) * (inside & half)
        a = np.where(a > 0.2 * a.max(), a, 0.0)          # drop the noise floor of the dark body
        if a.sum() <= 0:
            return None
        centres.append(np.array([np.sum(a * u), np.sum(a * v)]) / a.sum())
    f, b = centres
    return (f + b) / 2, np.arctan2(f[1] - b[1], f[0] - b[0])


def _near_turned(o, t, uv, reach):
    """Whether the turned occluder (a pole) `o` comes within `reach` px of uv at time t."""
    c = occluder_centre(o, t)
    if c is None:
        return False
    a = np.radians(o.angle)
    d = np.subtract(uv, c)
    along, across = d[0] * np.cos(a) + d[1] * np.sin(a), -d[0] * np.sin(a) + d[1] * np.cos(a)
    return np.hypot(max(abs(along) - o.size[0] / 2, 0.0), max(abs(across) - o.size[1] / 2, 0.0)) < reach


def colour_beside(frame, uv, heading, half, ring=(1.5, 5.0), chroma=40.0):
    """Whether a strongly coloured pixel (chroma above `chroma` levels) lies in
    the ring `ring` px beyond the square of half sizes `half` (px) around uv:
    another tag, a rail or the ball, whose colour blur and 4:2:0 bleed into the window."""
    c, s = np.cos(heading), np.sin(heading)
    r = int(np.ceil(np.hypot(*half) + ring[1])) + 1
    u0, v0 = int(round(uv[0])), int(round(uv[1]))
    h, w = frame.shape[:2]
    x0, y0, x1, y1 = max(u0 - r, 0), max(v0 - r, 0), min(u0 + r + 1, w), min(v0 + r + 1, h)
    v, u = np.mgrid[y0:y1, x0:x1].astype(float)
    a = np.abs((u - uv[0]) * c + (v - uv[1]) * s) - half[0]
    b = np.abs(-(u - uv[0]) * s + (v - uv[1]) * c) - half[1]
    out = np.maximum(a, b)
    band = (out > ring[0]) & (out <= ring[1])
    amount = np.linalg.norm(frame[y0:y1, x0:x1, ::-1].astype(float) @ _CHROMA.T, axis=-1)
    return bool(np.any(amount[band] > chroma))


def label_errors(ds, frames, occluders=(), chroma_shift=(0.0, 0.0), window_m=None, body_rgb=None):
    """Centre (px) and heading (deg) errors of the labels against bar_measurement,
    for every visible robot whose body lies wholly in the frame and clear of the
    occluders (a partly hidden bar moves its centroid), poles included. The
    measured centre is first moved back by `chroma_shift` (px), where a 4:2:0
    codec displaced the colour. `window_m`: the window's half sizes (along,
    across) in metres, each grown by 1.5 px (default bar_measurement's), and
    then robots with colour beside that window are left out too;
    `body_rgb`: unmix the marks' colours (see bar_measurement)."""
    H = np.array(ds.meta["homography"])
    colours = {r.id: (r.front, r.back) for r in ds.robots}
    L = ds.labels
    centre_err, heading_err = [], []
    for i in frames:
        img = ds.frame(i)
        t = i / ds.fps
        boxes = [b for b in (occluder_box(o, t) for o in occluders if not o.angle) if b is not None]
        poles = [o for o in occluders if o.angle]
        for k in range(L.rows(i).start, L.rows(i).stop):
            xy = np.array([[L.x[k], L.y[k]]])
            scale = hg.local_scale(H, xy, np.array([L.theta[k]]))[0]
            reach = 0.05 * scale + 2                           # body half-diagonal plus blur, px
            u, v = L.u[k], L.v[k]
            if not L.visible[k] or not (reach <= u <= ds.width - reach and reach <= v <= ds.height - reach):
                continue
            if any(b[0] - reach < u < b[2] + reach and b[1] - reach < v < b[3] + reach for b in boxes):
                continue
            if any(_near_turned(o, t, (u, v), reach) for o in poles):
                continue
            window = None if window_m is None else (window_m[0] * scale + 1.5, window_m[1] * scale + 1.5)
            if window is not None and colour_beside(img, (u, v), L.heading[k], window):
                continue
            got = bar_measurement(img, (u, v), L.heading[k], scale, *colours[int(L.robot[k])], window, body_rgb)
            assert got is not None, f"frame {i} robot {L.robot[k]}: bars not found"
            centre_err.append(np.hypot(got[0][0] - chroma_shift[0] - u, got[0][1] - chroma_shift[1] - v))
            heading_err.append(abs(np.degrees(np.angle(np.exp(1j * (got[1] - L.heading[k]))))))
    return np.array(centre_err), np.array(heading_err)


def test_wander_is_seeded_bounded_and_smooth():
    a = Wander.random(4, np.random.default_rng(3), u_max=6.0)
    b = Wander.random(4, np.random.default_rng(3), u_max=6.0)
    t = np.linspace(0, 20, 2001)
    ua = np.array([a(x) for x in t])
    assert np.array_equal(ua, np.array([b(x) for x in t]))
    assert ua.shape == (2001, 4, 2) and np.abs(ua).max() <= 6.0
    # slope bound: sum of 2 pi f A over the tones (each motor gets half of u+ +/- u-)
    bound = np.max(np.sum(2 * np.pi * a.freq * a.amp, axis=(1, 2)))
    assert np.abs(np.diff(ua, axis=0)).max() / 0.01 <= bound + 1e-9
    # robots drive mostly forwards and turn both ways
    common = ua.sum(axis=2)
    assert (common > 0).mean() > 0.8 and (np.diff(ua, axis=2) > 0).any() and (np.diff(ua, axis=2) < 0).any()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("make") / "ds"
    assert main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(out), "--frames", "12"]) == 0
    return out


def test_make_writes_a_readable_dataset_with_true_labels(small):
    ds = read_dataset(small)
    s = scenario.load(str(SPECS / "clean.toml"))
    assert ds.n_frames == 12 and (ds.width, ds.height, ds.fps) == (640, 480, 15.0)
    assert [(r.id, r.front, r.back) for r in ds.robots] == [(r.id, r.front, r.back) for r in s.robots]
    assert np.allclose(ds.homography, s.camera.homography())
    L = ds.labels
    assert len(L) == 12 * 3 and L.x is not None
    # frame 0 shows the scenario's start poses; labels project the world pose
    assert np.allclose(np.column_stack([L.x[:3], L.y[:3], L.theta[:3]]), [r.pose for r in s.robots], atol=1e-6)
    H = s.camera.homography()
    xy = np.column_stack([L.x, L.y])
    assert np.allclose(np.column_stack([L.u, L.v]), hg.project(H, xy), atol=1e-4)
    assert np.allclose(np.angle(np.exp(1j * (L.heading - hg.project_heading(H, xy, L.theta)))), 0, atol=1e-6)
    # robots move: 12 frames at 15 fps of the wander pattern
    assert np.all(np.hypot(*(xy[-3:] - xy[:3]).T) > 0.01)
    # clean frames: the bars' colour centroids give the label to 0.1 px, 0.75 degree
    # (measured on all of datasets/clean: 0.05 px, 0.42 deg at most)
    centre, heading = label_errors(ds, range(12))
    assert len(centre) >= 20 and centre.max() < 0.1 and heading.max() < 0.75


def test_same_seed_same_dataset_other_seed_differs(small, tmp_path):
    again = tmp_path / "again"
    assert main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(again), "--frames", "12"]) == 0
    assert (again / "labels.csv").read_bytes() == (small / "labels.csv").read_bytes()
    assert (again / "frames" / "000011.png").read_bytes() == (small / "frames" / "000011.png").read_bytes()
    other = tmp_path / "other"
    assert main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(other), "--frames", "12",
                 "--seed", "99"]) == 0
    assert (other / "labels.csv").read_bytes() != (small / "labels.csv").read_bytes()


def test_effect_options_override_the_scenario(tmp_path):
    out = tmp_path / "fx"
    args = ["dataset", "make", str(SPECS / "clean.toml"), "--out", str(out), "--frames", "3",
            "--noise", "4", "--blur", "1", "--gradient", "-0.2", "--vignette", "0.1", "--brightness", "0.1",
            "--jpeg", "70", "--distractors", "5", "--occluders", "2", "--floor", "texture", "--seed", "5"]
    assert main(args) == 0
    meta = json.loads((out / "meta.json").read_text())
    fx = meta["generator"]["effects"]
    assert (fx["noise_sigma"], fx["blur_sigma"], fx["gradient"], fx["vignette"], fx["brightness_amplitude"],
            fx["jpeg_quality"], fx["distractors"], fx["occluders"], fx["floor"]) == \
        (4.0, 1.0, -0.2, 0.1, 0.1, 70, 5, 2, "texture")
    assert meta["generator"]["seed"] == 5
    frame = read_dataset(out).frame(0)
    assert frame.astype(float).std() > 5             # textured, noisy, not the plain floor


@pytest.mark.parametrize("extra,message", [
    (["--gradient", "2"], "--gradient: must be <= 0.9"),
    (["--noise", "-1"], "--noise: must be >= 0"),
    (["--floor", "nowhere.png"], "nowhere.png: no such image file"),
    (["--crf", "20"], "--crf and --chroma-location need a codec"),
    (["--codec", "mp4v", "--crf", "20"], "--codec mp4v goes through OpenCV's VideoWriter"),
    (["--codec", "h264", "--crf", "60"], "--crf: must be <= 51"),
    (["--veil", "1.2"], "--veil: must be <= 0.9"),
], ids=["gradient", "noise", "floor", "crf-alone", "mp4v-crf", "crf-range", "veil"])
def test_bad_options_exit_2(tmp_path, capsys, extra, message):
    code = main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(tmp_path / "x"),
                 "--frames", "2"] + extra)
    assert code == 2 and message in capsys.readouterr().err


def test_codec_passes_whole_frames_through_4_2_0_and_keeps_the_labels(small, tmp_path):
    """--codec h264 --crf 18: the same labels byte for byte; each frame the clean
    render within a few levels (measured mean 1.05-1.07) but not identical; the
    colour of every visible robot's bars moved by the siting's closed form
    (+0.5 px in u, see test_camera_codec), its luma not."""
    pytest.importorskip("av")
    out = tmp_path / "video"
    assert main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(out), "--frames", "12",
                 "--codec", "h264", "--crf", "18"]) == 0
    assert (out / "labels.csv").read_bytes() == (small / "labels.csv").read_bytes()
    fx = json.loads((out / "meta.json").read_text())["generator"]["effects"]
    assert (fx["codec"], fx["codec_crf"], fx["chroma_location"]) == ("h264", 18, "left")
    video, clean = read_dataset(out), read_dataset(small)
    for i in (0, 6, 11):
        d = np.abs(video.frame(i).astype(int) - clean.frame(i))
        assert 0 < d.mean() < 2.0
    shifted, _ = label_errors(video, range(12), chroma_shift=(0.5, 0.0))
    unshifted, _ = label_errors(video, range(12))
    assert np.median(shifted) < 0.15 < 0.35 < np.median(unshifted)      # measured 0.08 and 0.46 px


def test_poles_and_light_options_reach_the_renderer(tmp_path):
    out = tmp_path / "poles"
    assert main(["dataset", "make", str(SPECS / "clean.toml"), "--out", str(out), "--frames", "20",
                 "--poles", "3", "--tint", "0.3", "--veil", "0.2"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    fx = meta["generator"]["effects"]
    assert (fx["tint"], fx["veil"]) == (0.3, 0.2) and fx["poles"] >= 3 * 8 - 4 and fx["occluders"] == fx["poles"]
    ds = read_dataset(out)
    # poles never cover marks: every robot whose centre is in view is visible
    L = ds.labels
    inside = (L.u > 25) & (L.u < ds.width - 25) & (L.v > 25) & (L.v < ds.height - 25)
    assert L.visible[inside].all()


def test_unknown_scenario_exits_2(tmp_path, capsys):
    assert main(["dataset", "make", "no-such", "--out", str(tmp_path / "x")]) == 2
    assert "neither a built-in" in capsys.readouterr().err


def test_floor_image_relative_to_the_scenario_file(tmp_path):
    img = np.full((120, 160, 3), (60, 120, 180), np.uint8)
    cv2.rectangle(img, (20, 20), (140, 100), (200, 200, 200), -1)
    cv2.imwrite(str(tmp_path / "floor.png"), img)
    text = (SPECS / "clean.toml").read_text().replace(
        "[effects]", '[effects]\nfloor = "floor.png"')
    (tmp_path / "s.toml").write_text(text)
    out = tmp_path / "ds"
    assert main(["dataset", "make", str(tmp_path / "s.toml"), "--out", str(out), "--frames", "1"]) == 0
    frame = read_dataset(out).frame(0)
    # the arena's corner region shows the image's border colour (BGR 60, 120, 180)
    assert np.all(np.abs(frame[5, 5].astype(int) - (60, 120, 180)) <= 2)


# -- the shipped datasets --------------------------------------------------------

def test_shipped_datasets_fit_in_28_mb():
    """19.4 MB for the nine sets without video, 7.6 MB for the two through a codec."""
    total = sum(p.stat().st_size for name in SHIPPED for p in (ROOT / "datasets" / name).rglob("*")
                if p.is_file())
    assert total <= 28e6


# Tolerances: the independent measurement's own errors over every frame of each
# set (sharp sets: <= 0.085 px and 0.42 deg; `noisy`, where noise 3 and JPEG q75
# disturb the chroma: 0.27 px, 1.8 deg) with some margin.  A labels file one
# frame off would show as ~3 px and ~5 deg on the moving robots.
@pytest.mark.parametrize("name,tol_px,tol_deg,robots", [
    ("clean", 0.15, 0.75, 3), ("noisy", 0.5, 3.0, 4), ("shared-front", 0.15, 0.75, 5),
    ("occlusion", 0.15, 0.75, 4), ("distractors", 0.15, 0.75, 4), ("hd", 0.15, 0.75, 9),
    # marker models (the window splits the marks as it does bars; their own errors over every
    # frame: vss-dots 0.12 px 0.46 deg, vss-halves 0.06 px 0.66 deg, dots-apart's 7-px dots
    # under noise and JPEG 0.43 px 2.5 deg)
    ("vss-dots", 0.25, 1.0, 3), ("vss-halves", 0.15, 1.2, 3), ("dots-apart", 0.7, 4.0, 4),
    # through H.264 4:2:0, measured after taking off the closed-form chroma shift (+0.5 px in u;
    # without it the medians are 0.46 and 0.50 px); their own errors over every frame:
    # vss-dots-video 0.19 px 1.2 deg; halves-poles (unmixed, 20-px tags, an isoluminant magenta
    # half and pale ones whose chroma the codec quantises) 0.48 px 6.4 deg, medians 0.15 px 1.2 deg
    ("vss-dots-video", 0.3, 2.0, 3), ("halves-poles", 0.7, 8.0, 3),
])
def test_shipped_dataset_labels_agree_with_frames(name, tol_px, tol_deg, robots):
    ds = read_dataset(ROOT / "datasets" / name)
    assert 30 <= ds.n_frames <= 60 and len(ds.robots) == robots
    assert len(ds.labels) == ds.n_frames * robots
    s = scenario.load(str(SPECS / f"{name}.toml"))
    occluders = s.effects.occluders + _poles(ds, s, POLES.get(name, 0))
    shift = CHROMA_SHIFT[s.effects.chroma_location] if s.effects.codec in ("h264", "hevc") else (0.0, 0.0)
    sample = [0, ds.n_frames // 3, 2 * ds.n_frames // 3, ds.n_frames - 1]
    centre, heading = label_errors(ds, sample, occluders, shift, **_measure(name, s.markers))
    assert len(centre) >= robots
    assert centre.max() < tol_px and heading.max() < tol_deg
    assert np.median(centre) < 0.4 * tol_px and np.median(heading) < 0.5 * tol_deg


def _measure(name, m):
    """label_errors' window and unmixing for a set: the tag of `halves-poles` fills
    the body (the window is the body, grown) and its pale halves' chroma is near
    the cyan's opposite (unmixed)."""
    if name != "halves-poles":
        return {}
    return {"window_m": (m.body_length / 2, m.body_width / 2), "body_rgb": m.body_colour}


def _poles(ds, s, count):
    """The set's poles, made again as `dataset make --poles` made them, from the labels' world poses."""
    if not count:
        return ()
    L = ds.labels
    poses = np.column_stack([L.x, L.y, L.theta]).reshape(ds.n_frames, -1, 3)
    return pushing_poles(np.array(ds.meta["homography"]), s.markers, poses, np.arange(ds.n_frames) / ds.fps,
                         count, (ds.width, ds.height), np.random.default_rng([s.seed, 4]))


def test_shipped_sets_have_what_their_names_say():
    fronts = [r.front for r in read_dataset(ROOT / "datasets" / "shared-front").robots]
    assert len(fronts) >= 4 and len(set(fronts)) == 1
    hd = read_dataset(ROOT / "datasets" / "hd")
    assert (hd.width, hd.height) == (1280, 720) and len(hd.robots) >= 8
    occ = read_dataset(ROOT / "datasets" / "occlusion").labels
    assert 0.05 < 1 - occ.visible.mean() < 0.6              # some robots hidden, not most
    for name in SHIPPED:
        assert (ROOT / "datasets" / "specs" / f"{name}.toml").is_file()
        assert f"datasets/specs/{name}.toml" in (ROOT / "datasets" / "README.md").read_text()
