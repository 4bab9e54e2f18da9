"""Numerical guards: whatever reaches the controller -- NaN, inf,
absurd magnitudes, missing robots -- no voltage is ever NaN, inf or beyond
u_max, and the loop's last guard counts anything it had to fix.

Hypothesis runs derandomised (seeded by the test's source)."""

from __future__ import annotations

import csv
import json
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from visform.estimation.alphabeta import PoseFilter
from visform.estimation.jacobian import JacobianEstimator
from visform.formation.step import control_step
from visform.formation.robot_laws import RobotLaws
from visform.session import driver
from visform.sim import loop
from visform.sim import scenario
from visform.sim.controller import SeedController
from visform.sim.safety import guard_voltages


@pytest.fixture(autouse=True)
def _quiet_overflow():
    """Overflow and invalid-value warnings are what these inputs are made of."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


N = 3
U_MAX = 12.0
PROFILE = settings(derandomize=True, max_examples=200, deadline=None, database=None,
                   suppress_health_check=[HealthCheck.function_scoped_fixture])   # _quiet_overflow

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(
    [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e300, -1e300, 1e-300, 5e-324]))
moderate = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


def arr(shape, elements=wild):
    return hnp.arrays(np.float64, shape, elements=elements)


step_inputs = st.tuples(arr((N, 2)), arr((N,)), arr((N,)), arr((N,)), arr((N, 2)), arr((N, 2)),
                        arr((N,)), arr((N,)))


def _laws(dt=1 / 30):
    gains = np.array([[7.0, 6.0, 5.0], [8.0, 6.0, 8.0], [8.0, 6.0, 5.0]])
    return RobotLaws(gains, Kv=0.0119, Tv=0.132, Kphi=0.17, Tphi=0.365, u_max=U_MAX, v_hold=0.5, dt=dt)


def _ok(u):
    assert u.shape == (N, 2)
    assert np.all(np.isfinite(u)), u
    assert np.all(np.abs(u) <= U_MAX), u


@PROFILE
@given(st.lists(step_inputs, min_size=1, max_size=6))
def test_control_step_voltages_always_finite_and_limited(steps):
    # A sequence of steps (the laws carry reference-rate state from step to
    # step) with any values in positions, headings, rates, desired positions,
    # desired velocities and image Jacobians.
    laws = _laws()
    kg = np.array([27, 27, 27, 27, 20, 20.0])
    for xi, phi, v, w, xd, xdd, jv, jphi in steps:
        u, e = control_step(laws, xi, phi, v, w, xd, xdd, kg, 50.0, jv, jphi)
        _ok(u)


@PROFILE
@given(st.lists(st.tuples(arr((N, 2), moderate), arr((N,), moderate), arr((N,), moderate)), min_size=2,
                max_size=6), st.integers(0, N - 1), wild)
def test_one_bad_robot_gets_zero_volts_the_others_are_controlled(steps, bad, value):
    # A robot whose input is not finite gets 0 V; the others' voltages are those
    # of the same step with the bad robot's input replaced by a finite one
    # (the laws are per robot once the reference velocities are given).
    laws_a, laws_b = _laws(), _laws()
    for xr, v, phi in steps:
        w = np.zeros(N)
        ua = laws_a.voltages(xr, v, phi, w)
        v_bad = v.copy()
        v_bad[bad] = value if not np.isfinite(value) else np.nan
        ub = laws_b.voltages(xr, v_bad, phi, w)
        _ok(ua)
        _ok(ub)
        assert np.all(ub[bad] == 0.0)
        keep = np.arange(N) != bad
        np.testing.assert_allclose(ub[keep], ua[keep], rtol=1e-12, atol=1e-12)
        laws_a, laws_b = _laws(), _laws()   # compare single steps from the same state


@PROFILE
@given(arr((N, 2)), st.floats(0.1, 100.0))
def test_guard_voltages(u, u_max):
    out, bad, over = guard_voltages(u, u_max)
    assert np.all(np.isfinite(out)) and np.all(np.abs(out) <= u_max)
    assert bad == int(np.sum(~np.isfinite(u)))
    assert over == int(np.sum(np.isfinite(u) & (np.abs(u) > u_max)))
    fine = np.isfinite(u) & (np.abs(u) <= u_max)
    np.testing.assert_array_equal(out[fine], u[fine])          # good values untouched
    assert np.all(out[~np.isfinite(u)] == 0.0)


@PROFILE
@given(st.lists(st.tuples(arr((N, 3), st.one_of(moderate, st.sampled_from([np.nan, np.inf, -np.inf]))),
                          hnp.arrays(bool, (N,))), min_size=1, max_size=12))
def test_pose_filter_outputs_finite_or_not_yet_started(steps):
    # Measurements may be NaN or inf (a bad detection); the filter ignores
    # them: every robot is either not started yet (NaN) or finite.
    f = PoseFilter(N, 1 / 30, g=0.5, h=0.1, max_coast=0.2)
    for z, det in steps:
        out = f.update(z, det)
        started = np.isfinite(out.pose).all(axis=1)
        assert np.all(np.isnan(out.pose[~started]))
        assert np.all(np.isfinite(out.rates[started]))
        assert np.all(np.abs(out.pose[started, 2]) <= np.pi + 1e-12)


@PROFILE
@given(st.lists(st.tuples(arr((N, 2), st.floats(-U_MAX, U_MAX)), arr((N,)), arr((N,)),
                          hnp.arrays(bool, (N,))), min_size=1, max_size=12))
def test_jacobian_estimates_stay_finite_and_bounded(steps):
    # Image rates may be NaN, inf or absurd; the estimates stay finite, J_v > 0,
    # and within the prior's bound ratio.
    est = JacobianEstimator([0.0119] * N, [0.132] * N, [0.17] * N, [0.365] * N, dt=1 / 30,
                            J_v0=400.0, J_phi0=-1.0)
    for u, speed, turn, valid in steps:
        jv, jphi = est.update(u, speed, turn, valid=valid)
        assert np.all(np.isfinite(jv)) and np.all(np.isfinite(jphi))
        assert np.all(jv > 0) and np.all(jv <= 400.0 * 3 + 1e-9) and np.all(jv >= 400.0 / 3 - 1e-9)
        assert np.all(np.abs(jphi) >= 1 / 3 - 1e-12) and np.all(np.abs(jphi) <= 3 + 1e-12)


# -- the loop with corrupted measurements and a corrupted controller -----------------------

def _voltages(d):
    with (d / "log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return np.array([[float(r[f"u{s}{i}"]) for i in range(1, N + 1) for s in "RL"] for r in rows])


def test_corrupted_measurements_never_reach_a_voltage(tmp_path, monkeypatch):
    # Ideal sensing whose readings are randomly replaced by NaN, inf or 1e300
    # (seeded): the run completes, every logged voltage is finite and within
    # u_max, and the laws' own guard leaves nothing for the loop's last guard.
    rng = np.random.default_rng(9)
    real = loop.IdealSensing.measure

    def measure(self, t):
        m = real(self, t)
        for a in (m.pose, m.speed, m.turn_rate):
            hit = rng.random(a.shape) < 0.2
            a[hit] = rng.choice([np.nan, np.inf, -np.inf, 1e300], size=int(hit.sum()))
        return m

    monkeypatch.setattr(loop.IdealSensing, "measure", measure)
    s = scenario.load("paper-sim1").with_overrides(duration=2.0)
    res = driver.run(s, tmp_path, video=False, progress=False)
    u = _voltages(tmp_path)
    assert len(u) == 100 and np.all(np.isfinite(u)) and np.all(np.abs(u) <= s.controller.u_max)
    assert res.summary["voltage_guard"] == {"nonfinite": 0, "clipped": 0}


def test_last_guard_zeroes_and_clips_and_counts(tmp_path, monkeypatch):
    # A controller gone wrong (NaN every 3rd step, 1000 V every 5th): the loop's
    # last guard sends 0 V for NaN and u_max for 1000 V, and counts them.
    s = scenario.load("paper-sim1").with_overrides(duration=1.0)     # 50 steps

    class Broken:
        def __init__(self):
            self.seed, self.k = SeedController.from_scenario(s), 0

        def voltages(self, t, m, desired):
            u = self.seed.voltages(t, m, desired).copy()
            self.k += 1
            if self.k % 3 == 0:
                u[0, 0] = np.nan
            if self.k % 5 == 0:
                u[1, 1] = 1000.0
            return u

    res = driver.run(s, tmp_path, video=False, progress=False, controller=Broken())
    u = _voltages(tmp_path)
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= s.controller.u_max
    assert np.all(u[2::3, 0] == 0.0)                  # steps 3, 6, ...: uR1 was NaN
    assert np.all(u[4::5, 3] == s.controller.u_max)   # steps 5, 10, ...: uL2 was 1000 V
    # 50 steps: 16 NaN (every 3rd), 10 over the limit (every 5th)
    assert res.summary["voltage_guard"] == {"nonfinite": 16, "clipped": 10}
    assert json.loads((tmp_path / "summary.json").read_text())["voltage_guard"]["nonfinite"] == 16
