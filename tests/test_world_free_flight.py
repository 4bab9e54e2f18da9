"""Free flight: where no body can touch anything, the world advances its robots
in closed form instead of stepping pymunk, and must agree with pymunk's own
loop (``World(..., free_flight=False)``) on poses and velocities within 1e-9
(m, rad, m/s, rad/s: the bound the speed-up was allowed). The closed form
differs from pymunk's step-by-step sums only by round-off (1e-15 relative a
step, about 1e-14 after a run), so 1e-9 leaves five orders of magnitude."""

from __future__ import annotations

import numpy as np
import pytest

from visform.common.specs import MarkerGeometry, MotorModel, ObstacleSpec, RobotSpec
from visform.sim import scenario
from visform.sim.faults.world import box_gap
from visform.world import World
from visform.world.space import FLIGHT_MARGIN, footprint

EXACT = 1e-9
SEED_ROBOT1 = MotorModel(0.0119, 0.132, 0.17, 0.365)
OTHER = MotorModel(0.02, 0.05, 0.3, 0.2)


def _both(make) -> tuple[World, World]:
    fast, slow = make(True), make(False)
    assert fast.free_flight and not slow.free_flight
    return fast, slow


def _drive(worlds, volts, ticks, push_at=None, motor_at=None):
    """Step both worlds alike (`ticks`: the times or durations to step to), with
    an optional push and motor change; return their states (frames, n, 5)."""
    out = [[], []]
    for k, (how, arg) in enumerate(ticks):
        for w, o in zip(worlds, out):
            if k == push_at:
                w.push(1, (0.012, -0.02))
            if k == motor_at:
                w.set_motor(0, OTHER)
            getattr(w, how)(volts[k], arg)
            o.append(np.hstack([w.poses, w.velocities]))
    return np.array(out[0]), np.array(out[1])


def _camera_frames(n: int, frames: int, seed: int):
    rng = np.random.default_rng(seed)
    volts = rng.uniform(-6.0, 9.0, (frames, n, 2))
    return volts, [("step_to", (k + 1) / 30.0) for k in range(frames)]


def test_camera_frames_with_a_push_and_a_motor_change_match_pymunk():
    """paper-experiment's robots at 30 fps (16 or 17 physics steps a frame)."""
    s = scenario.load("paper-experiment")
    fast, slow = _both(lambda ff: World.from_scenario(s, free_flight=ff))
    volts, ticks = _camera_frames(s.n, 120, seed=5)
    a, b = _drive((fast, slow), volts, ticks, push_at=40, motor_at=70)
    np.testing.assert_allclose(a, b, rtol=0, atol=EXACT)
    # Most steps flew (the comparison tested the closed form), and no contact was skipped.
    assert fast.free_steps > 0.5 * fast._steps and slow.free_steps == 0
    assert fast.contacts == slow.contacts
    assert fast.time == slow.time


