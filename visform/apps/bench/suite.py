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
  control, physics over one frame period, logging.
- ``tracker.WxH_nN``: tracker throughput on decoded frames (synthetic frames,
  mild noise and blur) against per-colour full-frame ``cv2.inRange`` +
  ``cv2.connectedComponentsWithStats``.
- ``control_step.nN``: formation law and robot laws of N robots against the
  same step with a dense ``numpy.linalg.solve`` of J.
- ``closed_loop.*``: simulated seconds per second of ``visform.sim.loop.run``
  (physics, sensing, control and logging; no figures, no video), by CPU time
  less that of set-up, and by the loop's own ``wall_time_s``; plus the time
  of each stage inside the loop.
- ``offline_tracking``: decoding plus tracking one video file against decoding
  alone.
- ``memory.closed_loop.*``: peak resident memory of a closed-loop run in a
  fresh process, and its growth over the run.
"""

from __future__ import annotations

import os
import sys

# One core. BLAS and OpenMP read these when numpy and OpenCV load their thread
# pools, so they are set before those imports (the CLI imports this module
# before anything else that loads numpy).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
_LOADED_BEFORE = [m for m in ("numpy", "cv2") if m in sys.modules]
for _name in THREAD_ENV:
    os.environ[_name] = "1"

import copy  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from functools import cache  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Iterator, Sequence  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from visform.common.errors import InputError  # noqa: E402

FORMAT = "visform-bench/1"


# -- figures ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    """A speed target as a feature issue states it: value `op` (">=" or "<=") `value`."""

    op: str
    value: float
    source: str      # where it is stated, e.g. "issue 2"

    def met(self, x: float) -> bool:
        return x >= self.value if self.op == ">=" else x <= self.value

    def gap(self, x: float) -> float:
        """How many times too slow (>1 when missed)."""
        return self.value / x if self.op == ">=" else x / self.value

    def text(self, unit: str) -> str:
        return f"{self.op} {self.value:g} {unit} ({self.source})"


@dataclass(frozen=True)
class Figure:
    """One measured figure: `values` (one per timed repeat) in `unit`.

    `lower_is_better` says which way is faster; `baseline` names the figure it
    is compared with (the ratio is how many times faster than the baseline)."""

    name: str
    unit: str
    values: tuple[float, ...]
    lower_is_better: bool = True
    target: Target | None = None
    baseline: str | None = None
    note: str = ""
    wall: tuple[float, ...] = ()    # the same by the wall clock, where it was kept

    @property
    def median(self) -> float:
        return float(np.median(self.values))

    @property
    def quartiles(self) -> tuple[float, float]:
        q1, q3 = np.percentile(self.values, [25, 75])
        return float(q1), float(q3)

    def speedup(self, base: "Figure") -> float:
        """Times faster than `base` (>1: this one is faster)."""
        r = base.median / self.median
        return r if self.lower_is_better else 1.0 / r


@dataclass(frozen=True)
class Timing:
    """Seconds per call, one value per timed repeat, by the process's CPU clock
    (the figure) and by the wall clock."""

    cpu: tuple[float, ...]
    wall: tuple[float, ...]


def times_ms(name: str, t: Timing | Sequence[float], **kw) -> Figure:
    """A time figure in ms from a Timing (or from plain seconds)."""
    if isinstance(t, Timing):
        return Figure(name, "ms", tuple(1e3 * x for x in t.cpu), wall=tuple(1e3 * x for x in t.wall), **kw)
    return Figure(name, "ms", tuple(1e3 * x for x in t), **kw)


def rates(name: str, t: Timing, unit: str, **kw) -> Figure:
    """A throughput figure (calls per second, e.g. frames/s)."""
    return Figure(name, unit, tuple(1.0 / x for x in t.cpu), lower_is_better=False,
                  wall=tuple(1.0 / x for x in t.wall), **kw)


# -- the harness -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Budget:
    """How long to measure: `--quick` for CI (under a minute), full otherwise."""

    repeats: int          # timed repeats per figure (at most)
    warmup_s: float       # untimed calls first, at least one, for about this long
    batch_s: float        # each timed repeat loops the call until it lasts this long
    figure_s: float       # fewer repeats (at least 3) when a figure would take longer
    loop_duration: float | None   # simulated s per closed-loop run (None: the scenario's)
    loop_repeats: int
    frames: int           # frames in a tracker sequence (one period of the motion)
    dense_max_n: int      # largest n of the dense-solve baseline
    tracker_max_pixels: int   # largest frame of the tracker throughput cases


QUICK = Budget(repeats=5, warmup_s=0.02, batch_s=0.01, figure_s=0.4, loop_duration=3.0,
               loop_repeats=3, frames=24, dense_max_n=300, tracker_max_pixels=1280 * 720)
FULL = Budget(repeats=21, warmup_s=0.3, batch_s=0.05, figure_s=4.0, loop_duration=None,
              loop_repeats=5, frames=64, dense_max_n=3000, tracker_max_pixels=1920 * 1080)


class Skip(Exception):
    """A case that cannot run here; the message says why."""


@dataclass(frozen=True)
class Skipped:
    """A figure of a case that ran, left out with the reason (e.g. a baseline too slow for --quick)."""

    name: str
    reason: str


def _batch(fn: Callable, number: int, setup: Callable[[], object] | None) -> tuple[float, float]:
    """CPU and wall seconds of `number` calls of fn (with `setup`: of
    fn(setup()), timing fn only)."""
    if setup is None:
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(number):
            fn()
        return time.process_time() - c0, time.perf_counter() - w0
    cpu = wall = 0.0
    for _ in range(number):
        state = setup()
        c0, w0 = time.process_time(), time.perf_counter()
        fn(state)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
    return cpu, wall


def per_call_many(fns: list[Callable], b: Budget,
                  setups: list[Callable[[], object] | None] | None = None) -> list[Timing]:
    """Seconds per call of each of `fns`, one value per timed repeat.

    Each function is warmed up, then its batch size is doubled until a batch
    lasts `b.batch_s`; the timed repeats then take turns (f0, f1, f0, f1, ...)
    so that a change of load on a shared machine hits a figure and its
    baseline alike. With a set-up, its result is passed to the function and
    only the function is timed, call by call (for calls that need fresh state)."""
    setups = setups or [None] * len(fns)
    numbers, first = [], []
    for fn, setup in zip(fns, setups):
        end = time.perf_counter() + b.warmup_s
        _batch(fn, 1, setup)
        while time.perf_counter() < end:
            _batch(fn, 1, setup)
        number, took = 1, _batch(fn, 1, setup)
        while took[1] < b.batch_s:
            number *= 2
            took = _batch(fn, number, setup)
        numbers.append(number)
        first.append(took)
    repeats = [int(max(3, min(b.repeats, b.figure_s / t[1]))) for t in first]
    runs = [[t] for t in first]
    for r in range(1, max(repeats)):
        for i, (fn, setup) in enumerate(zip(fns, setups)):
            if r < repeats[i]:
                runs[i].append(_batch(fn, numbers[i], setup))
    return [Timing(tuple(c / k for c, _ in rs), tuple(w / k for _, w in rs)) for rs, k in zip(runs, numbers)]


def per_call(fn: Callable, b: Budget, setup: Callable[[], object] | None = None) -> Timing:
    """Seconds per call of `fn`, one value per timed repeat (see `per_call_many`)."""
    return per_call_many([fn], b, [setup])[0]


# -- machine and threads ---------------------------------------------------------------------

def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": model,
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    try:
        import pymunk
        info["pymunk"] = pymunk.version
    except ImportError:
        info["pymunk"] = None
    return info


def limit_threads() -> dict:
    """Hold every thread pool to one thread; return what was set."""
    cv2.setNumThreads(1)
    info = {"env": {k: os.environ.get(k) for k in THREAD_ENV},
            "env_set_before_import": not _LOADED_BEFORE,
            "cv2_num_threads": cv2.getNumThreads()}
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
        threadpool_limits(1)
        info["threadpoolctl"] = [{"api": p.get("user_api"), "library": p.get("internal_api"),
                                  "threads": p.get("num_threads")} for p in threadpool_info()]
    except ImportError:
        info["threadpoolctl"] = "not installed (limits set through the environment)"
    return info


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
    """Every effect of the renderer on at once (issue 3's 'with all of them')."""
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

CASES: dict[str, Callable[[Budget], list["Figure | Skipped"]]] = {}


def case(name: str):
    def register(fn):
        CASES[name] = fn
        return fn
    return register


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


_render_case("stage.render.clean", "clean", Target("<=", 0.3, "issue 3"))
_render_case("stage.render.scenario_effects", "scenario", None)
_render_case("stage.render.all_effects", "all", Target("<=", 1.5, "issue 3"))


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
    from visform.world import World
    s = _scenario(EXPERIMENT)
    world = World.from_scenario(s)
    dt = s.timing.control_dt
    u = np.tile([1.5, 1.0], (s.n, 1))          # gentle circles, clear of the walls
    k = iter(range(1, 10**9))
    return [times_ms("stage.physics", per_call(lambda: world.step_to(u, next(k) * dt), b),
                     note=f"one camera frame: {dt / s.timing.physics_dt:.1f} pymunk steps, n={s.n}")]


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
    return [times_ms("stage.log", sec, note="one log.csv row, flushed")]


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


_tracker_case(640, 480, 3, Target(">=", 2000, "issue 4"))
_tracker_case(1280, 720, 10, Target(">=", 800, "issue 4"))
_tracker_case(1920, 1080, 30, None)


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


for _n, _t in ((3, None), (30, None), (300, None), (3000, Target("<=", 0.5, "issue 2"))):
    _control_case(_n, _t)


# -- cases: closed loop ----------------------------------------------------------------------

@contextmanager
def _no_figures() -> Iterator[None]:
    """The loop's figures are drawn after its clock stops (summary's
    wall_time_s); skipping them only saves the suite's time."""
    from visform.sim import loop
    saved = loop.write_figures
    loop.write_figures = lambda *a, **k: None
    try:
        yield
    finally:
        loop.write_figures = saved


# What the loop calls once a control step, by stage: (stage, module, function);
# "sense" holds render, track, filter and jacobian in camera runs.
LOOP_STAGES = (
    ("sense", "visform.sim.loop", "IdealSensing.measure"),
    ("sense", "visform.sim.camera_sensing", "CameraSensing.measure"),
    ("render", "visform.camera.render", "Renderer.render"),
    ("track", "visform.vision.tracker", "Tracker.update"),
    ("filter", "visform.estimation.alphabeta", "PoseFilter.update"),
    ("jacobian", "visform.estimation.jacobian", "JacobianEstimator.update"),
    ("control", "visform.sim.loop", "control_step"),
    ("physics", "visform.world.space", "World.step_to"),
    ("log", "visform.io.runlog", "RunLog.write"),
)
TOP_STAGES = ("sense", "control", "physics", "log")


@contextmanager
def _stage_clock() -> Iterator[dict[str, list[float]]]:
    """Time every call of the loop's stage functions by the thread's CPU clock
    (a wrapper: about 1 us a call) for as long as the context lasts: seconds
    per call, by stage."""
    times: dict[str, list[float]] = {}
    undo = []
    try:
        for stage, module, path in LOOP_STAGES:
            try:
                mod = importlib.import_module(module)
            except ImportError:
                continue
            owner_name, _, attr = path.rpartition(".")
            owner = getattr(mod, owner_name) if owner_name else mod
            fn = getattr(owner, attr)
            calls = times.setdefault(stage, [])

            def timed(*a, _fn=fn, _calls=calls, **k):
                t0 = time.thread_time()
                try:
                    return _fn(*a, **k)
                finally:
                    _calls.append(time.thread_time() - t0)
            setattr(owner, attr, timed)
            undo.append((owner, attr, fn))
        yield times
    finally:
        for owner, attr, fn in reversed(undo):
            setattr(owner, attr, fn)


def _closed_loop_case(name: str, scenario_name: str, effects: str, target: Target):
    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.sim import loop
        s = _scenario(scenario_name)
        if s.plane == "image":
            import visform.sim.camera_sensing  # noqa: F401  (skip cleanly while it cannot load)
        if effects == "off":
            from visform.camera.spec import EffectsSpec
            s = replace(s, effects=EffectsSpec())
        if b.loop_duration is not None:
            s = s.with_overrides(duration=min(b.loop_duration, s.timing.duration))
        cpu, wall = [], []
        with tempfile.TemporaryDirectory() as d, _no_figures():
            def cpu_of(sc, out: str) -> tuple[float, dict]:
                c0 = time.process_time()
                sm = loop.run(sc, Path(d) / out, video=False, progress=False).summary
                return time.process_time() - c0, sm
            cpu_of(s.with_overrides(duration=1.0), "warmup")
            # set-up, summary and one step, by CPU time: taken off each run's CPU time
            one = s.with_overrides(duration=s.timing.control_dt)
            fixed = min(cpu_of(one, f"one{k}")[0] for k in range(2))
            for k in range(b.loop_repeats):
                c, sm = cpu_of(s, f"r{k}")
                cpu.append(sm["duration"] / max(c - fixed, 1e-6))
                wall.append(sm["duration"] / max(sm["wall_time_s"], 1e-3))
            with _stage_clock() as times:      # one more run, instrumented: the split by stage
                c, sm = cpu_of(s, "stages")
        note = f"{s.timing.duration:g} s simulated, n={s.n}"
        if s.plane == "image":
            note += f", effects {effects}"
        figs = [Figure(name, "x", tuple(cpu), lower_is_better=False, target=target, note=note,
                       wall=tuple(wall))]
        steps = sm["steps"]
        for stage, calls in times.items():
            if calls:
                figs.append(times_ms(f"{name}.per_frame.{stage}", calls,
                                     note=f"inside the loop: {len(calls) / steps:g} calls a step"))
        other = c - fixed - sum(sum(times.get(k, ())) for k in TOP_STAGES)
        figs.append(Figure(f"{name}.per_frame.loop_other", "ms", (1e3 * other / steps,),
                           note="the loop's own time a step (mean): its CPU time less its stages"))
        return figs


_closed_loop_case("closed_loop.paper_sim1", "paper-sim1", "n/a", Target(">=", 50, "issue 2"))
_closed_loop_case("closed_loop.paper_experiment.effects", EXPERIMENT, "on", Target(">=", 30, "issue 5"))
_closed_loop_case("closed_loop.paper_experiment.no_effects", EXPERIMENT, "off", Target(">=", 100, "issue 5"))
_closed_loop_case("closed_loop.formation_22", "formation-22", "n/a", Target(">=", 30, "issue 2"))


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


def _offline_case(label: str, suffix: str, fourcc: str):
    name = f"offline_tracking.{label}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.offline import decode_seconds, track_seconds
        from visform.io.sources import VideoFile
        from visform.vision.tracker import MarkerColours
        if label == "ffv1" and b is QUICK:
            return [Skipped(name, "--quick: run in the full suite only")]
        frames, _, pairs = _tracker_sequence(640, 480, 3, 2 * b.frames)
        robots = [MarkerColours(i + 1, f, k) for i, (f, k) in enumerate(pairs)]
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / f"recording{suffix}"
            _write_video(path, frames, fourcc)
            video = VideoFile.open(path)
            decode_seconds(video)                 # warm-up of both passes
            track_seconds(video, robots)
            dec, trk = ([], []), ([], [])          # (cpu, wall) seconds per frame
            for _ in range(max(3, b.loop_repeats)):   # the passes take turns
                for out, run_pass in ((dec, lambda: decode_seconds(video)),
                                      (trk, lambda: track_seconds(video, robots))):
                    c0 = time.process_time()
                    count, sec = run_pass()[:2]
                    out[0].append((time.process_time() - c0) / count)   # all threads: decoder's too
                    out[1].append(sec / count)
        base = f"{name}.decode_only"
        dec_t, trk_t = Timing(*map(tuple, dec)), Timing(*map(tuple, trk))
        return [times_ms(name, trk_t, baseline=base, note="decode, tracker and pose filter, per frame"),
                times_ms(base, dec_t, note=f"{len(frames)} frames, 640x480, 3 robots, {fourcc} {suffix}"),
                Figure(f"{name}.overhead", "%", tuple(100 * (t / d - 1) for t, d in zip(trk_t.cpu, dec_t.cpu)),
                       target=Target("<=", 30, "issue 6"), note="tracking time on top of decoding alone",
                       wall=tuple(100 * (t / d - 1) for t, d in zip(trk_t.wall, dec_t.wall)))]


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
    with tempfile.TemporaryDirectory() as d, _no_figures():
        loop.run(s, Path(d), video=False, progress=False)
    print(json.dumps({"before_mb": before, "peak_mb": peak_rss_mb()}))


def _memory_case(scenario_name: str):
    name = f"memory.closed_loop.{scenario_name.replace('-', '_')}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        s = _scenario(scenario_name)
        duration = s.timing.duration if b.loop_duration is None else min(b.loop_duration, s.timing.duration)
        code = f"from visform.apps.bench.suite import memory_probe; memory_probe({scenario_name!r}, {duration!r})"
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            if "ImportError" in p.stderr or "ModuleNotFoundError" in p.stderr:
                raise Skip(last)
            raise RuntimeError(f"memory probe failed: {last}")
        m = json.loads(p.stdout.strip().splitlines()[-1])
        note = f"fresh process, {duration:g} s simulated, no video"
        return [Figure(f"{name}.peak_rss", "MB", (m["peak_mb"],), note=note),
                Figure(f"{name}.run_growth", "MB", (m["peak_mb"] - m["before_mb"],),
                       note="peak RSS during the run minus after imports and set-up")]


_memory_case("paper-sim1")
_memory_case(EXPERIMENT)


# -- the suite -------------------------------------------------------------------------------

@dataclass
class Results:
    figures: list[Figure] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)   # wall time of each case
    cpu_share: dict[str, float] = field(default_factory=dict)  # CPU time / wall time of each case


