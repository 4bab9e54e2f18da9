"""The performance suite, ``visform bench [--quick] [--json] [--only NAME]``.

Every figure is timed on one core (BLAS/OpenMP pools and OpenCV limited to one
thread), after a warm-up, over repeated runs; it reports the median and the
spread (quartiles, min, max) and, where a feature issue names one, the target
and a baseline measured in the same run. Figures are timed by the process's
CPU clock, which on one thread is the core's time and which other processes
on a shared machine disturb far less than the wall clock; the wall clock's
median is kept beside it, and a case that got less than 80 % of a core is
flagged. A case whose module does not exist yet is reported as skipped with
the ImportError, never faked.

Figures (``NAME.median_UNIT`` and friends in the JSON):

- ``stage.*``: each stage of the camera loop per frame, on paper-experiment's
  camera (640x480, 3 robots): render (no effects, the scenario's effects, all
  effects), full-frame colour classification, full-frame blob labelling,
  tracking (tracked robots; first acquisition: blobs and pairing), estimation,
  control, physics over one frame period (in free flight where nothing can
  touch, against pymunk stepped every physics step: ``stage.physics.pymunk``),
  logging.
- ``world_step.nN``: one control step of the world for the scaling cases' grid
  of N robots, free flight against pymunk every physics step.
- ``tracker.WxH_nN``: tracker throughput on decoded frames (synthetic frames,
  mild noise and blur) against per-colour full-frame ``cv2.inRange`` +
  ``cv2.connectedComponentsWithStats``.
- ``control_step.nN``: formation law and robot laws of N robots against the
  same step with a dense ``numpy.linalg.solve`` of J.
- ``closed_loop.*``: simulated seconds per second of ``visform.sim.loop.run``
  (physics, sensing, control and logging; no figures, no video), by CPU time
  less that of set-up, and by the loop's own ``wall_time_s``; plus the time
  of each stage inside the loop.
- ``offline_tracking.FMT``: `visform track` of a 1280x720 file (decoding in a
  reader thread ahead of the tracker) against decoding it alone, by the wall
  clock (the ratio's target) and by CPU time, and the floor of the wall
  ratio that the CPU time of `visform track` sets on this machine's cores;
  for mp4v also decoding alone and `visform track --decode-threads 1` on one
  FFmpeg thread (the baseline stays OpenCV's default of one thread per CPU),
  and decoding on one thread while another process tracks on the other core:
  the contention floor, what sharing the machine alone costs the decoder.
- ``sweep.*``: a run inside a Dask worker against the same run alone, the
  start-up, wind-down and overhead of ``visform sweep`` as a command against
  ``visform run``, the built-in latency-noise sweep with one and two workers,
  runs per second of a steady sweep on a LocalCluster of one and of two
  worker processes (wall clock), the scheduler's overhead per task and the
  projected speed-up of larger clusters (``visform.apps.bench.sweep``).
- ``startup.*``: CPU seconds of `visform --help`, `visform scenarios`,
  importing the loop and a 0.1 s run of paper-sim1, each in a fresh
  interpreter, against ``python -c "import numpy"`` in turn with them
  (``visform.apps.bench.startup``).
- ``memory.closed_loop.*``: peak resident memory of a closed-loop run in a
  fresh process, and its growth over the run.
"""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from functools import cache
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.apps.bench.harness import (
    QUICK,
    Budget,
    Figure,
    Skip,
    Skipped,
    Target,
    Timing,
    case,
    per_call,
    per_call_many,
    rates,
    times_ms,
)

# -- shared set-up ---------------------------------------------------------------------------

EXPERIMENT = "paper-experiment"


@cache
def _scenario(name: str):
    from visform.sim import scenario
    return scenario.load(name)


def _pose_sequence(s, frames: int, step: float = 0.005) -> NDArray[np.float64]:
    """(frames, n, 3) world poses that loop after `frames`: each robot drives
    forward round a circle from its start pose, `step` m a frame (2 px at
    paper-experiment's 400 px/m), turning 2 pi / frames a frame."""
    start = np.array([r.pose for r in s.robots])
    turn = 2 * np.pi * np.arange(frames) / frames
    radius = step * frames / (2 * np.pi)
    h = start[None, :, 2] + turn[:, None]                       # heading; the centre is to the left
    out = np.empty((frames,) + start.shape)
    out[..., 0] = start[:, 0] + radius * (np.sin(h) - np.sin(start[:, 2]))
    out[..., 1] = start[:, 1] - radius * (np.cos(h) - np.cos(start[:, 2]))
    out[..., 2] = np.angle(np.exp(1j * h))
    return out


def _renderer(s, effects=None):
    from visform.camera.render import Renderer
    colours = [(r.front, r.back) for r in s.robots]
    return Renderer(s.camera, s.markers, colours, s.effects if effects is None else effects,
                    s.seed, arena=s.arena)


def _all_effects(s):
    """Every effect of the renderer on at once (the render target's 'all effects')."""
    from visform.camera.spec import EffectsSpec, Occluder
    w, h = s.camera.size
    return EffectsSpec(noise_sigma=3.0, blur_sigma=0.8, gradient=0.3, vignette=0.3,
                       brightness_amplitude=0.2, brightness_period=10.0, jpeg_quality=80,
                       distractors=6, floor="texture",
                       occluders=(Occluder(size=(120.0, 90.0), start=(0.0, h / 2),
                                           velocity=(w / 4.0, 0.0)),))


@cache
def _experiment_frames(frames: int) -> list:
    """paper-experiment's camera frames (its effects) of `_pose_sequence`."""
    s = _scenario(EXPERIMENT)
    r = _renderer(s)
    dt = s.timing.control_dt
    return [r.render(p, k * dt).copy() for k, p in enumerate(_pose_sequence(s, frames))]


def _tracker(s):
    from visform.vision.tracker import MarkerColours, Tracker
    return Tracker([MarkerColours(r.id, r.front, r.back) for r in s.robots], s.camera.size)


class Cycle:
    """Calls `fn(item)` on items in turn, looping."""

    def __init__(self, items, fn):
        self.items, self.fn, self.k = items, fn, 0

    def __call__(self):
        item = self.items[self.k % len(self.items)]
        self.k += 1
        return self.fn(item)


# -- cases: pipeline stages ------------------------------------------------------------------