def _grid(n: int, spacing: float, ff: bool, obstacles=()) -> World:
    cols = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(n)
    robots = [RobotSpec(i + 1, np.array([spacing * (i % cols), spacing * (i // cols), rng.uniform(-3, 3)]),
                        np.ones(3), m, m, (i, 0, 0), (0, 0, i))
              for i, m in enumerate([SEED_ROBOT1, OTHER] * (n // 2) + [SEED_ROBOT1] * (n % 2))]
    span = spacing * (cols - 1)
    return World(robots, np.array([-1.0, span + 1.0, -1.0, span + 1.0]), 0.002, MarkerGeometry(),
                 obstacles=obstacles, free_flight=ff)


@pytest.mark.parametrize("duration", [0.02, 0.5], ids=["control-step", "long-steps"])
def test_a_spread_out_crowd_matches_pymunk(duration):
    """50 robots far apart, obstacles among them; whole steps of 10 and of 250
    physics steps (the latter in several free-flight stretches)."""
    obstacles = (ObstacleSpec("circle", np.array([0.35, 0.35]), radius=0.05),
                 ObstacleSpec("rect", np.array([1.25, 0.95]), size=np.array([0.1, 0.2]), angle=0.4))
    fast, slow = _both(lambda ff: _grid(50, 0.6, ff, obstacles))
    frames = 40 if duration < 0.1 else 4
    volts = np.random.default_rng(2).uniform(-3.0, 4.0, (frames, 50, 2))
    a, b = _drive((fast, slow), volts, [("step", duration)] * frames, push_at=1)
    np.testing.assert_allclose(a, b, rtol=0, atol=EXACT)
    assert fast.free_steps > 0 and fast.contacts == slow.contacts


def test_robots_driven_into_each_other_and_a_wall_count_the_same_contacts():
    """Close robots at full speed: the pymunk loop takes over where a contact is
    possible, so the contacts counted are the same and the states agree up to
    the first one (after it, pymunk's broadphase and warm-start history differ:
    7e-7 m here after 5 s)."""
    fast, slow = _both(lambda ff: _grid(4, 0.3, ff))
    volts = np.array([[12.0, 12.0], [12.0, 10.0], [-12.0, -11.0], [11.0, 12.0]])
    touched = None
    for k in range(150):
        for w in (fast, slow):
            w.step_to(volts, (k + 1) / 30.0)
        if touched is None and sum(slow.contacts.values()):
            touched = k
        if touched is None:
            np.testing.assert_allclose(fast.poses, slow.poses, rtol=0, atol=EXACT)
            np.testing.assert_allclose(fast.velocities, slow.velocities, rtol=0, atol=EXACT)
        assert fast.contacts == slow.contacts
    assert touched is not None and touched > 5
    assert sum(fast.contacts.values()) >= 2 and fast.contacts["robot_wall"] >= 1
    assert 0 < fast.free_steps < fast._steps


def test_no_flight_within_reach_of_a_wall():
    """A robot heading for a wall: the steps that could reach it are pymunk's."""
    robots = [RobotSpec(1, np.array([0.0, 0.0, 0.0]), np.ones(3), SEED_ROBOT1, SEED_ROBOT1, (1, 0, 0), (0, 0, 1))]
    w = World(robots, np.array([-0.5, 0.5, -0.5, 0.5]), 0.002, MarkerGeometry())
    w.step(np.full((1, 2), 12.0), 3.0)
    assert w.contacts["robot_wall"] == 1
    assert 0 < w.free_steps < w._steps


def test_a_robot_pushed_fast_at_another_meets_it_as_in_pymunk():
    """1.7 m/s after a 0.5 N s push, 64 ms steps (32 physics steps): more than
    half the neighbour list's skin a stretch, so the pairs come from that
    stretch's own query; the contact is counted alike and the states agree
    until it."""
    robots = [RobotSpec(i + 1, np.array(p), np.ones(3), SEED_ROBOT1, SEED_ROBOT1, (i, 0, 0), (0, 0, i))
              for i, p in enumerate([[0.0, 0.0, 0.0], [0.25, 0.01, 0.3], [0.0, 0.5, 1.0]])]
    fast, slow = _both(lambda ff: World(robots, np.array([-1.0, 2.0, -1.0, 1.0]), 0.002, MarkerGeometry(),
                                        free_flight=ff))
    for w in (fast, slow):
        w.push(0, (0.5, 0.0))
    for k in range(30):
        for w in (fast, slow):
            w.step(np.zeros((3, 2)), 0.064)
        assert fast.contacts == slow.contacts
        if not sum(slow.contacts.values()):
            np.testing.assert_allclose(fast.poses, slow.poses, rtol=0, atol=EXACT)
    assert fast.contacts["robot_robot"] >= 1 and fast.free_steps >= 64


def test_room_left_by_a_check_covers_later_stretches_up_to_the_contact():
    """Two robots 1 m apart driving slowly head-on: most stretches fly on the
    room the last full check left (no check of their own), each flown frame
    still ends with the bodies more than FLIGHT_MARGIN apart (the flights'
    guarantee; without charging each stretch's motion to that room they
    would fly 27 mm into each other here), and the contact comes at the same
    frame as in pymunk's loop, the states agreeing until then."""
    robots = [RobotSpec(i + 1, np.array(p), np.ones(3), SEED_ROBOT1, SEED_ROBOT1, (i, 0, 0), (0, 0, i))
              for i, p in enumerate([[-0.5, 0.0, 0.0], [0.5, 0.0, np.pi]])]
    fast, slow = _both(lambda ff: World(robots, np.array([-1.5, 1.5, -1.0, 1.0]), 0.002, MarkerGeometry(),
                                        free_flight=ff))
    passed, check = [0], fast._may_touch

    def counted(*args):
        touch = check(*args)
        passed[0] += not touch
        return touch
    fast._may_touch = counted
    volts, first = np.full((2, 2), 2.0), None
    for k in range(320):
        flown = fast.free_steps
        for w in (fast, slow):
            w.step_to(volts, (k + 1) / 30.0)
        if fast.free_steps - flown >= 16:                 # the whole frame flew
            corners = footprint(fast.poses, fast.geometry)
            assert box_gap(corners[0], corners[1]) > FLIGHT_MARGIN
        assert fast.contacts == slow.contacts
        if first is None and sum(slow.contacts.values()):
            first = k
        if first is None:
            np.testing.assert_allclose(fast.poses, slow.poses, rtol=0, atol=EXACT)
    assert first is not None and fast.contacts["robot_robot"] == 1
    stretches = fast.free_steps // 16
    assert stretches > 200 and passed[0] < stretches / 5     # most flew without a check of their own


def test_box_gaps_are_the_separating_axis_gaps_of_the_corners():
    """Against the faults' corner-based separating-axis gap (1e-12 m: round-off)."""
    from visform.world import footprint
    from visform.world.space import box_gaps
    g = MarkerGeometry()
    rng = np.random.default_rng(4)
    a = np.column_stack([rng.uniform(-0.1, 0.1, (200, 2)), rng.uniform(-np.pi, np.pi, 200)])
    b = np.column_stack([rng.uniform(-0.1, 0.1, (200, 2)), rng.uniform(-np.pi, np.pi, 200)])
    got = box_gaps(b[:, :2] - a[:, :2], np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2]),
                   g.body_length / 2, g.body_width / 2)
    ca, cb = footprint(a, g), footprint(b, g)
    want = [box_gap(ca[k], cb[k]) for k in range(200)]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert (got < 0).any() and (got > 0).any()
