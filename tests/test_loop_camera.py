"""Closed loop on the image plane: the seed's laboratory experiment with the
camera as the only sensor."""

import json
from dataclasses import replace

import numpy as np
import pytest

from visform.camera.homography import unproject
from visform.estimation.jacobian import homography_jacobians
from visform.sim import scenario
from visform.session.driver import run


def _log(d, n=3):
    data = np.genfromtxt(d / "log.csv", delimiter=",", names=True)
    errors = np.column_stack([data[f"e{k}"] for k in range(1, 2 * n + 1)])
    truth = np.stack([np.column_stack([data[f"x{i}"], data[f"y{i}"], data[f"phi{i}"]])
                      for i in range(1, n + 1)], axis=1)
    return data["t"], errors, truth


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    res = run(scenario.load("paper-experiment"), d, video=False, progress=False)
    return res, d


@pytest.mark.slow
def test_experiment_converges_then_tracks_within_2px(experiment):
    # Issue 5: converges, then tracks the moving formation (10, 8.1) px/s with an
    # error norm of at most 2 px.
    res, d = experiment
    t, e, _ = _log(d)
    norm = np.linalg.norm(e, axis=1)
    assert norm[0] > 100.0            # started away from the goal
    assert res.summary["settle_time"] is not None          # below 1 % of the start
    inside = np.nonzero(norm <= 2.0)[0]
    assert len(inside) and t[inside[0]] < 25.0             # converged with 5 s to spare
    assert np.all(norm[inside[0]:] <= 2.0)                 # and then tracked within 2 px
    assert res.summary["frames"] == res.summary["steps"] == 900
    assert res.summary["max_abs_voltage"] <= 12.0


@pytest.mark.slow
def test_experiment_world_positions_form_the_pixel_formation(experiment):
    # Issue 5: the true world positions agree with the desired pixel formation
    # mapped back through the (true) homography to within 1 cm.
    res, d = experiment
    s = scenario.load("paper-experiment")
    H = np.array(json.loads((d / "summary.json").read_text())["homography"])
    t, _, truth = _log(d)
    late = np.nonzero(t >= 27.0)[0]
    for k in late[::10]:
        desired_px = s.formation.at(t[k])[0]
        desired_world = unproject(H, desired_px)
        assert np.max(np.linalg.norm(truth[k, :, :2] - desired_world, axis=1)) < 0.01


def _tilted(tmp_path):
    """paper-experiment under a camera tilted 25 deg and yawed 12 deg, moved so
    that it still sees the arena; the robots start at the same pixels."""
    text = scenario.builtin_path("paper-experiment").read_text()
    text = text.replace("tilt_deg = 0.0", "tilt_deg = 25.0").replace("yaw_deg = 0.0", "yaw_deg = 12.0")
    text = text.replace("height = 1.5 ", "height = 1.3 ").replace("position = [0.0, 0.0]",
                                                                  "position = [0.1, 0.6]")
    path = tmp_path / "tilted.toml"
    path.write_text(text)
    s = scenario.load(str(path))
    start_px = np.array([[110.0, 230.0], [60.0, 290.0], [170.0, 280.0]])   # as in the file
    xy = unproject(s.camera.homography(), start_px)
    robots = tuple(replace(r, pose=np.array([*p, r.pose[2]])) for r, p in zip(s.robots, xy))
    return replace(s, robots=robots)


@pytest.mark.slow
def test_tilted_camera_jacobian_converges_and_formation_converges(tmp_path):
    # Issue 5: with a tilted camera (a homography far from a similarity), the
    # estimated J_v converges to within 5 % of the homography's local scale along
    # each robot's heading (truth: the derivative of the homography, computed
    # from the true camera), and the formation still converges.
    s = _tilted(tmp_path)
    H = s.camera.homography()
    A = H[:2, :2] / H[2, 2]
    sv = np.linalg.svd(A, compute_uv=False)
    assert sv[0] / sv[1] > 1.05 or abs(H[2, 0]) + abs(H[2, 1]) > 1e-3   # not a similarity
    res = run(s, tmp_path / "out", video=False, progress=False)
    t, e, truth = _log(tmp_path / "out")
    jv_true, _ = homography_jacobians(H, truth[-1, :, :2], truth[-1, :, 2])
    jv = np.array(res.summary["jacobians_final"]["J_v"])
    assert np.all(np.abs(jv / jv_true - 1.0) < 0.05)
    assert np.linalg.norm(e[-1]) < 2.0


def test_same_seed_same_log_camera(tmp_path):
    s = scenario.load("paper-experiment").with_overrides(duration=2.0)
    run(s, tmp_path / "a", video=False, progress=False)
    run(s, tmp_path / "b", video=False, progress=False)
    assert (tmp_path / "a" / "log.csv").read_bytes() == (tmp_path / "b" / "log.csv").read_bytes()
