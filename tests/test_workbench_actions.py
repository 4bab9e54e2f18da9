"""Calibrate and check from the workbench: each calibration writes into
OUT/calibration.toml the table the command writes from the same clicks
(`visform calibrate colours` and `visform calibrate camera` run on the store's
files, compared table by table), with per-point, per-line and per-class
results for the page; the check tracks frames through that calibration, says
why a robot was not found, and scores labels as `visform eval` does."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.apps.cli import main
from visform.apps.workbench import actions
from visform.apps.workbench.frames import FrameStore
from visform.apps.workbench.store import Store
from visform.camera.homography import project
from visform.common.errors import InputError
from visform.common.tables import load_toml
from visform.io.dataset import read_dataset
from visform.sim import scenario
from visform.vision.explain import STAGES

ROOT = Path(__file__).resolve().parents[1]
NOISY = ROOT / "datasets" / "noisy"


def _same(a, b, path="") -> None:
    """Two TOML trees equal: ints and strings exactly, floats to 1e-9
    relative (one process, one code path, the same input)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(a), sorted(b))
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{k}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


@pytest.fixture()
def noisy(tmp_path):
    frames = FrameStore.open(str(NOISY), tmp_path / "out")
    return frames, Store.of(frames, tmp_path / "out"), read_dataset(NOISY)


def _click_robots(store, ds, frames=(0, 10, 20), sigma=1.5, seed=4):
    """Rough robot clicks: the labelled centres plus Gaussian noise (seeded)."""
    rng = np.random.default_rng(seed)
    for f in frames:
        rows = ds.labels.rows(f)
        for r, u, v, seen in zip(ds.labels.robot[rows], ds.labels.u[rows], ds.labels.v[rows],
                                 ds.labels.visible[rows]):
            if seen:
                du, dv = rng.normal(0.0, sigma, 2)
                store.apply("robots", {"op": "add", "item": {"frame": int(f), "robot": int(r), "u": float(u + du),
                                                              "v": float(v + dv)}})


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """Colours calibrated once on the noisy set's frames 0, 10, 20 (the slow
    step: the module's other tests copy its calibration file)."""
    out = tmp_path_factory.mktemp("calibrated") / "out"
    frames = FrameStore.open(str(NOISY), out)
    store = Store.of(frames, out)
    _click_robots(store, read_dataset(NOISY))
    return store, actions.calibrate(store, frames, "colours")


def test_colours_write_what_the_command_writes_with_masks_on_the_robots(calibrated, tmp_path):
    store, result = calibrated
    ds = read_dataset(NOISY)
    assert result["tables"] == ["colours"] and result["file"] == "calibration.toml"
    reference = tmp_path / "command.toml"
    assert main(["calibrate", "colours", str(NOISY), "--clicks", str(store.path("robots")),
                 "--out", str(reference)]) == 0
    _same(load_toml(reference), load_toml(store.calibration))
    fit = load_toml(store.calibration)["colours"]["fit"]
    assert [c["pixels"] for c in result["classes"]] == fit["pixels"][1:]
    assert [c["misclassified"] for c in result["classes"]] == pytest.approx(fit["misclassified"][1:], abs=1e-6)
    assert result["found"]["learned"] == result["found"]["of"] == 12          # 4 robots, 3 frames
    # each class's mask: over the marks of the robots wearing it (within 12 px of their
    # labelled centres: bars 10 px either side), hardly anywhere else (under 0.5 % of
    # the frame farther than 30 px from every robot)
    rows = ds.labels.rows(result["frame"])
    centres = np.column_stack([ds.labels.u[rows], ds.labels.v[rows]])
    vv, uu = np.mgrid[0:480, 0:640]
    dist = np.min([np.hypot(uu - u, vv - v) for u, v in centres], axis=0)
    for c in result["classes"]:
        png = cv2.imdecode(np.frombuffer(base64.b64decode(c["overlay_png"]), np.uint8), cv2.IMREAD_UNCHANGED)
        assert png.shape == (480, 640, 4)
        on = png[..., 3] > 0
        wearers = [int(r.split()[0]) for r in c["robots"]]
        for rid in wearers:
            k = list(ds.labels.robot[rows]).index(rid)
            near = np.hypot(uu - centres[k, 0], vv - centres[k, 1]) <= 12
            assert (on & near).sum() >= 10, (c["class"], rid)
        assert (on & (dist > 30)).mean() < 0.005


def test_colours_refuse_a_click_on_no_robot_and_write_nothing(noisy):
    frames, store, ds = noisy
    _click_robots(store, ds, frames=(0,))
    store.apply("robots", {"op": "add", "item": {"frame": 0, "robot": 1, "u": 5.0, "v": 5.0}})   # the corner
    with pytest.raises(InputError, match="robot 1") as e:
        actions.calibrate(store, frames, "colours")
    assert "\n" not in str(e.value) and not store.calibration.exists()


