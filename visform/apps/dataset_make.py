"""`visform dataset make`: drive a scenario's world with a seeded, smooth random
'wander' voltage pattern, render every camera frame and write a labelled-frames
dataset whose labels come from the world's truth through the camera."""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from visform.camera import codec
from visform.camera.effects import random_occluders
from visform.camera.poles import pushing_poles
from visform.camera.render import Renderer
from visform.camera.spec import EffectsSpec
from visform.common.specs import MarkerGeometry
from visform.common.errors import InputError
from visform.common.tables import check_number
from visform.common.types import Poses, Voltages
from visform.io.dataset import Labels, write_dataset
from visform.sim import scenario as scenarios


WANDER_TONES = 3                   # sinusoids summed per robot and channel


@dataclass(frozen=True)
class Wander:
    """Smooth random voltages: per robot, common u+ = uR + uL and differential
    u- = uR - uL, each a mean plus a sum of sinusoids of random frequency
    (0.05-0.5 Hz), phase and weight; per-motor voltages clipped to u_max."""

    mean: NDArray[np.float64]      # (n, 2) means of u+, u- (V)
    amp: NDArray[np.float64]       # (n, 2, K) amplitudes (V)
    freq: NDArray[np.float64]      # (n, 2, K) Hz
    phase: NDArray[np.float64]     # (n, 2, K) rad
    u_max: float

    @classmethod
    def random(cls, n: int, rng: np.random.Generator, u_max: float,
               forward: float = 8.0, spread: float = 7.0, turn: float = 7.0) -> "Wander":
        """u+ around `forward` V (+/- `spread`: robots mostly drive forwards, now
        and then back up), u- within +/- `turn` V."""
        w = rng.dirichlet(np.ones(WANDER_TONES), size=(n, 2))               # weights sum to 1
        amp = w * np.array([spread, turn])[None, :, None]
        mean = np.column_stack([np.full(n, forward), np.zeros(n)])
        return cls(mean, amp, rng.uniform(0.05, 0.5, (n, 2, WANDER_TONES)),
                   rng.uniform(0, 2 * np.pi, (n, 2, WANDER_TONES)), u_max)

    def __call__(self, t: float) -> Voltages:
        s = self.mean + np.sum(self.amp * np.sin(2 * np.pi * self.freq * t + self.phase), axis=-1)
        u = 0.5 * np.column_stack([s[:, 0] + s[:, 1], s[:, 0] - s[:, 1]])   # [uR, uL]
        return np.clip(u, -self.u_max, self.u_max)


def simulate(s: scenarios.Scenario, frames: int, seed: int) -> tuple[NDArray, Poses]:
    """Frame times (F,) and true poses (F, n, 3) of the scenario's world driven
    by a Wander pattern, sampled at the camera's frame rate."""
    from visform.world import World

    world = World.from_scenario(replace(s, seed=seed))
    wander = Wander.random(s.n, np.random.default_rng([seed, 1]), s.controller.u_max)
    times = np.arange(frames) / s.camera.fps
    poses = np.empty((frames, s.n, 3))
    for k, t in enumerate(times):
        poses[k] = world.poses
        world.step_to(wander(t), (k + 1) / s.camera.fps)
    return times, poses


def frame_labels(renderer: Renderer, times: NDArray, poses: Poses, ids: list[int]) -> Labels:
    """Labels of every frame: projected centre and heading, visibility, world pose."""
    F, n = poses.shape[:2]
    uv, heading, visible = zip(*(renderer.labels(p, t) for p, t in zip(poses, times)))
    flat = poses.reshape(-1, 3)
    return Labels(np.repeat(np.arange(F), n), np.tile(ids, F), np.concatenate(uv)[:, 0],
                  np.concatenate(uv)[:, 1], np.concatenate(heading), np.concatenate(visible),
                  flat[:, 0], flat[:, 1], flat[:, 2])


