"""Online image Jacobians J_v, J_phi (seed eqs. 17-20) against a tilted camera's homography."""

import numpy as np
import pytest

from visform.camera.spec import CameraSpec
from visform.estimation.alphabeta import PoseFilter, gains_critically_damped
from visform.estimation.jacobian import (
    JacobianEstimator,
    JacobianSettings,
    homography_jacobians,
    image_rates,
    zoh_step,
)

FPS = 30.0
DT = 1.0 / FPS
# Seed's model constants (robots 1, 2 and 3), SI.
KV = np.array([0.0119, 0.0119, 0.0128])
TV = np.array([0.132, 0.132, 0.14])
KPHI = np.array([0.17, 0.17, 0.22])
TPHI = np.array([0.365, 0.365, 0.4])
H_TILTED = CameraSpec(tilt_deg=30.0, yaw_deg=20.0, height=1.5).homography()
# Pose filter: critically damped, theta 0.7 on position, 0.8 on the noisier heading.
_GP, _HP = gains_critically_damped(0.7)
_GA, _HA = gains_critically_damped(0.8)
HEADING_AWARE_GAINS = ([_GP, _GP, _GA], [_HP, _HP, _HA])


def _project(H, xy):
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return p[:, :2] / p[:, 2:]


def _image_pose(H, P):
    """Image pose of world poses P (n, 3): heading from a 0.1 mm step forward."""
    q = _project(H, P[:, :2])
    d = _project(H, P[:, :2] + 1e-4 * np.column_stack([np.cos(P[:, 2]), np.sin(P[:, 2])])) - q
    return np.column_stack([q, np.arctan2(d[:, 1], d[:, 0])])


def _truth(H, P):
    """J_v, J_phi by finite differences of the projection (independent of the library):
    image distance per metre along the heading, image heading change per heading change."""
    e = 1e-6
    fwd = np.column_stack([np.cos(P[:, 2]), np.sin(P[:, 2])])
    jv = np.linalg.norm(_project(H, P[:, :2] + e * fwd) - _project(H, P[:, :2] - e * fwd), axis=1) / (2 * e)
    a = _image_pose(H, P + [0, 0, 1e-4])[:, 2] - _image_pose(H, P - [0, 0, 1e-4])[:, 2]
    return jv, np.angle(np.exp(1j * a)) / 2e-4


def _simulate(H, P0, voltages, steps, sigma=(0.3, 0.01), seed=3, sub=25):
    """The world under eq. (6) with voltages(t) -> (n, 2) held per frame, integrated in
    `sub` sub-steps (exact first-order response, midpoint pose); the camera sees the
    image poses with Gaussian noise (px, rad). Yields (u, image pose, true world pose)."""
    rng = np.random.default_rng(seed)
    P, v, w = P0.astype(float).copy(), np.zeros(len(P0)), np.zeros(len(P0))
    h = DT / sub
    for k in range(steps):
        u = voltages(k * DT)
        up, um = u[:, 0] + u[:, 1], u[:, 0] - u[:, 1]
        for _ in range(sub):
            v1 = KV * up + (v - KV * up) * np.exp(-h / TV)
            w1 = KPHI * um + (w - KPHI * um) * np.exp(-h / TPHI)
            vm, wm = (v + v1) / 2, (w + w1) / 2
            P[:, 0] += vm * np.cos(P[:, 2] + wm * h / 2) * h
            P[:, 1] += vm * np.sin(P[:, 2] + wm * h / 2) * h
            P[:, 2] += wm * h
            v, w = v1, w1
        noise = rng.normal(0.0, 1.0, (len(P), 3)) * [sigma[0], sigma[0], sigma[1]]
        yield u, _image_pose(H, P) + noise, P.copy()


def _start(H):
    c = np.linalg.solve(H, [320.0, 240.0, 1.0])
    c = c[:2] / c[2]
    return np.column_stack([c[0] + np.array([-0.15, 0.0, 0.15]), c[1] + np.array([0.0, 0.1, -0.1]),
                            np.array([0.3, 2.0, -1.2])])


def _run(H, P0, voltages, seconds, prior_error=(1.3, 0.7), settings=JacobianSettings()):
    pf = PoseFilter(3, DT, *HEADING_AWARE_GAINS)
    jv0, jphi0 = homography_jacobians(H, P0[:, :2], P0[:, 2])
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, jv0 * prior_error[0], jphi0 * prior_error[1],
                            settings, match_gains=pf.speed_turn_gains())
    pf.update(_image_pose(H, P0), np.ones(3, bool))
    rows = []
    for k, (u, z, P) in enumerate(_simulate(H, P0, voltages, int(seconds * FPS))):
        f = pf.update(z, np.ones(3, bool))
        jv, jphi = est.update(u, *image_rates(f.pose, f.rates), valid=~f.coasting)
        rows.append((k * DT, jv, jphi, *_truth(H, P)))
    t = np.array([r[0] for r in rows])
    return t, *(np.array([r[i] for r in rows]) for i in range(1, 5))


