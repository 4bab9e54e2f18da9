"""The barrier QP (visform.formation.barrier) on arrays: optimality against an
independent solver (scipy's SLSQP, to 1e-4 of the speed bound), the exact
fast path, safety of single integrators driven through it, the obstacle
geometry's closed forms, the deadlock breaker's direction and infeasible
problems stopping the robots involved."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from visform.formation.barrier import OCTAGON, BarrierFilter, Obstacles, obstacle_distances

D, GAMMA, V = 0.15, 2.0, 0.1


def _constraints(p, obstacles, arena):
    """The QP's rows as (a(w) >= 0) callables for SLSQP, in u (not scaled)."""
    n = len(p)
    cons = []
    for i in range(n):
        for j in range(i + 1, n):
            d = np.linalg.norm(p[i] - p[j])
            if d < D + 2 * V / GAMMA:
                nrm = (p[i] - p[j]) / d
                cons.append(lambda u, i=i, j=j, nrm=nrm, d=d:
                            nrm @ (u.reshape(n, 2)[i] - u.reshape(n, 2)[j]) + GAMMA * (d - D))
    dist, normal = obstacle_distances(p, obstacles)
    for i, k in zip(*np.nonzero(dist < D / 2 + V / GAMMA)):
        cons.append(lambda u, i=i, k=k: normal[i, k] @ u.reshape(n, 2)[i] + GAMMA * (dist[i, k] - D / 2))
    for i in range(n):
        for axis in range(2):
            lo = max(-OCTAGON * V, -GAMMA * (p[i, axis] - arena[2 * axis] - D / 2))
            hi = min(OCTAGON * V, GAMMA * (arena[2 * axis + 1] - D / 2 - p[i, axis]))
            cons.append(lambda u, i=i, a=axis, lo=lo: u[2 * i + a] - lo)
            cons.append(lambda u, i=i, a=axis, hi=hi: hi - u[2 * i + a])
        for sgn in (1.0, -1.0):
            cons.append(lambda u, i=i, s=sgn: OCTAGON * V - abs(u[2 * i] + s * u[2 * i + 1]) * np.sqrt(0.5))
    return [{"type": "ineq", "fun": c} for c in cons]


@pytest.mark.parametrize("exact_rounds", [4, 0])
def test_qp_matches_an_independent_solver(exact_rounds):
    """Both ways to the optimum: the active-set step (exact_rounds 4) and OSQP (0)."""
    rng = np.random.default_rng(3)
    arena = np.array([-0.6, 0.6, -0.6, 0.6])
    obstacles = Obstacles(circles=np.array([[0.3, 0.3]]), radii=np.array([0.05]),
                          rects=np.array([[-0.3, 0.25]]), half_sizes=np.array([[0.08, 0.04]]),
                          angles=np.array([0.4]))
    checked, solved_by = 0, {"exact": 0, "osqp": 0}
    for _ in range(2000):
        if checked == 6:
            break
        p = rng.uniform(-0.45, 0.45, size=(6, 2))
        if np.min(np.linalg.norm(p[:, None] - p[None], axis=2) + 9 * np.eye(6)) < D + 0.01:
            continue
        if np.min(obstacle_distances(p, obstacles)[0]) < D / 2 + 0.01:
            continue
        ref = rng.normal(scale=0.12, size=(6, 2))
        f = BarrierFilter(6, D, GAMMA, arena, obstacles, sidestep_gain=0.0, eps=1e-7,
                          exact_rounds=exact_rounds)
        got, stopped = f.filter(p, ref, V)
        if f.stats.active_steps == 0:
            continue                   # the reference met every row: not a test of the solution
        solved_by["exact" if f.stats.exact_solves else "osqp"] += 1
        clipped = ref * np.minimum(1, OCTAGON * V / np.linalg.norm(ref, axis=1))[:, None]
        best = minimize(lambda u: np.sum((u - clipped.ravel()) ** 2), clipped.ravel(),
                        constraints=_constraints(p, obstacles, arena), method="SLSQP",
                        options={"ftol": 1e-12, "maxiter": 500})
        assert best.success and not stopped.any()
        np.testing.assert_allclose(got.ravel(), best.x, atol=1e-4 * V)
        checked += 1
    assert checked == 6
    if exact_rounds:
        assert solved_by["exact"] >= 3          # most found by the active-set step, the rest by OSQP
    else:
        assert solved_by == {"exact": 0, "osqp": 6}


def test_far_apart_the_reference_passes_unchanged():
    f = BarrierFilter(3, D, GAMMA, [-5, 5, -5, 5])
    p = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.5]])
    ref = np.array([[0.05, 0.0], [0.0, 0.03], [-0.02, 0.01]])
    got, _ = f.filter(p, ref, V)
    assert np.array_equal(got, ref)
    assert f.stats.active_steps == 0 and f.stats.solves == 0
    fast = np.array([[0.5, 0.0], [0.0, 0.0], [0.0, 0.0]])        # faster than the bound: slowed, same direction
    got, _ = f.filter(p, fast, V)
    np.testing.assert_allclose(got[0], [OCTAGON * V, 0.0])


