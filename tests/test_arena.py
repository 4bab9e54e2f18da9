"""Several cameras over one floor in the closed loop: the arena-2cam and
arena-4cam scenarios, their calibration files (re-derived from rendered
frames), the formation across the seams, and the unseen-floor warning.

References: the world's true poses and the simulator's true cameras (read
here only, as the referee; the loop and the calibration never read them), the
issue's targets (slots within 5 mm, seam step <= 2 mm, no robot lost for a
frame, cameras agreeing within 3 mm in their overlap, no contact and no
safety-distance violation)."""

from dataclasses import replace

import numpy as np
import pytest

from visform.calibrate.file import read_calibration
from visform.camera.homography import project, unproject
from visform.session.driver import run
from visform.session.resolver import resolve
from visform.sim import scenario
from visform.sim.floor_points import floor_calibration
from visform.sim.floor_sensing import check_coverage
from visform.sim.loop import ClosedLoop, build_parts


def _floor_grid(arena, step=0.05):
    x0, x1, y0, y1 = arena
    xs, ys = np.arange(x0 + 0.05, x1 - 0.05 + 1e-9, step), np.arange(y0 + 0.05, y1 - 0.05 + 1e-9, step)
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def _in_view(spec, xy, margin=0.0):
    uv = project(spec.homography(), xy)
    return (uv[:, 0] >= margin) & (uv[:, 1] >= margin) & (uv[:, 0] <= spec.width - 1 - margin) \
        & (uv[:, 1] <= spec.height_px - 1 - margin)


def _check_shipped(name):
    """The shipped calibration file against the true cameras (the referee)."""
    s = scenario.load(name)
    shipped = read_calibration(s.calibration)
    xy = _floor_grid(s.arena)
    for spec in s.cameras:
        seen = xy[_in_view(spec, xy)]
        # a pixel seen by the true camera maps to its floor point within 1.5 mm
        err = np.hypot(*(unproject(shipped.camera_of(spec.id).homography, project(spec.homography(), seen))
                         - seen).T)
        assert err.max() < 1.5e-3, (spec.id, err.max())
    # the cameras agree on a floor spot in their overlap (the issue asks 3 mm)
    for a in range(len(s.cameras)):
        for b in range(a + 1, len(s.cameras)):
            both = xy[_in_view(s.cameras[a], xy, 20) & _in_view(s.cameras[b], xy, 20)]
            if not len(both):
                continue
            pa, pb = (unproject(shipped.camera_of(c.id).homography, project(c.homography(), both))
                      for c in (s.cameras[a], s.cameras[b]))
            assert np.hypot(*(pa - pb).T).max() < 3e-3


def _check_rederived(name):
    """The same fit from the same rendered frames gives the shipped file
    (tolerance: OpenCV's kernels differ by CPU)."""
    s = scenario.load(name)
    shipped = read_calibration(s.calibration)
    xy = _floor_grid(s.arena)
    for spec, table in zip(s.cameras, floor_calibration(s)):
        assert table["image_size"] == list(spec.size) == list(shipped.camera_of(spec.id).image_size)
        seen = xy[_in_view(spec, xy)]
        again = project(np.array(table["homography"]), seen)
        assert np.abs(again - project(shipped.camera_of(spec.id).homography, seen)).max() < 0.05, spec.id


@pytest.mark.parametrize("name", ["arena-2cam", "arena-4cam"])
def test_shipped_calibrations_place_the_floor_within_a_few_mm(name):
    _check_shipped(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["arena-2cam", "arena-4cam"])
def test_shipped_calibrations_are_rederived_from_rendered_frames(name):
    _check_rederived(name)


def _stepped(s, steps):
    """Step scenario `s`'s default parts (no files): true poses and the fused
    floor estimates, each step."""
    rig = resolve(s)
    parts = build_parts(s, rig, None, video=False, log_format=None)
    loop = ClosedLoop(s, parts)
    truth, est = [], []
    for _ in range(steps):
        truth.append(parts.world.poses.copy())       # the world the cameras render this step
        loop.step()
        est.append(parts.sensing.estimate)
    return truth, est, loop


def _seam_figures(truth, est):
    truth = np.array(truth)
    fused = np.array([e.filtered.pose for e in est])
    measured = np.array([e.measured for e in est])
    seen = np.array([e.seen.any(axis=1) for e in est])
    both = np.array([e.seen.sum(axis=1) > 1 for e in est])
    step = lambda p: np.hypot(*np.diff(p[..., :2] - truth[..., :2], axis=0).transpose(2, 0, 1))  # noqa: E731
    near = both[1:] | both[:-1]
    return seen, both, step(fused)[near], step(measured)[near], np.hypot(*(measured - truth)[..., :2].T)