def test_homography_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(0.0, 0.6, 20), rng.uniform(-1.1, -0.5, 20), rng.uniform(-np.pi, np.pi, 20)])
    jv, jphi = homography_jacobians(H_TILTED, P[:, :2], P[:, 2])
    tv, tphi = _truth(H_TILTED, P)
    assert jv == pytest.approx(tv, rel=1e-6)
    assert jphi == pytest.approx(tphi, rel=1e-4)
    # Top-down, no yaw: u = f x / h, v = -f y / h: J_v = f / h = 400 px/m, J_phi = -1.
    jv, jphi = homography_jacobians(CameraSpec().homography(), P[:, :2], P[:, 2])
    assert jv == pytest.approx(np.full(20, 400.0)) and jphi == pytest.approx(np.full(20, -1.0))


def test_zoh_step_is_the_exact_first_order_response():
    # From rest under a constant u: rate(t) = K u (1 - exp(-t/T)), integral K u (t - T (1 - exp(-t/T))).
    rate, moved = np.zeros(3), np.zeros(3)
    for _ in range(15):
        rate, d = zoh_step(rate, KV, TV, np.full(3, 10.0), DT)
        moved += d
    t = 15 * DT
    assert rate == pytest.approx(KV * 10 * (1 - np.exp(-t / TV)), rel=1e-12)
    assert moved == pytest.approx(KV * 10 * (t - TV * (1 - np.exp(-t / TV))), rel=1e-12)


def _straight(t):
    """Back and forth along the heading (u- = 0): speed through zero, heading fixed,
    about +-3 cm of travel."""
    up = 7.0 * np.sin(2.5 * t + np.array([0.0, 1.0, 2.0]))
    return np.column_stack([up / 2, up / 2])


def _turning(t):
    """Turning to and fro on the spot (u+ = 0): heading swings about +-0.08 rad."""
    um = 3.5 * np.sin(2 * np.pi * t / 1.5 + np.array([0.0, 1.0, 2.0]))
    return np.column_stack([um / 2, -um / 2])


def test_jv_converges_to_the_tilted_homography_scale():
    # Truth: image distance per metre along each robot's heading, by finite differences of
    # the homography of a camera tilted 30 deg (far from a similarity). Prior 30 % high.
    t, jv, _, tv, _ = _run(H_TILTED, _start(H_TILTED), _straight, 20.0)
    late = t > 8.0
    err = np.abs(jv[late] / tv[late] - 1)
    assert err.max() < 0.05, err.max()
    assert np.median(err) < 0.02


def test_jphi_converges_to_the_tilted_homography_value_and_its_sign():
    # Truth: d(image heading)/d(heading) at each robot, by finite differences; negative (v down).
    # Prior 30 % low in magnitude.
    t, _, jphi, _, tphi = _run(H_TILTED, _start(H_TILTED), _turning, 20.0)
    late = t > 8.0
    assert np.all(tphi < 0)
    err = np.abs(jphi[late] / tphi[late] - 1)
    assert err.max() < 0.05, err.max()
    assert np.median(err) < 0.025


def test_jphi_sign_is_learned_from_a_wrong_prior():
    P0 = _start(H_TILTED)
    t, _, jphi, _, tphi = _run(H_TILTED, P0, _turning, 12.0, prior_error=(1.0, -1.0))
    assert np.all(jphi[t > 8.0] < 0)
    assert np.abs(jphi[-1] / tphi[-1] - 1).max() < 0.05


def test_small_speeds_and_invalid_steps_leave_the_prior():
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [300.0] * 3, [-1.0] * 3)
    for _ in range(100):   # voltages too small: |v_model| < v_min, |omega_model| < omega_min
        jv, jphi = est.update(np.full((3, 2), 0.2), np.full(3, 50.0), np.full(3, 5.0))
    assert jv.tolist() == [300.0] * 3 and jphi.tolist() == [-1.0] * 3
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [300.0] * 3, [-1.0] * 3)
    for _ in range(100):   # large voltages but the robot is coasting (not measured)
        jv, jphi = est.update(np.array([[8.0, 2.0]] * 3), np.full(3, 50.0), np.full(3, 5.0),
                              valid=np.zeros(3, bool))
    assert jv.tolist() == [300.0] * 3 and jphi.tolist() == [-1.0] * 3


def test_estimate_is_bounded():
    # Image rates 100x the prior's prediction, the outlier gate off: J is clipped at
    # bound_ratio times the prior.
    s = JacobianSettings(bound_ratio=2.0, gate=1e9)
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [300.0] * 3, [-1.0] * 3, s)
    for _ in range(200):
        v_model, w_model = est.model_rates[:, 0], est.model_rates[:, 1]
        jv, jphi = est.update(np.array([[8.0, 2.0]] * 3), 100 * 300.0 * v_model, -100 * w_model)
    assert jv == pytest.approx([600.0] * 3) and jphi == pytest.approx([-2.0] * 3)