@pytest.mark.parametrize("n, seed, steps", [(8, 0, 1500), (30, 1, 2000)])
def test_single_integrators_through_the_filter_stay_apart_and_arrive(n, seed, steps):
    """Robots p' = u from random safe starts to a random permutation of the starts;
    the pair and obstacle distances never fall below D, D/2 (less OSQP's 1e-5 tolerance)."""
    rng = np.random.default_rng(seed)
    side = 0.25 * np.sqrt(n)
    pts = []
    while len(pts) < n:
        q = rng.uniform(-side, side, 2)
        if np.linalg.norm(q) > 0.2 and all(np.linalg.norm(q - r) > 1.5 * D for r in pts):
            pts.append(q)
    start = np.array(pts)
    goal = start[rng.permutation(n)]
    obstacles = Obstacles(circles=np.zeros((1, 2)), radii=np.array([0.05]))
    arena = [-side - 0.2, side + 0.2, -side - 0.2, side + 0.2]
    f = BarrierFilter(n, D, GAMMA, arena, obstacles)
    p, dt = start.copy(), 0.02
    dmin, omin = np.inf, np.inf
    for _ in range(steps):
        u, stopped = f.filter(p, 2.0 * (goal - p), V)
        assert not stopped.any()
        p = p + u * dt
        d = np.linalg.norm(p[:, None] - p[None], axis=2) + 9 * np.eye(n)
        dmin = min(dmin, d.min())
        omin = min(omin, obstacle_distances(p, obstacles)[0].min())
    assert dmin >= D - 1e-3 and omin >= D / 2 - 1e-3
    assert np.max(np.linalg.norm(p - goal, axis=1)) < 0.01      # no deadlock
    st = f.stats                        # the binding rows solved exactly, mostly; OSQP for the rest
    assert st.exact_solves + st.solves == st.active_steps and st.exact_solves > 0.9 * st.active_steps


def test_obstacle_distances_closed_forms():
    obs = Obstacles(circles=np.array([[1.0, 0.0]]), radii=np.array([0.5]),
                    rects=np.array([[0.0, 2.0]]), half_sizes=np.array([[1.0, 0.5]]),
                    angles=np.array([np.pi / 2]))   # turned: 1 m along y, 0.5 m along x
    p = np.array([[3.0, 0.0], [0.0, 0.0], [0.0, 2.2], [1.0, 4.0]])
    dist, nrm = obstacle_distances(p, obs)
    np.testing.assert_allclose(dist[:, 0], [1.5, 0.5, np.hypot(1, 2.2) - 0.5, 4 - 0.5])
    np.testing.assert_allclose(nrm[0, 0], [1, 0])
    np.testing.assert_allclose(dist[:, 1], [np.hypot(2.5, 1.0), 1.0, -0.5 + 0.0, np.hypot(0.5, 1.0)], atol=1e-12)
    np.testing.assert_allclose(nrm[1, 1], [0, -1], atol=1e-12)     # below the turned box
    assert abs(dist[2, 1] + 0.5) < 1e-12                           # inside: depth to the nearest face (x)


def test_head_on_pair_sidesteps_to_the_right_and_passes():
    f = BarrierFilter(2, D, GAMMA)
    p = np.array([[-0.1, 0.0], [0.1, 0.0]])                         # closer than D + band
    u, _ = f.filter(p, np.array([[V, 0.0], [-V, 0.0]]), V)
    assert u[0, 1] < 0 < u[1, 1]        # robot 1 (heading +x) steps to -y, robot 2 (heading -x) to +y


def test_a_wall_slows_a_robot_heading_into_it():
    """0.1 m from the wall, D/2 = 0.075 m: the wall's row allows gamma (0.1 - D/2)
    = 0.05 m/s towards it; far from every wall the reference passes (the wall
    rows are only filled in while a robot is near one)."""
    f = BarrierFilter(2, D, GAMMA, [-0.6, 0.6, -0.6, 0.6], sidestep_gain=0.0)
    far = np.array([[0.0, -0.3], [0.0, 0.3]])
    ref = np.array([[-0.08, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(f.filter(far, ref, V)[0], ref)
    near = np.array([[-0.5, -0.3], [0.0, 0.3]])
    u, _ = f.filter(near, ref, V)
    np.testing.assert_allclose(u, [[-GAMMA * (0.1 - D / 2), 0.0], [0.0, 0.0]], atol=1e-9)


def test_a_pair_measured_inside_the_distance_is_pushed_apart():
    """A live run's robots start where they are: 0.8 D apart and told to stay,
    the rows ask for gamma (D - d) of opening speed, shared between the two."""
    f = BarrierFilter(2, D, GAMMA, sidestep_gain=0.0)
    p = np.array([[0.0, 0.0], [0.8 * D, 0.0]])
    u, stopped = f.filter(p, np.zeros((2, 2)), V)
    assert not stopped.any()
    np.testing.assert_allclose(u, [[-0.1 * GAMMA * D, 0.0], [0.1 * GAMMA * D, 0.0]], atol=1e-9)


def test_infeasible_rows_stop_the_robots_involved():
    """A robot boxed in by four neighbours, all inside the distance: separating
    them needs 0.08 m/s per pair, beyond the speed bound (0.92 x 0.05); a fifth
    robot far away is not involved and keeps moving."""
    c = 0.11
    p = np.array([[0, 0], [c, 0], [-c, 0], [0, c], [0, -c], [2.0, 2.0]], dtype=float)
    f = BarrierFilter(6, D, GAMMA)
    ref = np.zeros((6, 2))
    ref[5] = [0.03, 0.0]
    u, stopped = f.filter(p, ref, 0.05)
    assert stopped[:5].all() and not stopped[5]
    np.testing.assert_allclose(u[:5], 0.0)
    np.testing.assert_allclose(u[5], [0.03, 0.0], atol=1e-4)
    assert f.stats.infeasible_steps == 1 and f.stats.stopped_robot_steps == 5


def test_missing_osqp_names_the_extra(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_osqp(name, *a, **k):
        if name == "osqp":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_osqp)
    with pytest.raises(ImportError, match=r"pip install 'visform\[safety\]'"):
        BarrierFilter(2, D, GAMMA)
