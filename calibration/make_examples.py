"""Regenerates the example rig's calibration inputs (seeded): the floor marks of
example-points.csv, the board photo example-board.png, and two camera frames
with the robots in view (example-frames/) with rough clicks on them
(example-clicks.csv) and the markers' colours (example-markers.json), as seen by
the paper-experiment camera (600 px focal length, 1.5 m, straight down).

    python calibration/make_examples.py
    visform calibrate camera --points calibration/example-points.csv --out calibration/example.toml
    visform calibrate colours calibration/example-frames --clicks calibration/example-clicks.csv \
        --markers calibration/example-markers.json --out calibration/example.toml
    visform run step-test --out runs/step-test --no-video
    visform calibrate dynamics runs/step-test --calibration calibration/example.toml \
        --out calibration/example.toml      # adds [robots.N], [dynamics], example-dynamics.png
"""

import json
from pathlib import Path

import cv2
import numpy as np

from visform.sim import scenario
from visform.camera.board import BoardSpec, render_board
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec
from visform.apps.dataset_make import simulate
from visform.common.tables import Table, load_toml

HERE = Path(__file__).resolve().parent


def main() -> None:
    cam = CameraSpec()
    H = cam.homography()
    rng = np.random.default_rng(2024)
    # Tape marks every 0.3 m on the floor, clicked in the image to about 0.3 px.
    x, y = np.meshgrid([-0.6, -0.3, 0.0, 0.3, 0.6], [-0.45, -0.15, 0.15, 0.45])
    world = np.column_stack([x.ravel(), y.ravel()])
    p = np.column_stack([world, np.ones(len(world))]) @ H.T
    uv = p[:, :2] / p[:, 2:] + rng.normal(0.0, 0.3, (len(world), 2))
    lines = ["x,y,u,v"] + [f"{a:.3f},{b:.3f},{c:.1f},{d:.1f}" for (a, b), (c, d) in zip(world, uv)]
    (HERE / "example-points.csv").write_text("\n".join(lines) + "\n")
    # The board of board.toml on the floor (noise-free, to keep the PNG small).
    spec = BoardSpec.from_table(Table(load_toml(HERE / "board.toml"), "board.toml:"))
    cv2.imwrite(str(HERE / "example-board.png"), render_board(spec, H, cam.size))
    colour_examples(rng)


def colour_examples(rng: np.random.Generator, frames: tuple[int, ...] = (0, 45)) -> None:
    """Two frames of the paper-experiment rig (its noise and blur) with the robots
    wandering, each robot clicked to about 1.5 px, and the markers' colours."""
    s = scenario.load("paper-experiment")
    times, poses = simulate(s, max(frames) + 1, 3)
    cam = Renderer(s.camera, s.markers, [(r.front, r.back) for r in s.robots], s.effects, 3, arena=s.arena)
    folder = HERE / "example-frames"
    folder.mkdir(exist_ok=True)
    lines = ["frame,robot,u,v"]
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:06d}.png"), cam.render(poses[f], times[f]))
        uv = cam.labels(poses[f], times[f])[0] + rng.normal(0.0, 1.5, (s.n, 2))
        lines += [f"{k},{r.id},{u:.1f},{v:.1f}" for r, (u, v) in zip(s.robots, uv)]
    (HERE / "example-clicks.csv").write_text("\n".join(lines) + "\n")
    markers = [json.dumps({"id": r.id, "front": list(r.front), "back": list(r.back)}) for r in s.robots]
    (HERE / "example-markers.json").write_text('{"robots": [\n  ' + ",\n  ".join(markers) + "\n]}\n")


if __name__ == "__main__":
    main()
