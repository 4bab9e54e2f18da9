"""Robot speed and heading laws, seed eqs. (6)-(10) and their image form (17)-(19).

The plant is seed eq. (6) integrated here with its exact zero-order-hold
discretisation (the voltages are constant over a control period), independent
of the pymunk world.
"""

import numpy as np
import pytest

from visform.formation.step import control_step
from visform.formation.error_model import formation_error
from visform.formation.law import reference_velocity
from visform.formation.robot_laws import RobotLaws, saturate, wrap_angle
from visform.sim import scenario

# Seed section IV, robot 1 of the experiment (the seed's simulations give no constants).
KV, TV, KPHI, TPHI = 0.0119, 0.132, 0.17, 0.365
SIM_GAINS = (1.0, 1.3, 2.7)


def plant_step(u, v, phi, phi_dot, h, Kv=KV, Tv=TV, Kphi=KPHI, Tphi=TPHI):
    """Eq. (6) over h with u = [uR, uL] held: v' = (Kv u+ - v)/Tv, phi'' = (Kphi u- - phi')/Tphi."""
    up, um = u[:, 0] + u[:, 1], u[:, 0] - u[:, 1]
    ev, ew = np.exp(-h / Tv), np.exp(-h / Tphi)
    v1 = Kv * up + (v - Kv * up) * ev
    phi1 = phi + Kphi * um * h + (phi_dot - Kphi * um) * Tphi * (1 - ew)
    w1 = Kphi * um + (phi_dot - Kphi * um) * ew
    return v1, phi1, w1


def laws_for(n, gains=SIM_GAINS, dt=0.02, u_max=12.0, v_hold=1e-3, **kw):
    return RobotLaws(np.tile(gains, (n, 1)), KV, TV, KPHI, TPHI, u_max=u_max, v_hold=v_hold,
                     dt=dt, **kw)


def track_constant_reference(dt, phi_err0, phi_dot0, v0, v_r=0.1, phi_r=0.5, gains=SIM_GAINS,
                             T=8.0):
    """One robot, constant reference velocity, exact plant; errors at the control instants."""
    laws = RobotLaws([gains], KV, TV, KPHI, TPHI, u_max=1e6, v_hold=1e-3, dt=dt)
    xr = np.array([[v_r * np.cos(phi_r), v_r * np.sin(phi_r)]])
    v, phi, w = np.array([v0]), np.array([phi_r - phi_err0]), np.array([phi_dot0])
    steps = int(round(T / dt))
    phi_err, v_err = np.empty(steps + 1), np.empty(steps + 1)
    for k in range(steps + 1):
        phi_err[k], v_err[k] = phi_r - phi[0], v_r - v[0]
        u = laws.voltages(xr, v, phi, w)
        v, phi, w = plant_step(u, v, phi, w, dt)
    return np.arange(steps + 1) * dt, phi_err, v_err


def eq8_solution(t, p0, d0, k2, k3):
    """phi~'' + k2 phi~' + k3 phi~ = 0 from its characteristic roots (distinct, real or complex)."""
    r1, r2 = np.roots([1.0, k2, k3]).astype(complex)
    c2 = (d0 - r1 * p0) / (r2 - r1)
    c1 = p0 - c2
    return (c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t)).real


@pytest.mark.parametrize("gains", [SIM_GAINS, (1.0, 5.0, 4.0)], ids=["complex-roots", "real-roots"])
def test_heading_error_follows_eq8(gains):
    # phi~(0) = 1 rad, phi~'(0) = -phi'(0) = -0.3 rad/s, constant phi_r (phi_r' = phi_r'' = 0).
    # The law is continuous-time and held over each period, so the sampled response departs
    # from eq. (8) by O(dt): measured 0.60 dt |phi~(0)| for the seed gains. Tolerance dt |phi~(0)|
    # at dt = 20 ms and 1 ms, and first order: halving dt halves the deviation (ratio 2 +- 0.2).
    k2, k3 = gains[1], gains[2]
    dev = {}
    for dt in (0.02, 0.01, 0.001):
        t, phi_err, _ = track_constant_reference(dt, 1.0, 0.3, 0.0, gains=gains)
        dev[dt] = np.abs(phi_err - eq8_solution(t, 1.0, -0.3, k2, k3)).max()
        assert dev[dt] <= dt * 1.0
    assert 1.8 < dev[0.02] / dev[0.01] < 2.2


