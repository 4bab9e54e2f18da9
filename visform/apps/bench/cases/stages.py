"""`stage.*` and `world_step.*`: each stage of the camera loop per frame on
paper-experiment's camera, the 30-robot camera alone, and one control step
of the world for the scaling grid."""

from __future__ import annotations

import copy
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from visform.apps.bench.harness import Budget, Figure, Target, case, per_call, per_call_many, times_ms
from visform.apps.bench.cases.shared import (
    EXPERIMENT,
    WIDE_LENS,
    Cycle,
    all_effects,
    experiment_frames,
    load_scenario,
    pose_sequence,
    renderer,
    robot_laws,
    scenario_tracker,
)

def _render_case(name: str, which: str, target: Target | None):
    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.camera.spec import EffectsSpec
        s = load_scenario(EXPERIMENT)
        effects = {"clean": EffectsSpec(), "scenario": None, "all": all_effects(s)}[which]
        r = renderer(s, effects)
        dt = s.timing.control_dt
        poses = pose_sequence(s, b.frames)
        k = iter(range(10**9))
        return [times_ms(name, per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                         target=target, note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}")]


_render_case("stage.render.clean", "clean", Target("<=", 0.3))
_render_case("stage.render.scenario_effects", "scenario", None)
_render_case("stage.render.all_effects", "all", Target("<=", 1.5))


@case("stage.render.lens_all_effects")
def _render_lens(b: Budget) -> list[Figure]:
    """All effects through a k1 = -0.3 lens: the scene drawn on the ideal
    canvas and remapped into the raw frame per moving rectangle."""
    s = load_scenario(EXPERIMENT)
    s = replace(s, cameras=(replace(s.camera, distortion=WIDE_LENS),))
    r = renderer(s, all_effects(s))
    dt = s.timing.control_dt
    poses = pose_sequence(s, b.frames)
    k = iter(range(10**9))
    return [times_ms("stage.render.lens_all_effects",
                     per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                     target=Target("<=", 1.5), baseline="stage.render.all_effects",
                     note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}, k1 = -0.3")]


@case("stage.classify")
def _classify(b: Budget) -> list[Figure]:
    from visform.vision.colours import classify
    s = load_scenario(EXPERIMENT)
    frames = experiment_frames(b.frames)
    lut = scenario_tracker(s).lut
    return [times_ms("stage.classify", per_call(Cycle(frames, lambda f: classify(f, lut)), b),
                     note="full frame, all marker colours in one lookup")]


@case("stage.blobs")
def _blobs(b: Budget) -> list[Figure]:
    from visform.vision.blobs import blobs
    from visform.vision.colours import classify
    s = load_scenario(EXPERIMENT)
    frames = experiment_frames(b.frames)
    t = scenario_tracker(s)
    classes = np.unique(t.cls)
    masks = [classify(f, t.lut)[None] == classes[:, None, None] for f in frames]
    return [times_ms("stage.blobs", per_call(Cycle(masks, blobs), b),
                     note="full-frame masks of every class, one labelling call")]


@case("stage.track.tracked")
def _track_tracked(b: Budget) -> list[Figure]:
    s = load_scenario(EXPERIMENT)
    frames = experiment_frames(b.frames)
    t = scenario_tracker(s)
    for f in frames:
        t.update(f)
    if not t.update(frames[0]).detected.all():
        raise RuntimeError("the tracker lost a robot on paper-experiment's frames")
    return [times_ms("stage.track.tracked", per_call(Cycle(frames, t.update), b),
                     note="search windows around predictions: classify, blobs, pairing, centroids")]


@case("stage.track.acquire")
def _track_acquire(b: Budget) -> list[Figure]:
    s = load_scenario(EXPERIMENT)
    frames = experiment_frames(b.frames)
    template = scenario_tracker(s)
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
    s = load_scenario(EXPERIMENT)
    H = s.camera.homography()
    poses = pose_sequence(s, b.frames)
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


@case("stage.control")
def _stage_control(b: Budget) -> list[Figure]:
    from visform.formation.step import control_step
    s = load_scenario(EXPERIMENT)
    poses = pose_sequence(s, b.frames)
    laws = robot_laws(s.n, s.timing.control_dt)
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
    s = load_scenario(EXPERIMENT)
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
    s = load_scenario(EXPERIMENT)
    poses = pose_sequence(s, b.frames)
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


@case("stage.render.n30_1080p")
def _render_30(b: Budget) -> list[Figure]:
    """The camera of the 30-robot loop alone: 1920x1080, noise and blur, every
    robot moving (the render share of closed_loop.camera_n30_1080p)."""
    from visform.apps.bench.scale import camera_grid_scenario
    s = camera_grid_scenario(30, (1920, 1080), 5.0)
    r = renderer(s)
    dt = s.timing.control_dt
    poses = pose_sequence(s, b.frames)
    k = iter(range(10**9))
    return [times_ms("stage.render.n30_1080p",
                     per_call(lambda: r.render(poses[(i := next(k)) % len(poses)], i * dt), b),
                     note=f"{s.camera.width}x{s.camera.height_px}, n={s.n}, noise and blur")]
