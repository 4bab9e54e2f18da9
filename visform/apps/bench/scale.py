"""Scenarios of any size for the scaling cases: n robots on a square grid
(0.3 m apart, all heading +x) driving to the same grid 15 % larger whose
centroid moves at (0.03, 0.02) m/s, as formation-22 does with its ring; the
seed's robot 1 for every robot, kg 30 (relative) / 15 (centroid), a = 50."""

from __future__ import annotations

import math

import numpy as np

from visform.sim.scenario import Scenario, parse

SPACING = 0.3        # m between grid neighbours
GROW = 1.15          # the desired grid's scale about the start grid's centroid
MARGIN = 2.0         # m of floor around the grid


def grid_scenario(n: int, duration: float = 10.0) -> Scenario:
    """The world-plane grid formation of `n` robots (n >= 2)."""
    cols = math.ceil(math.sqrt(n))
    k = np.arange(n)
    xy = SPACING * np.column_stack([k % cols, k // cols]).astype(float)
    xy -= xy.mean(axis=0)
    desired = GROW * xy
    lo, hi = xy.min(axis=0) - MARGIN, xy.max(axis=0) + MARGIN
    robots = [{"id": i + 1, "pose": [float(x), float(y), 0.0], "gains": [1.0, 1.3, 2.7],
               "motor": {"Kv": 0.0119, "Tv": 0.132, "Kphi": 0.17, "Tphi": 0.365},
               "front": [i % 256, (i // 256) % 256, 200], "back": [40, 40, 40]}
              for i, (x, y) in enumerate(xy)]
    data = {"name": f"grid-{n}", "description": f"{n} robots: grid to a 15 % larger moving grid",
            "plane": "world", "duration": duration, "seed": 0,
            "arena": [float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])],
            "timing": {"physics_dt": 0.002, "control_dt": 0.02},
            "controller": {"kg": [30.0] * (2 * n - 2) + [15.0, 15.0], "a": 50.0, "u_max": 12.0},
            "formation": {"desired": desired.ravel().tolist(), "velocity": [0.03, 0.02]},
            "robots": robots}
    return parse(data, f"grid-{n}.toml")


CAMERA_SPACING = 0.2   # m between grid neighbours under the camera
PALETTE = ((220, 40, 40), (235, 215, 40), (40, 90, 230), (40, 200, 60), (230, 120, 30), (180, 60, 200))


def camera_grid_scenario(n: int = 30, size: tuple[int, int] = (1920, 1080), duration: float = 10.0) -> Scenario:
    """The image-plane grid formation of `n` robots (at most 30) under a
    camera of `size` px looking down from 1.5 m (800 px/m at 1920 wide), the
    seed experiment's gains, paper-experiment's noise and blur. Marker colours:
    the 15 pairs of six colours, then the same pairs reversed, in the grid's
    far half (a pair and its reverse are told apart by their motion)."""
    if not 2 <= n <= 30:
        raise ValueError(f"camera_grid_scenario: 2..30 robots, got {n}")
    from visform.camera.homography import project
    pairs = [(PALETTE[i], PALETTE[j]) for i in range(6) for j in range(i + 1, 6)]
    pairs = (pairs + [(b, a) for a, b in pairs])[:n]
    cols = math.ceil(math.sqrt(n * 1.25))
    k = np.arange(n)
    xy = CAMERA_SPACING * np.column_stack([k % cols, k // cols]).astype(float)
    xy -= xy.mean(axis=0)
    width, height = size
    focal = 1200.0 * width / 1920.0
    robots = [{"id": i + 1, "pose": [float(x), float(y), 0.0], "gains": [7.0, 6.0, 5.0],
               "motor": {"Kv": 0.0119, "Tv": 0.132, "Kphi": 0.17, "Tphi": 0.365},
               "front": list(f), "back": list(b)} for i, ((x, y), (f, b)) in enumerate(zip(xy, pairs))]
    half = np.array([width, height]) / 2 / focal * 1.5          # the view's half size on the floor, m
    data = {"name": f"camera-grid-{n}", "description": f"{n} robots under a {width}x{height} camera",
            "plane": "image", "duration": duration, "seed": 1,
            "arena": [float(-half[0]), float(half[0]), float(-half[1]), float(half[1])],
            "timing": {"physics_dt": 0.002},
            "camera": {"width": width, "height_px": height, "fps": 30.0, "focal_px": focal, "height": 1.5},
            "effects": {"noise_sigma": 2.0, "blur_sigma": 0.6},
            "estimation": {"jv_prior": 0.9 * focal / 1.5, "jphi_prior": -1.0},
            "controller": {"kg": [27.0] * (2 * n - 2) + [20.0, 20.0], "a": 50.0, "u_max": 12.0, "v_hold": 0.5},
            "formation": {"desired": [0.0] * (2 * n), "velocity": [10.0, 8.1]},
            "robots": robots}
    H = parse(data, f"camera-grid-{n}.toml").camera.homography()
    data["formation"]["desired"] = project(H, GROW * xy).ravel().tolist()
    return parse(data, f"camera-grid-{n}.toml")
