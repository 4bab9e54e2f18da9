"""Formation error model, seed eqs. (1)-(2): y(xi), J, and the O(n) J^-1."""

import numpy as np
import pytest

from visform.formation.error_model import (
    apply_jacobian,
    formation_error,
    jacobian,
    output,
    solve_jacobian,
)


def test_output_hand_example():
    # Seed eq. (2) by hand for xi = (1, 2), (4, 6), (0, -1):
    # [x2-x1, y2-y1, x3-x2, y3-y2, mean x, mean y] = [3, 4, -4, -7, 5/3, 7/3]; exact up to rounding.
    y = output([[1.0, 2.0], [4.0, 6.0], [0.0, -1.0]])
    np.testing.assert_allclose(y, [3, 4, -4, -7, 5 / 3, 7 / 3], rtol=0, atol=1e-15)


def test_jacobian_n3_is_the_printed_matrix():
    # The matrix printed under seed eq. (2), written out for n = 3 (columns x1 y1 x2 y2 x3 y3).
    t = 1 / 3
    expected = np.array([
        [-1, 0, 1, 0, 0, 0],
        [0, -1, 0, 1, 0, 0],
        [0, 0, -1, 0, 1, 0],
        [0, 0, 0, -1, 0, 1],
        [t, 0, t, 0, t, 0],
        [0, t, 0, t, 0, t],
    ])
    np.testing.assert_array_equal(jacobian(3), expected)


@pytest.mark.parametrize("n", [2, 3, 7, 50])
def test_jacobian_is_dy_dxi_and_apply_matches_dense(n):
    # y is linear, so J xi = y(xi) (eq. 1); and apply_jacobian must equal the dense product.
    rng = np.random.default_rng(n)
    xi = rng.normal(size=(n, 2))
    J = jacobian(n)
    np.testing.assert_allclose(J @ xi.ravel(), output(xi), rtol=0, atol=1e-12)
    np.testing.assert_allclose(apply_jacobian(xi), J @ xi.ravel(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", range(2, 51))
def test_solve_jacobian_inverts_J(n):
    # J (J^-1 x) = x, 1e-10 (brief); and J^-1 x equals a dense LU solve (1e-10 relative
    # to |x|: the dense solve's own rounding is ~1e-16 cond(J), and cond(J) = 32 at n = 50).
    rng = np.random.default_rng(100 + n)
    x = rng.normal(size=2 * n) * rng.uniform(0.1, 10.0)
    J = jacobian(n)
    sol = solve_jacobian(x)
    assert sol.shape == (n, 2)
    np.testing.assert_allclose(J @ sol.ravel(), x, rtol=0, atol=1e-10 * max(1.0, np.abs(x).max()))
    np.testing.assert_allclose(sol.ravel(), np.linalg.solve(J, x), rtol=0,
                               atol=1e-10 * max(1.0, np.abs(x).max()))
    # and the other way round: J^-1 (J xi) = xi
    xi = rng.normal(size=(n, 2))
    np.testing.assert_allclose(solve_jacobian(apply_jacobian(xi)), xi, rtol=0, atol=1e-10)


def test_formation_error_is_yd_minus_y():
    # Section II: e = y(xi_d) - y(xi), each side computed from eq. (2) directly.
    rng = np.random.default_rng(7)
    xi, xi_d = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    d = np.concatenate([(xi_d[1:] - xi_d[:-1]).ravel(), xi_d.mean(axis=0)])
    y = np.concatenate([(xi[1:] - xi[:-1]).ravel(), xi.mean(axis=0)])
    np.testing.assert_allclose(formation_error(xi, xi_d), d - y, rtol=0, atol=1e-14)


def test_seed_sim1_initial_error():
    # Seed section IV: xi(0) = (-0.4,-0.2), (-0.3,-0.3), (0,0); desired triangle
    # (-0.2,0), (0.2,0), (0,0.3). By hand: y(xi) = [0.1,-0.1, 0.3,0.3, -0.7/3,-0.5/3],
    # y(xi_d) = [0.4,0, -0.2,0.3, 0,0.1]; e = [0.3,0.1, -0.5,0, 0.7/3, 0.8/3].
    e = formation_error([[-0.4, -0.2], [-0.3, -0.3], [0.0, 0.0]],
                        [[-0.2, 0.0], [0.2, 0.0], [0.0, 0.3]])
    np.testing.assert_allclose(e, [0.3, 0.1, -0.5, 0.0, 0.7 / 3, 0.8 / 3], rtol=0, atol=1e-15)


@pytest.mark.parametrize("bad", [np.zeros((1, 2)), np.zeros((3, 3)), np.zeros(6)])
def test_output_rejects_bad_shapes(bad):
    with pytest.raises(ValueError):
        output(bad)


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros(2), np.zeros((3, 2))])
def test_solve_rejects_bad_shapes(bad):
    with pytest.raises(ValueError):
        solve_jacobian(bad)
