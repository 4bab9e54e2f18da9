"""Floor perception over several cameras: fusion weights by place in each view,
no jump at a seam's handover, coasting, the search only where a robot may be,
and the unseen part of a floor.

References: the rendered robots' true poses (the renderer draws them; only the
tests read them), closed-form view footprints of top-down pinhole cameras, and
one camera's own frame-to-frame noise measured in the same run."""

from dataclasses import replace

import numpy as np
import pytest

from visform.camera.homography import project, unproject
from visform.camera.lens import Lens, jacobian_det
from visform.camera.render import Renderer
from visform.camera.spec import CameraSpec, EffectsSpec
from visform.common.errors import InputError
from visform.common.rig import CameraRig, Rig, RobotRig
from visform.common.specs import MarkerGeometry
from visform.estimation.spec import EstimationSpec
from visform.camera.coverage import unseen_area
from visform.sim.floor_perception import FLOOR_WEIGHT, FloorPerception
from visform.vision.colours import MarkerColours
from visform.vision.tracker import Detections

DT = 1 / 30
COLOURS = [((220, 40, 40), (235, 215, 40)), ((40, 90, 230), (235, 215, 40)), ((40, 200, 60), (220, 40, 40))]
# two top-down 640x360 pinhole cameras, 500 px/m: x in [-1.09, 0.19] and [-0.19, 1.09] m, y in [-0.36, 0.36] m
SPECS = [CameraSpec(width=640, height_px=360, focal_px=500.0, height=1.0, position=(-0.45, 0.0), id=1),
         CameraSpec(width=640, height_px=360, focal_px=500.0, height=1.0, position=(0.45, 0.0), id=2)]
EFFECTS = EffectsSpec(noise_sigma=2.0, blur_sigma=0.6)


def _rig(specs, homographies=None, lenses=None) -> Rig:
    robots = tuple(RobotRig(i + 1, MarkerColours(i + 1, f, b)) for i, (f, b) in enumerate(COLOURS))
    cams = tuple(CameraRig(c.size, c.fps, c.homography() if homographies is None else homographies[k],
                           None if lenses is None else lenses[k], None, c.latency_frames, c.id)
                 for k, c in enumerate(specs))
    return Rig(robots, cams, MarkerGeometry())


def _renderers(specs, seed=3):
    return [Renderer(c, MarkerGeometry(), COLOURS, EFFECTS, seed + k) for k, c in enumerate(specs)]


def _crossing(v: float = 0.2, steps: int = 150) -> np.ndarray:
    """(T, 3, 3) true poses: robot 1 drives along +x across the seam at `v`
    m/s, robot 2 rests in camera 1's own part, robot 3 in camera 2's."""
    t = np.arange(steps) * DT
    poses = np.zeros((steps, 3, 3))
    poses[:, 0, 0], poses[:, 0, 1] = -0.55 + v * t, 0.05
    poses[:, 1] = [-0.8, -0.15, 1.0]
    poses[:, 2] = [0.8, 0.15, -2.0]
    return poses


def _run(perception, renderers, truth, frames_of=None):
    out = []
    for k, poses in enumerate(truth):
        frames = [r.render(poses, k * DT) for r in renderers]
        if frames_of is not None:
            frames = frames_of(k, frames)
        out.append(perception.update(frames))
    return out


def _steps(est_xy: np.ndarray, truth_xy: np.ndarray) -> np.ndarray:
    """|frame-to-frame change of the error| (T - 1,) m: the estimate's steps beyond the true motion."""
    e = est_xy - truth_xy
    return np.hypot(*np.diff(e, axis=0).T)


def test_handover_across_the_seam_has_no_step_beyond_one_cameras_noise():
    truth = _crossing()
    perception = FloorPerception.of_rig(_rig(SPECS), DT)
    est = _run(perception, _renderers(SPECS), truth)
    seen = np.array([e.seen for e in est])                      # (T, n, k)
    fused = np.array([e.measured for e in est])
    assert seen[:, 0].any(axis=1).all(), "robot 1 lost for a frame at the seam"
    assert seen[5:, 1, 0].all() and not seen[:, 1, 1].any() and seen[5:, 2, 1].all() and not seen[:, 2, 0].any()
    # the robot passes from camera 1 alone, through both, to camera 2 alone
    both = seen[:, 0].all(axis=1)
    assert seen[0, 0, 0] and not seen[0, 0, 1] and both.any() and seen[-1, 0, 1] and not seen[-1, 0, 0]
    err = np.hypot(*(fused[:, 0, :2] - truth[:, 0, :2]).T)
    assert err.max() < 1.5e-3                                  # 0.75 px at 500 px/m
    step = _steps(fused[:, 0, :2], truth[:, 0, :2])
    # one camera's own noise: camera 1's steps while it alone sees robot 1
    alone = seen[:, 0, 0] & ~seen[:, 0, 1]
    cam1 = np.array([e.camera_poses[0, 0, :2] for e in est])
    run = np.flatnonzero(alone[1:] & alone[:-1])
    noise = _steps(cam1, truth[:, 0, :2])[run].max()
    seam = np.flatnonzero(both[1:] | both[:-1])
    assert step[seam].max() <= max(noise, 2e-4) and step.max() <= 2e-3
    assert perception.report()["handovers"] == [1, 0, 0]
    assert [c["frames"] for c in perception.report()["cameras"]] == [len(truth)] * 2


