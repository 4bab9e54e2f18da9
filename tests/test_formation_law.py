"""Formation law, seed eqs. (3)-(5) and (13), under ideal velocity following."""

import numpy as np
import pytest
from scipy.special import lambertw

from visform.formation.error_model import formation_error
from visform.formation.law import reference_velocity, saturating_gain
from visform.sim import scenario

A = 50.0
KG = np.array([30.0, 30, 30, 30, 15, 15])   # seed section IV, sim 1


def test_saturating_gain_hand_values():
    # Eq. (13) by hand: 30 * 0.5 / (50 + 0.5) and 15 * (-2) / (50 + 2).
    np.testing.assert_allclose(saturating_gain(np.array([0.5, -2.0]), np.array([30.0, 15.0]), 50.0),
                               [15 / 50.5, -30 / 52], rtol=1e-15)


def test_saturating_gain_properties():
    # Seed section III: x^T K(x) > 0 for x != 0; Remark 2: |K_i| < kg_i, and K ~ (kg/a) e
    # for small e: K_i / ((kg_i/a) e_i) = a / (a + |e_i|), off by about |e_i|/a < 1e-5 for
    # |e_i| < 5e-4 (here e ~ N(0, 5e-5)).
    rng = np.random.default_rng(3)
    for _ in range(100):
        e = rng.normal(size=6) * 10 ** rng.uniform(-3, 3)
        K = saturating_gain(e, KG, A)
        assert e @ K > 0
        assert np.all(np.abs(K) < KG)
    e = rng.normal(size=6) * 5e-5
    assert np.abs(e).max() < 5e-4
    np.testing.assert_allclose(saturating_gain(e, KG, A), KG / A * e, rtol=1e-5)


@pytest.mark.parametrize("a", [0.0, -1.0])
def test_saturating_gain_rejects_nonpositive_a(a):
    with pytest.raises(ValueError):
        saturating_gain(np.ones(6), KG, a)


def test_zero_error_gives_the_desired_velocity():
    # Eq. (3) with e = 0: xi_r' = J^-1 J xi_d' = xi_d' (1e-14, rounding of the O(n) solve).
    rng = np.random.default_rng(4)
    xi_d, xi_d_dot = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
    np.testing.assert_allclose(reference_velocity(xi_d, xi_d, xi_d_dot, 1.0, A), xi_d_dot,
                               rtol=0, atol=1e-14)


def _rk4_ideal_following(xi0, desired, kg, a, T, h):
    """xi' = xi_r'(t, xi) (ideal velocity controllers, seed section III), classic RK4."""
    def f(t, xi):
        xi_d, xi_d_dot = desired(t)
        return reference_velocity(xi, xi_d, xi_d_dot, kg, a)
    ts = np.arange(int(round(T / h)) + 1) * h
    xi = np.array(xi0, dtype=float)
    errors = [formation_error(xi, desired(0.0)[0])]
    for t in ts[:-1]:
        k1 = f(t, xi)
        k2 = f(t + h / 2, xi + h / 2 * k1)
        k3 = f(t + h / 2, xi + h / 2 * k2)
        k4 = f(t + h, xi + h * k3)
        xi = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        errors.append(formation_error(xi, desired(t + h)[0]))
    return ts, np.array(errors)


def _rotating(t):
    """A desired triangle turning at 0.2 rad/s about a centroid moving at (0.03, -0.02) m/s."""
    base = np.array([[-0.2, 0.0], [0.2, 0.0], [0.0, 0.3]])
    w, c_dot = 0.2, np.array([0.03, -0.02])
    c, s = np.cos(w * t), np.sin(w * t)
    R, R_dot = np.array([[c, -s], [s, c]]), w * np.array([[-s, -c], [c, -s]])
    return base @ R.T + c_dot * t, base @ R_dot.T + c_dot


def _sim(velocity):
    spec = scenario.load("paper-sim1").formation
    return lambda t: (spec.desired + np.asarray(velocity) * t,
                      np.broadcast_to(np.asarray(velocity, float), spec.desired.shape))


@pytest.mark.parametrize("desired", [
    scenario.load("paper-sim1").formation.at,   # static (seed sim 1)
    _sim([0.05, 0.05]),                          # seed sim 3: 0.0707 m/s at 45 degrees
    _rotating,                                   # any desired trajectory t -> (xi_d, xi_d')
], ids=["static", "moving-centroid", "rotating"])
def test_ideal_following_lyapunov_and_closed_form(desired):
    s = scenario.load("paper-sim1")
    xi0 = np.array([r.pose[:2] for r in s.robots])
    ts, e = _rk4_ideal_following(xi0, desired, KG, A, T=30.0, h=0.01)
    # Seed eqs. (4)-(5): V = |e|^2 / 2 never increases (exact decrease; RK4 keeps it).
    V = 0.5 * np.sum(e * e, axis=1)
    assert np.all(np.diff(V) <= 0.0)
    # Eq. (4) is e_i' = -kg_i e_i / (a + |e_i|) for each component; integrating,
    # a ln|e| + |e| = a ln|e0| + |e0| - kg t, i.e. |e(t)| = a W((|e0|/a) exp((|e0| - kg t)/a))
    # (Lambert W, principal branch). RK4 with h = 0.01 s on rates <= kg/a = 0.6 /s has a
    # global error ~1e-12 m; tolerance 1e-9 m.
    e0 = e[0]
    E = A * lambertw(np.abs(e0) / A * np.exp((np.abs(e0) - np.outer(ts, KG)) / A)).real
    np.testing.assert_allclose(e, np.sign(e0) * E, rtol=0, atol=1e-9)