def test_speed_error_follows_eq10():
    # phi~ = 0 throughout (phi = phi_r, phi' = 0): v~(t) = v~(0) exp(-k1 t), v~(0) = 0.1 m/s.
    # O(dt) as above: measured 1.2 dt |v~(0)|; tolerance 2 dt |v~(0)|, and first order in dt.
    dev = {}
    for dt in (0.02, 0.01, 0.001):
        t, phi_err, v_err = track_constant_reference(dt, 0.0, 0.0, 0.0)
        assert np.all(phi_err == 0.0)
        dev[dt] = np.abs(v_err - 0.1 * np.exp(-SIM_GAINS[0] * t)).max()
        assert dev[dt] <= 2 * dt * 0.1
    assert 1.8 < dev[0.02] / dev[0.01] < 2.2


def test_speed_error_with_heading_error_follows_eq10():
    # Eq. (10) with the cos factor: v~(t) = v~(0) exp(-k1 int_0^t cos phi~), phi~ from eq. (8);
    # integral by the trapezoid rule on a 0.1 ms grid (error ~1e-9). dt = 1 ms, tolerance
    # 2 dt |v~(0)| as above.
    dt = 0.001
    t, _, v_err = track_constant_reference(dt, 1.0, 0.3, 0.02)
    fine = np.linspace(0.0, t[-1], 10 * (len(t) - 1) + 1)
    c = np.cos(eq8_solution(fine, 1.0, -0.3, SIM_GAINS[1], SIM_GAINS[2]))
    integral = np.concatenate([[0.0], np.cumsum((c[1:] + c[:-1]) / 2 * np.diff(fine))])[::10]
    expected = 0.08 * np.exp(-SIM_GAINS[0] * integral)
    assert np.abs(v_err - expected).max() <= 2 * dt * 0.08


def test_first_step_and_rate_estimates():
    # First step: all reference rates zero. Then a reference turning at a constant 0.5 rad/s
    # with speed growing at 0.02 m/s^2: the low-pass estimates converge to those rates
    # (geometric, factor 1 - beta = 2/3 per step: after 60 steps < 1e-9 relative) and
    # phi_r'' to 0.
    dt, w, acc = 0.02, 0.5, 0.02
    laws = laws_for(1, dt=dt)
    for k in range(61):
        t = k * dt
        vr = 0.05 + acc * t
        xr = np.array([[vr * np.cos(w * t + 3.0), vr * np.sin(w * t + 3.0)]])   # crosses pi
        laws.voltages(xr, np.zeros(1), np.zeros(1), np.zeros(1))
        d = laws.diagnostics
        if k == 0:
            assert d.phi_r_dot[0] == 0 and d.phi_r_ddot[0] == 0 and d.v_r_dot[0] == 0
    np.testing.assert_allclose(d.phi_r_dot, w, rtol=1e-8)
    np.testing.assert_allclose(d.v_r_dot, acc, rtol=1e-8)
    np.testing.assert_allclose(d.phi_r_ddot, 0.0, atol=1e-7)


