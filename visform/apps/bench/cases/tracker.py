"""`tracker.*`: tracker throughput on synthetic and rendered frames against
a full-frame inRange baseline, undistortion's share, chroma siting, the
marker models and acquisition on a cluttered field."""

from __future__ import annotations

import copy
import math
from functools import cache

import numpy as np

from visform.apps.bench.harness import Budget, Figure, Skipped, Target, case, per_call, per_call_many, rates, times_ms
from visform.apps.bench.cases.shared import PALETTE, WIDE_LENS, Cycle, tracker_sequence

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
    frames, truth, pairs = tracker_sequence(1280, 720, 10, b.frames)
    t = Tracker([MarkerColours(i + 1, f, k) for i, (f, k) in enumerate(pairs)], (1280, 720))
    t.update(frames[0])
    lens = Lens(intrinsics(800.0, (639.5, 359.5)), WIDE_LENS)
    poses = [np.column_stack([d.uv, d.heading]) for d in (t.update(f) for f in frames)]
    track, undistort = per_call_many([Cycle(frames, t.update), Cycle(poses, lens.undistort_poses)], b)
    share = tuple(100 * u / k for u, k in zip(undistort.cpu, track.cpu))
    return [Figure(name, "%", share, target=Target("<=", 5),
                   note=f"{1e3 * float(np.median(undistort.cpu)):.3f} ms of "
                        f"{1e3 * float(np.median(track.cpu)):.3f} ms per frame")]


def _tracker_case(width: int, height: int, n: int, target: Target | None):
    name = f"tracker.{width}x{height}_n{n}"

    @case(name)
    def run(b: Budget) -> list[Figure]:
        from visform.apps.bench.vision import Scene, inrange_step
        from visform.vision.tracker import MarkerColours, Tracker
        if width * height > b.tracker_max_pixels:
            return [Skipped(name, "--quick: run in the full suite only")]
        frames, truth, pairs = tracker_sequence(width, height, n, b.frames)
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
    frames, truth, pairs = tracker_sequence(1280, 720, 10, b.frames)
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
    from visform.vision.tracker_setup import make_tracker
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
    from visform.vision.tracker_setup import make_tracker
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
