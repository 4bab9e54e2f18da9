"""Alpha-beta pose filter: lag, noise reduction, angle wrapping, coasting, re-acquisition."""

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.estimation.alphabeta import (
    GainRule,
    PoseFilter,
    gains_benedict_bordner,
    gains_critically_damped,
    gains_kalata,
    wrap,
)

DT = 1.0 / 30.0


def _ramp(n, steps, start, rate):
    """Constant-velocity tracks (steps, n, 3); heading left unwrapped."""
    k = np.arange(steps)[:, None, None] * DT
    return start[None] + rate[None] * k


def test_wrap_range():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0])
    w = wrap(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    # (-pi, pi]: pi and -pi both map to +pi; 7 - 2 pi by hand.
    assert w[:4] == pytest.approx([np.pi] * 4)
    assert w[5] == pytest.approx(7.0 - 2 * np.pi)


def test_gain_rules():
    # Critically damped (fading memory): g = 1 - theta^2, h = (1 - theta)^2 (Brookner 1998, ch. 1).
    assert gains_critically_damped(0.5) == pytest.approx((0.75, 0.25))
    # Benedict-Bordner: h = g^2 / (2 - g).
    assert gains_benedict_bordner(0.5) == pytest.approx((0.5, 0.25 / 1.5))
    # Kalata's tracking index satisfies lambda^2 = h^2 / (1 - g) (Kalata 1984, "The tracking index").
    g, h = gains_kalata(sigma_accel=20.0, sigma_meas=0.3, dt=DT)
    lam = 20.0 * DT ** 2 / 0.3
    assert 0 < g < 1 and 0 < h < 2
    assert h * h / (1 - g) == pytest.approx(lam * lam, rel=1e-9)
    with pytest.raises(ValueError):
        gains_critically_damped(1.0)


def test_gain_rule_table_names_the_field():
    rule = GainRule.from_table(Table({"rule": "benedict-bordner", "g": 0.4}, "s.toml: estimation.position"))
    assert rule.gains(DT) == pytest.approx(gains_benedict_bordner(0.4))
    with pytest.raises(InputError, match="estimation.position.rule"):
        GainRule.from_table(Table({"rule": "magic"}, "s.toml: estimation.position"))
    with pytest.raises(InputError, match="estimation.position.theta"):
        GainRule.from_table(Table({"theta": 1.5}, "s.toml: estimation.position"))
    with pytest.raises(InputError, match="estimation.position.h"):
        GainRule.from_table(Table({"rule": "manual", "g": 0.9, "h": 2.5}, "s.toml: estimation.position"))


@pytest.mark.parametrize("gains", [gains_critically_damped(0.7), gains_benedict_bordner(0.5)],
                         ids=["critical", "benedict-bordner"])
def test_constant_velocity_zero_steady_lag(gains):
    # A g-h filter is a type-2 loop: zero steady error on a ramp (Brookner 1998, sec. 1.2.4).
    n = 4
    start = np.array([[10.0, 20.0, 0.1], [300.0, 200.0, -3.0], [0.5, -0.2, 1.0], [5.0, 5.0, 3.1]])
    rate = np.array([[10.0, 8.1, 0.2], [-20.0, 3.0, -0.5], [0.05, 0.02, 0.0], [1.0, -1.0, 0.4]])
    truth = _ramp(n, 400, start, rate)
    f = PoseFilter(n, DT, *gains)
    for k in range(400):
        out = f.update(np.concatenate([truth[k, :, :2], wrap(truth[k, :, 2:])], axis=1), np.ones(n, bool))
    assert np.abs(out.pose[:, :2] - truth[-1, :, :2]).max() < 1e-8
    assert np.abs(wrap(out.pose[:, 2] - truth[-1, :, 2])).max() < 1e-8
    assert np.abs(out.rates - rate).max() < 1e-6
    assert not out.coasting.any() and np.all(out.age == 0.0)


@pytest.mark.parametrize("gains", [gains_critically_damped(0.7), gains_benedict_bordner(0.5),
                                   gains_critically_damped(0.4)],
                         ids=["critical-0.7", "benedict-bordner-0.5", "critical-0.4"])
def test_noise_variance_reduction_matches_closed_form(gains):
    # Steady-state variance reduction of a g-h filter on white noise (Kalata 1984; Brookner,
    # "Tracking and Kalman Filters Made Easy", 1998, ch. 1; filterpy's GHFilter.VRF):
    # VRR_x = (2g^2 + 2h - 3gh) / (g (4 - 2g - h)), VRR_v = 2h^2 / (g (4 - 2g - h)) / dt^2.
    g, h = gains
    d = g * (4 - 2 * g - h)
    vrr_x, vrr_v = (2 * g * g + 2 * h - 3 * g * h) / d, 2 * h * h / d
    rng = np.random.default_rng(5)
    n, steps, sigma = 200, 700, 0.5
    start = rng.uniform(0, 400, (n, 3)) * [1, 1, 0]
    rate = rng.uniform(-20, 20, (n, 3)) * [1, 1, 0.01]
    truth = _ramp(n, steps, start, rate)
    f = PoseFilter(n, DT, g, h)
    err_x, err_v = [], []
    for k in range(steps):
        z = truth[k] + rng.normal(0.0, sigma, (n, 3)) * [1, 1, 0]
        out = f.update(z, np.ones(n, bool))
        if k >= 100:                          # past the transient
            err_x.append(out.pose[:, :2] - truth[k, :, :2])
            err_v.append(out.rates[:, :2] - rate[:, :2])
    # ~240 000 correlated samples per statistic: sampling error of a variance about 1 %.
    assert np.var(err_x) / sigma ** 2 == pytest.approx(vrr_x, rel=0.02)
    assert np.var(err_v) * DT ** 2 / sigma ** 2 == pytest.approx(vrr_v, rel=0.03)
    assert np.var(err_x) < sigma ** 2


def test_heading_across_pi_does_not_spin():
    # Heading turning at +1.5 rad/s through +pi: wrapped measurements jump by -2 pi.
    f = PoseFilter(1, DT, *gains_critically_damped(0.6))
    phi = 2.5 + 1.5 * DT * np.arange(120)
    rates, headings = [], []
    for p in phi:
        out = f.update([[100.0, 100.0, wrap(p)]], [True])
        rates.append(out.rates[0, 2])
        headings.append(out.pose[0, 2])
    rates = np.array(rates[30:])
    assert np.abs(rates - 1.5).max() < 1e-3           # the rate never sees the jump
    assert np.all(np.abs(headings) <= np.pi)
    assert np.abs(wrap(np.array(headings) - wrap(phi))).max() < 0.05


def test_coasting_follows_the_prediction_and_reacquires_without_transient():
    f = PoseFilter(2, DT, *gains_critically_damped(0.7), max_coast=0.5)
    start = np.array([[50.0, 60.0, 0.3], [200.0, 100.0, -1.0]])
    rate = np.array([[12.0, -5.0, 0.1], [0.0, 3.0, 0.0]])
    truth = _ramp(2, 200, start, rate)
    for k in range(200):
        seen = np.array([not 100 <= k < 108, True])   # robot 1 missed for 8 frames (0.27 s)
        z = np.where(seen[:, None], truth[k], np.nan)
        out = f.update(z, seen)
        if 100 <= k < 108:
            assert out.coasting.tolist() == [True, False]
            assert out.age[0] == pytest.approx((k - 99) * DT)
        if k > 80:  # constant velocity: the prediction is exact, so coasting and re-acquisition are seamless
            assert np.abs(out.pose[0, :2] - truth[k, 0, :2]).max() < 1e-6
    assert not out.coasting.any()


def test_long_gap_goes_stale_and_reinitialises_at_the_measurement():
    f = PoseFilter(1, DT, *gains_critically_damped(0.7), max_coast=0.2)
    for k in range(60):
        out = f.update([[10.0 + 30.0 * k * DT, 50.0, 0.0]], [True])
    held = None
    for k in range(30):                                 # 1 s gap, max_coast 0.2 s
        out = f.update([[np.nan] * 3], [False])
        if out.age[0] > 0.2 + 1e-9:
            held = out.pose.copy() if held is None else held
            assert np.all(out.rates == 0.0)
            assert np.array_equal(out.pose, held)       # stale: pose held, no run-off
    assert out.track_age[0] == pytest.approx(89 * DT)   # one track since the first detection (k = 0)
    out = f.update([[400.0, 300.0, 2.0]], [True])       # re-acquired far away
    assert out.pose[0].tolist() == [400.0, 300.0, 2.0]  # reset at the measurement
    assert np.all(out.rates == 0.0)                     # rate zeroed (stated rule)
    assert out.track_age[0] == 0.0                      # a new track
    out = f.update([[400.0, 300.0, 2.0]], [True])
    assert out.pose[0].tolist() == pytest.approx([400.0, 300.0, 2.0])
    assert out.track_age[0] == pytest.approx(DT)


def test_first_detection_initialises_and_unseen_robots_are_nan():
    f = PoseFilter(3, DT, 0.5, 0.1)
    out = f.update([[1.0, 2.0, 3.0], [np.nan] * 3, [4.0, 5.0, -3.0]], [True, False, True])
    assert out.pose[0].tolist() == [1.0, 2.0, 3.0] and out.pose[2].tolist() == [4.0, 5.0, -3.0]
    assert np.isnan(out.pose[1]).all() and np.isnan(out.rates[1]).all()
    assert out.age[1] == np.inf and out.coasting.tolist() == [False, True, False]
    assert out.track_age.tolist() == [0.0, np.inf, 0.0]


def test_world_plane_units():
    # The same filter on metres: a ramp at 0.05 m/s is followed exactly.
    f = PoseFilter(1, 0.02, *gains_critically_damped(0.5))
    for k in range(200):
        out = f.update([[0.05 * k * 0.02, -0.3, np.pi / 4]], [True])
    assert out.rates[0] == pytest.approx([0.05, 0.0, 0.0], abs=1e-9)


def test_unstable_gains_rejected():
    with pytest.raises(ValueError):
        PoseFilter(2, DT, 1.5, 1.5)


def test_gh_step_is_filterpys_bit_for_bit():
    """GH is filterpy.gh.GHFilter's update written out (filterpy, a test
    dependency, is the reference): 50 steps of (4, 3) states, equal bit for bit."""
    from filterpy.gh import GHFilter

    from visform.estimation.alphabeta import GH
    rng = np.random.default_rng(11)
    x0, dx0 = rng.standard_normal((4, 3)), rng.standard_normal((4, 3))
    g, h = np.array([0.5, 0.5, 0.3]), np.array([0.15, 0.15, 0.05])
    ours = GH(x0.copy(), dx0.copy(), 1 / 30, g, h)
    ref = GHFilter(x=x0.copy(), dx=dx0.copy(), dt=1 / 30, g=g, h=h)
    for _ in range(50):
        z = rng.standard_normal((4, 3)) * 100
        a, b = ours.update(z), ref.update(z)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("x", [0.05, 0.3, 0.5, 0.77, 0.95])
def test_gain_rules_are_filterpys_bit_for_bit(x):
    from filterpy.gh import benedict_bornder_constants, critical_damping_parameters

    from visform.estimation.alphabeta import gains_benedict_bordner, gains_critically_damped
    assert gains_critically_damped(x) == tuple(critical_damping_parameters(x, order=2))
    assert gains_benedict_bordner(x) == tuple(benedict_bornder_constants(x))