def test_a_calibration_disagreement_is_blended_not_jumped():
    """Camera 2 calibrated 3 mm off along x: its floor poses disagree with camera
    1's by 3 mm; across the seam the fused estimate's steps stay far below it."""
    shift = np.array([[1.0, 0.0, -0.003], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])   # floor x -> x - 3 mm
    Hs = [SPECS[0].homography(), SPECS[1].homography() @ np.linalg.inv(shift)]
    truth = _crossing()
    est = _run(FloorPerception.of_rig(_rig(SPECS, Hs), DT), _renderers(SPECS), truth)
    both = np.array([e.seen[0].all() for e in est])
    gap = np.array([e.camera_poses[1, 0, 0] - e.camera_poses[0, 0, 0] for e in est])[both]
    assert np.median(gap) == pytest.approx(-0.003, abs=3e-4)
    step = _steps(np.array([e.measured[0, :2] for e in est]), truth[:, 0, :2])
    assert step.max() < 6e-4          # a switch from one camera to the other would step 3 mm


def test_weights_favour_the_view_centre_over_lens_edges_and_borders():
    """Two cameras of one view: one through a barrel lens (k1 = -0.3), whose
    corners hold fewer raw pixels per square metre. At the centre they weigh
    alike; near a corner the lens camera weighs less; near its frame's border
    a camera weighs almost nothing."""
    spec = CameraSpec(width=640, height_px=360, focal_px=500.0, height=1.0)
    lens = Lens(spec.intrinsics(), (-0.3, 0.0, 0.0, 0.0, 0.0), "standard")
    p = FloorPerception.of_rig(_rig([spec, replace(spec, id=2)], lenses=[lens, None]), DT)
    ideal = np.array([[319.5, 179.5, 0.3], [120.0, 70.0, 0.3], [319.5, 179.5, 0.3]])
    raw = lens.distort_poses(ideal)                  # camera 1 sees through its lens
    det1 = Detections(np.ones(3, bool), raw[:, :2], raw[:, 2])
    near_border = ideal.copy()
    near_border[2, :2] = [2.0, 179.5]            # robot 3: 2 px from camera 2's left border
    det2 = Detections(np.ones(3, bool), near_border[:, :2], near_border[:, 2])
    poses, seen, w, fused, rejected = p._fuse([det1, det2])
    assert seen.all() and np.allclose(w.sum(axis=1), 1.0)
    assert w[0, 0] == pytest.approx(0.5, abs=1e-3)
    # the lens's local area scale there, det d(raw)/d(ideal), is the weight ratio
    ratio = abs(jacobian_det(lens.K, lens.D, lens.model, ideal[1:2, :2])[0])
    assert ratio < 0.8 and w[1, 0] / w[1, 1] == pytest.approx(ratio, rel=1e-6)
    assert w[2, 1] / w[2, 0] == pytest.approx(FLOOR_WEIGHT / (1 + FLOOR_WEIGHT), rel=1e-6)
    np.testing.assert_allclose(poses[0, :2, :2], poses[1, :2, :2], atol=1e-9)     # one floor, both cameras
    np.testing.assert_allclose(fused[:2, :2], poses[1, :2, :2], atol=1e-9)


def test_seen_by_no_camera_coasts_then_stops():
    truth = _crossing(v=0.1, steps=40)
    estimation = EstimationSpec(max_coast=0.3)
    p = FloorPerception.of_rig(_rig(SPECS), DT, estimation)
    dark = lambda k, frames: [None, None] if k >= 20 else frames      # noqa: E731
    est = _run(p, _renderers(SPECS), truth, dark)
    f = [e.filtered for e in est]
    assert not f[19].coasting.any() and f[20].coasting.all() and np.isnan(est[20].measured).all()
    # coasting extrapolates the rates (robot 1 drives on at 0.1 m/s), then holds once stale
    assert f[24].pose[0, 0] - f[19].pose[0, 0] == pytest.approx(5 * DT * 0.1, abs=1.5e-3)
    stale = [k for k in range(20, 40) if f[k].age[0] > estimation.max_coast]
    assert stale and np.all(f[stale[-1]].rates[:, :2] == 0.0)
    np.testing.assert_array_equal(f[stale[-1]].pose, f[stale[0]].pose)
    assert p.report()["cameras"][0]["frames_missing"] == 20