@pytest.mark.parametrize("method", ["rls", "alphabeta"])
def test_noise_free_untilted_camera_is_exact(method):
    # Top-down camera: J_v = 400 px/m and J_phi = -1 everywhere; with noise-free images and
    # lag matching, both sides of the ratio carry the same filter lag, so the estimate is exact
    # up to the curved path's second-order terms (the speed is filtered as a 2-D velocity and
    # projected on the filtered heading): 0.3 %.
    H = CameraSpec().homography()
    P0 = np.array([[0.0, 0.0, 0.3], [0.2, 0.1, 2.0], [-0.2, -0.1, -1.2]])
    both = lambda t: _straight(t) + _turning(t)  # noqa: E731
    pf = PoseFilter(3, DT, *gains_critically_damped(0.7))
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [500.0] * 3, [-0.8] * 3,
                            JacobianSettings(method=method), match_gains=pf.speed_turn_gains())
    pf.update(_image_pose(H, P0), np.ones(3, bool))
    for u, z, _ in _simulate(H, P0, both, 300, sigma=(0.0, 0.0)):
        f = pf.update(z, np.ones(3, bool))
        jv, jphi = est.update(u, *image_rates(f.pose, f.rates))
    assert jv == pytest.approx([400.0] * 3, rel=3e-3)
    assert jphi == pytest.approx([-1.0] * 3, rel=3e-3)


def test_least_squares_beats_smoothing_the_ratio_under_noise():
    # The module's argument for RLS: the ratio y/x has noise ~ 1/|x|; weighting by x^2 is the
    # inverse-variance weighting. Same seeded sequence, same memory scale: RLS has lower error.
    P0 = _start(H_TILTED)
    errs = {}
    for method in ("rls", "alphabeta"):
        t, _, jphi, _, tphi = _run(H_TILTED, P0, _turning, 14.0, settings=JacobianSettings(method=method))
        errs[method] = np.median(np.abs(jphi[t > 8.0] / tphi[t > 8.0] - 1))
    assert errs["rls"] < 0.8 * errs["alphabeta"], errs


def _stream(est, ratio, steps, u=(8.0, 2.0), noise=0.0, rng=None):
    """Feed `steps` samples whose image rates are `ratio` (n, 2) times the truth
    J = (400, -1) applied to the model's rates; returns the estimates (steps, n, 2)."""
    out = []
    uc = np.array([[u[0] + u[1], u[0] - u[1]]] * 3)
    for _ in range(steps):
        x = zoh_step(est.rate, est.K, est.T, uc, DT)[0]       # the model's rates after this step
        y = np.array(ratio) * np.array([400.0, -1.0]) * x
        if noise:
            y = y + noise * rng.normal(size=y.shape) * np.abs(y)
        jv, jphi = est.update(np.array([u] * 3), y[:, 0], y[:, 1])
        out.append(np.column_stack([jv, jphi]))
    return np.array(out)


def test_without_outliers_the_gated_rls_is_the_plain_rls():
    # Noisy samples (2 %) all inside the gate: bit-identical to the same RLS with the
    # gate off (what the pinned reference logs of paper-experiment rely on).
    rng = np.random.default_rng(7)
    gated = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [360.0] * 3, [-1.0] * 3)
    plain = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [360.0] * 3, [-1.0] * 3, JacobianSettings(gate=1e9))
    for k in range(300):
        u = np.array([[8.0 + np.sin(k / 9), 2.0 + 3 * np.cos(k / 7)]] * 3)
        zoh = zoh_step(gated.rate, gated.K, gated.T,
                       np.column_stack([u[:, 0] + u[:, 1], u[:, 0] - u[:, 1]]), DT)[0]
        y = zoh * [400.0, -1.0] * (1 + 0.02 * rng.normal(size=(3, 2)))
        a, b = gated.update(u, y[:, 0], y[:, 1]), plain.update(u, y[:, 0], y[:, 1])
        assert np.array_equal(a, b)
    assert gated.rejected == 0
    assert np.allclose(a[0], 400.0, rtol=0.01) and np.allclose(a[1], -1.0, rtol=0.02)


def test_a_push_or_stall_teaches_j_nothing_and_a_real_change_rearms():
    est = JacobianEstimator(KV, TV, KPHI, TPHI, DT, [400.0] * 3, [-1.0] * 3)
    _stream(est, [[1, 1]] * 3, 60)
    assert est.rejected == 0
    # a push: the robot moves 4x faster than its voltages say, for 0.3 s
    J = _stream(est, [[4, 4]] * 3, 9)
    assert np.allclose(J[-1], [400.0, -1.0], rtol=1e-6)
    # a stall against another robot for 7 s: nothing moves (never re-arms to ~0)
    J = _stream(est, [[0.01, -0.02]] * 3, 210)
    assert np.allclose(J, [400.0, -1.0], rtol=1e-6) and est.rearmed == 0
    # back to normal: learning resumes after hold_s without an outlier
    _stream(est, [[1, 1]] * 3, 60)
    # a real change (the camera moved: 2.5x the scale, the mirror image): after
    # rearm_s of consistent outliers the estimate is the new one
    J = _stream(est, [[2.5, -1]] * 3, int(3.5 * FPS))
    assert est.rearmed == 6
    np.testing.assert_allclose(J[-1], np.tile([1000.0, 1.0], (3, 1)), rtol=0.01)