def test_homography_writes_what_the_command_writes_with_residuals(noisy, tmp_path):
    frames, store, ds = noisy
    H = ds.homography                                   # the dataset's true floor homography
    rng = np.random.default_rng(8)
    world = np.array([[x, y] for x in (-0.35, -0.1, 0.15, 0.4) for y in (-0.25, 0.0, 0.25)])
    image = project(H, world) + rng.normal(0.0, 0.3, world.shape)
    image[4] += (6.0, -5.0)                             # one misclick: RANSAC leaves it out
    store.apply("labels", {"op": "add", "item": {"frame": 2, "robot": 1, "visible": 0}})   # labelled before
    for (x, y), (u, v) in zip(world, image):
        store.apply("floor", {"op": "add", "item": {"x": float(x), "y": float(y), "u": float(u), "v": float(v)}})
    result = actions.calibrate(store, frames, "homography")
    reference = tmp_path / "command.toml"
    assert main(["calibrate", "camera", "--points", str(store.path("floor")), "--out", str(reference)]) == 0
    _same(load_toml(reference), load_toml(store.calibration))
    assert result["inliers"] == 11 and not result["points"][4]["inlier"]
    assert result["points"][4]["error_px"] > 5.0
    assert result["rms_px"] == pytest.approx(load_toml(store.calibration)["camera"]["reprojection_rms_px"],
                                             abs=1e-4)
    # the fit against the truth over the points' region: 11 points with 0.3 px click
    # noise leave the fit about 2 sigma off at the region's corners (measured 0.52 px
    # there, 0.06-0.4 px inside); bound 1 px
    fitted = np.array(result["homography"])
    grid = np.array([[x, y] for x in np.linspace(-0.35, 0.4, 6) for y in np.linspace(-0.25, 0.25, 5)])
    assert np.abs(project(fitted, grid) - project(H, grid)).max() < 1.0
    assert np.allclose(json.loads((store.labels_dir / "meta.json").read_text())["homography"], fitted)
    for p in result["points"]:                          # drawn where the fit puts the world point
        assert math.hypot(p["u"] - p["residual_px"][0] - p["projected"][0],
                          p["v"] - p["residual_px"][1] - p["projected"][1]) < 1e-6


def _to_polyline(p, curve) -> float:
    """Distance of point p from the polyline `curve` (k, 2)."""
    a, b = curve[:-1], curve[1:]
    t = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0.0, 1.0)
    return float(np.min(np.hypot(*(a + t[:, None] * (b - a) - p).T)))


@pytest.fixture()
def wide(tmp_path):
    """A 1280x720 frame of the wide-lens rig (k1 = -0.3); the lines and the
    floor points come from its true camera: straight floor lines are straight
    in ideal pixels, and the true lens distorts them into the raw frame."""
    s = scenario.load("wide-lens")
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "000000.png"), np.full((720, 1280, 3), 120, np.uint8))
    frames = FrameStore.open(str(folder), tmp_path / "out")
    return s, frames, Store.of(frames, tmp_path / "out")


def _floor_lines(s, rng, sigma=0.3):
    """Four floor lines near the view's edges, 9 points each, raw px with click noise."""
    H, lens = s.camera.homography(), s.camera.lens()
    ends = [((-1.2, -0.55), (1.2, -0.6)), ((-1.2, 0.6), (1.2, 0.55)), ((-1.15, -0.6), (-1.1, 0.6)),
            ((1.1, -0.6), (1.15, 0.6))]
    out = []
    for a, b in ends:
        t = np.linspace(0.0, 1.0, 9)[:, None]
        xy = np.array(a) + t * (np.array(b) - np.array(a))
        out.append(lens.distort(project(H, xy)) + rng.normal(0.0, sigma, (9, 2)))
    return out


