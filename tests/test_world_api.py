"""World API: determinism, whole physics steps, construction from a scenario, bad input."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.common.specs import MarkerGeometry, MotorModel, RobotSpec
from visform.sim import scenario
from visform.world import World, footprint

SEED_ROBOT1 = MotorModel(0.0119, 0.132, 0.17, 0.365)   # seed robot 1, SI units


def _crowd(seed: int = 3, n: int = 8) -> World:
    """n robots on a 3 x 2 grid-ish layout in a small arena, so they collide often."""
    rng = np.random.default_rng(seed)
    poses = [[-0.3 + 0.2 * (i % 4), -0.1 + 0.2 * (i // 4), rng.uniform(-np.pi, np.pi)] for i in range(n)]
    robots = [RobotSpec(i + 1, np.array(p), np.ones(3), SEED_ROBOT1, SEED_ROBOT1, (i, 0, 0), (0, 0, i))
              for i, p in enumerate(poses)]
    return World(robots, np.array([-0.5, 0.5, -0.3, 0.3]), 0.002, MarkerGeometry())


def _run(world: World, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(150):   # 3 s at 50 Hz: 8 V ahead plus random +-4 V, a push, a weaker motor
        world.step(8.0 + rng.uniform(-4, 4, size=(world.n, 2)), 0.02)
        if k == 40:
            world.push(2, (0.02, -0.01))
        if k == 80:
            world.set_motor(5, MotorModel(0.006, 0.2, 0.08, 0.5))
        out.append(np.hstack([world.poses, world.velocities]))
    return out


def _wall_gap(states: list[np.ndarray]) -> float:
    """Smallest distance of any body corner to the arena [-0.5, 0.5] x [-0.3, 0.3] walls."""
    c = np.array([footprint(s[:, :3], MarkerGeometry()) for s in states])
    return min((0.5 - np.abs(c[..., 0])).min(), (0.3 - np.abs(c[..., 1])).min())


def test_same_inputs_same_trajectory_to_the_bit():
    a, b = _run(_crowd(), 7), _run(_crowd(), 7)
    for pa, pb in zip(a, b):
        assert np.array_equal(pa, pb)
    # The run went through pymunk's contact solver: bodies reached the walls (within 1 mm).
    assert _wall_gap(a) < 1e-3
    # Different voltages give a different trajectory (the comparison above can fail).
    assert not np.array_equal(a[-1], _run(_crowd(), 8)[-1])


def test_time_counts_whole_physics_steps():
    w = _crowd()
    for _ in range(3):
        w.step(np.zeros((w.n, 2)), 0.02)   # 0.02 / 0.002 = 10.000000000000002: accepted
    w.step(np.zeros((w.n, 2)), 0.002)
    assert w.time == 31 * 0.002


@pytest.mark.parametrize("duration", [0.003, 1 / 30, 0.0, -0.002, float("nan"), float("inf")],
                         ids=["1.5-steps", "1/30-s", "zero", "negative", "nan", "inf"])
def test_bad_duration_raises(duration):
    w = _crowd()
    with pytest.raises(ValueError, match="whole"):
        w.step(np.zeros((w.n, 2)), duration)
    assert w.time == 0.0


@pytest.mark.parametrize("volts", [np.zeros((3, 2)), np.zeros((8, 3)), np.full((8, 2), np.nan)],
                         ids=["rows", "columns", "nan"])
def test_bad_voltages_raise(volts):
    with pytest.raises(ValueError, match="voltages"):
        _crowd().step(volts, 0.02)


def test_bad_index_and_impulse_raise():
    w = _crowd()
    with pytest.raises(IndexError):
        w.push(8, (0.0, 0.1))
    with pytest.raises(IndexError):
        w.set_motor(-1, SEED_ROBOT1)
    with pytest.raises(ValueError, match="impulse"):
        w.push(0, (0.0, float("nan")))


def test_from_scenario_starts_at_the_scenario_poses():
    s = scenario.load("paper-sim1")
    w = World.from_scenario(s)
    assert w.n == 3 and w.time == 0.0 and w.physics_dt == s.timing.physics_dt
    np.testing.assert_array_equal(w.poses, np.array([r.pose for r in s.robots]))
    np.testing.assert_array_equal(w.velocities, np.zeros((3, 2)))


def test_robot_outside_the_arena_is_an_input_error():
    s = scenario.load("paper-sim1")
    text = scenario.builtin_path("paper-sim1").read_text().replace(
        "pose = [0.0, 0.0, 0.0]", "pose = [1.48, 0.0, 0.0]")   # body reaches x = 1.5175 > 1.5
    bad = scenario.parse(tomllib.loads(text), "bad.toml", "/tmp/bad.toml")
    assert bad.robots[2].pose[0] == 1.48 and s.arena[1] == 1.5
    with pytest.raises(InputError, match=r"^bad\.toml: robots\[2\]\.pose: robot 3"):
        World.from_scenario(bad)


def test_step_to_follows_a_30fps_clock_over_2ms_steps():
    w = _crowd()
    for k in range(1, 31):
        w.step_to(np.zeros((w.n, 2)), k / 30)
        # Nearest physics step to k/30 s: |time - k/30| <= dt / 2 (never drifts).
        assert abs(w.time - k / 30) <= 0.001 + 1e-12
    assert w.time == pytest.approx(1.0, abs=1e-12)   # 30 frames = 500 steps exactly
    with pytest.raises(ValueError, match="before"):
        w.step_to(np.zeros((w.n, 2)), 0.5)