def _render_case(name: str, which: str, target: Target | None):
    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.camera.spec import EffectsSpec
        s = _scenario(EXPERIMENT)
        effects = {"clean": EffectsSpec(), "scenario": None, "all": _all_effects(s)}[which]
        r = _renderer(s, effects)
        dt = s.timing.control_dt
        poses = _pose_sequence(s, b.frames)
        k = iter(range(10**9))
        return [times_ms(name, per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                         target=target, note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}")]


_render_case("stage.render.clean", "clean", Target("<=", 0.3))
_render_case("stage.render.scenario_effects", "scenario", None)
_render_case("stage.render.all_effects", "all", Target("<=", 1.5))

WIDE_LENS = (-0.3, 0.1, 0.0, 0.0, 0.0)    # wide-lens's k1, k2, p1, p2, k3


@case("stage.render.lens_all_effects")
def _render_lens(b: Budget) -> list[Figure]:
    """All effects through a k1 = -0.3 lens: the scene drawn on the ideal
    canvas and remapped into the raw frame per moving rectangle."""
    s = _scenario(EXPERIMENT)
    s = replace(s, camera=replace(s.camera, distortion=WIDE_LENS))
    r = _renderer(s, _all_effects(s))
    dt = s.timing.control_dt
    poses = _pose_sequence(s, b.frames)
    k = iter(range(10**9))
    return [times_ms("stage.render.lens_all_effects",
                     per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                     target=Target("<=", 1.5), baseline="stage.render.all_effects",
                     note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}, k1 = -0.3")]


@case("tracker.undistort_1280x720_n10")
def _undistort_share(b: Budget) -> list[Figure]:
    """Undistorting the tracked points (centres and headings of 10 robots,
    cv2.undistortPoints iterated to convergence) as a share of the tracker's
    time per 1280x720 frame, both timed in the same repeats."""
    from visform.camera.lens import Lens, intrinsics
    from visform.vision.tracker import MarkerColours, Tracker
    name = "tracker.undistort_1280x720_n10"
    if 1280 * 720 > b.tracker_max_pixels:
        return [Skipped(name, "--quick: run in the full suite only")]
    frames, truth, pairs = _tracker_sequence(1280, 720, 10, b.frames)
    t = Tracker([MarkerColours(i + 1, f, k) for i, (f, k) in enumerate(pairs)], (1280, 720))
    t.update(frames[0])
    lens = Lens(intrinsics(800.0, (639.5, 359.5)), WIDE_LENS)
    poses = [np.column_stack([d.uv, d.heading]) for d in (t.update(f) for f in frames)]
    track, undistort = per_call_many([Cycle(frames, t.update), Cycle(poses, lens.undistort_poses)], b)
    share = tuple(100 * u / k for u, k in zip(undistort.cpu, track.cpu))
    return [Figure(name, "%", share, target=Target("<=", 5),
                   note=f"{1e3 * float(np.median(undistort.cpu)):.3f} ms of "
                        f"{1e3 * float(np.median(track.cpu)):.3f} ms per frame")]


@case("stage.classify")
def _classify(b: Budget) -> list[Figure]:
    from visform.vision.colours import classify
    s = _scenario(EXPERIMENT)
    frames = _experiment_frames(b.frames)
    lut = _tracker(s).lut
    return [times_ms("stage.classify", per_call(Cycle(frames, lambda f: classify(f, lut)), b),
                     note="full frame, all marker colours in one lookup")]


@case("stage.blobs")
def _blobs(b: Budget) -> list[Figure]:
    from visform.vision.blobs import blobs
    from visform.vision.colours import classify
    s = _scenario(EXPERIMENT)
    frames = _experiment_frames(b.frames)
    t = _tracker(s)
    classes = np.unique(t.cls)
    masks = [classify(f, t.lut)[None] == classes[:, None, None] for f in frames]
    return [times_ms("stage.blobs", per_call(Cycle(masks, blobs), b),
                     note="full-frame masks of every class, one labelling call")]


@case("stage.track.tracked")
def _track_tracked(b: Budget) -> list[Figure]:
    s = _scenario(EXPERIMENT)
    frames = _experiment_frames(b.frames)
    t = _tracker(s)
    for f in frames:
        t.update(f)
    if not t.update(frames[0]).detected.all():
        raise RuntimeError("the tracker lost a robot on paper-experiment's frames")
    return [times_ms("stage.track.tracked", per_call(Cycle(frames, t.update), b),
                     note="search windows around predictions: classify, blobs, pairing, centroids")]


@case("stage.track.acquire")
def _track_acquire(b: Budget) -> list[Figure]:
    s = _scenario(EXPERIMENT)
    frames = _experiment_frames(b.frames)
    template = _tracker(s)
    template.update(frames[0])         # learned marker geometry, as after a first frame
    fresh = Cycle(frames, lambda f: (copy.deepcopy(template), f))

    def acquire(state):
        t, f = state
        t.tracked[:] = False
        t.update(f)
    return [times_ms("stage.track.acquire", per_call(acquire, b, setup=fresh),
                     note="all robots lost: full-frame search, blobs and pairing")]


@case("stage.estimate")
def _estimate(b: Budget) -> list[Figure]:
    from visform.camera.homography import project, project_heading
    from visform.estimation.alphabeta import PoseFilter
    from visform.estimation.jacobian import JacobianEstimator
    s = _scenario(EXPERIMENT)
    H = s.camera.homography()
    poses = _pose_sequence(s, b.frames)
    z = [np.column_stack([project(H, p[:, :2]), project_heading(H, p[:, :2], p[:, 2])]) for p in poses]
    dt = s.timing.control_dt
    m = np.array([[r.model.Kv, r.model.Tv, r.model.Kphi, r.model.Tphi] for r in s.robots])
    pf = PoseFilter(s.n, dt, g=0.5, h=0.15)
    je = JacobianEstimator(*m.T, dt=dt, J_v0=np.full(s.n, 400.0), J_phi0=np.full(s.n, -1.0))
    seen, u = np.ones(s.n, bool), np.full((s.n, 2), 2.0)

    def step(zk):
        f = pf.update(zk, seen)
        c, sn = np.cos(f.pose[:, 2]), np.sin(f.pose[:, 2])
        je.update(u, f.rates[:, 0] * c + f.rates[:, 1] * sn, f.rates[:, 2])
    return [times_ms("stage.estimate", per_call(Cycle(z, step), b),
                     note="alpha-beta pose filter and J_v, J_phi estimator, n=3")]


def _control_inputs(n: int, seed: int = 0) -> dict:
    """A formation of n robots away from a ring formation, with speeds and rates."""
    rng = np.random.default_rng(seed)
    spread = 0.3 * np.sqrt(n)
    ang = 2 * np.pi * np.arange(n) / n
    return dict(xi=rng.uniform(-spread, spread, (n, 2)),
                xi_d=spread * np.column_stack([np.cos(ang), np.sin(ang)]),
                xi_d_dot=np.broadcast_to([0.03, 0.02], (n, 2)),
                v=rng.uniform(0.0, 0.1, n), phi=rng.uniform(-np.pi, np.pi, n),
                phi_dot=rng.uniform(-0.5, 0.5, n),
                kg=np.r_[np.full(2 * n - 2, 30.0), 15.0, 15.0], a=50.0)


def _laws(n: int, dt: float = 0.02):
    from visform.formation.robot_laws import RobotLaws
    return RobotLaws(np.tile([1.0, 1.3, 2.7], (n, 1)), 0.0119, 0.132, 0.17, 0.365,
                     u_max=12.0, v_hold=1e-3, dt=dt)


@case("stage.control")
def _stage_control(b: Budget) -> list[Figure]:
    from visform.formation.controller import control_step
    s = _scenario(EXPERIMENT)
    poses = _pose_sequence(s, b.frames)
    laws = _laws(s.n, s.timing.control_dt)
    kg, a = s.controller.kg, s.controller.a
    xi_d, xi_d_dot = s.formation.at(0.0)
    jv, jphi = np.full(s.n, 400.0), np.full(s.n, -1.0)
    v, w = np.full(s.n, 20.0), np.full(s.n, 0.1)

    def step(p):
        control_step(laws, p[:, :2] * 400.0, p[:, 2], v, w, xi_d, xi_d_dot, kg, a, jv, jphi)
    return [times_ms("stage.control", per_call(Cycle(poses, step), b),
                     note="image plane, n=3: formation law and robot laws with J_v, J_phi")]


@case("stage.physics")
def _physics(b: Budget) -> list[Figure]:
    """One camera frame of the world, in free flight where nothing can touch,
    against pymunk stepped every physics step: paper-experiment's three robots
    circling from its start, two of which soon meet and stay pressed together
    against a wall, so that most frames are pymunk's (the note says how many)."""
    from visform.world import World
    s = _scenario(EXPERIMENT)
    dt = s.timing.control_dt
    u = np.tile([1.5, 1.0], (s.n, 1))          # gentle circles, clear of the walls
    worlds = [World.from_scenario(s, free_flight=ff) for ff in (True, False)]
    ks = [iter(range(1, 10**9)) for _ in worlds]
    fast, slow = per_call_many([lambda w=w, k=k: w.step_to(u, next(k) * dt) for w, k in zip(worlds, ks)], b)
    flown = worlds[0].free_steps / max(worlds[0]._steps, 1)
    return [times_ms("stage.physics", fast, baseline="stage.physics.pymunk",
                     note=f"one camera frame: {dt / s.timing.physics_dt:.1f} physics steps, n={s.n}, "
                          f"{100 * flown:.0f} % of them in free flight"),
            times_ms("stage.physics.pymunk", slow, note="the same frames, pymunk stepped every physics step")]


@case("world_step")
def _world_step(b: Budget) -> list[Figure]:
    """One 20 ms control step (10 physics steps) of the scaling cases' grid of
    robots, free flight against pymunk every physics step, n = 3, 22 and 1000."""
    from visform.apps.bench.scale import grid_scenario
    from visform.world import World
    figs: list[Figure] = []
    for n in (3, 22, 1000):
        s = grid_scenario(n)
        dt = s.timing.control_dt
        u = np.tile([1.2, 0.8], (n, 1))         # the whole grid circling in place (0.35 m radius)
        worlds = [World.from_scenario(s, free_flight=ff) for ff in (True, False)]
        ks = [iter(range(1, 10**9)) for _ in worlds]
        fast, slow = per_call_many([lambda w=w, k=k: w.step_to(u, next(k) * dt) for w, k in zip(worlds, ks)], b)
        flown = worlds[0].free_steps / max(worlds[0]._steps, 1)
        figs += [times_ms(f"world_step.n{n}", fast, baseline=f"world_step.n{n}.pymunk",
                          note=f"one control step: 10 physics steps, {100 * flown:.0f} % in free flight"),
                 times_ms(f"world_step.n{n}.pymunk", slow, note="the same steps, pymunk every physics step")]
    return figs


@case("stage.log")
def _log(b: Budget) -> list[Figure]:
    from visform.io.runlog import RunLog
    s = _scenario(EXPERIMENT)
    poses = _pose_sequence(s, b.frames)
    u, e = np.full((s.n, 2), 1.0), np.zeros(2 * s.n)
    with tempfile.TemporaryDirectory() as d:
        log = RunLog(Path(d) / "log.csv", s.n)
        k = iter(range(10**9))
        try:
            sec = per_call(lambda: log.write((i := next(k)) * 0.033, poses[i % len(poses)],
                                             poses[i % len(poses)], u, e), b)
        finally:
            log.close()
    return [times_ms("stage.log", sec, note="one log.csv row (written a block at a time)")]


# -- cases: tracker throughput ---------------------------------------------------------------

PALETTE = ((220, 40, 40), (235, 215, 40), (40, 90, 230), (40, 200, 60), (230, 120, 30), (180, 60, 200))


@cache
def _tracker_sequence(width: int, height: int, n: int, frames: int) -> tuple:
    """Synthetic decoded frames: n robots (distinct colour pairs, no pair the
    reverse of another up to 15 robots) on a grid, each driving forward round a
    circle (2 px a frame at 480 rows, one lap over `frames`, either way round),
    paper-experiment's mild noise and blur. Robots scale with the frame height
    (20 px bars at 480 rows)."""
    from visform.vision import synthetic as syn
    rng = np.random.default_rng(n)
    scale = height / 480
    look = syn.RobotLook().scaled(scale)
    pairs = [(PALETTE[i], PALETTE[j]) for i in range(6) for j in range(i + 1, 6)]
    pairs = (pairs + [(k, f) for f, k in pairs])[:n]     # reversed pairs only past 15 robots
    cols = math.ceil(math.sqrt(n * width / height))
    rows = math.ceil(n / cols)
    cell = np.array([width / cols, height / rows])
    centres = (np.array([(i % cols, i // cols) for i in range(n)]) + 0.5) * cell
    radius = 2.0 * scale * frames / (2 * np.pi)
    phase = rng.uniform(0, 2 * np.pi, n)
    way = rng.choice([-1.0, 1.0], n)                     # counter-clockwise or clockwise
    floor = syn.floor((width, height), texture=4.0, rng=rng)
    # sensor noise, sigma 2: one field, a different window of it per frame
    noise = rng.standard_normal((height, width + frames, 3), dtype=np.float32) * 2.0
    seq, truth = [], []
    for k in range(frames):
        a = phase + way * 2 * np.pi * k / frames
        uv = centres + radius * np.column_stack([np.cos(a), np.sin(a)])
        f = floor.copy()
        syn.draw_robots(f, uv, a + way * np.pi / 2, pairs, look, ss=4)
        f = syn.degrade(f, rng, blur=0.6) + noise[:, k:k + width]
        seq.append(np.clip(np.rint(f), 0, 255).astype(np.uint8))
        truth.append(uv)
    return seq, truth, pairs


def _tracker_case(width: int, height: int, n: int, target: Target | None):
    name = f"tracker.{width}x{height}_n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.vision import Scene, inrange_step
        from visform.vision.tracker import MarkerColours, Tracker
        if width * height > b.tracker_max_pixels:
            return [Skipped(name, "--quick: run in the full suite only")]
        frames, truth, pairs = _tracker_sequence(width, height, n, b.frames)
        t = Tracker([MarkerColours(i + 1, f, k) for i, (f, k) in enumerate(pairs)], (width, height))
        t.update(frames[0])              # first acquisition; then one period of tracking
        hits = 0
        for k in range(1, len(frames) + 1):
            d = t.update(frames[k % len(frames)])
            hits += int(np.sum(d.detected & (np.hypot(*(d.uv - truth[k % len(frames)]).T) < 3.0)))
        scene = Scene(frames, np.array(truth), np.zeros((len(frames), n)), t.robots, (width, height))
        ours, base = per_call_many([Cycle(frames, t.update), Cycle(frames, inrange_step(scene))], b)
        colours = {c for p in pairs for c in p}
        bname = f"{name}.baseline_inrange_cc"
        return [rates(name, ours, "fps", target=target, baseline=bname,
                      note=f"{100 * hits / (n * len(frames)):.1f} % of robots found within 3 px"),
                rates(bname, base, "fps", note=f"{len(colours)} colours x (inRange + CC)")]


_tracker_case(640, 480, 3, Target(">=", 2000))
_tracker_case(1280, 720, 10, Target(">=", 800))
_tracker_case(1920, 1080, 30, None)


@case("tracker.chroma.1280x720_n10")
def _chroma_tracker(b: Budget) -> list[Figure]:
    """The tracked path measuring and cancelling the chroma siting offset (the
    default) beside the same tracker without it, timed in turns, on the
    1280x720 sequence of `tracker.1280x720_n10` passed through libx264 with
    chroma sited left (the H.264 default: the estimate engages, +0.5 px
    across), or as rendered when PyAV is missing."""
    from visform.common.errors import InputError
    from visform.vision.tracker import MarkerColours, Tracker, TrackerParams
    frames, truth, pairs = _tracker_sequence(1280, 720, 10, b.frames)
    note = "frames as rendered (no PyAV for the h264 round trip)"
    try:
        from visform.camera.codec import round_trip
        frames = round_trip(frames, "h264", chroma_location="left", preset="ultrafast")
        note = "frames through h264, chroma sited left"
    except InputError:
        pass
    robots = [MarkerColours(i + 1, f, k) for i, (f, k) in enumerate(pairs)]
    ours, plain = Tracker(robots, (1280, 720)), Tracker(robots, (1280, 720), params=TrackerParams(chroma_siting=False))
    for f in frames:
        ours.update(f)
        plain.update(f)
    err = [np.nanmean(ours.update(f).uv - u, axis=0) for f, u in zip(frames, truth)]
    shift = ours.chroma_shift
    timings = per_call_many([Cycle(frames, ours.update), Cycle(frames, plain.update)], b)
    name = "tracker.chroma.1280x720_n10"
    bias = np.mean(err, axis=0)
    return [rates(name, timings[0], "fps", target=Target(">=", 800), baseline=f"{name}.baseline_no_chroma",
                  note=f"{note}; shift taken off ({shift[0]:+.2f}, {shift[1]:+.2f}) px, "
                       f"mean bias left ({bias[0]:+.2f}, {bias[1]:+.2f}) px"),
            rates(f"{name}.baseline_no_chroma", timings[1], "fps", note="the same tracker, chroma_siting = False")]


# -- cases: marker models and a cluttered field ----------------------------------------------

MODEL_CAMERA = dict(width=1280, height_px=720, focal_px=800.0, height=1.6)   # 500 px/m, as vss-dots


def _marker_models() -> dict:
    from visform.common.specs import MarkerGeometry
    body = dict(body_length=0.075, body_width=0.075)
    return {"bars": MarkerGeometry(),
            "dots": MarkerGeometry(model="dots", front_radius=0.016, back_radius=0.016, heading_offset=90.0,
                                   **body),
            "halves": MarkerGeometry(model="halves", tag_length=0.065, tag_width=0.065, **body)}


@cache
def _model_sequence(model: str, n: int, frames: int, field: bool) -> tuple:
    """Rendered 1280x720 frames of `n` robots with marker model `model`, each
    driving round a circle (one lap over `frames`), mild noise and blur; with
    `field`, on the VSS field (lines, rails, ball, three opponents with
    multi-colour tags, vignette, JPEG). Returns (frames, robots, model, H)."""
    from visform.camera.render import Renderer
    from visform.camera.spec import CameraSpec, EffectsSpec
    from visform.vision.colours import MarkerColours
    m = _marker_models()[model]
    cam = CameraSpec(**MODEL_CAMERA)
    pairs = [(PALETTE[i], PALETTE[j]) for i in range(6) for j in range(i + 1, 6)][:n]
    fx = EffectsSpec(noise_sigma=1.0, blur_sigma=0.7)
    if field:
        fx = EffectsSpec(noise_sigma=1.0, blur_sigma=0.7, vignette=0.25, jpeg_quality=85, field="vss",
                         opponents=3, floor_colour=(28, 30, 30))
    r = Renderer(cam, m, pairs, fx, 5, arena=[-0.75, 0.75, -0.65, 0.65])
    cols = math.ceil(math.sqrt(n * 16 / 9))
    grid = np.array([((i % cols + 0.5) / cols - 0.5) * 1.1 for i in range(n)]), \
        np.array([((i // cols + 0.5) / math.ceil(n / cols) - 0.5) * 0.9 for i in range(n)])
    a = 2 * np.pi * np.arange(frames)[:, None] / frames + np.arange(n)[None]
    poses = np.stack([grid[0] + 0.05 * np.cos(a), grid[1] + 0.05 * np.sin(a), a + np.pi / 2], axis=-1)
    seq = [r.render(p, k / 30).copy() for k, p in enumerate(poses)]
    return seq, [MarkerColours(i + 1, f, b) for i, (f, b) in enumerate(pairs)], m, cam.homography()


@case("tracker.model.1280x720_n10")
def _model_trackers(b: Budget) -> list[Figure]:
    """The tracked path of each marker model, the three timed in turns (so the
    machine's load hits them alike), bars the baseline of the others."""
    from visform.io.markers import make_tracker
    runs, notes = [], []
    for model in ("bars", "dots", "halves"):
        frames, robots, m, H = _model_sequence(model, 10, b.frames, False)
        t = make_tracker(robots, (1280, 720), None if model == "bars" else m, H)
        for f in frames:
            t.update(f)
        found = np.mean([t.update(f).detected.mean() for f in frames])
        runs.append(Cycle(frames, t.update))
        notes.append(f"tracked path, {100 * found:.1f} % of robots found")
    timings = per_call_many(runs, b)
    base = "tracker.model.bars.1280x720_n10"
    return [rates(f"tracker.model.{model}.1280x720_n10", timing, "fps", target=Target(">=", 800),
                  baseline=None if model == "bars" else base, note=note)
            for model, timing, note in zip(("bars", "dots", "halves"), timings, notes)]


@case("tracker.acquire.vss_720p")
def _acquire_field(b: Budget) -> list[Figure]:
    """All robots lost on a cluttered VSS field at 1280x720: the marker-model
    search (dots, sizes from the model) beside today's full-frame search (the
    bars tracker, nothing learned: decimated by 2, then full resolution)."""
    from visform.io.markers import make_tracker
    frames, robots, m, H = _model_sequence("dots", 3, 8, True)
    ours, today = make_tracker(robots, (1280, 720), m, H), make_tracker(robots, (1280, 720))
    if not ours.update(frames[0]).detected.all():
        raise RuntimeError("the dots tracker missed a robot on the field frame")
    fresh = lambda t: Cycle(frames, lambda f: (copy.deepcopy(t), f))       # noqa: E731

    def acquire(state):
        t, f = state
        t.tracked[:] = False
        t.geom[:] = np.nan                  # as on a first frame: nothing learned
        t.update(f)
    name = "tracker.acquire.vss_720p"
    base = per_call(acquire, b, setup=fresh(today))
    return [times_ms(name, per_call(acquire, b, setup=fresh(ours)), target=Target("<=", 10.0),
                     baseline=f"{name}.baseline_bars_search",
                     note="3 robots (dots) lost on a field with lines, rails, ball, 3 opponents"),
            times_ms(f"{name}.baseline_bars_search", base, note="today's full-frame search, same frames")]


# -- cases: control step ---------------------------------------------------------------------

def _control_case(n: int, target: Target | None):
    name = f"control_step.n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.formation.controller import control_step
        from visform.formation.error_model import formation_error, jacobian
        from visform.formation.law import saturating_gain
        x = _control_inputs(n)
        laws = _laws(n)

        def ours():
            return control_step(laws, x["xi"], x["phi"], x["v"], x["phi_dot"], x["xi_d"],
                                x["xi_d_dot"], x["kg"], x["a"])[0]
        note = "formation law + robot laws"
        bname = f"{name}.dense_solve"
        if n > b.dense_max_n:
            return [times_ms(name, per_call(ours, b), target=target, note=note),
                    Skipped(bname, f"--quick: one dense {2 * n}x{2 * n} solve takes seconds")]
        J = jacobian(n)
        yd_dot = J @ np.ravel(x["xi_d_dot"])

        def dense():
            e = formation_error(x["xi"], x["xi_d"])
            xr = np.linalg.solve(J, yd_dot + saturating_gain(e, x["kg"], x["a"])).reshape(n, 2)
            return laws.voltages(xr, x["v"], x["phi"], x["phi_dot"])
        if not np.allclose(ours(), dense(), atol=1e-9):
            raise RuntimeError(f"{name}: the dense baseline disagrees with the O(n) law")
        t_ours, t_dense = per_call_many([ours, dense], b)
        return [times_ms(name, t_ours, target=target, baseline=bname, note=note),
                times_ms(bname, t_dense, note="numpy.linalg.solve on the dense J")]


for _n, _t in ((3, None), (30, None), (300, None), (3000, Target("<=", 0.5))):
    _control_case(_n, _t)


# -- cases: closed loop ----------------------------------------------------------------------

@case("stage.render.n30_1080p")
def _render_30(b: Budget) -> list[Figure]:
    """The camera of the 30-robot loop alone: 1920x1080, noise and blur, every
    robot moving (the render share of closed_loop.camera_n30_1080p)."""
    from visform.apps.bench.scale import camera_grid_scenario
    s = camera_grid_scenario(30, (1920, 1080), 5.0)
    r = _renderer(s)
    dt = s.timing.control_dt
    poses = _pose_sequence(s, b.frames)
    k = iter(range(10**9))
    return [times_ms("stage.render.n30_1080p",
                     per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                     note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}, noise and blur")]


TOP_STAGES = ("sense", "control", "physics", "log")


def _timed(owner, attr: str, calls: list[float]) -> None:
    """Time every call of `owner.attr` (a bound method of an object the run was
    built from) by the thread's CPU clock, about 1 us a call."""
    fn = getattr(owner, attr)

    def timed(*a, **k):
        t0 = time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            calls.append(time.thread_time() - t0)
    setattr(owner, attr, timed)


def stage_clock(times: dict[str, list[float]]):
    """An `instrument` hook for :func:`visform.sim.loop.run`: times the loop's
    stages, by stage name, into `times` ("sense" holds render, track, filter and
    jacobian in camera runs)."""
    def instrument(parts) -> None:
        clock = {k: times.setdefault(k, []) for k in TOP_STAGES}
        _timed(parts.sensing, "measure", clock["sense"])
        _timed(parts.controller, "voltages", clock["control"])
        _timed(parts.world, "step_to", clock["physics"])
        _timed(parts.log, "write", clock["log"])
        _timed(parts.log, "close", clock["log"])
        camera = getattr(parts.sensing, "perception", None)
        if camera is not None:
            _timed(camera.tracker, "update", times.setdefault("track", []))
            _timed(camera.filter, "update", times.setdefault("filter", []))
            _timed(parts.sensing.jacobian, "update", times.setdefault("jacobian", []))
            source = parts.sensing.source
            while not hasattr(source, "renderer"):       # the chain of frame sources
                source = source.source
            _timed(source.renderer, "render", times.setdefault("render", []))
    return instrument


def loop_figures(name: str, s, b: Budget, target: Target | None, note: str,
                 baseline: str | None = None, **run_kw) -> list[Figure]:
    """Simulated seconds per CPU second of ``visform.sim.loop.run(s)`` (no
    video, no figures; `run_kw` passed on, e.g. the log format), its CPU time
    per control step, and the split by stage from one more, instrumented run
    (the log's share of the step among them)."""
    from visform.sim import loop
    cpu, wall = [], []
    with tempfile.TemporaryDirectory() as d:
        def cpu_of(sc, out: str, instrument=None) -> tuple[float, dict]:
            c0 = time.process_time()
            sm = loop.run(sc, Path(d) / out, video=False, progress=False, figures=False,
                          instrument=instrument, **run_kw).summary
            return time.process_time() - c0, sm
        cpu_of(s.with_overrides(duration=min(1.0, s.timing.duration)), "warmup")
        # set-up, summary and one step, by CPU time: taken off each run's CPU time
        one = s.with_overrides(duration=s.timing.control_dt)
        fixed = min(cpu_of(one, f"one{k}")[0] for k in range(2))
        per_step = []
        for k in range(b.loop_repeats):
            c, sm = cpu_of(s, f"r{k}")
            cpu.append(sm["duration"] / max(c - fixed, 1e-6))
            wall.append(sm["duration"] / max(sm["wall_time_s"], 1e-3))
            per_step.append((c - fixed) / sm["steps"])
        times: dict[str, list[float]] = {}      # one more run, instrumented: the split by stage
        c, sm = cpu_of(s, "stages", stage_clock(times))
    figs = [Figure(name, "x", tuple(cpu), lower_is_better=False, target=target, note=note,
                   wall=tuple(wall), baseline=baseline),
            times_ms(f"{name}.per_step", per_step, note="CPU time of one control step (set-up taken off)")]
    steps = sm["steps"]
    for stage, calls in times.items():
        if calls:
            figs.append(times_ms(f"{name}.per_frame.{stage}", calls,
                                 note=f"inside the loop: {len(calls) / steps:g} calls a step"))
            figs.append(Figure(f"{name}.mean.{stage}", "ms", (1e3 * sum(calls) / steps,),
                               note="inside the loop: the stage's CPU time per step (mean)"))
    other = c - fixed - sum(sum(times.get(k, ())) for k in TOP_STAGES)
    figs.append(Figure(f"{name}.per_frame.loop_other", "ms", (1e3 * other / steps,),
                       note="the loop's own time a step (mean): its CPU time less its stages"))
    figs.append(Figure(f"{name}.log_share", "%", (100 * sum(times["log"]) / max(c - fixed, 1e-9),),
                       note="writing the log (rows, blocks, closing) in the instrumented run's CPU time"))
    return figs


def _closed_loop_case(name: str, scenario_name: str, effects: str, target: Target | None,
                      safety: bool | None = None, baseline: str | None = None,
                      max_duration: float | None = None):
    """`safety`: the scenario's [safety] filter on or off (None: as it is);
    `max_duration`: simulated seconds at most per run (the largest scenarios)."""
    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = _scenario(scenario_name)
        if safety is not None:
            s = replace(s, safety=replace(s.safety, enabled=safety))
        if max_duration is not None:
            s = s.with_overrides(duration=min(max_duration, s.timing.duration))
        if s.plane == "image":
            import visform.sim.camera_sensing  # noqa: F401  (skip cleanly while it cannot load)
        if effects == "off":
            from visform.camera.spec import EffectsSpec
            s = replace(s, effects=EffectsSpec())
        if b.loop_duration is not None:
            s = s.with_overrides(duration=min(b.loop_duration, s.timing.duration))
        note = f"{s.timing.duration:g} s simulated, n={s.n}"
        if s.plane == "image":
            note += f", effects {effects}"
        if safety is not None:
            note += f", barrier filter {'on' if safety else 'off'}"
        return loop_figures(name, s, b, target, note, baseline=baseline)


_closed_loop_case("closed_loop.paper_sim1", "paper-sim1", "n/a", Target(">=", 50))
_closed_loop_case("closed_loop.paper_experiment.effects", EXPERIMENT, "on", Target(">=", 30))
_closed_loop_case("closed_loop.paper_experiment.no_effects", EXPERIMENT, "off", Target(">=", 60))
_closed_loop_case("closed_loop.formation_22", "formation-22", "n/a", Target(">=", 30))
_closed_loop_case("closed_loop.formation_22.safety", "formation-22", "n/a", Target(">=", 30),
                  safety=True, baseline="closed_loop.formation_22")
_closed_loop_case("closed_loop.grid_to_ring_100.no_safety", "grid-to-ring-100", "n/a", None,
                  safety=False, max_duration=20.0)
_closed_loop_case("closed_loop.grid_to_ring_100.safety", "grid-to-ring-100", "n/a", Target(">=", 5),
                  safety=True, baseline="closed_loop.grid_to_ring_100.no_safety", max_duration=20.0)


@case("safety_filter.n100")
def _safety_filter(b: Budget) -> list[Figure]:
    """The barrier filter alone at n = 100: the QP's inputs of a grid-to-ring-100
    run (its first 20 s, where the robots crowd), replayed in order on a fresh
    filter (warm starts as in the run), beside the control step without it."""
    from visform.formation.controller import control_step
    from visform.sim import loop
    from visform.sim.safety import SafetyFilter
    s = _scenario("grid-to-ring-100")
    s = s.with_overrides(duration=min(20.0, b.loop_duration or 20.0))
    calls: list[tuple] = []

    def record(parts) -> None:
        f = parts.safety
        inner = f.qp.filter

        def keep(p, xr, v):
            calls.append((p.copy(), np.array(xr, copy=True), np.array(v, copy=True)))
            return inner(p, xr, v)
        f.qp.filter = keep
    with tempfile.TemporaryDirectory() as d:
        loop.run(s, Path(d), video=False, progress=False, figures=False, instrument=record)
    replay = SafetyFilter(s).qp
    it = iter(())

    def one():
        nonlocal it
        try:
            args = next(it)
        except StopIteration:
            replay.__init__(s.n, replay.distance, replay.gamma, replay.arena, replay.obstacles,
                            sidestep_gain=replay.sidestep_gain)
            it = iter(calls)
            args = next(it)
        return replay.filter(*args)
    laws = _laws(s.n)
    slots = s.formation.at(0.0)
    kg, a = s.controller.kg, s.controller.a
    states = [(p, np.zeros(s.n), np.zeros(s.n), np.zeros(s.n)) for p, _, _ in calls]
    k = [0]

    def control():
        p, phi, v, w = states[k[0] % len(states)]
        k[0] += 1
        return control_step(laws, p, phi, v, w, slots[0], slots[1], kg, a)[0]
    t_filter, t_control = per_call_many([one, control], b)
    active = replay.stats.active_steps / max(replay.stats.steps, 1)
    note = f"{len(calls)} steps of grid-to-ring-100 replayed, {100 * active:.0f} % needing the QP"
    return [times_ms("safety_filter.n100", t_filter, target=Target("<=", 1.0), note=note,
                     baseline="control_step.n100.no_filter"),
            times_ms("control_step.n100.no_filter", t_control,
                     note="formation law + robot laws, n = 100, the same states")]


# -- cases: scale ----------------------------------------------------------------------------

@case("closed_loop.camera_n30_1080p")
def _camera_30(b: Budget) -> list[Figure]:
    """The camera loop with 30 robots at 1920x1080 (>= 5x real time)."""
    import visform.sim.camera_sensing  # noqa: F401
    from visform.apps.bench.scale import camera_grid_scenario
    if b is QUICK:
        return [Skipped("closed_loop.camera_n30_1080p", "--quick: run in the full suite only")]
    s = camera_grid_scenario(30, (1920, 1080), 5.0)
    return loop_figures("closed_loop.camera_n30_1080p", s, b, Target(">=", 5),
                        "5 s simulated, n=30, 1920x1080, noise and blur")


SCALE_N = (3, 10, 30, 100, 300, 1000)
SCALE_TARGETS = {100: Target(">=", 10), 1000: Target(">=", 1)}
QUICK_SCALE_MAX = 100       # --quick: up to this many robots


def scale_duration(n: int, b: Budget) -> float:
    """Simulated seconds of a scaling run: 10 s up to 100 robots, then fewer
    (2 s at 1000: the cost per step is what is measured); 1 s in --quick."""
    return 1.0 if b is QUICK else float(max(2.0, min(10.0, 1000.0 / n)))


def _scale_case(n: int):
    name = f"world_scale.n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.scale import grid_scenario
        if b is QUICK and n > QUICK_SCALE_MAX:
            return [Skipped(name, "--quick: run in the full suite only")]
        s = grid_scenario(n, scale_duration(n, b))
        return loop_figures(name, s, b, SCALE_TARGETS.get(n),
                            f"{s.timing.duration:g} s simulated, grid to a moving grid, log.csv")


for _n in SCALE_N:
    _scale_case(_n)

LOG_N = 100
LOG_VARIANTS = (("csv", 1), ("npz", 1), ("csv", 5), ("npz", 2))   # (format, every k-th step)


@case("log_share.n100")
def _log_share(b: Budget) -> list[Figure]:
    """The log's share of a 30 s world-plane run at 100 robots, by format and rate."""
    from visform.apps.bench.scale import grid_scenario
    s = grid_scenario(LOG_N, 1.0 if b is QUICK else 30.0)
    figs = []
    for fmt, every in LOG_VARIANTS:
        label = f"log_share.n{LOG_N}.{fmt}" + ("" if every == 1 else f"_every{every}")
        times: dict[str, list[float]] = {}
        with tempfile.TemporaryDirectory() as d:
            from visform.sim import loop
            loop.run(s.with_overrides(duration=min(1.0, s.timing.duration)), Path(d) / "w", video=False,
                     progress=False, figures=False, log_format=fmt, log_every=every)
            shares = []
            for k in range(max(3, b.loop_repeats)):
                times.clear()
                c0 = time.process_time()
                loop.run(s, Path(d) / f"r{k}", video=False, progress=False, figures=False,
                         instrument=stage_clock(times), log_format=fmt, log_every=every)
                shares.append(100 * sum(times["log"]) / (time.process_time() - c0))
        # the target is met with --log-format npz; log.csv stays the default (text's floor is
        # CPython's %.9g formatting, about 0.15 ms a 100-robot row)
        figs.append(Figure(label, "%", tuple(shares), target=Target("<=", 10) if fmt == "npz" else None,
                           note=f"log.{fmt}, every {every} step(s), of the whole {s.timing.duration:g} s run's CPU time"
                                + ("" if fmt == "npz" else " (the default format; the target is log.npz's)")))
    return figs


@case("stage.log.n100")
def _log_rows_100(b: Budget) -> list[Figure]:
    """One 100-robot log row, block-formatted, against the row-by-row csv writer it
    replaced, and against formatting the row's numbers alone (the floor of text)."""
    import csv as csv_mod

    from visform.io.runlog import RunLog, log_header
    n = LOG_N
    rng = np.random.default_rng(0)
    truth, meas, u, e = rng.standard_normal((n, 3)), rng.standard_normal((n, 3)), rng.standard_normal((n, 2)), \
        rng.standard_normal(2 * n)
    values = tuple([0.5, *np.concatenate([truth, meas, u], axis=1).ravel().tolist(), *e.tolist()])
    row = ",".join(["%.9g"] * len(values)) + "\r\n"
    with tempfile.TemporaryDirectory() as d:
        log = RunLog(Path(d) / "log.csv", n)
        fh = open(Path(d) / "old.csv", "w", newline="")
        w = csv_mod.writer(fh)
        w.writerow(log_header(n))

        def row_by_row():
            per = np.concatenate([truth, meas, u], axis=1)
            w.writerow([f"{v:.9g}" for v in [0.5, *per.ravel().tolist(), *e.tolist()]])
            fh.flush()
        try:
            ours, base, floor = per_call_many([lambda: log.write(0.5, truth, meas, u, e), row_by_row,
                                               lambda: row % values], b)
        finally:
            log.close()
            fh.close()
    bname = "stage.log.n100.row_by_row"
    return [times_ms("stage.log.n100", ours, baseline=bname, note="block-formatted log.csv, per row (1001 numbers)"),
            times_ms(bname, base, note="csv.writer row by row, flushed (the writer before blocks)"),
            times_ms("stage.log.n100.format_only", floor,
                     note="the row's 1001 numbers through one %.9g format call, no file: the floor of text")]

# -- cases: start-up ---------------------------------------------------------------------------

@case("startup")
def _start_up(b: Budget) -> list[Figure]:
    from visform.apps.bench.startup import start_up
    return start_up(b)


# -- cases: sweeps on Dask -------------------------------------------------------------------

@case("sweep")
def _sweep(b: Budget) -> list[Figure | Skipped]:
    from visform.apps.bench.sweep import all_figures
    return all_figures(b)


# -- cases: offline tracking -----------------------------------------------------------------

def _write_video(path: Path, frames: list, fourcc: str, fps: float = 30.0) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    if not writer.isOpened():
        raise Skip(f"this OpenCV cannot write {fourcc} video")
    for f in frames:
        writer.write(f)
    writer.release()


# (name, file suffix, fourcc): mp4v, the usual lab recording; FFV1, what `visform
# run --record` writes (lossless, so noise makes it slow to decode: full suite only)
OFFLINE_FORMATS = (("mp4v", ".mp4", "mp4v"), ("ffv1", ".mkv", "FFV1"))
OFFLINE_SCENE = (1280, 720, 10)     # width, height, robots
OFFLINE_PERIODS = 4                 # the tracker sequence's period, repeated in the file
OFFLINE_ONE_THREAD = ("mp4v",)      # also measured on one FFmpeg thread (FFV1 needs its threads)
# whose decoding is cheaper than tracking, so no overlap hides the tracker: the target is the
# wall ratio within 1.05x of its CPU floor (FFV1's is the wall ratio itself, <= 1.15)
OFFLINE_FLOOR_TARGET = ("mp4v",)


def _offline_case(label: str, suffix: str, fourcc: str):
    name = f"offline_tracking.{label}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.offline import decode_beside_tracking, decode_seconds, visform_track_seconds
        from visform.io.sources import VideoFile
        if label == "ffv1" and b is QUICK:
            return [Skipped(name, "--quick: run in the full suite only")]
        w, h, n = OFFLINE_SCENE
        frames, _, pairs = _tracker_sequence(w, h, n, b.frames)
        markers = {"robots": [{"id": i + 1, "front": list(f), "back": list(k)} for i, (f, k) in enumerate(pairs)]}
        with tempfile.TemporaryDirectory() as d:
            path, mfile = Path(d) / f"recording{suffix}", Path(d) / "markers.json"
            _write_video(path, frames * OFFLINE_PERIODS, fourcc)
            mfile.write_text(json.dumps(markers))
            video = VideoFile.open(path)
            out = Path(d) / "out"
            passes = {"decode": lambda: decode_seconds(video),
                      "track": lambda: visform_track_seconds(path, mfile, out)}
            if label in OFFLINE_ONE_THREAD:
                passes["decode1"] = lambda: decode_seconds(replace(video, threads=1))
                passes["track1"] = lambda: visform_track_seconds(path, mfile, out, decode_threads=1)
            for run_pass in passes.values():      # warm-up
                run_pass()
            got = {k: ([], []) for k in passes}   # (cpu, wall) seconds per frame
            for _ in range(max(3, b.loop_repeats)):   # the passes take turns
                for key, run_pass in passes.items():
                    c0 = time.process_time()
                    count, sec = run_pass()
                    got[key][0].append((time.process_time() - c0) / count)   # all threads: decoder's too
                    got[key][1].append(sec / count)
            if label in OFFLINE_ONE_THREAD:
                got["beside"] = tuple(map(list, zip(*decode_beside_tracking(
                    replace(video, threads=1), path, mfile, max(3, b.loop_repeats)))))
        base = f"{name}.decode_only"
        t = {k: Timing(*map(tuple, v)) for k, v in got.items()}
        dec_t, trk_t = t["decode"], t["track"]
        scene = f"{len(frames) * OFFLINE_PERIODS} frames, {w}x{h}, {n} robots, {fourcc} {suffix}"
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        wall_ratio = tuple(a / b for a, b in zip(trk_t.wall, dec_t.wall))
        floor = tuple(a / cores / b for a, b in zip(trk_t.cpu, dec_t.wall))
        figures = [times_ms(name, trk_t, baseline=base,
                            note="`visform track FILE --markers M`: read-ahead decoding, tracker, filter, poses.csv"),
                   times_ms(base, dec_t, note=f"{scene}, decoding alone (FFmpeg's threads: OpenCV's default)"),
                   Figure(f"{name}.wall_ratio", "x", wall_ratio,
                          target=None if label in OFFLINE_FLOOR_TARGET else Target("<=", 1.15),
                          note="wall time of visform track / wall time of decoding alone (2 threads overlap)"),
                   Figure(f"{name}.wall_ratio_floor", "x", floor,
                          note=f"CPU time of visform track spread over {cores} cores / wall time of decoding alone: "
                               "no overlap does better at today's costs"),
                   Figure(f"{name}.wall_ratio_vs_floor", "x", tuple(a / f for a, f in zip(wall_ratio, floor)),
                          target=Target("<=", 1.05) if label in OFFLINE_FLOOR_TARGET else None,
                          note="the wall ratio over its CPU floor, repeat by repeat: how much of the overlap "
                               "the floor allows is lost"),
                   Figure(f"{name}.cpu_overhead", "%", tuple(100 * (a / b - 1) for a, b in zip(trk_t.cpu, dec_t.cpu)),
                          note="CPU time of tracking on top of decoding, both threads")]
        if "track1" in t:
            figures += [times_ms(f"{base}.one_thread", t["decode1"], baseline=base,
                                 note="decoding alone on one FFmpeg thread"),
                        times_ms(f"{name}.one_thread", t["track1"], baseline=name,
                                 note="`visform track ... --decode-threads 1`: the tracker has the other core"),
                        Figure(f"{name}.one_thread.wall_ratio", "x",
                               tuple(a / b for a, b in zip(t["track1"].wall, dec_t.wall)),
                               note="wall time of visform track --decode-threads 1 / wall time of decoding alone "
                                    "(OpenCV's default threads)"),
                        times_ms(f"{base}.beside_tracking", t["beside"], baseline=f"{base}.one_thread",
                                 note="decoding alone on one FFmpeg thread while another process tracks "
                                      "the scene on the other core (no GIL or queue shared)"),
                        Figure(f"{name}.contention_floor", "x",
                               tuple(a / float(np.median(dec_t.wall)) for a in t["beside"].wall),
                               note="decoding on one core beside a tracker on the other / decoding alone "
                                    "(OpenCV's default threads): the best split of this machine between the "
                                    "two, so the lowest wall ratio visform track can reach here")]
        return figures


for _fmt in OFFLINE_FORMATS:
    _offline_case(*_fmt)


# -- cases: memory ---------------------------------------------------------------------------

def peak_rss_mb() -> float:
    """This process's peak resident memory, MB: VmHWM (the high-water mark of
    this address space, which an exec starts afresh), else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_probe(scenario_name: str, duration: float) -> None:
    """Child process of the memory case: run one closed loop (no video, no
    figures) and print its peak RSS after set-up and after the run, MB, as JSON."""
    from visform.sim import loop
    s = _scenario(scenario_name).with_overrides(duration=duration)
    if s.plane == "image":
        import visform.sim.camera_sensing  # noqa: F401
    before = peak_rss_mb()
    with tempfile.TemporaryDirectory() as d:
        loop.run(s, Path(d), video=False, progress=False, figures=False)
    print(json.dumps({"before_mb": before, "peak_mb": peak_rss_mb()}))


def _memory_case(scenario_name: str):
    name = f"memory.closed_loop.{scenario_name.replace('-', '_')}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = _scenario(scenario_name)
        duration = s.timing.duration if b.loop_duration is None else min(b.loop_duration, s.timing.duration)
        code = f"from visform.apps.bench.cases import memory_probe; memory_probe({scenario_name!r}, {duration!r})"
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            if "ImportError" in p.stderr or "ModuleNotFoundError" in p.stderr:
                raise Skip(last)
            raise RuntimeError(f"memory probe failed: {last}")
        m = json.loads(p.stdout.strip().splitlines()[-1])
        note = f"fresh process, {duration:g} s simulated, no video"
        return [Figure(f"{name}.peak_rss", "MB", (m["peak_mb"],), note=note,
                       target=Target("<=", 150) if scenario_name == EXPERIMENT else None),
                Figure(f"{name}.run_growth", "MB", (m["peak_mb"] - m["before_mb"],),
                       note="peak RSS during the run minus after imports and set-up")]


_memory_case("paper-sim1")
_memory_case(EXPERIMENT)


def rss_mb() -> float:
    """This process's resident memory now, MB (VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise Skip("no /proc/self/status: resident memory unknown")


def growth_probe(scenario_name: str, duration: float, every_s: float) -> None:
    """Child process of the long-run memory case: one closed loop of
    `duration` simulated s (no video, no figures), its resident memory sampled
    every `every_s` simulated s; prints the samples (t, MB) and the peak, JSON."""
    from visform.sim import loop
    s = _scenario(scenario_name).with_overrides(duration=duration)
    if s.plane == "image":
        import visform.sim.camera_sensing  # noqa: F401
    samples: list[tuple[float, float]] = []

    def instrument(parts) -> None:
        write, next_t = parts.log.write, [0.0]

        def sampled(t, *a, **k):
            write(t, *a, **k)
            if t >= next_t[0]:
                samples.append((t, rss_mb()))
                next_t[0] += every_s
        parts.log.write = sampled
    with tempfile.TemporaryDirectory() as d:
        loop.run(s, Path(d), video=False, progress=False, figures=False, instrument=instrument)
    print(json.dumps({"samples": samples, "peak_mb": peak_rss_mb()}))


LONG_RUN_S = 3600.0     # a 1-hour simulated camera run
SETTLED_S = 60.0        # growth is measured from here on


@case("memory.long_run.paper_experiment")
def _long_run(b: Budget) -> list[Figure]:
    if b is QUICK:
        return [Skipped("memory.long_run.paper_experiment", "--quick: a 1-hour run is for the full suite")]
    code = (f"from visform.apps.bench.cases import growth_probe; "
            f"growth_probe({EXPERIMENT!r}, {LONG_RUN_S!r}, 30.0)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=7200)
    if p.returncode != 0:
        raise RuntimeError(f"memory probe failed: {(p.stderr.strip().splitlines() or ['no output'])[-1]}")
    m = json.loads(p.stdout.strip().splitlines()[-1])
    t, mb = np.array(m["samples"]).T
    at = float(mb[np.searchsorted(t, SETTLED_S)])
    later = float(mb[t >= SETTLED_S].max())
    note = f"fresh process, {LONG_RUN_S:g} s simulated, RSS sampled every 30 s"
    return [Figure("memory.long_run.paper_experiment.growth", "%", (100 * (later - at) / at,),
                   target=Target("<=", 5), note=f"{note}: largest RSS after {SETTLED_S:g} s over RSS at it"),
            Figure("memory.long_run.paper_experiment.rss_at_60s", "MB", (at,), note=note),
            Figure("memory.long_run.paper_experiment.rss_max", "MB", (later,), note=note),
            Figure("memory.long_run.paper_experiment.peak_rss", "MB", (m["peak_mb"],), note=note)]


