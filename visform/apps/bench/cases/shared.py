"""What the cases share: paper-experiment's scenario, poses, frames and
tracker, the synthetic tracker sequence, the control inputs and laws, and
the closed-loop figures with their split by stage."""

from __future__ import annotations

import math
import tempfile
import time
from functools import cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from visform.apps.bench.harness import Budget, Figure, Target, times_ms

EXPERIMENT = "paper-experiment"


@cache
def load_scenario(name: str):
    from visform.sim import scenario
    return scenario.load(name)


def pose_sequence(s, frames: int, step: float = 0.005) -> NDArray[np.float64]:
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


def renderer(s, effects=None):
    from visform.camera.render import Renderer
    colours = [(r.front, r.back) for r in s.robots]
    return Renderer(s.camera, s.markers, colours, s.effects if effects is None else effects,
                    s.seed, arena=s.arena)


def all_effects(s):
    """Every effect of the renderer on at once (the render target's 'all effects')."""
    from visform.camera.spec import EffectsSpec, Occluder
    w, h = s.camera.size
    return EffectsSpec(noise_sigma=3.0, blur_sigma=0.8, gradient=0.3, vignette=0.3,
                       brightness_amplitude=0.2, brightness_period=10.0, jpeg_quality=80,
                       distractors=6, floor="texture",
                       occluders=(Occluder(size=(120.0, 90.0), start=(0.0, h / 2),
                                           velocity=(w / 4.0, 0.0)),))


@cache
def experiment_frames(frames: int) -> list:
    """paper-experiment's camera frames (its effects) of `_pose_sequence`."""
    s = load_scenario(EXPERIMENT)
    r = renderer(s)
    dt = s.timing.control_dt
    return [r.render(p, k * dt).copy() for k, p in enumerate(pose_sequence(s, frames))]


def scenario_tracker(s):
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


WIDE_LENS = (-0.3, 0.1, 0.0, 0.0, 0.0)    # wide-lens's k1, k2, p1, p2, k3


def control_inputs(n: int, seed: int = 0) -> dict:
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


def robot_laws(n: int, dt: float = 0.02):
    from visform.formation.robot_laws import RobotLaws
    return RobotLaws(np.tile([1.0, 1.3, 2.7], (n, 1)), 0.0119, 0.132, 0.17, 0.365,
                     u_max=12.0, v_hold=1e-3, dt=dt)


PALETTE = ((220, 40, 40), (235, 215, 40), (40, 90, 230), (40, 200, 60), (230, 120, 30), (180, 60, 200))


@cache
def tracker_sequence(width: int, height: int, n: int, frames: int) -> tuple:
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