def _lens_keys(camera) -> dict:
    """meta.json's optional lens keys (homography then maps to ideal pixels; labels stay raw)."""
    lens = camera.lens()
    if lens is None:
        return {}
    return {"camera_matrix": lens.K.tolist(), "distortion": list(lens.coefficients), "lens_model": lens.model}


def make_dataset(s: scenarios.Scenario, out: str | Path, frames: int, effects: EffectsSpec,
                 seed: int, poles: int = 0) -> int:
    """Render `frames` frames of scenario `s` with `effects` (and `poles`
    pushing robots) into dataset `out`."""
    times, poses = simulate(s, frames, seed)
    if poles:
        pushing = pushing_poles(s.camera.homography(), s.markers, poses, times, poles, s.camera.size,
                                np.random.default_rng([seed, 4]))
        effects = replace(effects, occluders=effects.occluders + pushing)
    colours = [(r.front, r.back) for r in s.robots]
    renderer = Renderer(s.camera, s.markers, colours, effects, seed, arena=s.arena, board=s.board)
    ids = [r.id for r in s.robots]
    labels = frame_labels(renderer, times, poses, ids)
    meta = {
        "width": s.camera.width, "height": s.camera.height_px, "fps": s.camera.fps,
        "homography": s.camera.homography(), "world_units": "m",
        "robots": [{"id": r.id, "front": list(r.front), "back": list(r.back)} for r in s.robots],
        **({} if s.markers == MarkerGeometry() else {"marker": s.markers.to_table()}),
        **_lens_keys(s.camera),
        "generator": {"command": "visform dataset make", "scenario": s.name, "seed": seed,
                      "frames": frames, "effects": _describe(effects)},
    }
    bar = tqdm(total=frames, unit="frame", desc="dataset", disable=not sys.stderr.isatty())
    with bar:
        def rendered():
            for p, t in zip(poses, times):
                yield renderer.render(p, t)
                bar.update()
        if effects.codec == "none":
            return write_dataset(out, meta, rendered(), labels)
        with tempfile.TemporaryDirectory(prefix="visform-dataset-") as tmp:
            video = Path(tmp) / "frames.mp4"     # the whole frames through a real 4:2:0 codec
            codec.write_video(rendered(), video, fps=s.camera.fps, **effects.codec_options())
            return write_dataset(out, meta, codec.read_video(video), labels)


# described only when used (older sets' meta.json stay as they were)
_SCENE_KEYS = ("field", "opponents", "tint", "veil", "codec", "codec_crf", "chroma_location")


def _describe(e: EffectsSpec) -> dict:
    d = {k: getattr(e, k) for k in e.__dataclass_fields__ if k not in ("occluders",) + _SCENE_KEYS}
    d["occluders"] = len(e.occluders)
    d.update({k: getattr(e, k) for k in _SCENE_KEYS if getattr(e, k) != getattr(EffectsSpec(), k)})
    if e.codec in ("h264", "hevc"):
        d["chroma_location"] = e.chroma_location          # the siting used, even the default
    if any(o.angle for o in e.occluders):
        d["poles"] = sum(1 for o in e.occluders if o.angle)
    return d


# -- command line ----------------------------------------------------------------

# option -> (EffectsSpec field, low, high): the ranges EffectsSpec.from_table allows
EFFECT_OPTIONS = {
    "noise": ("noise_sigma", 0.0, 100.0),
    "blur": ("blur_sigma", 0.0, 20.0),
    "gradient": ("gradient", -0.9, 0.9),
    "vignette": ("vignette", 0.0, 0.9),
    "brightness": ("brightness_amplitude", 0.0, 0.9),
    "jpeg": ("jpeg_quality", 0, 100),
    "distractors": ("distractors", 0, 1000),
    "tint": ("tint", -0.9, 0.9),
    "veil": ("veil", 0.0, 0.9),
    "crf": ("codec_crf", 0, 51),
}