def test_a_camera_searches_only_for_robots_that_may_be_in_its_view():
    truth = _crossing(steps=6)
    p = FloorPerception.of_rig(_rig(SPECS), DT)
    searched = []
    tracker = p.cameras[1].tracker
    acquire = tracker._acquire
    tracker._acquire = lambda frame, lost, *a: (searched.append(lost.tolist()), acquire(frame, lost, *a))
    _run(p, _renderers(SPECS), truth)
    # first frame: no track anywhere, every robot searched; then never robot 2 (camera 1's own part)
    assert searched[0] == [0, 1, 2] and all(1 not in s for s in searched[1:])
    masks = p._search_masks()
    assert not masks[1, 1] and not masks[0, 2] and masks[0, 1] and masks[1, 2]


def test_unseen_part_of_the_floor_is_measured():
    """The two views cover x in [-1.09, 1.09], y in [-0.36, 0.36] m: of the
    arena [-1, 1] x [-0.4, 0.4], 2.0 m x 0.08 m is unseen (closed form)."""
    rig = _rig(SPECS)
    assert unseen_area(rig.cameras, [-1.0, 1.0, -0.4, 0.4]) == pytest.approx(0.16, abs=1e-3)
    assert unseen_area(rig.cameras, [-1.0, 1.0, -0.3, 0.3]) == 0.0
    assert unseen_area(rig.cameras[:1], [-1.0, 1.0, -0.3, 0.3]) == pytest.approx(0.81 * 0.6, abs=2e-3)


def test_a_camera_without_a_homography_is_named():
    rig = _rig(SPECS)
    rig = replace(rig, cameras=(rig.cameras[0], replace(rig.cameras[1], homography=None)))
    with pytest.raises(InputError, match="camera 2: no calibrated homography"):
        FloorPerception.of_rig(rig, DT)


def test_a_detection_far_from_its_robots_track_is_rejected_and_forgotten():
    """Camera 2 takes robot 1 for its reversed twin (another robot's place,
    heading turned 180 deg): the fusion keeps camera 1's robot 1 and camera 2
    drops that track, to search for it again."""
    p = FloorPerception.of_rig(_rig(SPECS), DT)
    truth = np.array([[0.0, 0.05, 0.0], [0.1, -0.1, 0.5], [0.8, 0.15, -2.0]])
    for _ in range(3):                                   # live tracks at the truth
        p.filter.update(truth, np.ones(3, bool))
    uv = [project(c.homography(), truth[:, :2]) for c in SPECS]
    wrong = uv[1].copy()
    wrong[0] = uv[1][1]                                   # robot 1 reported at robot 2's place
    det1 = Detections(np.array([True, True, False]), uv[0], np.array([0.0, -0.5, np.nan]))
    det2 = Detections(np.array([True, False, True]), wrong, np.array([np.pi - 0.5, np.nan, 2.0]))
    poses, seen, w, fused, rejected = p._fuse([det1, det2])
    assert rejected.tolist() == [[False, False, False], [True, False, False]]
    assert seen[0].tolist() == [True, False] and w[0].tolist() == [1.0, 0.0]
    np.testing.assert_allclose(fused[:, :2], truth[:, :2], atol=1e-9)
    p.cameras[1].tracker.tracked[:] = True
    p.cameras[1].tracker.forget(rejected[1])
    assert p.cameras[1].tracker.tracked.tolist() == [False, True, True]


def test_a_cameras_known_latency_is_brought_to_the_estimates_time():
    """Camera 2 delivers its frames 2 frames late (and says so): its floor
    poses of a robot driving at 0.2 m/s are 13 mm behind camera 1's, unless
    advanced along the track's rates by its latency."""
    late = [SPECS[0], replace(SPECS[1], latency_frames=2)]
    truth = _crossing(steps=120)
    renderers = _renderers(late)
    queue = []

    def delayed(k, frames):
        queue.append(frames[1].copy())
        return [frames[0], queue[max(0, len(queue) - 3)]]

    p = FloorPerception.of_rig(_rig(late), DT)
    est = _run(p, renderers, truth, delayed)
    both = [e for e in est[30:] if e.seen[0].all()]
    assert len(both) > 10
    gap = np.array([e.camera_poses[1, 0, 0] - e.camera_poses[0, 0, 0] for e in both])
    as_seen = np.array([unproject(late[1].homography(), e.detections[1].uv[:1])[0, 0]
                        - e.camera_poses[0, 0, 0] for e in both])
    assert np.median(as_seen) == pytest.approx(-2 * DT * 0.2, abs=1e-3)       # its frame: 13 mm behind
    assert np.abs(np.median(gap)) < 1e-3