def test_heading_hold_near_the_goal():
    laws = laws_for(2, v_hold=1e-3)
    phi = np.array([0.7, -2.0])
    # robot 0 has a reference heading 0.7; robot 1 starts at rest with a zero reference
    laws.voltages(np.array([[0.1 * np.cos(0.7), 0.1 * np.sin(0.7)], [0.0, 0.0]]),
                  np.zeros(2), phi, np.zeros(2))
    d = laws.diagnostics
    assert d.held.tolist() == [False, True]
    assert d.phi_r[1] == -2.0                  # before any reference: its own heading
    # now a vanishing reference pointing backwards (0.7 + pi): below v_hold, the heading is held
    tiny = 1e-4 * np.array([np.cos(0.7 + np.pi), np.sin(0.7 + np.pi)])
    u = laws.voltages(np.array([tiny, tiny]), np.zeros(2), phi, np.zeros(2))
    d = laws.diagnostics
    assert d.held.all()
    np.testing.assert_array_equal(d.phi_r, phi)        # held: 0.7 and -2.0
    np.testing.assert_array_equal(d.phi_r_dot, 0.0)
    np.testing.assert_array_equal(d.phi_r_ddot, 0.0)
    np.testing.assert_array_equal(u[:, 0] - u[:, 1], 0.0)   # u- = 0: no spin
    # the same reference without the hold rule would command a half-turn
    free = laws_for(2, v_hold=0.0)
    u_free = free.voltages(np.array([tiny, tiny]), np.zeros(2), phi, np.zeros(2))
    assert np.all(np.abs(u_free[:, 0] - u_free[:, 1]) > 1.0)
    # leaving the hold: heading rates restart from zero (no spike from the jump in phi_r)
    laws.voltages(np.array([[0.0, 0.1], [0.0, 0.1]]), np.zeros(2), phi, np.zeros(2))
    d = laws.diagnostics
    assert not d.held.any()
    np.testing.assert_array_equal(d.phi_r_dot, 0.0)
    np.testing.assert_allclose(d.phi_r, np.pi / 2)


def test_wrap_angle():
    # (-pi, pi]: pi and -pi both map to pi; any angle keeps its sine and cosine.
    np.testing.assert_array_equal(wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.0]),
                                  [np.pi, np.pi, np.pi, 0.0])
    x = np.random.default_rng(5).uniform(-1e3, 1e3, 10000)
    w = wrap_angle(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-12)


def test_reference_crossing_pi_turns_the_short_way():
    # Reference heading pi - 0.01, then -pi + 0.01 (0.02 rad further CCW, across pi); robot at
    # pi - 0.01, at rest. The error is +0.02 rad and the estimated rate +0.02/dt times the
    # low-pass beta = dt / (2 dt + dt) = 1/3, not -2 pi + 0.02; phi_r'' = rate / dt * beta.
    # Eq. (7) then gives a moderate positive (CCW) u-, not the long way round.
    dt = 0.02
    laws = laws_for(1, dt=dt)
    phi = np.array([np.pi - 0.01])
    for ang in (np.pi - 0.01, -np.pi + 0.01):
        u = laws.voltages(0.1 * np.array([[np.cos(ang), np.sin(ang)]]), np.zeros(1), phi,
                          np.zeros(1))
    d = laws.diagnostics
    np.testing.assert_allclose(d.phi_err, 0.02, atol=1e-12)
    np.testing.assert_allclose(d.phi_r_dot, 0.02 / dt / 3, rtol=1e-9)
    rate = 0.02 / dt / 3
    k2, k3 = SIM_GAINS[1:]
    expected = TPHI * (rate / dt / 3 + k2 * rate + k3 * 0.02) / KPHI     # 12.97 V
    np.testing.assert_allclose(u[0, 0] - u[0, 1], expected, rtol=1e-9)
    assert not d.saturated[0]


def test_saturation_limits_and_keeps_turning():
    rng = np.random.default_rng(11)
    n, u_max = 500, 6.0
    laws = laws_for(n, u_max=u_max)
    for _ in range(5):
        xr = rng.normal(size=(n, 2)) * 10 ** rng.uniform(-4, 2, (n, 1))
        u = laws.voltages(xr, rng.normal(size=n), rng.uniform(-4, 4, n), rng.normal(size=n) * 5)
        d = laws.diagnostics
        assert np.all(np.abs(u) <= u_max) and d.saturated.any()
        # differential kept exactly while it fits (|u-| <= 2 u_max), else at its limit
        fits = np.abs(d.u_minus) <= 2 * u_max
        np.testing.assert_allclose((u[:, 0] - u[:, 1])[fits], d.u_minus[fits], atol=1e-12)
        np.testing.assert_allclose((u[:, 0] - u[:, 1])[~fits], 2 * u_max * np.sign(d.u_minus[~fits]))
        # common part keeps its sign, and is exact where nothing saturates
        up = u[:, 0] + u[:, 1]
        assert np.all(up * d.u_plus >= 0)
        np.testing.assert_allclose(up[~d.saturated], d.u_plus[~d.saturated], atol=1e-12)