def select(only: str | None) -> list[str]:
    names = [n for n in CASES if only is None or only in n]
    if not names:
        raise InputError(f"--only {only}: no benchmark matches; names: {', '.join(CASES)}")
    return names


def run_suite(names: list[str], b: Budget, progress: Callable[[str], None] = lambda _: None) -> Results:
    res = Results()
    for name in names:
        progress(name)
        t0, c0, measured = time.perf_counter(), _cpu_seconds(), len(res.figures)
        try:
            for item in CASES[name](b):
                if isinstance(item, Skipped):
                    res.skipped[item.name] = item.reason
                else:
                    res.figures.append(item)
        except Skip as exc:
            res.skipped[name] = str(exc)
        except ImportError as exc:
            res.skipped[name] = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # a broken case is reported, and makes the exit status 1
            res.errors[name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc(file=sys.stderr)
        wall = time.perf_counter() - t0
        res.seconds[name] = round(wall, 2)
        if len(res.figures) > measured:
            res.cpu_share[name] = round((_cpu_seconds() - c0) / max(wall, 1e-9), 2)
    return res


def _cpu_seconds() -> float:
    """CPU time of this process and its finished children (user + system), s."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


CONTENDED = 0.8   # a case that got less CPU than this share of its wall time was slowed by others


def _key_unit(unit: str) -> str:
    return {"%": "pct"}.get(unit, unit.lower())


def to_json(res: Results, mode: str, machine: dict, threads: dict, started: str, elapsed: float,
            only: str | None) -> dict:
    """One object: run information, then per figure NAME.median_UNIT, .q1_UNIT,
    .q3_UNIT, .min_UNIT, .max_UNIT (process CPU time), .wall_median_UNIT (the
    wall clock's median, or null), .unit, .runs, .target, .met, .gap (times too
    slow; below 1 the margin), .ratio (times faster than .baseline), .note."""
    out: dict = {"format": FORMAT, "mode": mode, "only": only,
                 "started": started, "elapsed_s": round(elapsed, 2),
                 "machine": machine, "threads": threads}
    by_name = {f.name: f for f in res.figures}
    for f in res.figures:
        u = _key_unit(f.unit)
        q1, q3 = f.quartiles
        base = by_name.get(f.baseline) if f.baseline else None
        out.update({f"{f.name}.median_{u}": f.median, f"{f.name}.q1_{u}": q1, f"{f.name}.q3_{u}": q3,
                    f"{f.name}.min_{u}": min(f.values), f"{f.name}.max_{u}": max(f.values),
                    f"{f.name}.wall_median_{u}": float(np.median(f.wall)) if f.wall else None,
                    f"{f.name}.unit": f.unit, f"{f.name}.runs": len(f.values),
                    f"{f.name}.target": f.target.text(f.unit) if f.target else None,
                    f"{f.name}.met": f.target.met(f.median) if f.target else None,
                    f"{f.name}.gap": f.target.gap(f.median) if f.target else None,
                    f"{f.name}.ratio": f.speedup(base) if base else None,
                    f"{f.name}.baseline": f.baseline if base else None,
                    f"{f.name}.note": f.note})
    out["skipped"] = res.skipped
    out["errors"] = res.errors
    out["case_seconds"] = res.seconds
    out["cpu_share"] = res.cpu_share
    return out


def _num(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


HEADER = ["figure", "median", "q1-q3", "wall", "unit", "target", "met", "vs baseline"]


def table_rows(out: dict) -> list[list[str]]:
    """The table's rows from a :func:`to_json` object, in the order measured."""
    rows = []
    for name in (k[:-len(".runs")] for k in out if k.endswith(".runs")):
        unit = out[f"{name}.unit"]
        med, q1, q3, wall = (out[f"{name}.{k}_{_key_unit(unit)}"]
                             for k in ("median", "q1", "q3", "wall_median"))
        met, ratio = out[f"{name}.met"], out[f"{name}.ratio"]
        rows.append([name, _num(med), f"{_num(q1)}-{_num(q3)}" if out[f"{name}.runs"] > 1 else "",
                     "" if wall is None else _num(wall), unit, out[f"{name}.target"] or "",
                     "" if met is None else "yes" if met else f"NO ({out[f'{name}.gap']:.2f}x short)",
                     "" if not ratio else f"{ratio:,.0f}x" if ratio >= 1000 else f"{ratio:.3g}x"])
    return rows


def machine_line(out: dict) -> str:
    m, t = out["machine"], out["threads"]
    return (f"{m['cpu']}, {m['cores']} cores (load {m['load_average']}), {m['platform']}; Python "
            f"{m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']}, pymunk {m['pymunk']}; one "
            f"thread (OpenCV {t['cv2_num_threads']}, BLAS/OpenMP by environment); {out['mode']} run "
            f"of {out['started']}, {out['elapsed_s']:.0f} s")


def text_table(out: dict) -> str:
    rows = [HEADER] + table_rows(out)
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines += [f"skipped  {name}: {why}" for name, why in out["skipped"].items()]
    lines += [f"ERROR    {name}: {why}" for name, why in out["errors"].items()]
    return "\n".join(lines + ["", machine_line(out)] + _contention(out))


def _contention(out: dict) -> list[str]:
    slow = {k: v for k, v in out.get("cpu_share", {}).items() if v < CONTENDED}
    if not slow:
        return []
    return [f"warning: other processes took the CPU: these cases got less than {CONTENDED:.0%} of a "
            "core and read slow: " + ", ".join(f"{k} ({v:.0%})" for k, v in slow.items())]


def markdown_table(out: dict) -> str:
    """The table with each figure's note, as Markdown."""
    lines = ["| " + " | ".join(HEADER + ["note"]) + " |", "|" + "---|" * (len(HEADER) + 1)]
    lines += ["| `" + r[0] + "` | " + " | ".join(r[1:] + [out[f"{r[0]}.note"]]) + " |"
              for r in table_rows(out)]
    pad = " |" * (len(HEADER) - 1)
    lines += [f"| `{name}` | skipped: {why}{pad}" for name, why in out["skipped"].items()]
    lines += [f"| `{name}` | ERROR: {why}{pad}" for name, why in out["errors"].items()]
    return "\n".join(lines + ["", machine_line(out)] + _contention(out))


def _saved(path: str) -> dict:
    from visform.common.tables import load_json
    out = load_json(path)
    if not isinstance(out, dict) or out.get("format") != FORMAT:
        raise InputError(f"{path}: format: expected {FORMAT!r} (the output of visform bench --json)")
    return out


def bench_command(args) -> int:
    if args.markdown:               # render a saved run, measure nothing
        print(markdown_table(_saved(args.markdown)))
        return 0
    b = QUICK if args.quick else FULL
    names = select(args.only)
    threads = limit_threads()
    machine = machine_info()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    show = sys.stderr.isatty()
    res = run_suite(names, b, (lambda n: sys.stderr.write(f"\rbench: {n:<48}")) if show else (lambda _: None))
    if show:
        sys.stderr.write("\r" + " " * 56 + "\r")
    out = to_json(res, "quick" if args.quick else "full", machine, threads, started,
                  time.perf_counter() - t0, args.only)
    if args.json:
        print(json.dumps(out, indent=1))
    elif args.markdown == "":
        print(markdown_table(out))
    else:
        print(text_table(out))
    return 1 if res.errors else 0
