"""World contacts: no sideways slip, walls hold robots in, robots do not pass
through each other, pushes act through the body's mass."""

from __future__ import annotations

import numpy as np
import pytest

from visform.common.specs import MarkerGeometry, MotorModel, RobotSpec
from visform.world import ROBOT_MASS, World, footprint, lag_coefficients
from visform.world.space import COLLISION_SLOP

DT = 0.002
SEED_ROBOT1 = MotorModel(0.0119, 0.132, 0.17, 0.365)   # seed robot 1, SI units
GEOM = MarkerGeometry()
V_MAX = SEED_ROBOT1.Kv * 24.0   # m/s at 12 V on both motors (steady state of eq. 6)
# Overlap allowed: pymunk detects a contact after the step that made it, so a body can
# enter by one step of closing travel (V_MAX dt at a wall, 2 V_MAX dt between two robots,
# 0.57 and 1.14 mm), on top of the overlap pymunk leaves alone (COLLISION_SLOP, 0.2 mm).
WALL_OVERLAP = V_MAX * DT + COLLISION_SLOP
PAIR_OVERLAP = 2 * V_MAX * DT + COLLISION_SLOP


def _world(poses, arena=(-10.0, 10.0, -10.0, 10.0)):
    robots = [RobotSpec(i + 1, np.asarray(p, float), np.ones(3), SEED_ROBOT1, SEED_ROBOT1,
                        (i, 0, 0), (0, 0, i)) for i, p in enumerate(poses)]
    return World(robots, np.array(arena), DT, GEOM)


def test_sideways_impulse_leaves_no_lateral_velocity_after_one_step():
    phi = 0.6
    world = _world([[0.0, 0.0, phi]])
    heading, lateral = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    j_fwd, j_lat = 0.01, 0.03                       # N s
    world.push(0, tuple(j_fwd * heading + j_lat * lateral))
    world.step(np.zeros((1, 2)), DT)
    body_v = np.array(world._bodies[0].velocity)   # the pymunk body itself
    # The lateral part is dropped (to round-off, 1e-12 m/s); the forward part J/m decays by one
    # ZOH step of the speed lag: a_v = exp(-dt/Tv).
    assert abs(body_v @ lateral) < 1e-12
    a_v = lag_coefficients([SEED_ROBOT1], DT)[0, 0]
    assert world.velocities[0, 0] == pytest.approx(j_fwd / ROBOT_MASS * a_v, rel=1e-12)
    before = world.poses
    world.step(np.zeros((1, 2)), 0.5)
    moved = world.poses[0, :2] - before[0, :2]
    # It moves along its heading only: lateral displacement 0 to round-off (1e-12 m) ...
    assert abs(moved @ lateral) < 1e-12
    # ... and coasts by the lag's integral of the decaying speed, v1 dt a (1 - a^m) / (1 - a).
    v1, m = j_fwd / ROBOT_MASS * a_v, round(0.5 / DT)
    assert moved @ heading == pytest.approx(v1 * DT * a_v * (1 - a_v ** m) / (1 - a_v), rel=1e-9)


def test_purely_sideways_push_does_not_move_the_robot():
    world = _world([[0.2, -0.1, -1.0]])
    world.push(0, (0.05 * np.sin(-1.0), -0.05 * np.cos(-1.0)))   # along -lateral
    world.step(np.zeros((1, 2)), 0.1)
    # The velocity is dropped before the position is integrated: the pose is unchanged (1e-12).
    np.testing.assert_allclose(world.poses, [[0.2, -0.1, -1.0]], atol=1e-12)


@pytest.mark.parametrize("phi", [0.0, np.pi / 2, 2.5, -2.0], ids=["east", "north", "northwest", "southwest"])
def test_walls_hold_robots_driven_at_them(phi):
    arena = (-0.5, 0.5, -0.4, 0.4)
    world = _world([[0.0, 0.0, phi], [0.2, 0.2, phi + 0.3]], arena)
    volts = np.array([[12.0, 12.0], [12.0, 11.0]])     # full ahead; full ahead and turning
    reach = []
    for _ in range(200):                               # 4 s: 0.28 m/s reaches any wall in < 2 s
        world.step(volts, 0.02)
        c = footprint(world.poses, GEOM)
        assert c[..., 0].min() > arena[0] - WALL_OVERLAP and c[..., 0].max() < arena[1] + WALL_OVERLAP
        assert c[..., 1].min() > arena[2] - WALL_OVERLAP and c[..., 1].max() < arena[3] + WALL_OVERLAP
        reach.append(min(c[..., 0].min() - arena[0], arena[1] - c[..., 0].max(),
                         c[..., 1].min() - arena[2], arena[3] - c[..., 1].max()))
    # They did reach the walls (a corner within 2 mm of one), so the bound was tested.
    assert min(reach) < 2e-3


def _overlap_depth(a: np.ndarray, b: np.ndarray) -> float:
    """Penetration depth of two convex polygons (4, 2) by the separating-axis theorem
    (<= 0 when they are apart)."""
    depth = np.inf
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for n in np.column_stack([-edges[:, 1], edges[:, 0]]):
            n = n / np.linalg.norm(n)
            pa, pb = a @ n, b @ n
            depth = min(depth, min(pa.max(), pb.max()) - max(pa.min(), pb.min()))
    return depth


@pytest.mark.parametrize("offset", [0.0, 0.03], ids=["head-on", "glancing"])
def test_robots_driven_into_each_other_do_not_pass_through(offset):
    world = _world([[-0.3, 0.0, 0.0], [0.3, offset, np.pi]])
    volts = np.full((2, 2), 12.0)
    closest = np.inf
    for _ in range(200):   # 4 s
        world.step(volts, 0.02)
        c = footprint(world.poses, GEOM)
        assert _overlap_depth(c[0], c[1]) < PAIR_OVERLAP
        closest = min(closest, np.linalg.norm(world.poses[0, :2] - world.poses[1, :2]))
        # Neither got past the other along x.
        assert world.poses[0, 0] < world.poses[1, 0]
    # They met: centres closer than a body length plus 5 mm at some point.
    assert closest < GEOM.body_length + 5e-3


def test_robot_pushing_a_wall_stays_and_keeps_its_heading():
    arena = (-0.5, 0.5, -0.5, 0.5)
    world = _world([[0.3, 0.0, 0.0]], arena)
    world.step(np.full((1, 2), 12.0), 3.0)
    # Head-on at the east wall: it stops with its front face on the wall (within WALL_OVERLAP),
    # heading and y unchanged (a square contact: no torque, no sideways force; 1e-6 allows
    # for the contact solver's round-off), speed near zero: each step
    # the lag adds b_v u+ = Kv u+ (1 - a_v) and the contact takes it away.
    x, y, phi = world.poses[0]
    assert x + GEOM.body_length / 2 == pytest.approx(arena[1], abs=WALL_OVERLAP)
    assert abs(y) < 1e-6 and abs(phi) < 1e-6
    b_v = lag_coefficients([SEED_ROBOT1], DT)[0, 1]
    assert abs(world.velocities[0, 0]) <= b_v * 24.0 * 1.01
