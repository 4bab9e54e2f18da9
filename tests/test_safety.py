"""The barrier filter in the closed loop (visform.sim.safety) on the built-in
safe-formation scenarios, and its bad input.

Criteria (the README's safety table): with the filter on, the true poses'
smallest centre distance >= the safety distance, no robot-robot contact in
pymunk (its begin-contact count), every robot's body clear of every obstacle
(its circumscribed circle), every robot within 1 cm of its slot at the end;
the barrier deficit bound (how far the real robots got inside the QP's
barrier) within the margin. With the filter off, swap-4 collides or
deadlocks."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.sim import scenario
from visform.session.driver import run
from visform.sim.safety import SafetyFilter

SAFE = ["swap-4", pytest.param("crossing-10", marks=pytest.mark.slow),
        pytest.param("obstacle-pass", marks=pytest.mark.slow),
        pytest.param("camera-swap", marks=pytest.mark.slow),
        pytest.param("reform-12", marks=pytest.mark.slow),
        pytest.param("grid-to-ring-100", marks=pytest.mark.slow)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache = {}

    def get(name, enabled=True, assignment=None, duration=None, out=False):
        key = (name, enabled, assignment, duration)
        if key not in cache:
            s = scenario.load(name).with_overrides(duration)
            s = replace(s, safety=replace(s.safety, enabled=enabled),
                        formation=replace(s.formation, assignment=assignment or s.formation.assignment))
            d = tmp_path_factory.mktemp(f"{name}-{enabled}")
            cache[key] = run(s, d, video=False, progress=False, figures=False).summary, d
        return cache[key] if out else cache[key][0]
    return get


@pytest.mark.parametrize("name", SAFE)
def test_filter_keeps_the_robots_apart_and_every_robot_reaches_its_slot(runs, name):
    s = runs(name)
    safety = s["safety"]
    image = s["plane"] == "image"
    assert safety["min_pair_distance_px" if image else "min_pair_distance_m"] >= safety["distance"]
    assert s["contacts"]["robot_robot"] == 0
    assert s["contacts"]["robot_obstacle"] == 0
    assert safety.get("min_obstacle_clearance_m", 1.0) > 0
    assert s["slot_error_final_max"] <= (2.0 if image else 0.01)     # 2 px, 1 cm
    assert safety["barrier_deficit_max"] <= safety["margin"]
    assert safety["infeasible_steps"] == 0


def test_swap_4_without_the_filter_collides_and_deadlocks(runs):
    off = runs("swap-4", enabled=False)
    assert off["contacts"]["robot_robot"] > 0
    assert off["slot_error_final_max"] > 0.1
    assert "safety" not in off


@pytest.mark.slow
def test_reform_12_optimal_assignment_travels_less_than_fixed(runs):
    # Over the whole run (65 s) measured 7.05 m optimal against 17.9 m fixed (which
    # has not reached its wedge by then); compared here up to the wedge's switch at
    # 35 s, where both left the same grid for the same ring: 2.70 m against 7.42 m.
    optimal, d = runs("reform-12", out=True)
    fixed = runs("reform-12", assignment="fixed", duration=35.0)
    rows = np.loadtxt(d / "log.csv", delimiter=",", skiprows=1)
    t, xy = rows[:, 0], rows[:, 1:1 + 8 * 12].reshape(len(rows), 12, 8)[:, :, :2]
    upto = xy[t < 35.0 - 1e-9]
    optimal_35 = float(np.sum(np.linalg.norm(np.diff(upto, axis=0), axis=2)))
    assert optimal_35 <= fixed["path_length_m"]
    assert optimal["path_length_m"] <= 8.0
    assert [r["phase"] for r in optimal["assignments"]] == [0, 1, 2]
    assert all(o["total_squared_distance"] <= f["total_squared_distance"] + 1e-12
               for o, f in zip(optimal["assignments"][:2], fixed["assignments"][:2]))   # same start


def _scenario(name: str, safety: str, formation: str | None = None) -> scenario.Scenario:
    data = tomllib.loads(scenario.builtin_path(name).read_text())
    data["safety"] = tomllib.loads(safety)
    if formation is not None:
        data["formation"] = tomllib.loads(formation)
    return scenario.parse(data, f"{name}.toml")


@pytest.mark.parametrize("safety, formation, message", [
    ("enabled = true\ndistance = 0.7", None, r"safety\.distance: robots \d and \d start 0\.5657 m apart"),
    ("enabled = true\n[[obstacles]]\nshape = \"circle\"\ncentre = [0.4, 0.0]\nradius = 0.05", None,
     r"safety\.obstacles\[0\]: robot 2 starts within"),
    ("enabled = true\n[[obstacles]]\nshape = \"rect\"\ncentre = [0.0, 0.7]\nsize = [0.2, 0.1]", 
     "shape = \"column\"\nsize = 0.2\ncentre = [0.0, 0.4]",
     r"safety\.obstacles\[0\]: formation slot 4 \(column\) ends within 0\.06"),
])
def test_bad_safety_input_is_one_clear_error(safety, formation, message):
    s = _scenario("swap-4", safety, formation)
    with pytest.raises(InputError, match=message):
        SafetyFilter(s)


@pytest.mark.parametrize("safety, field", [
    ("distance = -0.1", "safety.distance"),
    ("gamma = -1.0", "safety.gamma"),
    ("gamma = 0", "safety.gamma"),
    ("speed_fraction = 1.5", "safety.speed_fraction"),
    ("radius = 3", "safety.radius"),
    ("[[obstacles]]\nshape = \"star\"\ncentre = [0, 0]", "safety.obstacles[0].shape"),
    ("[[obstacles]]\nshape = \"circle\"\ncentre = [0, 0]\nradius = -1", "safety.obstacles[0].radius"),
])
def test_bad_safety_table_names_the_field(safety, field):
    with pytest.raises(InputError, match=field.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        _scenario("swap-4", safety)


def test_unknown_shape_names_the_field():
    with pytest.raises(InputError, match=r"formation\.shape: 'star' is not one of"):
        _scenario("swap-4", "", 'shape = "star"\nsize = 0.3')


def test_image_plane_needs_a_margin_in_pixels_and_a_homography_for_obstacles():
    data = tomllib.loads(scenario.builtin_path("paper-experiment").read_text())
    data["safety"] = {"enabled": True, "distance": 40.0}
    with pytest.raises(InputError, match=r"safety\.margin: missing"):
        SafetyFilter(scenario.parse(data, "x.toml"))
    data["safety"] = {"enabled": True, "distance": 40.0, "margin": 10.0,
                      "obstacles": [{"shape": "circle", "centre": [0.0, 0.0], "radius": 0.05}]}
    with pytest.raises(InputError, match=r"safety\.obstacles: the image plane needs a calibration file's homography"):
        SafetyFilter(scenario.parse(data, "x.toml"))


def test_image_plane_robots_starting_too_close_in_pixels_are_bad_input_unless_live():
    """camera-swap (48 px at 400 px/m) with robot 2 started 0.1 m from robot 1:
    40 px through the scenario's camera, the pixels the filter will measure.
    A live run (start_known=False) starts wherever the robots are: no check."""
    data = tomllib.loads(scenario.builtin_path("camera-swap").read_text())
    data["robots"][1]["pose"] = [-0.2, 0.0, 3.1416]
    s = scenario.parse(data, "camera-swap.toml")
    with pytest.raises(InputError, match=r"safety\.distance: robots 1 and 2 start 40 px apart, closer "
                                         r"than the safety distance 48 px"):
        SafetyFilter(s)
    SafetyFilter(s, start_known=False)


def test_an_infeasible_qp_stops_the_robots_involved_and_is_counted(tmp_path):
    """Five robots in a plus, 0.125 m apart (>= the distance, inside distance +
    margin): the rows ask each outer robot to move away faster than the speed
    bound allows, so the QP is infeasible; the run goes on, those robots stop,
    and the count lands in summary.json."""
    data = tomllib.loads(scenario.builtin_path("swap-4").read_text())
    c = 0.125
    robot = dict(data["robots"][0])
    data["robots"] = [dict(robot, id=k + 1, pose=[x, y, 0.0], front=[220, 40, 40], back=b)
                      for k, ((x, y), b) in enumerate(zip(
                          [(0, 0), (c, 0), (-c, 0), (0, c), (0, -c)],
                          [[235, 215, 40], [40, 90, 230], [40, 200, 60], [230, 120, 30], [180, 60, 200]]))]
    data["formation"] = {"shape": "ring", "size": 0.3}
    data["controller"]["kg"] = [30.0] * 8 + [15.0, 15.0]
    data["duration"] = 3.0
    s = scenario.parse(data, "plus.toml")
    summary = run(s, tmp_path, video=False, progress=False).summary
    assert summary["safety"]["infeasible_steps"] > 0
    assert summary["safety"]["stopped_robot_steps"] >= 2 * summary["safety"]["infeasible_steps"]
    assert summary["steps"] == 150
    assert summary["contacts"]["robot_robot"] == 0