def test_lens_writes_what_the_command_writes_and_straightens_the_lines(wide, tmp_path):
    s, frames, store = wide
    rng = np.random.default_rng(2)
    for k, pts in enumerate(_floor_lines(s, rng)):
        for u, v in pts:
            store.apply("lines", {"op": "add", "item": {"frame": 0, "line": k, "u": float(u), "v": float(v)}})
    H, lens = s.camera.homography(), s.camera.lens()
    world = np.array([[x, y] for x in (-1.0, -0.3, 0.3, 1.0) for y in (-0.5, 0.0, 0.5)])
    raw = lens.distort(project(H, world)) + rng.normal(0.0, 0.3, world.shape)
    for (x, y), (u, v) in zip(world, raw):
        store.apply("floor", {"op": "add", "item": {"x": float(x), "y": float(y), "u": float(u), "v": float(v)}})
    result = actions.calibrate(store, frames, "lens")
    reference = tmp_path / "command.toml"
    assert main(["calibrate", "camera", "--lines", str(store.path("lines")), "--image-size", "1280", "720",
                 "--points", str(store.path("floor")), "--out", str(reference)]) == 0
    _same(load_toml(reference), load_toml(store.calibration))
    assert result["note"] is None and result["homography"]["lens"]
    # straightness (plumb-line residuals, px): curved by the lens before, within the
    # click noise after (0.3 px noise: RMS under 0.6 px on every line)
    for line in result["lines"]:
        assert line["rms_before_px"] > 3.0 and line["rms_after_px"] < 0.6
        assert len(line["undistorted"]) == len(line["raw"]) == 9
        # the straight line drawn back on the raw frame passes through the clicks
        # (within 1 px: the 0.3 px click noise, and the chords of the 64-point polyline)
        curve = np.array(line["straight_raw"])
        assert max(_to_polyline(p, curve) for p in np.array(line["raw"])) < 1.0
    # k1 against the truth at the fit's focal length (k1 f^-2 is what the pixels fix)
    k1_true = -0.3 * (result["focal_px"] / 800.0) ** 2
    assert result["k1"] == pytest.approx(k1_true, rel=0.1)
    # the floor points then lie within 5 mm of where they are on the floor
    assert max(p["error_mm"] for p in result["homography"]["points"]) < 5.0


def test_lens_alone_keeps_what_it_may_and_refuses_to_leave_a_stale_homography(wide):
    """Lens then homography, as `calibrate camera` merges them: the lens alone
    goes into a file without a homography; the homography is then fitted
    through it and the plumb-line fit's keys stay. A lens alone over a file
    whose homography was fitted without it is refused (that homography would
    be wrong through the lens) and the file is left as it was."""
    s, frames, store = wide
    for k, pts in enumerate(_floor_lines(s, np.random.default_rng(3))):
        for u, v in pts:
            store.apply("lines", {"op": "add", "item": {"line": k, "u": float(u), "v": float(v)}})
    store.calibration.parent.mkdir(parents=True, exist_ok=True)
    result = actions.calibrate(store, frames, "lens")
    assert result["homography"] is None and result["note"] is None
    lens_table = load_toml(store.calibration)["camera"]
    assert "homography" not in lens_table and lens_table["image_size"] == [1280, 720]
    H, lens = s.camera.homography(), s.camera.lens()
    world = np.array([[x, y] for x in (-1.0, -0.3, 0.3, 1.0) for y in (-0.5, 0.0, 0.5)])
    for (x, y), (u, v) in zip(world, lens.distort(project(H, world))):
        store.apply("floor", {"op": "add", "item": {"x": float(x), "y": float(y), "u": float(u), "v": float(v)}})
    result = actions.calibrate(store, frames, "homography")
    assert result["lens"] and max(p["error_mm"] for p in result["points"]) < 5.0
    camera = load_toml(store.calibration)["camera"]
    kept = {k: v for k, v in lens_table.items() if k != "source"}     # source: now the floor points'
    assert {"line_rms_px", "fixed", "note"} <= set(kept)
    _same({k: camera[k] for k in kept}, kept)
    assert "homography" in camera and "kept the lens" in result["report"]
    # a homography fitted on raw pixels, then a lens alone: refused, nothing written
    text = ("[camera]\nhomography = [[500.0, 0.0, 640.0], [0.0, -500.0, 360.0], [0.0, 0.0, 1.0]]\n"
            "reprojection_rms_px = 0.2\n")
    store.calibration.write_text(text)
    store.apply("floor", {"op": "clear"})
    with pytest.raises(InputError, match="fitted through no lens and would be wrong through this one: click "
                                         "the floor points"):
        actions.calibrate(store, frames, "lens")
    assert store.calibration.read_text() == text


def test_roi_goes_into_the_calibration_and_check_says_who_is_outside(noisy):
    frames, store, ds = noisy
    for u, v in [(0, 0), (320, 0), (320, 479), (0, 479)]:             # the left half of the view
        store.apply("roi", {"op": "add", "item": {"u": u, "v": v}})
    result = actions.calibrate(store, frames, "roi")
    assert result["polygon"] == [[0, 0], [320, 0], [320, 479], [0, 479]]
    assert load_toml(store.calibration)["roi"]["polygon"] == result["polygon"]
    checked = actions.check(frames, {"calibration": str(store.calibration)}, [0], store)
    rows = ds.labels.rows(0)
    for r, u in zip(ds.labels.robot[rows], ds.labels.u[rows]):
        robot = next(x for x in checked["frames"][0]["robots"] if x["id"] == r)
        if u < 300:
            assert robot["detected"]
        elif u > 340:
            assert not robot["detected"] and robot["lost"]["stage"] == "roi"


