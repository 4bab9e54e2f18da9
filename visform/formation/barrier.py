"""Control-barrier-function safety filter on the reference velocities xi_r'.

The filter changes the formation law's xi_r' (n, 2) as little as possible,

    min_u  sum_i |u_i - xi_ri'|^2
    s.t.   n_ij . (u_i - u_j) >= -gamma (|p_i - p_j| - D)         every near pair i < j
           n_io . u_i         >= -gamma (dist(p_i, O) - D / 2)     every near obstacle O
           u_x in [-gamma (x - x_min - D/2), gamma (x_max - D/2 - x)]   walls (same for y)
           |u_i| <= v_max,i  (an inscribed octagon)                 the speed the motors allow

with n_ij = (p_i - p_j) / |p_i - p_j| and n_io the outward normal of the
obstacle's nearest point. Each row is a linear barrier h = distance - D (or D/2
to a wall or obstacle, the robot's half of the safety distance) with
h' >= -gamma h, so a single integrator p' = u starting safe stays safe.
The unknowns are u / v_max (dimensionless), so OSQP's tolerances are relative.

Only rows that can bind are built: with |u| <= v_max the pair row holds for
any u once |p_i - p_j| >= D + 2 v_max / gamma (the obstacle row once
dist >= D/2 + v_max / gamma), so near pairs come from a KD-tree query of that
radius: O(n) rows, not O(n^2). When the reference already satisfies every row
it is the optimum and no QP is solved.

Speed first: the reference is limited to the speed bound along its own
direction (the disc inscribed in the octagon) before the QP, so the QP runs
only when a barrier row binds, and a fast robot is slowed rather than turned.

Deadlock breaker: a symmetric head-on approach has a QP optimum with no
sideways part (the robots stop face to face). Before the QP, a robot closing
on a neighbour or an obstacle within ``D + band`` gets a sidestep to its right,
proportional to the closing speed (``sidestep`` times it, fading to zero at
the band's edge): two robots meeting head-on pass each other on the left, as
in traffic; a group meeting in the middle circles counter-clockwise.

``BarrierFilter`` holds one OSQP problem and warm-starts it from the last
solution; rows come and go as robots approach, so a change of the rows'
pattern re-runs OSQP's setup (with the last solution as its warm start) and an
unchanged pattern only updates the numbers. A primal-infeasible QP (e.g. a
robot already inside the safety distance of several others) stops the robots
in the rows of OSQP's infeasibility certificate and re-solves for the others
(the stopped robots pinned at 0, the rows among them only dropped, so the
others still keep clear of them); if that fails too, every robot stops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from visform.common.types import Positions

Rows = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]
# (row index, column index, value, lower bound) of sparse rows  a . w >= lower

OCTAGON = np.cos(np.pi / 8)   # inradius of the regular octagon inscribed in the unit disc


@dataclass(frozen=True)
class Obstacles:
    """Static obstacles in control-plane units: circles (k, 2) centres and (k,)
    radii; rectangles (m, 2) centres, (m, 2) half sizes, (m,) angles (rad)."""

    circles: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    radii: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    rects: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    half_sizes: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    angles: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    @property
    def count(self) -> int:
        return len(self.radii) + len(self.angles)


def obstacle_distances(p: Positions, obstacles: Obstacles) -> tuple[NDArray, NDArray]:
    """Signed distances (n, k) from points p (n, 2) to every obstacle (negative
    inside) and the outward unit normals (n, k, 2) at the nearest boundary point;
    circles first, then rectangles."""
    p = np.asarray(p, dtype=float)
    d_c = p[:, None, :] - obstacles.circles[None]
    r_c = np.linalg.norm(d_c, axis=2)
    n_c = d_c / np.where(r_c > 0, r_c, 1.0)[..., None]
    n_c[r_c == 0] = [1.0, 0.0]
    dist_c = r_c - obstacles.radii[None]

    c, s = np.cos(obstacles.angles), np.sin(obstacles.angles)
    rel = p[:, None, :] - obstacles.rects[None]
    q = np.stack([rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c], -1)
    half = obstacles.half_sizes[None]
    outside = q - np.clip(q, -half, half)
    r_out = np.linalg.norm(outside, axis=2)
    inner = half - np.abs(q)                         # depth to each face when inside
    axis = np.argmin(inner, axis=2)
    depth = np.take_along_axis(inner, axis[..., None], 2)[..., 0]
    inside_n = np.where(axis[..., None] == np.arange(2), np.sign(q) + (q == 0), 0.0)
    n_local = np.where((r_out > 0)[..., None], outside / np.where(r_out > 0, r_out, 1.0)[..., None], inside_n)
    dist_r = np.where(r_out > 0, r_out, -depth)
    n_r = np.stack([n_local[..., 0] * c - n_local[..., 1] * s, n_local[..., 0] * s + n_local[..., 1] * c], -1)
    return np.concatenate([dist_c, dist_r], axis=1), np.concatenate([n_c, n_r], axis=1)


def near_pairs(p: Positions, radius: float) -> NDArray[np.int64]:
    """Pairs (m, 2), i < j, of points closer than radius (KD-tree)."""
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]   # a stable order: same pairs, same rows


def pair_rows(p: Positions, pairs: NDArray[np.int64], distance: float, gamma: float,
              v_scale: NDArray[np.float64], first_row: int) -> Rows:
    """Rows n_ij . (u_i - u_j) >= -gamma (d_ij - D) in the scaled unknowns w = u / v_max."""
    i, j = pairs[:, 0], pairs[:, 1]
    diff = p[i] - p[j]
    d = np.linalg.norm(diff, axis=1)
    nrm = diff / np.maximum(d, 1e-12)[:, None]
    m = len(pairs)
    rows = np.repeat(first_row + np.arange(m), 4)
    cols = np.stack([2 * i, 2 * i + 1, 2 * j, 2 * j + 1], 1).ravel()
    vals = np.stack([nrm[:, 0] * v_scale[i], nrm[:, 1] * v_scale[i],
                     -nrm[:, 0] * v_scale[j], -nrm[:, 1] * v_scale[j]], 1).ravel()
    return rows, cols, vals, -gamma * (d - distance)


def obstacle_rows_for(p: Positions, obstacles: Obstacles, obs_pairs: NDArray[np.int64], clearance: float,
                      gamma: float, v_scale: NDArray[np.float64], first_row: int) -> Rows:
    """Rows n_io . u_i >= -gamma (dist_io - clearance) for the [robot, obstacle]
    pairs (m, 2), in the scaled unknowns."""
    robot, obs = obs_pairs[:, 0], obs_pairs[:, 1]
    if len(robot) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0), np.zeros(0)
    dist, normal = obstacle_distances(p[robot], obstacles)
    k = np.arange(len(robot))
    nrm = normal[k, obs]
    rows = np.repeat(first_row + k, 2)
    cols = np.stack([2 * robot, 2 * robot + 1], 1).ravel()
    vals = (nrm * v_scale[robot, None]).ravel()
    return rows, cols, vals, -gamma * (dist[k, obs] - clearance)


def _satisfies(w: NDArray, lo: NDArray, hi: NDArray, pairs: NDArray, prow: Rows,
               obs_pairs: NDArray, orow: Rows) -> bool:
    """Whether w (n, 2) meets every row (then it is the QP's optimum)."""
    if np.any(w < lo) or np.any(w > hi):
        return False
    r2 = np.sqrt(0.5)
    if np.any(np.abs(w[:, 0] + w[:, 1]) * r2 > OCTAGON) or np.any(np.abs(w[:, 0] - w[:, 1]) * r2 > OCTAGON):
        return False
    if len(pairs):
        a = prow[2].reshape(-1, 4)
        i, j = pairs[:, 0], pairs[:, 1]
        lhs = a[:, 0] * w[i, 0] + a[:, 1] * w[i, 1] + a[:, 2] * w[j, 0] + a[:, 3] * w[j, 1]
        if np.any(lhs < prow[3]):
            return False
    if len(obs_pairs):
        a = orow[2].reshape(-1, 2)
        r = obs_pairs[:, 0]
        if np.any(a[:, 0] * w[r, 0] + a[:, 1] * w[r, 1] < orow[3]):
            return False
    return True


def wall_bounds(p: Positions, arena: ArrayLike | None, clearance: float, gamma: float,
                v_scale: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Lower and upper bounds (n, 2) of w = u / v_max from the walls and the speed
    octagon. Where a wall's bound crosses the speed bound (a robot past the wall's
    clearance, moving back slower than gamma h asks) the wall's side wins."""
    lo = np.full(p.shape, -OCTAGON)
    hi = np.full(p.shape, OCTAGON)
    if arena is not None:
        a = np.asarray(arena, dtype=float)
        wall_lo = -gamma * (p - a[[0, 2]] - clearance) / v_scale[:, None]
        wall_hi = gamma * (a[[1, 3]] - clearance - p) / v_scale[:, None]
        lo = np.maximum(lo, np.minimum(wall_lo, OCTAGON))
        hi = np.minimum(hi, np.maximum(wall_hi, -OCTAGON))
        hi = np.maximum(hi, lo)
    return lo, hi


def sidestep(p: Positions, w: NDArray, pairs: NDArray[np.int64], obs_pairs: NDArray[np.int64],
             obstacles: Obstacles, distance: float, band: float, gain: float) -> NDArray:
    """The deadlock breaker: w (n, 2) plus a sidestep to each robot's right
    while it closes on a neighbour or obstacle within distance + band."""
    out = w.copy()
    if len(pairs) and gain > 0:
        i, j = pairs[:, 0], pairs[:, 1]
        diff = p[i] - p[j]
        d = np.linalg.norm(diff, axis=1)
        nrm = diff / np.maximum(d, 1e-12)[:, None]
        closing = np.maximum(-np.sum(nrm * (w[i] - w[j]), axis=1), 0.0)
        fade = np.clip(1.0 - (d - distance) / band, 0.0, 1.0)
        side = (0.5 * gain * closing * fade)[:, None] * np.column_stack([-nrm[:, 1], nrm[:, 0]])
        np.add.at(out, i, side)        # right of the direction to j is (-n_y, n_x) for n from j to i
        np.add.at(out, j, -side)
    if len(obs_pairs) and gain > 0:
        robot, obs = obs_pairs[:, 0], obs_pairs[:, 1]
        dist, normal = obstacle_distances(p[robot], obstacles)
        k = np.arange(len(robot))
        dist, nrm = dist[k, obs], normal[k, obs]
        closing = np.maximum(-np.sum(nrm * w[robot], axis=1), 0.0)
        fade = np.clip(1.0 - (dist - distance / 2) / band, 0.0, 1.0)
        np.add.at(out, robot, (gain * closing * fade)[:, None] * np.column_stack([-nrm[:, 1], nrm[:, 0]]))
    return out


@dataclass
class BarrierStats:
    """Counts over a run, for summary.json."""

    steps: int = 0
    active_steps: int = 0        # a QP was needed (the reference broke a row)
    solves: int = 0
    setups: int = 0              # OSQP set-ups (the rows' pattern changed)
    infeasible_steps: int = 0
    stopped_robot_steps: int = 0  # robots stopped by an infeasible QP, summed over steps
    solve_ms: list | None = None

    def report(self) -> dict:
        ms = np.array(self.solve_ms or [0.0])
        return {"steps": self.steps, "active_steps": self.active_steps, "qp_solves": self.solves,
                "qp_setups": self.setups, "infeasible_steps": self.infeasible_steps,
                "stopped_robot_steps": self.stopped_robot_steps,
                "qp_ms_median": round(float(np.median(ms)), 4), "qp_ms_max": round(float(ms.max()), 4)}


class BarrierFilter:
    """The safety QP of the module docstring for n robots, warm-started.

    distance: D (control-plane units), the centre-to-centre distance the filter
    keeps (the caller adds any margin); gamma (1/s); arena: [xmin, xmax, ymin,
    ymax] or None; sidestep: the deadlock breaker's gain (0: off) and band
    (default D)."""

    def __init__(self, n: int, distance: float, gamma: float, arena: ArrayLike | None = None,
                 obstacles: Obstacles | None = None, sidestep_gain: float = 0.5,
                 band: float | None = None, eps: float = 1e-5):
        try:
            import osqp
        except ImportError:
            raise ImportError("the safety filter needs OSQP: pip install 'visform[safety]'") from None
        if not (distance > 0 and gamma > 0):
            raise ValueError(f"need distance > 0 and gamma > 0, got {distance}, {gamma}")
        self._osqp = osqp
        self.n, self.distance, self.gamma = n, float(distance), float(gamma)
        self.arena = None if arena is None else np.asarray(arena, dtype=float)
        self.obstacles = Obstacles() if obstacles is None else obstacles
        self.sidestep_gain = sidestep_gain
        self.band = self.distance if band is None else band
        self.eps = eps
        self.stats = BarrierStats(solve_ms=[])
        self.hysteresis = 0.5 * self.distance
        self._prob = None
        self._csc = None
        self._pairs = None
        self._p_pattern, self._reach = None, 0.0
        self._x = None
        self._P = sp.identity(2 * n, format="csc")
        d = np.arange(n)
        # fixed rows: 2n identity (bounds on w), then n (w_x + w_y)/sqrt2, n (w_x - w_y)/sqrt2
        r2 = np.sqrt(0.5)
        self._fixed = (np.concatenate([np.arange(2 * n), np.repeat(2 * n + d, 2), np.repeat(3 * n + d, 2)]),
                       np.concatenate([np.arange(2 * n), np.stack([2 * d, 2 * d + 1], 1).ravel(),
                                       np.stack([2 * d, 2 * d + 1], 1).ravel()]),
                       np.concatenate([np.ones(2 * n), np.full(2 * n, r2),
                                       np.tile([r2, -r2], n)]))

    def filter(self, p: ArrayLike, xi_r_dot: ArrayLike, v_max: ArrayLike) -> tuple[Positions, NDArray[np.bool_]]:
        """Safe velocities (n, 2) for robots at p (n, 2) with reference velocities
        xi_r_dot (n, 2) and speed limits v_max (n,) or scalar (control-plane
        units/s), and the mask of robots stopped by an infeasible QP."""
        p = np.asarray(p, dtype=float)
        vs = np.broadcast_to(np.asarray(v_max, dtype=float), (self.n,)).copy()
        w_ref = np.asarray(xi_r_dot, dtype=float) / vs[:, None]
        speed = np.sqrt(w_ref[:, 0] ** 2 + w_ref[:, 1] ** 2)
        w_ref = w_ref * np.minimum(1.0, OCTAGON / np.maximum(speed, 1e-300))[:, None]
        n, D, g = self.n, self.distance, self.gamma
        self.stats.steps += 1
        reach = 2.0 * vs.max() / g
        pairs, obs_pairs = self._rows_pattern(p, reach)
        prow = pair_rows(p, pairs, D, g, vs, 4 * n)
        orow = obstacle_rows_for(p, self.obstacles, obs_pairs, D / 2, g, vs, 4 * n + len(pairs))
        w_ref = sidestep(p, w_ref, pairs, obs_pairs, self.obstacles, D, self.band, self.sidestep_gain)
        lo, hi = wall_bounds(p, self.arena, D / 2, g, vs)
        stopped = np.zeros(n, dtype=bool)
        if _satisfies(w_ref, lo, hi, pairs, prow, obs_pairs, orow):
            return w_ref * vs[:, None], stopped       # the reference is the optimum
        self.stats.active_steps += 1
        vals = np.concatenate([self._fixed[2], prow[2], orow[2]])
        m = 4 * n + len(pairs) + len(orow[3])
        l = np.concatenate([lo.ravel(), np.full(2 * n, -OCTAGON), prow[3], orow[3]])
        u = np.concatenate([hi.ravel(), np.full(2 * n, OCTAGON), np.full(m - 4 * n, np.inf)])
        if self._csc is None:
            rows = np.concatenate([self._fixed[0], prow[0], orow[0]])
            cols = np.concatenate([self._fixed[1], prow[1], orow[1]])
            order = np.lexsort((rows, cols))
            indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=2 * n))])
            self._csc = (order, rows[order], indptr, m)
        order, indices, indptr, _ = self._csc
        data = vals[order]
        w0 = w_ref.ravel()
        w, bad_rows = self._solve(data, -w0, l, u)
        if bad_rows is not None:
            A = self._matrix(data)
            stopped = self._robots_in(A, bad_rows)
            lo2, hi2 = l.copy(), u.copy()
            csr = A.tocsr()
            free = np.add.reduceat((~stopped[csr.indices // 2]).astype(int), csr.indptr[:-1])
            lo2[free == 0], hi2[free == 0] = -np.inf, np.inf      # rows among stopped robots only
            pin = np.repeat(stopped, 2)
            lo2[:2 * n][pin], hi2[:2 * n][pin] = 0.0, 0.0
            w, bad_rows = self._solve(data, -w0, lo2, hi2)
            if bad_rows is not None:
                stopped[:] = True
                w = np.zeros(2 * n)
            self.stats.infeasible_steps += 1
            self.stats.stopped_robot_steps += int(stopped.sum())
            w = w.reshape(n, 2)
            w[stopped] = 0.0
            return w * vs[:, None], stopped
        return w.reshape(n, 2) * vs[:, None], stopped

    @property
    def last_pairs(self) -> NDArray[np.int64]:
        """The robot pairs (m, 2) that had rows in the last step."""
        return np.zeros((0, 2), dtype=np.int64) if self._pairs is None else self._pairs

    def _rows_pattern(self, p: Positions, reach: float) -> tuple[NDArray, NDArray]:
        """The pairs and robot-obstacle pairs that get rows: all that can bind
        (closer than D + reach, resp. D/2 + reach/2), from a superset found with
        ``hysteresis`` more, kept while no robot has moved more than half the
        hysteresis since (then it still covers them: fewer KD-tree queries and
        OSQP set-ups)."""
        D, n = self.distance, self.n
        if self._pairs is not None and reach <= self._reach:
            moved = p - self._p_pattern          # a pair's distance changes by at most both moves
            if float(np.max(moved[:, 0] ** 2 + moved[:, 1] ** 2)) <= (self.hysteresis / 2) ** 2:
                return self._pairs, self._obs_pairs
        self._p_pattern, self._reach = p.copy(), reach
        self._pairs = near_pairs(p, D + reach + self.hysteresis)
        dist = obstacle_distances(p, self.obstacles)[0] if self.obstacles.count else np.zeros((n, 0))
        self._obs_pairs = np.argwhere(dist < D / 2 + reach / 2 + self.hysteresis).astype(np.int64).reshape(-1, 2)
        self._csc = None
        self._prob = None
        return self._pairs, self._obs_pairs

    def _matrix(self, data) -> sp.csc_matrix:
        order, indices, indptr, m = self._csc
        return sp.csc_matrix((data, indices, indptr), shape=(m, 2 * self.n))

    def _solve(self, data, q, l, u):
        """OSQP on (A, q, l, u), A's values `data` in CSC order; (w, None) or
        (None, rows of the infeasibility certificate)."""
        t0 = time.perf_counter()
        if self._prob is None:
            self._prob = self._osqp.OSQP(algebra="builtin")
            self._prob.setup(self._P, q, self._matrix(data), l, u, verbose=False, warm_starting=True,
                             polishing=False,
                             eps_abs=self.eps, eps_rel=self.eps, max_iter=20000)
            if self._x is not None:
                self._prob.warm_start(x=self._x)
            self.stats.setups += 1
        else:
            self._prob.update(q=q, l=l, u=u, Ax=data)
        res = self._prob.solve(raise_error=False)
        self.stats.solves += 1
        self.stats.solve_ms.append(1e3 * (time.perf_counter() - t0))
        status = res.info.status_val
        S = self._osqp.SolverStatus
        if status in (S.OSQP_SOLVED, S.OSQP_SOLVED_INACCURATE) and np.all(np.isfinite(res.x)):
            self._x = res.x.copy()
            return res.x, None
        self._prob = None        # a failed solve leaves no warm start worth keeping
        self._x = None
        if status == S.OSQP_PRIMAL_INFEASIBLE and res.prim_inf_cert is not None:
            cert = np.abs(res.prim_inf_cert)
            return None, np.nonzero(cert > 1e-3 * max(cert.max(), 1e-300))[0]
        return None, np.arange(len(l))

    def _robots_in(self, A, bad_rows) -> NDArray[np.bool_]:
        """Robots (n,) with a coefficient in the given rows."""
        sub = A.tocsr()[bad_rows]
        robots = np.zeros(self.n, dtype=bool)
        robots[np.unique(sub.indices // 2)] = True
        return robots
