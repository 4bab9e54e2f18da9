"""The tracker on video files made from labelled frames: FFV1 decodes
to the very frames (so tracking is unchanged), and on lossy mp4v the accuracy
stays within 1.5x the tracker's clean accuracy targets.

Frames come from the shipped `datasets/clean` set and from frames rendered
here with the camera's renderer (paper-experiment's camera and robots, no
effects), labels from the renderer's projection of the true poses.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from visform.camera.render import Renderer
from visform.camera.spec import EffectsSpec
from visform.io.sources import VideoFile
from visform.sim import scenario
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker, wrap

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
# Tracker issue (4), clean frames: position median 0.15 px, p95 0.4 px;
# heading median 0.5 deg, p95 1.5 deg. Lossy mp4v may use 1.5x these.
CLEAN = {"pos_median": 0.15, "pos_p95": 0.4, "hd_median": 0.5, "hd_p95": 1.5}
LOSSY_FACTOR = 1.5


def rendered(frames: int = 36):
    """paper-experiment's camera and robots driving and turning (no effects):
    frames, robots, label uv (F, n, 2), heading (F, n), visible (F, n), fps."""
    s = scenario.load("paper-experiment")
    r = Renderer(s.camera, s.markers, [(x.front, x.back) for x in s.robots], EffectsSpec(), 5, arena=s.arena)
    p0 = np.array([x.pose for x in s.robots])
    rate = np.array([[0.10, 0.05, 0.8], [0.12, -0.03, -0.5], [-0.08, 0.09, 0.3]])   # m/s, m/s, rad/s
    out, uv, hd, vis = [], [], [], []
    for k in range(frames):
        t = k / s.camera.fps
        poses = p0 + rate * t
        out.append(r.render(poses, t).copy())
        a, b, c = r.labels(poses, t)
        uv.append(a), hd.append(b), vis.append(c)
    robots = tuple(MarkerColours(x.id, x.front, x.back) for x in s.robots)
    return out, robots, np.array(uv), np.array(hd), np.array(vis), s.camera.fps


def dataset(name: str):
    from visform.io.dataset import read_dataset

    path = DATASETS / name
    if not (path / "meta.json").is_file():
        pytest.skip(f"datasets/{name} is not in this tree")
    ds = read_dataset(path)
    ids = [r.id for r in ds.robots]
    col = {rid: i for i, rid in enumerate(ids)}
    L = ds.labels
    uv = np.full((ds.n_frames, len(ids), 2), np.nan)
    hd = np.full((ds.n_frames, len(ids)), np.nan)
    vis = np.zeros((ds.n_frames, len(ids)), bool)
    r = np.array([col[int(x)] for x in L.robot])
    uv[L.frame, r, 0], uv[L.frame, r, 1], hd[L.frame, r], vis[L.frame, r] = L.u, L.v, L.heading, L.visible
    robots = tuple(MarkerColours(x.id, tuple(x.front), tuple(x.back)) for x in ds.robots)
    return list(ds), robots, uv, hd, vis, ds.fps


def encode(path: Path, frames, fourcc: str, fps: float) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def track(frames, robots):
    tr = Tracker(robots, (frames[0].shape[1], frames[0].shape[0]))
    det = [tr.update(f) for f in frames]
    return (np.array([d.detected for d in det]), np.array([d.uv for d in det]),
            np.array([d.heading for d in det]))


def errors(det, uv, hd, label_uv, label_hd, visible):
    """Position (px) and heading (deg) errors of the detections of visible
    robots within 3 px of their label (the spec's correct detection), recall."""
    err = np.hypot(*(uv - label_uv).transpose(2, 0, 1))
    ok = det & visible & (err <= 3.0)
    return err[ok], np.degrees(np.abs(wrap(hd - label_hd)))[ok], ok.sum() / visible.sum()


@pytest.fixture(scope="module", params=["rendered", "clean"])
def material(request):
    return rendered() if request.param == "rendered" else dataset("clean")


def test_ffv1_frames_are_the_frames_and_tracking_is_unchanged(material, tmp_path):
    frames, robots, *_, fps = material
    video = VideoFile.open(encode(tmp_path / "v.mkv", frames, "FFV1", fps))
    decoded = [f for _, _, f in video]
    assert len(decoded) == len(frames)
    assert all(np.array_equal(a, b) for a, b in zip(decoded, frames))     # bit-identical
    for a, b in zip(track(decoded, robots), track(frames, robots)):
        np.testing.assert_array_equal(a, b)                                # same measurements, exactly


def test_mp4v_accuracy_within_1_5x_the_clean_bounds(material, tmp_path):
    frames, robots, label_uv, label_hd, visible, fps = material
    video = VideoFile.open(encode(tmp_path / "v.mp4", frames, "mp4v", fps))
    decoded = [f for _, _, f in video]
    assert len(decoded) == len(frames)
    assert not all(np.array_equal(a, b) for a, b in zip(decoded, frames))  # it is lossy
    det, uv, hd = track(decoded, robots)
    pos, head, recall = errors(det, uv, hd, label_uv, label_hd, visible)
    k = LOSSY_FACTOR
    assert recall >= 0.995                                   # tracker issue: recall of visible robots
    assert np.median(pos) <= k * CLEAN["pos_median"] and np.percentile(pos, 95) <= k * CLEAN["pos_p95"]
    assert np.median(head) <= k * CLEAN["hd_median"] and np.percentile(head, 95) <= k * CLEAN["hd_p95"]
    # no detection of a robot where it is not (false detections), as on the frames themselves
    far = det & ~(np.hypot(*(uv - label_uv).transpose(2, 0, 1)) <= 3.0)
    assert not far.any()