def effects_from_args(s: scenarios.Scenario, args: argparse.Namespace, seed: int) -> EffectsSpec:
    """The scenario's [effects] with the command-line overrides."""
    e = s.effects
    changes = {}
    for option, (name, low, high) in EFFECT_OPTIONS.items():
        value = getattr(args, option, None)
        if value is not None:
            changes[name] = type(getattr(e, name))(check_number(value, f"--{option}", low=low, high=high))
    floor = getattr(args, "floor", None)
    if floor is None and e.floor not in ("plain", "texture") and s.source:
        path = Path(e.floor)
        if not path.is_absolute() and not path.exists():      # relative to the scenario file
            changes["floor"] = str(Path(s.source).parent / path)
    elif floor is not None:
        changes["floor"] = floor
    if getattr(args, "codec", None) is not None:
        changes["codec"] = args.codec
    if getattr(args, "chroma_location", None) is not None:
        changes["chroma_location"] = args.chroma_location
    codec_name = changes.get("codec", e.codec)
    if codec_name == "mp4v" and ("codec_crf" in changes or "chroma_location" in changes):
        raise InputError("--codec mp4v goes through OpenCV's VideoWriter: give no --crf or --chroma-location")
    if codec_name == "none" and ("codec_crf" in changes or "chroma_location" in changes):
        raise InputError("--crf and --chroma-location need a codec (--codec h264 or hevc)")
    if getattr(args, "occluders", None) is not None:
        w, h = s.camera.size
        changes["occluders"] = random_occluders(args.occluders, w, h, args.frames / s.camera.fps,
                                                np.random.default_rng([seed, 2]))
    return replace(e, **changes)


def board_view_poses(n: int, board, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rvec, tvec) of `n` boards held facing the camera 0.6-0.9 m away, tilted
    up to 0.5 rad about two axes and turned up to 0.3 rad, their centres
    spread over the view: the views a hand-held board calibration takes."""
    centre = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square
    poses = []
    for _ in range(n):
        ax, ay = rng.uniform(-0.5, 0.5, 2)
        R = cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))[0] @ \
            cv2.Rodrigues(np.array([np.pi + ax, ay, 0.0]))[0]      # facing the camera: x about pi
        d = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 1.0])
        poses.append((cv2.Rodrigues(R)[0].ravel(), d * rng.uniform(0.6, 0.9) - R @ centre))
    return poses


def write_board_views(s: scenarios.Scenario, out: Path, n: int, seed: int) -> None:
    """OUT/board-views/view-KK.png (the board held in front of the camera, its
    lens included) and OUT/board-floor.png (on the floor at its [board] pose)."""
    from visform.camera.board import render_board_view

    if s.board is None:
        raise InputError(f"{s.name}: --board-views needs a [board] table in the scenario")
    folder = out / "board-views"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 0xB0A2D])
    for k, (rvec, tvec) in enumerate(board_view_poses(n, s.board, rng)):
        cv2.imwrite(str(folder / f"view-{k:02d}.png"),
                    render_board_view(s.board, s.camera.intrinsics(), rvec, tvec, s.camera.size, s.camera.lens()))
    floor = Renderer(s.camera, s.markers, [], EffectsSpec(), seed, arena=s.arena, board=s.board)
    cv2.imwrite(str(out / "board-floor.png"), floor.render(np.zeros((0, 3)), 0.0))
    print(f"{folder}: {n} board views; {out / 'board-floor.png'}: the board on the floor")


def make_command(args: argparse.Namespace) -> int:
    s = scenarios.load(args.scenario)
    seed = s.seed if args.seed is None else args.seed
    effects = effects_from_args(s, args, seed)
    count = make_dataset(s, args.out, args.frames, effects, seed, poles=args.poles or 0)
    if args.board_views:
        write_board_views(s, Path(args.out), args.board_views, seed)
    size = sum(p.stat().st_size for p in Path(args.out).rglob("*") if p.is_file())
    print(f"{args.out}: {count} frames, {s.n} robots, {s.camera.width}x{s.camera.height_px}, "
          f"{size / 1e6:.1f} MB")
    return 0
