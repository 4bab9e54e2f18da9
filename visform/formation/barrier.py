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

Exact step before OSQP: the optimum of this projection is w = w0 + A_S^T lambda
for the rows S at a bound, with (A_S A_S^T) lambda = b_S - A_S w0. Starting
from the last step's S (rows bind for many steps in a row) plus the rows
broken, a few rounds of adding broken rows and dropping rows whose lambda has
the wrong sign usually find an S for which w meets every row and every lambda
has its bound's sign: the KKT conditions of the strictly convex QP, so w is its
optimum (to 1e-9, tighter than OSQP's tolerance). Only when no such S turns up
within the rounds (or S's rows are dependent) does OSQP solve the QP, and its
duals give the next step's S. A k x k solve for the few binding rows costs a
fraction of OSQP's refactorisation and iterations.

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
solution (exact or OSQP's); rows come and go as robots approach, so a change
of the rows' pattern re-runs OSQP's setup (when OSQP is next needed) and an
unchanged pattern only updates the numbers. A primal-infeasible QP (e.g. a
robot already inside the safety distance of several others) stops the robots
in the rows of OSQP's infeasibility certificate and re-solves for the others
(the stopped robots pinned at 0, the rows among them only dropped, so the
others still keep clear of them); if that fails too, every robot stops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from visform.common.neighbours import pairs_within
from visform.common.types import Positions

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
    """Pairs (m, 2), i < j, of points closer than radius."""
    pairs = pairs_within(p, radius).astype(np.int64)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]   # a stable order: same pairs, same rows


class Geometry(NamedTuple):
    """The rows' geometry at one step, computed once for the rows, the check of
    the reference and the deadlock breaker: robot pairs (i, j) with distance d
    and unit normal nrm from j to i; robot-obstacle pairs (robot, obs) with
    signed distance obs_d and outward normal obs_nrm."""

    i: NDArray[np.int64]
    j: NDArray[np.int64]
    d: NDArray[np.float64]
    nrm: NDArray[np.float64]
    robot: NDArray[np.int64]
    obs: NDArray[np.int64]
    obs_d: NDArray[np.float64]
    obs_nrm: NDArray[np.float64]


def geometry(p: Positions, pairs: NDArray[np.int64], obstacles: Obstacles,
             obs_pairs: NDArray[np.int64]) -> Geometry:
    """Distances and normals of the robot pairs (m, 2) and robot-obstacle pairs (k, 2)."""
    i, j = pairs[:, 0], pairs[:, 1]
    diff = p[i] - p[j]
    d = np.sqrt(diff[:, 0] ** 2 + diff[:, 1] ** 2)
    nrm = diff / np.maximum(d, 1e-12)[:, None]
    robot, obs = obs_pairs[:, 0], obs_pairs[:, 1]
    if len(robot):
        dist, normal = obstacle_distances(p[robot], obstacles)
        k = np.arange(len(robot))
        obs_d, obs_nrm = dist[k, obs], normal[k, obs]
    else:
        obs_d, obs_nrm = np.zeros(0), np.zeros((0, 2))
    return Geometry(i, j, d, nrm, robot, obs, obs_d, obs_nrm)


def pair_values(g: Geometry, v_scale: NDArray[np.float64]) -> NDArray[np.float64]:
    """Coefficients (m, 4) of the pair rows n_ij . (u_i - u_j) in the scaled
    unknowns w = u / v_max, on columns (2i, 2i + 1, 2j, 2j + 1)."""
    return np.concatenate([g.nrm * v_scale[g.i, None], g.nrm * -v_scale[g.j, None]], axis=1)


def lower_bounds(g: Geometry, distance: float, gamma: float) -> tuple[NDArray, NDArray]:
    """The rows' lower bounds -gamma h: pairs (h = d - D), obstacles (h = dist - D / 2)."""
    return -gamma * (g.d - distance), -gamma * (g.obs_d - distance / 2)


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


def sidestep(w: NDArray, g: Geometry, distance: float, band: float, gain: float) -> NDArray:
    """The deadlock breaker: w (n, 2) plus a sidestep to each robot's right
    while it closes on a neighbour or obstacle within distance + band."""
    if gain <= 0:
        return w
    n = len(w)
    robots, side = [], []
    if len(g.i):
        rel = w[g.i] - w[g.j]
        closing = np.maximum(-(g.nrm[:, 0] * rel[:, 0] + g.nrm[:, 1] * rel[:, 1]), 0.0)
        k = 0.5 * gain * closing * np.clip(1.0 - (g.d - distance) / band, 0.0, 1.0)
        if k.any():     # right of the direction to j is (-n_y, n_x) for n from j to i; j gets the opposite
            robots += [g.i, g.j]
            step = k[:, None] * np.column_stack([-g.nrm[:, 1], g.nrm[:, 0]])
            side += [step, -step]
    if len(g.robot):
        ur = w[g.robot]
        closing = np.maximum(-(g.obs_nrm[:, 0] * ur[:, 0] + g.obs_nrm[:, 1] * ur[:, 1]), 0.0)
        k = gain * closing * np.clip(1.0 - (g.obs_d - distance / 2) / band, 0.0, 1.0)
        if k.any():
            robots.append(g.robot)
            side.append(k[:, None] * np.column_stack([-g.obs_nrm[:, 1], g.obs_nrm[:, 0]]))
    if not robots:
        return w
    who, add = np.concatenate(robots), np.concatenate(side)
    return w + np.column_stack([np.bincount(who, add[:, 0], n), np.bincount(who, add[:, 1], n)])


@dataclass
class RowsPattern:
    """The QP's rows for one set of near pairs (kept while the pattern holds):
    the pairs, the positions p and reach they were found for, every row as up to
    4 (column, coefficient) entries (cols, vals: (m, 4); unused entries point at
    a dummy column 2n with coefficient 0), the bounds lower <= A w <= upper, and
    the CSC structure of A for OSQP (csc_order: the used entries of vals.ravel()
    in CSC order). Rows: 2n identity (walls and the octagon's box), n
    (w_x + w_y)/sqrt2, n (w_x - w_y)/sqrt2, one per pair, one per robot-obstacle
    pair."""

    pairs: NDArray[np.int64]
    obs_pairs: NDArray[np.int64]
    p: NDArray[np.float64]
    reach: float
    cols: NDArray[np.int64]
    vals: NDArray[np.float64]
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    csc_order: NDArray[np.int64]
    indices: NDArray[np.int64]
    indptr: NDArray[np.int64]
    near_wall: bool = True            # False: no wall bound can bind, the box rows stay the octagon's

    def __post_init__(self):
        self._w = np.zeros(len(self.indptr))       # w and the dummy column's 0, for products

    @classmethod
    def build(cls, n: int, p, reach: float, pairs, obs_pairs, near_wall: bool = True) -> "RowsPattern":
        m_p, m_o = len(pairs), len(obs_pairs)
        m = 4 * n + m_p + m_o
        dummy = 2 * n
        d, i, j, robot = np.arange(n), pairs[:, 0], pairs[:, 1], obs_pairs[:, 0]
        cols = np.full((m, 4), dummy, dtype=np.int64)
        vals = np.zeros((m, 4))
        cols[:2 * n, 0], vals[:2 * n, 0] = np.arange(2 * n), 1.0
        r2 = np.sqrt(0.5)
        for k, sign in ((2, 1.0), (3, -1.0)):       # the octagon's diagonal faces
            rows = slice(k * n, (k + 1) * n)
            cols[rows, 0], cols[rows, 1] = 2 * d, 2 * d + 1
            vals[rows, 0], vals[rows, 1] = r2, sign * r2
        cols[4 * n:4 * n + m_p] = np.stack([2 * i, 2 * i + 1, 2 * j, 2 * j + 1], 1)
        cols[4 * n + m_p:, 0], cols[4 * n + m_p:, 1] = 2 * robot, 2 * robot + 1
        lower = np.concatenate([np.full(4 * n, -OCTAGON), np.zeros(m_p + m_o)])
        upper = np.concatenate([np.full(4 * n, OCTAGON), np.full(m_p + m_o, np.inf)])
        flat_cols = cols.ravel()
        used = np.nonzero(flat_cols != dummy)[0]
        row_of = used // 4
        order = used[np.lexsort((row_of, flat_cols[used]))]     # CSC: by column, then row
        indptr = np.concatenate([[0], np.cumsum(np.bincount(flat_cols[used], minlength=2 * n))])
        return cls(pairs, obs_pairs, p, reach, cols, vals, lower, upper, order, order // 4, indptr, near_wall)

    def fill(self, geo: Geometry, v_scale, lo, hi, distance: float, gamma: float) -> None:
        """This step's coefficients and bounds (lo, hi (n, 2) of w from the walls
        and the octagon's box; None: the box alone, as built)."""
        n2 = 2 * len(v_scale)
        m_p = len(geo.i)
        first = 2 * n2
        self.vals[first:first + m_p] = pair_values(geo, v_scale)
        self.vals[first + m_p:, :2] = geo.obs_nrm * v_scale[geo.robot, None]
        if lo is not None:
            self.lower[:n2], self.upper[:n2] = lo.ravel(), hi.ravel()
        self.lower[first:first + m_p], self.lower[first + m_p:] = lower_bounds(geo, distance, gamma)

    def products(self, w: NDArray) -> NDArray:
        """A w (m,) for w (2n,)."""
        self._w[:-1] = w
        return np.einsum("ij,ij->i", self.vals, self._w[self.cols])

    def matrix(self):
        """A with the current coefficients (scipy.sparse.csc_matrix), for OSQP."""
        import scipy.sparse as sp      # with OSQP (which needs it): only a run with a safety filter loads it

        return sp.csc_matrix((self.vals.ravel()[self.csc_order], self.indices, self.indptr),
                             shape=(len(self.lower), len(self.indptr) - 1))


def active_set_solution(pat: RowsPattern, w0: NDArray, guess: tuple[NDArray, NDArray],
                        rounds: int = 4, tol: float = 1e-9) -> tuple[NDArray, NDArray, NDArray] | None:
    """The QP's exact optimum min |w - w0|^2, lower <= A w <= upper, if w0
    meets every row (then it is w0) or a few rounds of active-set guesses find
    it: the rows at a bound S (starting from `guess`, rows and whether at their
    lower bound, plus the rows broken), lambda from (A_S A_S^T) lambda =
    b_S - A_S w0, w = w0 + A_S^T lambda. w is the optimum when it meets every
    row (to tol) and every lambda has its bound's sign: the KKT conditions of a
    strictly convex QP. A row with the wrong sign leaves S, a broken row joins
    it. Returns (w, S, at lower) or None (no certificate within the rounds, or
    S's rows dependent: OSQP then)."""
    r = r0 = pat.products(w0)
    if not np.any((r < pat.lower) | (r > pat.upper)):
        return w0, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
    rows, at_low = guess
    if len(rows):           # from the guess alone: the rows its solution breaks join next
        low, high = np.zeros(len(r), dtype=bool), np.zeros(len(r), dtype=bool)
    else:
        low, high = r < pat.lower - tol, r > pat.upper + tol
    ar = np.arange(len(pat.lower))
    for _ in range(rounds):
        low[rows], high[rows] = False, False
        broken = np.nonzero(low | high)[0]
        rows = np.concatenate([rows, broken])
        at_low = np.concatenate([at_low, low[broken]])
        if len(rows) == 0:
            return None
        A = np.zeros((len(rows), len(w0) + 1))           # the last column: the dummy one
        A[ar[:len(rows), None], pat.cols[rows]] = pat.vals[rows]
        A = A[:, :-1]
        b = np.where(at_low, pat.lower[rows], pat.upper[rows])
        try:
            lam = np.linalg.solve(A @ A.T, b - A @ w0)
        except np.linalg.LinAlgError:
            return None
        w = w0 + lam @ A
        r = pat.products(w)
        if np.any(np.abs(r[rows] - b) > tol):
            return None                                  # dependent rows: no exact solution here
        wrong = np.where(at_low, lam < -tol, lam > tol) & (pat.lower[rows] != pat.upper[rows])
        low, high = r < pat.lower - tol, r > pat.upper + tol   # (an equality row takes either sign)
        if not wrong.any() and not (low.any() or high.any()):
            return w, rows, at_low
        rows, at_low = rows[~wrong], at_low[~wrong]
        if len(rows) == 0:                   # all dropped: back to the rows the reference breaks
            low, high = r0 < pat.lower - tol, r0 > pat.upper + tol
    return None


@dataclass
class BarrierStats:
    """Counts over a run, for summary.json."""

    steps: int = 0
    active_steps: int = 0        # a QP was needed (the reference broke a row)
    exact_solves: int = 0        # of those, solved exactly by the active-set step
    solves: int = 0              # OSQP solves
    setups: int = 0              # OSQP set-ups (the rows' pattern changed)
    infeasible_steps: int = 0
    stopped_robot_steps: int = 0  # robots stopped by an infeasible QP, summed over steps
    solve_ms: list | None = None

    def report(self) -> dict:
        ms = np.array(self.solve_ms or [0.0])
        return {"steps": self.steps, "active_steps": self.active_steps, "exact_solves": self.exact_solves,
                "qp_solves": self.solves,
                "qp_setups": self.setups, "infeasible_steps": self.infeasible_steps,
                "stopped_robot_steps": self.stopped_robot_steps,
                "qp_ms_median": round(float(np.median(ms)), 4), "qp_ms_max": round(float(ms.max()), 4)}


class BarrierFilter:
    """The safety QP of the module docstring for n robots, warm-started.

    distance: D (control-plane units), the centre-to-centre distance the filter
    keeps (the caller adds any margin); gamma (1/s); arena: [xmin, xmax, ymin,
    ymax] or None; sidestep: the deadlock breaker's gain (0: off) and band
    (default D); eps: OSQP's tolerances; exact_rounds: active-set rounds tried
    before OSQP (0: OSQP whenever the reference breaks a row)."""

    def __init__(self, n: int, distance: float, gamma: float, arena: ArrayLike | None = None,
                 obstacles: Obstacles | None = None, sidestep_gain: float = 0.5,
                 band: float | None = None, eps: float = 1e-5, exact_rounds: int = 4):
        try:
            import osqp
        except ImportError:
            raise ImportError("the safety filter needs OSQP: pip install 'visform[safety]'") from None
        import scipy.sparse as sp
        if not (distance > 0 and gamma > 0):
            raise ValueError(f"need distance > 0 and gamma > 0, got {distance}, {gamma}")
        self._osqp = osqp
        self.n, self.distance, self.gamma = n, float(distance), float(gamma)
        self.arena = None if arena is None else np.asarray(arena, dtype=float)
        self.obstacles = Obstacles() if obstacles is None else obstacles
        self.sidestep_gain = sidestep_gain
        self.band = self.distance if band is None else band
        self.eps = eps
        self.exact_rounds = exact_rounds
        self.stats = BarrierStats(solve_ms=[])
        self.hysteresis = 0.5 * self.distance
        self._prob = None
        self._pattern: RowsPattern | None = None
        self._active = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))   # the last optimum's rows at a bound
        self.last_geometry: Geometry | None = None
        self._x = None
        self._P = sp.identity(2 * n, format="csc")

    def filter(self, p: ArrayLike, xi_r_dot: ArrayLike, v_max: ArrayLike) -> tuple[Positions, NDArray[np.bool_]]:
        """Safe velocities (n, 2) for robots at p (n, 2) with reference velocities
        xi_r_dot (n, 2) and speed limits v_max (n,) or scalar (control-plane
        units/s), and the mask of robots stopped by an infeasible QP."""
        p = np.asarray(p, dtype=float)
        vs = np.broadcast_to(np.asarray(v_max, dtype=float), (self.n,))
        w_ref = np.asarray(xi_r_dot, dtype=float) / vs[:, None]
        speed = np.sqrt(w_ref[:, 0] ** 2 + w_ref[:, 1] ** 2)
        if speed.max() > OCTAGON:
            w_ref = w_ref * np.minimum(1.0, OCTAGON / np.maximum(speed, 1e-300))[:, None]
        n, D, g = self.n, self.distance, self.gamma
        self.stats.steps += 1
        pat = self._rows_pattern(p, 2.0 * float(vs.max()) / g)
        geo = self.last_geometry = geometry(p, pat.pairs, self.obstacles, pat.obs_pairs)
        w_ref = sidestep(w_ref, geo, D, self.band, self.sidestep_gain)
        lo, hi = wall_bounds(p, self.arena, D / 2, g, vs) if pat.near_wall else (None, None)
        pat.fill(geo, vs, lo, hi, D, g)
        stopped = np.zeros(n, dtype=bool)
        w0 = w_ref.ravel()
        t0 = time.perf_counter()
        exact = active_set_solution(pat, w0, self._active, self.exact_rounds)
        if exact is not None:
            w, rows, at_low = exact
            self._active = (rows, at_low)
            if len(rows) == 0:
                return w_ref * vs[:, None], stopped       # the reference is the optimum
            self.stats.active_steps += 1
            self.stats.exact_solves += 1
            self.stats.solve_ms.append(1e3 * (time.perf_counter() - t0))
            self._x = w
            return w.reshape(n, 2) * vs[:, None], stopped
        self.stats.active_steps += 1
        w, bad_rows = self._solve(pat, -w0, t0=t0)
        if bad_rows is not None:
            A = pat.matrix()
            stopped = self._robots_in(A, bad_rows)
            lo2, hi2 = pat.lower.copy(), pat.upper.copy()
            csr = A.tocsr()
            free = np.add.reduceat((~stopped[csr.indices // 2]).astype(int), csr.indptr[:-1])
            lo2[free == 0], hi2[free == 0] = -np.inf, np.inf      # rows among stopped robots only
            pin = np.repeat(stopped, 2)
            lo2[:2 * n][pin], hi2[:2 * n][pin] = 0.0, 0.0
            w, bad_rows = self._solve(pat, -w0, lo2, hi2)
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
        return np.zeros((0, 2), dtype=np.int64) if self._pattern is None else self._pattern.pairs

    def _rows_pattern(self, p: Positions, reach: float) -> RowsPattern:
        """The pairs and robot-obstacle pairs that get rows: all that can bind
        (closer than D + reach, resp. D/2 + reach/2), from a superset found with
        ``hysteresis`` more, kept while no robot has moved more than half the
        hysteresis since (then it still covers them: fewer KD-tree queries and
        OSQP set-ups)."""
        D, n = self.distance, self.n
        pat = self._pattern
        if pat is not None and reach <= pat.reach:
            moved = p - pat.p           # a pair's distance changes by at most both moves
            if float(np.max(moved[:, 0] ** 2 + moved[:, 1] ** 2)) <= (self.hysteresis / 2) ** 2:
                return pat
        pairs = near_pairs(p, D + reach + self.hysteresis)
        dist = obstacle_distances(p, self.obstacles)[0] if self.obstacles.count else np.zeros((n, 0))
        obs_pairs = np.argwhere(dist < D / 2 + reach / 2 + self.hysteresis).astype(np.int64).reshape(-1, 2)
        near_wall = self.arena is not None and bool(         # a wall's bound binds only within D/2 + reach/2
            np.min(np.concatenate([p - self.arena[[0, 2]], self.arena[[1, 3]] - p]))
            < D / 2 + reach / 2 + self.hysteresis)
        self._pattern = RowsPattern.build(n, p.copy(), reach, pairs, obs_pairs, near_wall)
        self._active = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))
        self._prob = None
        return self._pattern

    def _solve(self, pat: RowsPattern, q, l=None, u=None, t0: float | None = None):
        """OSQP on the pattern's matrix and bounds (or the bounds l, u given),
        warm-started from the last solution; (w, None) or (None, rows of the
        infeasibility certificate). A solution also leaves its rows at a bound
        (OSQP's duals: y < 0 at the lower bound, y > 0 at the upper) as the next
        step's active-set guess."""
        l = pat.lower if l is None else l
        u = pat.upper if u is None else u
        t0 = time.perf_counter() if t0 is None else t0
        if self._prob is None:
            self._prob = self._osqp.OSQP(algebra="builtin")
            self._prob.setup(self._P, q, pat.matrix(), l, u, verbose=False, warm_starting=True,
                             polishing=False,
                             eps_abs=self.eps, eps_rel=self.eps, max_iter=20000)
            self.stats.setups += 1
        else:
            self._prob.update(q=q, l=l, u=u, Ax=pat.vals.ravel()[pat.csc_order])
        if self._x is not None:
            self._prob.warm_start(x=self._x)
        res = self._prob.solve(raise_error=False)
        self.stats.solves += 1
        self.stats.solve_ms.append(1e3 * (time.perf_counter() - t0))
        status = res.info.status_val
        S = self._osqp.SolverStatus
        if status in (S.OSQP_SOLVED, S.OSQP_SOLVED_INACCURATE) and np.all(np.isfinite(res.x)):
            self._x = res.x.copy()
            y = res.y
            rows = np.nonzero(np.abs(y) > 1e-6 * max(float(np.abs(y).max()), 1e-300))[0]
            self._active = (rows, y[rows] < 0)
            return res.x, None
        self._prob = None        # a failed solve leaves no warm start worth keeping
        self._x = None
        self._active = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))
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
