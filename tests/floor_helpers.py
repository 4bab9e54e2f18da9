"""Two 1280x720 cameras over a 3 m x 1.5 m floor, and their floor marks
clicked with noise: the set-up of the several-camera calibration, track and
live tests."""

from __future__ import annotations

import copy

import numpy as np

from visform.camera.homography import project
from visform.common.tables import load_toml
from visform.sim import scenario

SIZE = (1280, 720)
ARENA = [-1.5, 1.5, -0.75, 0.75]          # a 3 m x 1.5 m floor
# two 1280x720 cameras 2 m up, each over one half and turned and tilted a little
# (the second mounted the other way round): views 3.0 m x 1.7 m, overlapping ~1.5 m
CAMERAS = [
    {"id": 1, "width": 1280, "height_px": 720, "focal_px": 840.0, "height": 2.0,
     "position": [-0.75, 0.02], "yaw_deg": 2.0, "tilt_deg": 2.0},
    {"id": 2, "width": 1280, "height_px": 720, "focal_px": 840.0, "height": 2.0,
     "position": [0.75, -0.03], "yaw_deg": -178.0, "tilt_deg": -2.0},
]


def two_camera_scenario(cameras=CAMERAS) -> scenario.Scenario:
    data = copy.deepcopy(load_toml(scenario.builtin_path("paper-sim1")))
    data.pop("camera", None)
    data.update(cameras=copy.deepcopy(cameras), sensing="cameras", arena=ARENA)
    return scenario.parse(data, "two-cameras.toml")


def clicked_points(s, tmp_path, noise_px=0.3, seed=32, xs=np.arange(-1.35, 1.36, 0.3),
                   ys=np.arange(-0.6, 0.61, 0.3), margin=10, prefix="cam") -> list[str]:
    """Floor marks on the grid `xs` x `ys` (m; every 0.3 m by default); each
    camera's CSV (tmp_path/PREFIX<id>.csv) holds those it sees (`margin` px
    inside its frame) at their true pixels plus seeded Gaussian noise."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(xs, ys)
    floor = np.column_stack([gx.ravel(), gy.ravel()])
    paths = []
    for cam in s.cameras:
        uv = project(cam.homography(), floor)
        inside = np.all((uv > margin) & (uv < np.array(cam.size) - margin), axis=1)
        uv = uv[inside] + rng.normal(0.0, noise_px, (int(inside.sum()), 2))
        path = tmp_path / f"{prefix}{cam.id}.csv"
        path.write_text("x,y,u,v\n" + "".join(f"{x:.4f},{y:.4f},{u:.3f},{v:.3f}\n"
                                               for (x, y), (u, v) in zip(floor[inside], uv)))
        paths.append(str(path))
    return paths


def calibrated(s, tmp_path, **marks) -> str:
    """The cameras calibrated from their clicked marks (clicked_points(**marks):
    0.3 px noise) by `visform calibrate camera`, into tmp_path/cal.toml."""
    from visform.apps import cli

    points = [arg for csv in clicked_points(s, tmp_path, **marks) for arg in ("--points", csv)]
    out = tmp_path / "cal.toml"
    assert cli.main(["calibrate", "camera", *points, "--image-size", *map(str, s.cameras[0].size),
                     "--out", str(out)]) == 0
    return str(out)


LIVE_SCENARIO = """
name = "two-cameras-live"
description = "three robots cross the seam of two 480x360 cameras (300 px/m, 15 frames/s) to a triangle"
plane = "world"
sensing = "cameras"
duration = 30.0
seed = 0
arena = [-1.2, 1.2, -0.55, 0.55]
calibration = "cal.toml"

[timing]
physics_dt = 0.002

[[cameras]]
id = 1
width = 480
height_px = 360
fps = 15.0
focal_px = 450.0
height = 1.5
position = [-0.5, 0.0]
yaw_deg = 1.0

[[cameras]]
id = 2
width = 480
height_px = 360
fps = 15.0
focal_px = 450.0
height = 1.5
position = [0.5, 0.01]
yaw_deg = 179.0

[controller]
kg = [30, 30, 30, 30, 15, 15]
a = 50.0
u_max = 12.0

[formation]
desired = [0.2, 0.0, 0.6, 0.0, 0.4, 0.3]
velocity = [0.0, 0.0]

[[robots]]
id = 1
pose = [-0.85, -0.2, 0.0]
gains = [1.0, 1.3, 2.7]
motor = { Kv = 0.0119, Tv = 0.132, Kphi = 0.17, Tphi = 0.365 }
front = [220, 40, 40]
back = [235, 215, 40]

[[robots]]
id = 2
pose = [-0.75, -0.35, 0.3]
gains = [1.0, 1.3, 2.7]
motor = { Kv = 0.0119, Tv = 0.132, Kphi = 0.17, Tphi = 0.365 }
front = [40, 90, 230]
back = [235, 215, 40]

[[robots]]
id = 3
pose = [-0.6, 0.1, -0.3]
gains = [1.0, 1.3, 2.7]
motor = { Kv = 0.0119, Tv = 0.132, Kphi = 0.17, Tphi = 0.365 }
front = [40, 200, 60]
back = [235, 215, 40]
"""


def live_scenario(tmp_path) -> str:
    """Two 480x360 cameras (15 frames/s) over a 2.4 m x 1.1 m floor, three robots driving
    across their seam: the scenario file, with its calibration from clicked
    marks (0.3 px noise; tmp_path/live-cam<id>.csv) beside it."""
    path = tmp_path / "two-cameras-live.toml"
    path.write_text(LIVE_SCENARIO)
    calibrated(scenario.load(str(path)), tmp_path, seed=40, xs=np.arange(-1.15, 1.16, 0.23),
               ys=np.arange(-0.5, 0.51, 0.25), margin=8, prefix="live-cam")
    return str(path)