def test_saturate_pure_function():
    # u+ = 30, u- = 4, u_max = 12: u- kept, u+ cut to 24 - 4 = 20 -> uR = 12, uL = 8.
    u, limited = saturate(np.array([30.0, 2.0]), np.array([4.0, -1.0]), 12.0)
    np.testing.assert_array_equal(u, [[12.0, 8.0], [0.5, 1.5]])
    assert limited.tolist() == [True, False]


def test_never_nan():
    laws = laws_for(3, v_hold=0.0)          # no hold: atan2(0, 0) and v_r = 0 must be safe
    z = np.zeros(3)
    for _ in range(3):
        u = laws.voltages(np.zeros((3, 2)), z, z, z)
        assert np.all(np.isfinite(u)) and np.all(u == 0)
    # J_v, J_phi at zero (guarded) stay finite and within the limit
    u = laws.voltages(np.ones((3, 2)), z, z, z, J_v=np.zeros(3), J_phi=np.array([0.0, -0.0, 1e-30]))
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 12.0)


def test_missing_robot_gets_zero_volts_and_keeps_its_state():
    rng = np.random.default_rng(2)
    steps = [(rng.normal(size=(3, 2)) * 0.1, rng.normal(size=3) * 0.05, rng.uniform(-3, 3, 3),
              rng.normal(size=3)) for _ in range(3)]
    xr, v, phi, w = (x.copy() for x in steps[1])
    xr[1, 0], phi[2] = np.nan, np.inf          # robots 1 and 2 not measured in step 1
    a = laws_for(3)
    a.voltages(*steps[0])
    u_missing = a.voltages(xr, v, phi, w)
    u_after = a.voltages(*steps[2])
    assert np.all(np.isfinite(u_missing)) and np.all(u_missing[1:] == 0)
    # robots 1, 2 continue as if step 1 had not happened ...
    b = laws_for(3)
    b.voltages(*steps[0])
    np.testing.assert_allclose(u_after[1:], b.voltages(*steps[2])[1:], rtol=0, atol=1e-12)
    # ... and robot 0 is unaffected by the others (as in a run where all were measured)
    c = laws_for(3)
    c.voltages(*steps[0])
    np.testing.assert_allclose(u_missing[0], c.voltages(*steps[1])[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(u_after[0], c.voltages(*steps[2])[0], rtol=0, atol=1e-12)


def test_image_form_equals_world_form_scaled():
    # Independent check of the eqs. (17)-(19) mapping: a top-down camera with s px/m and the
    # image v axis down sees xi_bar' = s (x', -y'), v_bar = s v, phi_bar = -phi,
    # phi_bar' = -phi', i.e. J_v = s, J_phi = -1. The voltages must be the world-form ones
    # (1e-9 relative: rounding of the scaled arithmetic).
    rng = np.random.default_rng(8)
    n, s, dt = 40, 412.5, 1 / 30
    gains = rng.uniform(0.5, 8.0, (n, 3))
    kw = dict(Kv=rng.uniform(0.01, 0.02, n), Tv=rng.uniform(0.1, 0.2, n),
              Kphi=rng.uniform(0.1, 0.3, n), Tphi=rng.uniform(0.3, 0.5, n), u_max=9.0, dt=dt)
    world = RobotLaws(gains, v_hold=2e-3, **kw)
    image = RobotLaws(gains, v_hold=2e-3 * s, **kw)
    flip = np.array([1.0, -1.0])
    base = rng.normal(size=(n, 2)) * 0.05
    base[:5] *= 0.01                                    # some robots below v_hold: held
    for k in range(12):
        xr = base + 0.02 * np.sin(0.3 * k + np.arange(n))[:, None]
        if k == 6:
            xr[5:10] *= 1e-3                            # some enter a hold midway
        v, phi, w = rng.normal(size=n) * 0.05, rng.uniform(-3, 3, n), rng.normal(size=n)
        u_w = world.voltages(xr, v, phi, w)
        u_i = image.voltages(s * xr * flip, s * v, -phi, -w, J_v=np.full(n, s), J_phi=-np.ones(n))
        np.testing.assert_allclose(u_i, u_w, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(image.diagnostics.held, world.diagnostics.held)
    assert world.diagnostics.saturated.any() and not world.diagnostics.saturated.all()


def test_from_scenario_reads_belief_and_limits():
    s = scenario.load("paper-sim1")
    laws = RobotLaws.from_scenario(s)
    assert laws.n == 3 and laws.dt == s.timing.control_dt
    assert laws.u_max == s.controller.u_max and laws.v_hold == s.controller.v_hold
    np.testing.assert_array_equal(laws.k2, [1.3, 1.3, 1.3])
    np.testing.assert_array_equal(laws.Kv, [r.model.Kv for r in s.robots])


@pytest.mark.parametrize("bad", [dict(gains=np.ones((3, 2))), dict(Kv=0.0), dict(dt=0.0),
                                 dict(u_max=-1.0)])
def test_bad_parameters_raise(bad):
    kw = dict(gains=np.ones((3, 3)), Kv=KV, Tv=TV, Kphi=KPHI, Tphi=TPHI, u_max=12.0,
              v_hold=1e-3, dt=0.02)
    kw.update(bad)
    with pytest.raises(ValueError):
        RobotLaws(**kw)


def test_control_step_combines_law_and_robot_laws():
    rng = np.random.default_rng(9)
    n = 30
    xi, xi_d, xi_d_dot = rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    v, phi, w = rng.normal(size=n), rng.uniform(-3, 3, n), rng.normal(size=n)
    kg = rng.uniform(5, 30, 2 * n)
    u, e = control_step(laws_for(n), xi, phi, v, w, xi_d, xi_d_dot, kg, 50.0)
    u_ref = laws_for(n).voltages(reference_velocity(xi, xi_d, xi_d_dot, kg, 50.0), v, phi, w)
    np.testing.assert_array_equal(e, formation_error(xi, xi_d))
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)


def closed_loop(s, T, sub=10):
    """Formation law + robot laws on the exact eq. (6) plant; positions by the midpoint rule
    on sub-steps of the exact (v, phi) solution. Returns the error norms at control instants."""
    laws = RobotLaws.from_scenario(s)
    m = s.robots[0].motor
    dt = s.timing.control_dt
    x = np.array([r.pose for r in s.robots])
    v, w = np.zeros(s.n), np.zeros(s.n)
    h = dt / sub
    norms = []
    for k in range(int(round(T / dt)) + 1):
        xi_d, xi_d_dot = s.formation.at(k * dt)
        u, e = control_step(laws, x[:, :2], x[:, 2], v, w, xi_d, xi_d_dot,
                            s.controller.kg, s.controller.a)
        norms.append(np.linalg.norm(e))
        for _ in range(sub):
            vm, pm, _ = plant_step(u, v, x[:, 2], w, h / 2, m.Kv, m.Tv, m.Kphi, m.Tphi)
            x[:, 0] += h * vm * np.cos(pm)
            x[:, 1] += h * vm * np.sin(pm)
            v, x[:, 2], w = plant_step(u, v, x[:, 2], w, h, m.Kv, m.Tv, m.Kphi, m.Tphi)
    return np.array(norms)


@pytest.mark.parametrize("velocity", [(0.0, 0.0), (0.05, 0.05)], ids=["sim1", "sim3"])
def test_closed_loop_on_exact_plant_reaches_formation(velocity):
    # Seed section IV sims 1 and 3 (moving centroid, 0.0707 m/s at 45 degrees) without pymunk:
    # the error norm (0.69 m at t = 0, by hand from the seed's values) ends below 1 mm at 30 s
    # (the convergence criterion; measured 0.07 mm) and decreases over every 5 s window.
    from dataclasses import replace

    from visform.formation.paths import CentroidPath
    s = scenario.load("paper-sim1")
    s = replace(s, formation=replace(s.formation, path=CentroidPath("velocity", velocity=np.array(velocity))))
    norms = closed_loop(s, 30.0)
    np.testing.assert_allclose(norms[0], np.linalg.norm([0.3, 0.1, -0.5, 0, 0.7 / 3, 0.8 / 3]))
    assert norms[-1] < 1e-3
    assert np.all(np.diff(norms[::250]) < 0)