def test_check_tracks_through_the_calibration_and_scores_the_labels(noisy, calibrated):
    frames, store, ds = noisy
    store.out.mkdir(parents=True, exist_ok=True)
    store.calibration.write_bytes(calibrated[0].calibration.read_bytes())
    for f in range(2, 8):                           # labels from the truth: marks 9 px either side
        rows = ds.labels.rows(f)
        for r, u, v, h in zip(ds.labels.robot[rows], ds.labels.u[rows], ds.labels.v[rows], ds.labels.heading[rows]):
            d = 9.0 * np.array([math.cos(h), math.sin(h)])
            store.apply("labels", {"op": "add", "item": {"frame": f, "robot": int(r), "visible": 1,
                                                          "back": [float(u - d[0]), float(v - d[1])],
                                                          "front": [float(u + d[0]), float(v + d[1])]}})
    result = actions.check(frames, {"calibration": str(store.calibration)}, list(range(0, 10)), store)
    assert result["colours"] == "calibrated" and result["world"]
    assert result["found"] == result["of"] == 40
    first = result["frames"][3]["robots"][0]
    assert {"u", "v", "heading", "marks_heading", "x", "y", "theta"} <= set(first)
    labels = result["labels"]
    assert labels["labelled_frames"] == [2, 3, 4, 5, 6, 7] and labels["recall"] == 1.0
    assert labels["false_detections"] == 0 and labels["pos_err_px"]["median"] < 0.5
    assert len(labels["per_label"]) == 24 and all(p["error_px"] < 3.0 for p in labels["per_label"])
    # world positions through the dataset's (true) homography: within 2 mm of the
    # labels' x, y (400 px/m: the tracker's sub-pixel error is a fraction of a mm)
    for f in result["frames"]:
        rows = ds.labels.rows(f["frame"])
        for r, x, y in zip(f["robots"], ds.labels.x[rows], ds.labels.y[rows]):
            assert math.hypot(r["x"] - x, r["y"] - y) < 0.002
    ev = actions.evaluate_labels(store)                   # `visform eval` of the labels dataset
    assert ev["frames"] == 6 and ev["recall"] == 1.0
    json.dumps(result)


def test_check_gives_the_reason_for_a_robot_not_found(noisy, tmp_path):
    frames, store, ds = noisy
    markers = tmp_path / "markers.json"
    robots = json.loads((NOISY / "meta.json").read_text())["robots"]
    robots.append({"id": 5, "front": [200, 40, 200], "back": [40, 200, 220]})     # magenta: nowhere in the frames
    markers.write_text(json.dumps({"robots": robots}))
    result = actions.check(frames, {"markers": str(markers)}, [4, 5, 9], store)
    assert result["colours"] == "nominal" and result["ids"] == [1, 2, 3, 4, 5]
    for f in result["frames"]:
        lost = f["robots"][4]
        assert not lost["detected"] and lost["lost"]["stage"] in STAGES
        assert lost["lost"]["text"] and "\n" not in lost["lost"]["text"]
        assert all(r["detected"] for r in f["robots"][:4])


@pytest.mark.parametrize("indices,message", [([], "non-empty"), ([30], "has 30 frames"), ([1, 1], "twice"),
                                             (["1"], "integer"), (list(range(301)), "at most")])
def test_check_refuses_bad_frames(noisy, indices, message):
    frames, store, _ = noisy
    with pytest.raises(InputError, match=message):
        actions.check(frames, {}, indices, store)


def test_start_calibration_copies_the_given_file_once(tmp_path):
    given = tmp_path / "given.toml"
    given.write_text("[roi]\npolygon = [[0, 0], [10, 0], [10, 10]]\n")
    out = tmp_path / "out"
    assert actions.start_calibration(out, None) is None
    assert "a copy of" in actions.start_calibration(out, given)
    assert (out / "calibration.toml").read_text() == given.read_text()
    given.write_text("[roi]\npolygon = [[0, 0], [20, 0], [20, 20]]\n")
    assert "kept" in actions.start_calibration(out, given)
    assert "[10, 0]" in (out / "calibration.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\n")
    with pytest.raises(InputError):
        actions.start_calibration(tmp_path / "other", bad)


def test_unknown_calibration_and_empty_modes_are_refused(noisy):
    frames, store, _ = noisy
    for what, message in (("board", "expected one of"), ("colours", "no robot clicked"),
                          ("homography", "no floor point"), ("lens", "no line"), ("roi", "no region")):
        with pytest.raises(InputError, match=message):
            actions.calibrate(store, frames, what)
