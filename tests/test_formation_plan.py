"""Formation library: shapes, centroid paths, phases and slot assignment.
Reference values are the shapes' closed forms (exact to 1e-12); path velocities
are checked against central differences of the displacements (step 1e-6 s,
tolerance 1e-6); the optimal assignment against brute force over all
permutations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.formation.paths import CentroidPath
from visform.formation.plan import FormationPlan, SlotAssignment, optimal_assignment
from visform.formation.shapes import SHAPES, min_spacing, shape_offsets

S2 = np.sqrt(0.5)


@pytest.mark.parametrize("name, n, size, expected", [
    ("line", 3, 0.2, [[-0.2, 0], [0, 0], [0.2, 0]]),
    ("column", 3, 0.2, [[0, -0.2], [0, 0], [0, 0.2]]),
    ("ring", 4, 1.0, [[1, 0], [0, 1], [-1, 0], [0, -1]]),
    ("grid", 4, 0.5, [[-0.25, 0.25], [0.25, 0.25], [-0.25, -0.25], [0.25, -0.25]]),
    # apex, then left arm, right arm, 45 deg back; centroid at x = -2 S2 / 3
    ("wedge", 3, 1.0, [[2 * S2 / 3, 0], [-S2 / 3, S2], [-S2 / 3, -S2]]),
    # 6 points on a triangle of circumradius 1: vertices and edge midpoints
    ("polygon", 6, 1.0, [[1, 0], [0.25, np.sqrt(3) / 4], [-0.5, np.sqrt(3) / 2],
                         [-0.5, 0], [-0.5, -np.sqrt(3) / 2], [0.25, -np.sqrt(3) / 4]]),
], ids=lambda v: v if isinstance(v, str) else None)
def test_shapes_match_their_closed_forms(name, n, size, expected):
    got = shape_offsets(name, n, size, sides=3 if name == "polygon" else 0)
    np.testing.assert_allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize("name", [s for s in SHAPES if s != "points"])
def test_every_shape_is_centred_and_rotates_rigidly(name):
    base = shape_offsets(name, 7, 0.3, sides=5)
    turned = shape_offsets(name, 7, 0.3, np.pi / 3, sides=5)
    np.testing.assert_allclose(base.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(turned.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), np.linalg.norm(base, axis=1), atol=1e-12)
    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
    np.testing.assert_allclose(turned[:, 0], c * base[:, 0] - s * base[:, 1], atol=1e-12)
    assert min_spacing(base) > 0.1


def test_unknown_shape_is_an_error():
    with pytest.raises(ValueError, match="unknown shape"):
        shape_offsets("star", 3, 1.0)


PATHS = [
    CentroidPath("static"),
    CentroidPath("velocity", velocity=np.array([0.03, -0.02])),
    CentroidPath("waypoints", start=np.array([0.0, 0.0]), points=np.array([[1.0, 0.0], [1.0, 1.0]]), speed=0.2),
    CentroidPath("circle", radius=0.5, period=20.0, phase=0.3),
    CentroidPath("circle", radius=0.5, period=-20.0),
    CentroidPath("lissajous", amplitude=np.array([0.4, 0.3]), frequency=np.array([0.05, 0.1]), phase=np.pi / 2),
]


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.kind)
def test_paths_start_at_zero_and_their_velocity_is_the_derivative(path):
    np.testing.assert_allclose(path.at(0.0)[0], 0.0, atol=1e-12)
    h = 1e-6
    for t in (0.7, 3.3, 12.1):   # not on a waypoint corner (at 5 s and 10 s)
        d_plus, d_minus = path.at(t + h)[0], path.at(t - h)[0]
        np.testing.assert_allclose((d_plus - d_minus) / (2 * h), path.at(t)[1], atol=1e-6)


def test_waypoints_and_circle_reach_their_points():
    way = PATHS[2]
    np.testing.assert_allclose(way.at(5.0)[0], [1.0, 0.0], atol=1e-12)   # 1 m at 0.2 m/s
    np.testing.assert_allclose(way.at(99.0), [[1.0, 1.0], [0.0, 0.0]], atol=1e-12)
    circle = PATHS[3]
    np.testing.assert_allclose(circle.at(10.0)[0], -2 * 0.5 * np.array([np.cos(0.3), np.sin(0.3)]), atol=1e-12)
    np.testing.assert_allclose(circle.at(20.0)[0], 0.0, atol=1e-12)


def _plan(text: str, n: int = 4) -> FormationPlan:
    import tomllib

    return FormationPlan.from_table(Table(tomllib.loads(text), "s.toml: formation"), n)


def test_seed_desired_and_velocity_give_exactly_desired_plus_v_t():
    plan = _plan("desired = [70.0, 109.0, 31.0, 31.0, 109.0, 31.0]\nvelocity = [10.0, 8.1]", n=3)
    xi, xi_dot = plan.at(1.7)
    d = np.array([[70.0, 109.0], [31.0, 31.0], [109.0, 31.0]])
    assert np.array_equal(xi, d + np.array([10.0, 8.1]) * 1.7)    # bit for bit
    assert np.array_equal(xi_dot, np.broadcast_to([10.0, 8.1], (3, 2)))


def test_rotation_rate_turns_the_formation_about_its_moving_centroid():
    plan = _plan('shape = "ring"\nsize = 0.5\ncentre = [1.0, 2.0]\nvelocity = [0.1, 0.0]\nrotation_rate = 9.0')
    xi, xi_dot = plan.at(10.0)                      # 90 deg turned, centroid at (2, 2)
    np.testing.assert_allclose(xi.mean(axis=0), [2.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(xi[0], [2.0, 2.5], atol=1e-12)
    h = 1e-6
    np.testing.assert_allclose((plan.at(10 + h)[0] - plan.at(10 - h)[0]) / (2 * h), xi_dot, atol=1e-6)


def test_switches_change_the_shape_at_their_times():
    plan = _plan('shape = "grid"\nsize = 0.3\n[[switch]]\nat = 5.0\nshape = "ring"\nsize = 0.4\n'
                 '[[switch]]\nat = 9.0\nshape = "line"\nsize = 0.2\n')
    assert [p.shape for p in plan.phases] == ["grid", "ring", "line"]
    np.testing.assert_allclose(plan.at(4.99)[0], shape_offsets("grid", 4, 0.3))
    np.testing.assert_allclose(plan.at(5.0)[0], shape_offsets("ring", 4, 0.4))
    np.testing.assert_allclose(plan.at(20.0)[0], shape_offsets("line", 4, 0.2))


@pytest.mark.parametrize("text, field", [
    ('shape = "star"\nsize = 1.0', "formation.shape"),
    ('shape = "ring"', "formation.size"),
    ('shape = "ring"\nsize = -1.0', "formation.size"),
    ('shape = "polygon"\nsize = 1.0', "formation.sides"),
    ('shape = "ring"\nsize = 1.0\ndesired = [0, 0, 1, 0, 0, 1, 1, 1]', "formation.shape"),
    ('shape = "ring"\nsize = 1.0\nassignment = "greedy"', "formation.assignment"),
    ('shape = "ring"\nsize = 1.0\nvelocity = [1, 0]\npath = { kind = "circle", radius = 1, period = 5 }',
     "formation.velocity"),
    ('shape = "ring"\nsize = 1.0\npath = { kind = "spiral" }', "formation.path.kind"),
    ('shape = "ring"\nsize = 1.0\n[[switch]]\nat = 3.0\nshape = "line"\nsize = 1.0\n'
     '[[switch]]\nat = 2.0\nshape = "line"\nsize = 1.0', "formation.switch[1].at"),
    ('shape = "points"\npoints = [[0, 0], [1, 0]]', "formation.points"),
])
def test_bad_formation_tables_name_the_field(text, field):
    with pytest.raises(InputError, match=field.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        _plan(text)


def test_points_from_csv(tmp_path):
    (tmp_path / "p.csv").write_text("x,y\n0,0\n2,0\n2,2\n0,2\n")
    import tomllib

    t = Table(tomllib.loads('shape = "points"\nfile = "p.csv"\nsize = 0.5'), "s.toml: formation")
    plan = FormationPlan.from_table(t, 4, tmp_path)
    np.testing.assert_allclose(plan.at(0.0)[0], [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    (tmp_path / "bad.csv").write_text("0,0\n1,x\n")
    t = Table(tomllib.loads('shape = "points"\nfile = "bad.csv"'), "s.toml: formation")
    with pytest.raises(InputError, match="bad.csv"):
        FormationPlan.from_table(t, 2, tmp_path)


def test_optimal_assignment_is_the_brute_force_minimum():
    rng = np.random.default_rng(16)
    for _ in range(20):
        xi, slots = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
        best = min(np.sum((slots[list(p)] - xi) ** 2) for p in itertools.permutations(range(6)))
        got = optimal_assignment(xi, slots)
        assert np.sum((slots[got] - xi) ** 2) == pytest.approx(best, rel=1e-12)


def test_slot_assignment_reassigns_at_each_switch_and_records_it():
    plan = _plan('shape = "line"\nsize = 1.0\nassignment = "optimal"\n'
                 '[[switch]]\nat = 1.0\nshape = "column"\nsize = 1.0')
    a = SlotAssignment(plan)
    xi = np.array([[1.5, 0.0], [0.5, 0.0], [-0.5, 0.0], [-1.5, 0.0]])   # the line, reversed
    xi_d, _ = a.desired(0.0, xi)
    np.testing.assert_allclose(xi_d, xi)                                # each robot's own slot
    a.desired(0.5, xi)
    on_column = np.array([[0, 1.5], [0, 0.5], [0, -0.5], [0, -1.5]])   # the column, reversed
    xi_d, _ = a.desired(1.0, on_column)
    np.testing.assert_allclose(xi_d, on_column)
    assert [r["phase"] for r in a.records] == [0, 1]
    assert a.records[0]["slot_of_robot"] == [3, 2, 1, 0]
    assert a.records[1]["slot_of_robot"] == [3, 2, 1, 0]
    assert a.records[0]["total_squared_distance"] == pytest.approx(0.0)


def test_assignment_waits_for_every_robot_to_be_measured():
    plan = _plan('shape = "line"\nsize = 1.0\nassignment = "optimal"')
    a = SlotAssignment(plan)
    xi = np.array([[1.5, 0.0], [np.nan, np.nan], [-0.5, 0.0], [-1.5, 0.0]])
    a.desired(0.0, xi)
    assert a.records == []
    xi[1] = [0.5, 0.0]
    a.desired(0.1, xi)
    assert a.records[0]["slot_of_robot"] == [3, 2, 1, 0]


def test_reordered_plan_lists_the_slots_in_the_new_order_in_every_phase():
    plan = _plan('shape = "line"\nsize = 1.0\n[[switch]]\nat = 1.0\nshape = "column"\nsize = 1.0')
    order = [2, 0, 3, 1]
    again = plan.reordered(order)
    for t in (0.0, 1.5):
        np.testing.assert_array_equal(again.at(t)[0], plan.at(t)[0][order])


def test_overlay_labels_each_robots_assigned_slot():
    """The crosses are the same slots either way; only the robot ids beside
    them move with the assignment (robot i's id beside slot slot_of[i])."""
    from visform.report.overlay import draw_overlay

    frame = np.zeros((120, 200, 3), np.uint8)
    slots = np.array([[40.0, 40.0], [100.0, 40.0], [160.0, 40.0]])
    args = (frame, [7, 8, 9], np.zeros(3, bool), np.zeros((3, 2)), np.zeros(3), slots)
    plain = draw_overlay(*args)
    swapped = draw_overlay(*args, slot_of=np.array([2, 1, 0]))      # robots 7 and 9 exchange slots
    diff = np.any(plain != swapped, axis=2)
    ys, xs = np.nonzero(diff)
    assert len(xs) and np.all(ys > 40) and np.all(ys < 60)          # text rows below the crosses
    near = lambda x0: (xs > x0) & (xs < x0 + 30)
    assert near(40).any() and near(160).any() and not near(100).any()   # slot 2 keeps robot 8
    np.testing.assert_array_equal(draw_overlay(*args, slot_of=np.arange(3)), plain)
