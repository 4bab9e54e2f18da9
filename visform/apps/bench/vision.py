"""Speed and accuracy of the tracker, measured in one run against two baselines:

- per-colour segmentation: for each marker colour, ``cv2.inRange`` over the full
  frame and ``cv2.connectedComponentsWithStats`` on the mask (the usual way,
  one pass per colour, no pairing or sub-pixel step: a lower bound on the cost
  of any tracker built that way);
- OpenCV's ArUco detector (``cv2.aruco.ArucoDetector``, 4x4 dictionary,
  sub-pixel corner refinement) on the same scenes where each robot carries an
  ArUco marker the size of its body instead of colour bars.

Frames come from the independent generator (:mod:`visform.vision.synthetic`)
and are decoded before timing; every function returns plain numbers, and
OpenCV is held to one thread while timing (one core, timed by CPU time).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.apps.evaluate import score, track_all
from visform.common.types import Frame
from visform.vision import synthetic as sy
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Tracker


PALETTE = [(220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60), (230, 120, 30),
           (200, 50, 200), (40, 200, 210)]
ARUCO_DICT = cv2.aruco.DICT_4X4_50


@dataclass(frozen=True)
class Scene:
    """A tracked sequence with its truth: frames (F) of `size`, uv (F, n, 2), heading (F, n)."""

    frames: list[Frame]
    uv: NDArray
    heading: NDArray
    robots: tuple[MarkerColours, ...]
    size: tuple[int, int]


def make_scene(size: tuple[int, int], n: int, frames: int, seed: int = 0, aruco: bool = False,
               look: sy.RobotLook = sy.RobotLook(), **effects) -> Scene:
    """`n` robots with distinct colour pairs driving for `frames` frames; with
    `aruco`, the same motion with ArUco markers (id = robot index) instead of bars."""
    rng = np.random.default_rng(seed)
    colours = sy.colour_pairs(rng, PALETTE, n)
    uv, hd = sy.trajectories(rng, size, n, frames, border=look.body_length)
    background = sy.floor(size)
    if aruco:
        out = []
        for k in range(frames):
            f = background.copy()
            sy.draw_aruco(f, uv[k], hd[k], range(n), look.body_length, ARUCO_DICT)
            out.append(sy.degrade(f, rng, effects.get("noise", 0.0), effects.get("blur", 0.0),
                                  effects.get("jpeg", 0)))
    else:
        out = sy.render_sequence(uv, hd, colours, background, look, rng, **effects)
    robots = tuple(MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(colours))
    return Scene(out, uv, hd, robots, size)


@contextmanager
def one_thread() -> Iterator[None]:
    """OpenCV restricted to one thread for the duration."""
    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(old)


def fps(make: Callable[[], Callable[[Frame], object]], frames: Sequence[Frame], repeats: int = 3) -> float:
    """Best frames per second over `repeats` passes, from the process's CPU time
    (one thread, so one core; other work on a shared machine does not count);
    `make()` gives a fresh per-frame function for each pass (so a tracker
    starts from acquisition)."""
    best = 0.0
    with one_thread():
        for _ in range(repeats):
            step = make()
            t0 = time.process_time()
            for f in frames:
                step(f)
            best = max(best, len(frames) / max(time.process_time() - t0, 1e-9))
    return best


def tracker_step(scene: Scene) -> Callable[[Frame], object]:
    return Tracker(scene.robots, scene.size).update


def inrange_step(scene: Scene, tol: int = 60) -> Callable[[Frame], object]:
    """The per-colour baseline: inRange + connectedComponentsWithStats per colour."""
    colours = sorted({c for r in scene.robots for c in (r.front, r.back)})
    bounds = [(np.clip(np.array(c[::-1]) - tol, 0, 255).astype(np.uint8),
               np.clip(np.array(c[::-1]) + tol, 0, 255).astype(np.uint8)) for c in colours]

    def step(frame: Frame) -> list:
        return [cv2.connectedComponentsWithStats(cv2.inRange(frame, lo, hi), connectivity=8)
                for lo, hi in bounds]
    return step


def aruco_detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(ARUCO_DICT), params)


def aruco_step() -> Callable[[Frame], object]:
    det = aruco_detector()

    def step(frame: Frame):
        return det.detectMarkers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    return step


def aruco_poses(scene: Scene) -> tuple[NDArray, NDArray, NDArray]:
    """ArUco detections as the tracker reports them: detected (F, n), centre
    (F, n, 2) (mean of the corners), heading (F, n) (centre to the top edge's midpoint)."""
    det = aruco_detector()
    n = len(scene.robots)
    F = len(scene.frames)
    found, uv, hd = np.zeros((F, n), bool), np.full((F, n, 2), np.nan), np.full((F, n), np.nan)
    for k, frame in enumerate(scene.frames):
        corners, ids, _ = det.detectMarkers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        for c, i in zip(corners, [] if ids is None else ids.ravel()):
            if 0 <= i < n:
                c = c.reshape(4, 2).astype(float)
                centre = c.mean(axis=0)
                top = (c[0] + c[1]) / 2 - centre
                found[k, i], uv[k, i], hd[k, i] = True, centre, np.arctan2(top[1], top[0])
    return found, uv, hd


def accuracy(found: NDArray, uv: NDArray, heading: NDArray, scene: Scene) -> dict:
    return score(found, uv, heading, scene.uv, scene.heading, np.ones(found.shape, bool))


def compare(size: tuple[int, int], n: int, frames: int = 200, seed: int = 0, repeats: int = 3,
            **effects) -> dict:
    """Tracker, per-colour baseline and ArUco on one scene: frames/s and accuracy."""
    bars = make_scene(size, n, frames, seed, **effects)
    tags = make_scene(size, n, frames, seed, aruco=True, **effects)
    tracker_fps = fps(lambda: tracker_step(bars), bars.frames, repeats)
    baseline_fps = fps(lambda: inrange_step(bars), bars.frames, repeats)
    aruco_fps = fps(aruco_step, tags.frames, repeats)
    d, u, h, _ = track_all(Tracker(bars.robots, size), bars.frames)
    return {
        "size": list(size), "robots": n, "frames": frames, "effects": effects,
        "tracker_fps": tracker_fps, "baseline_fps": baseline_fps, "aruco_fps": aruco_fps,
        "speedup_vs_baseline": tracker_fps / baseline_fps,
        "speedup_vs_aruco": tracker_fps / aruco_fps,
        "tracker": accuracy(d, u, h, bars),
        "aruco": accuracy(*aruco_poses(tags), tags),
    }


def suite(quick: bool = False) -> list[dict]:
    """The comparisons the README reports: the tracker's two speed targets, clean,
    and the 640x480 scene with noise, blur and JPEG."""
    frames, repeats = (60, 1) if quick else (300, 3)
    return [compare((640, 480), 3, frames, 1, repeats),
            compare((1280, 720), 10, frames, 2, repeats),
            compare((640, 480), 3, frames, 3, repeats, noise=5.0, blur=0.7, jpeg=75)]


def table(results: Sequence[dict]) -> str:
    """A markdown table of :func:`suite` results."""
    rows = ["| scene | method | frames/s | vs tracker | recall | pos. error median / p95 (px) "
            "| heading error median / p95 (deg) |", "|---|---|---|---|---|---|---|"]
    for r in results:
        scene = f"{r['size'][0]}x{r['size'][1]}, {r['robots']} robots" + (
            ", noise+blur+JPEG" if r["effects"] else "")
        for name, key, acc in (("visform tracker", "tracker_fps", r["tracker"]),
                               ("per-colour inRange + CC (segmentation only)", "baseline_fps", None),
                               ("ArUco 4x4, subpixel corners", "aruco_fps", r["aruco"])):
            speed = r[key]
            ratio = r["tracker_fps"] / speed
            if acc is None:
                tail = "- | - | -"
            else:
                p, h = acc["pos_err_px"], acc["heading_err_deg"]
                fmt = lambda s: "-" if s["median"] is None else f"{s['median']:.3f} / {s['p95']:.3f}"  # noqa: E731
                tail = f"{acc['recall']:.3f} | {fmt(p)} | {fmt(h)}"
            rows.append(f"| {scene} | {name} | {speed:.0f} | {ratio:.1f}x | {tail} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table(suite()))