def test_arena_2cam_crosses_the_seam_without_a_step_or_a_lost_frame():
    """The first 11 s: the grid's right column crosses the seam (x = 0)."""
    s = scenario.load("arena-2cam")
    truth, est, loop = _stepped(s, 330)
    seen, both, step_f, step_m, err = _seam_figures(truth, est)
    assert seen.all(), "a robot lost for a frame"
    assert both.any(axis=0)[[3, 7, 11]].all()
    assert step_f.max() <= 2e-3 and step_m.max() <= 2e-3
    assert err.max() < 2e-3
    handed = loop.parts.sensing.perception.handovers
    assert (handed[[3, 7, 11]] >= 1).all()


@pytest.mark.slow
def test_arena_2cam_reaches_its_slots_across_the_seam_and_back(tmp_path):
    s = scenario.load("arena-2cam")
    truth, est, loop = _stepped(s, int(round(s.timing.duration / s.timing.control_dt)))
    seen, both, step_f, step_m, err = _seam_figures(truth, est)
    assert seen.all() and step_f.max() <= 2e-3 and step_m.max() <= 2e-3
    t_end = len(truth) * s.timing.control_dt
    slots = loop.slots.at(t_end)[0]
    final = loop.parts.world.poses[:, :2]
    assert np.hypot(*(final - slots).T).max() < 5e-3
    assert (loop.parts.sensing.perception.handovers >= 2).all()       # across and back
    assert not any(dict(loop.parts.world.contacts).values())


def test_arena_4cam_sees_every_robot_from_the_start():
    s = scenario.load("arena-4cam")
    truth, est, _ = _stepped(s, 30)
    seen, both, step_f, step_m, err = _seam_figures(truth, est)
    assert seen.all() and err.max() < 2e-3


@pytest.mark.slow
def test_arena_4cam_reaches_its_ring_without_contact_or_violation(tmp_path):
    s = scenario.load("arena-4cam")
    sm = run(s, tmp_path, video=False, progress=False, figures=False).summary
    assert not any(sm["contacts"].values()), sm["contacts"]
    safety = sm["safety"]
    assert safety["min_pair_distance_m"] >= s.safety.distance, safety
    arr_final = sm["slot_error_final_max"]
    assert arr_final is not None and arr_final < 0.01
    assert all(c == 0 for c in sm["stopped_frames"])


def test_views_that_leave_floor_unseen_are_warned(capsys):
    """arena-2cam's calibrated views hold y in [-0.8, 0.8] m: a floor 1.8 m deep
    leaves two 3 m x 0.1 m strips unseen (0.6 m^2, within the calibration's mm)."""
    s = scenario.load("arena-2cam")
    wide = replace(s, arena=np.array([-1.5, 1.5, -0.9, 0.9]))
    assert check_coverage(wide, resolve(wide)) == pytest.approx(0.6, abs=0.01)
    assert "m^2 of the arena [-1.5, 1.5, -0.9, 0.9] unseen" in capsys.readouterr().err
    assert check_coverage(s, resolve(s)) == 0.0 and capsys.readouterr().err == ""


def test_cameras_sensing_needs_each_cameras_calibration_and_one_frame_rate(tmp_path):
    from visform.common.errors import InputError
    from visform.common.tables import load_toml

    s = scenario.load("arena-2cam")
    with pytest.raises(InputError, match="camera 1 has no calibrated homography"):
        run(replace(s, calibration=None), tmp_path, video=False, progress=False, figures=False)
    data = load_toml(scenario.builtin_path("arena-2cam"))
    data["cameras"][1]["fps"] = 25.0
    with pytest.raises(InputError, match="cameras: fps: the cameras over one floor run at one frame rate"):
        scenario.parse(data, "two-rates.toml")


def test_a_cameras_run_records_each_camera_beside_the_first(tmp_path):
    """`visform run --record` of several cameras: one lossless file per camera,
    every frame of the run in each; a world-plane run with ideal sensing has none."""
    from visform.apps.cli import main
    from visform.io.sources import VideoFile

    rec = tmp_path / "cam.mkv"
    assert main(["run", "arena-2cam", "--duration", "0.2", "--record", str(rec), "--no-video",
                 "--out", str(tmp_path / "run")]) == 0
    for path in (rec, tmp_path / "cam.cam2.mkv"):
        video = VideoFile.open(path)
        assert tuple(video.size) == (1280, 720) and sum(1 for _ in video) == 6
    assert main(["run", "paper-sim1", "--duration", "0.2", "--record", str(rec), "--out", str(tmp_path / "r2")]) == 2
