"""World motors: seed eq. (6) responses to voltage steps, in free motion.

References are the closed-form step responses of the two first-order lags
v + Tv v' = Kv u+ and omega + Tphi omega' = Kphi u- from rest, and their
integrals; see each test for the tolerance and why."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from visform.common.angles import wrap_angle
from visform.common.specs import MarkerGeometry, MotorModel, RobotSpec
from visform.world import World, lag_coefficients

DT = 0.002      # s physics step
CONTROL = 0.02  # s between reads
# Seed robot 1 and two made-up robots with other constants (SI units).
MOTORS = [MotorModel(0.0119, 0.132, 0.17, 0.365),
          MotorModel(0.02, 0.05, 0.3, 0.2),
          MotorModel(0.008, 0.4, 0.1, 0.9)]
# [uR, uL]: forward and turning left; straight; backward and turning right.
VOLTS = np.array([[5.0, 3.0], [6.0, 6.0], [-4.0, -1.0]])
START = np.array([[-3.0, -3.0, 0.4], [0.0, 0.0, -2.0], [3.0, 3.0, 3.0]])


def _robots(poses, motors):
    return [RobotSpec(i + 1, np.asarray(p, float), np.ones(3), m, m, (i, 0, 0), (0, 0, i))
            for i, (p, m) in enumerate(zip(poses, motors))]


def _world(poses=START, motors=MOTORS):
    return World(_robots(poses, motors), np.array([-10.0, 10.0, -10.0, 10.0]), DT, MarkerGeometry())


def _analytic(t, motors=MOTORS, volts=VOLTS):
    """v(t), omega(t) and the heading change phi(t) - phi(0) from rest under a voltage step:
    x(t) = K u (1 - e^{-t/T}), integral K u (t - T (1 - e^{-t/T}))."""
    kv = np.array([m.Kv for m in motors]) * (volts[:, 0] + volts[:, 1])
    kw = np.array([m.Kphi for m in motors]) * (volts[:, 0] - volts[:, 1])
    tv = np.array([m.Tv for m in motors])
    tw = np.array([m.Tphi for m in motors])
    v = kv * (1 - np.exp(-t / tv))
    w = kw * (1 - np.exp(-t / tw))
    dphi = kw * (t - tw * (1 - np.exp(-t / tw)))
    return v, w, dphi, kv, kw


def test_velocity_and_yaw_rate_follow_eq6_step_response_exactly():
    world = _world()
    for k in range(1, 76):
        world.step(VOLTS, CONTROL)
        v, w, *_ = _analytic(k * CONTROL)
        # Exact ZOH discretisation: only round-off separates them (tolerance 1e-9 m/s, rad/s).
        np.testing.assert_allclose(world.velocities, np.column_stack([v, w]), rtol=0, atol=1e-9)
    assert world.time == pytest.approx(1.5, abs=1e-12)


def test_heading_matches_integral_of_eq6():
    world = _world()
    t = 1.5
    world.step(VOLTS, t)
    *_, dphi, _, kw = _analytic(t)
    # pymunk integrates the angle with each step's updated rate (a right Riemann sum of an
    # increasing |omega|), so it leads the integral by at most |Kphi u-| dt.
    np.testing.assert_allclose(world.poses[:, 2], wrap_angle(START[:, 2] + dphi),
                               rtol=0, atol=1e-12 + np.abs(kw).max() * DT)
    # Independently, that right Riemann sum in closed form: dt sum_{k=1..m} W (1 - a^k).
    a = lag_coefficients(MOTORS, DT)[:, 2]
    m = round(t / DT)
    riemann = kw * DT * (m - a * (1 - a ** m) / (1 - a))
    np.testing.assert_allclose(world.poses[:, 2], wrap_angle(START[:, 2] + riemann),
                               rtol=0, atol=1e-12)


def test_straight_line_position_matches_integral_of_eq6():
    volts = np.array([[6.0, 6.0], [-3.0, -3.0], [12.0, 12.0]])
    world = _world()
    t = 1.5
    world.step(volts, t)
    v, _, _, kv, _ = _analytic(t, volts=volts)
    dist = kv * (t - np.array([m.Tv for m in MOTORS]) * (1 - np.exp(-t / np.array([m.Tv for m in MOTORS]))))
    expected = START[:, :2] + dist[:, None] * np.column_stack([np.cos(START[:, 2]), np.sin(START[:, 2])])
    # Position integration (explicit Euler of the step's speed): off by at most |Kv u+| dt.
    np.testing.assert_allclose(world.poses[:, :2], expected, rtol=0, atol=np.abs(kv).max() * DT)
    np.testing.assert_allclose(world.poses[:, 2], START[:, 2], rtol=0, atol=1e-12)


def test_curved_position_matches_quadrature_of_eq6():
    world = _world()
    t = 1.5
    world.step(VOLTS, t)
    expected = []
    for i in range(3):
        def vel(s, c):
            v, _, dphi, _, _ = _analytic(s)
            return v[i] * (np.cos if c == 0 else np.sin)(START[i, 2] + dphi[i])
        expected.append([START[i, 0] + quad(vel, 0, t, args=(0,), epsabs=1e-13)[0],
                         START[i, 1] + quad(vel, 0, t, args=(1,), epsabs=1e-13)[0]])
    _, _, _, kv, kw = _analytic(t)
    V, W = np.abs(kv).max(), np.abs(kw).max()
    # Speed off by <= V dt (Riemann sum); the heading used in a step lags by <= W dt + omega dt,
    # turning the velocity by that angle over t: V * 2 W dt * t.
    np.testing.assert_allclose(world.poses[:, :2], np.array(expected), rtol=0,
                               atol=V * DT + V * 2 * W * DT * t)


def test_decay_after_the_voltage_is_removed():
    world = _world()
    world.step(VOLTS, 1.0)
    v0 = world.velocities
    world.step(np.zeros((3, 2)), 0.5)
    tau = np.array([[m.Tv, m.Tphi] for m in MOTORS])
    # Free response of the lags: x(t) = x0 e^{-t/T}, exact ZOH (1e-9).
    np.testing.assert_allclose(world.velocities, v0 * np.exp(-0.5 / tau), rtol=0, atol=1e-9)


def test_set_motor_changes_the_lag_from_now_on():
    world = _world()
    world.step(VOLTS, 1.0)
    v0 = world.velocities[0]
    weak = MotorModel(0.0119 / 2, 0.2, 0.17 / 2, 0.5)
    world.set_motor(0, weak)
    world.step(VOLTS, 0.6)
    up, um = VOLTS[0, 0] + VOLTS[0, 1], VOLTS[0, 0] - VOLTS[0, 1]
    # Lag from v0 towards the new steady state: K u + (v0 - K u) e^{-t/T}, exact (1e-9).
    expected = [weak.Kv * up + (v0[0] - weak.Kv * up) * np.exp(-0.6 / weak.Tv),
                weak.Kphi * um + (v0[1] - weak.Kphi * um) * np.exp(-0.6 / weak.Tphi)]
    np.testing.assert_allclose(world.velocities[0], expected, rtol=0, atol=1e-9)
    v, w, *_ = _analytic(1.6)
    np.testing.assert_allclose(world.velocities[1:], np.column_stack([v, w])[1:], rtol=0, atol=1e-9)


def test_wrap_angle_range():
    phi = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.0, 7.0, -7.0])
    w = wrap_angle(phi)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    # Same angle: cos and sin unchanged (1e-12).
    np.testing.assert_allclose(np.cos(w), np.cos(phi), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(phi), atol=1e-12)
    assert w[0] == np.pi and w[1] == np.pi
