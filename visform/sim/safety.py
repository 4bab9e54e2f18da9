"""Safety stages between the controller and the motors: the voltage guard
(always last), and the barrier filter of a run, from the scenario's ``[safety]``
table: the QP of :mod:`visform.formation.barrier` between the formation law and
the robot laws, as the seed controller's ``reference_filter(xi_r_dot, m) -> xi_r_dot``.

Planes. World plane: distance, margin and obstacles in metres, walls on the
arena. Image plane: the filter runs on the measured pixel positions (the
controller knows nothing else); ``distance`` and ``margin`` are pixels (for a
camera whose largest scale over the floor is s px/m, D px keep at least D / s
m: take s from the calibration), the walls are the image borders (robots stay
in view), and obstacles are mapped into pixels through the ``--calibration``
homography (a circle's radius times the largest local scale at its centre, a
rectangle as the bounding box of its mapped corners: both cover the
obstacle's image).

Speed bound (saturation-aware): each robot's |xi_r'| is bounded by
``speed_fraction`` of the top speed its motors reach at ``u_max`` (Kv u_max,
times J_v in the image plane, from the controller's model), leaving the rest
of the voltage for turning.

Margin (why the guarantee holds for the lagging unicycles). The rows keep a
single integrator p' = u safe. The robots track u with an error e = p' - u
(speed lag T_v, heading lag); with h = |p_i - p_j| - (D + m) the rows give
h' >= -gamma h - |e_i| - |e_j|, so (comparison lemma) h >= -2 e_max / gamma:
the true distance stays >= D as long as m >= 2 e_max / gamma. Under the filter
the commanded closing speed changes at most at gamma times 2 v_max, and a lag T
tracks a ramp of slope r with error r T, so e_max ~ 2 gamma T v_max and the
default is m = 4 T_v v_max (metres, world plane; set it in pixels for the image
plane). The run records ``barrier_deficit_max``, the bound z on how far the
true pairs got inside the QP's barrier (z' = -gamma z + the largest amount by
which a near pair closed faster than commanded), to check on each run that
z <= m, i.e. that the assumption held.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from visform.camera.homography import jacobian as homography_jacobian
from visform.camera.homography import project
from visform.common.errors import InputError
from visform.common.neighbours import pairs_within
from visform.common.types import Mask, Voltages
from visform.formation.barrier import BarrierFilter, Obstacles, obstacle_distances
from visform.sim.scenario import Scenario


def guard_voltages(u: Voltages, u_max: float) -> tuple[Voltages, int, int]:
    """Non-finite voltages become 0 V and voltages beyond +-u_max are clipped.
    Returns (voltages, non-finite count, clipped count)."""
    u = np.asarray(u, dtype=float)
    bad = ~np.isfinite(u)
    over = ~bad & (np.abs(u) > u_max)
    if not (bad.any() or over.any()):
        return u, 0, 0
    return np.clip(np.where(bad, 0.0, u), -u_max, u_max), int(bad.sum()), int(over.sum())


class VoltageGuard:
    """The last stage before the motors: :func:`guard_voltages` at the
    controller's limit, counted (both counts should stay 0), and robots unseen
    for longer than the estimator coasts get 0 V rather than be driven blind."""

    def __init__(self, u_max: float):
        self.u_max = u_max
        self.nonfinite = self.clipped = 0

    def __call__(self, u: Voltages, stale: Mask | None = None) -> Voltages:
        u, bad, over = guard_voltages(u, self.u_max)
        self.nonfinite += bad
        self.clipped += over
        if stale is not None and stale.any():
            u = np.where(stale[:, None], 0.0, u)
        return u

    def report(self) -> dict:
        return {"voltage_guard": {"nonfinite": self.nonfinite, "clipped": self.clipped}}


class SafetyFilter:
    """``reference_filter`` for a scenario with ``[safety] enabled = true``.

    `start_known`: the scenario's start poses are where the robots start (a
    simulated run), so robots starting too close are bad input (see
    :func:`check_start_and_slots`); a live run's robots start wherever they
    are (False): a pair measured inside the distance is separated by the
    filter (its rows ask for gamma (D + m - d) of opening speed; beyond the
    speed bound the QP is infeasible and the robots involved stop, counted).
    `homography`: the calibrated one (world m -> px) that places obstacles
    in an image-plane run; `qp_inputs`: each QP's inputs (positions,
    references, speed bounds; copies) are appended to it, for replays."""

    def __init__(self, s: Scenario, homography=None, start_known: bool = True, qp_inputs: list | None = None):
        spec = s.safety
        where = f"{Path(s.source).name or s.name}: safety"
        self.spec = spec
        self.image = s.plane == "image"
        model = np.array([[r.model.Kv, r.model.Tv] for r in s.robots])
        self.v_top = model[:, 0] * s.controller.u_max          # m/s at u_max, per robot
        if spec.margin is None:
            if self.image:
                raise InputError(f"{where}.margin: missing (image plane: give it in pixels)")
            margin = 4.0 * model[:, 1].max() * spec.speed_fraction * self.v_top.max()
        else:
            margin = spec.margin
        self.margin = float(margin)
        self.keep = spec.distance + self.margin                 # what the QP's rows keep
        H = None
        if self.image:
            arena = np.array([0.0, s.camera.width, 0.0, s.camera.height_px])
            if spec.obstacles:
                H = homography
                if H is None:
                    raise InputError(f"{where}.obstacles: the image plane needs a calibration file's "
                                     "homography to place obstacles in pixels")
        else:
            arena = s.arena
        self.obstacles = plane_obstacles(spec.obstacles, H)
        check_start_and_slots(s, self.obstacles, where, start_known)
        self.qp = BarrierFilter(s.n, self.keep, spec.gamma, arena, self.obstacles,
                                sidestep_gain=spec.sidestep)
        self.stopped = np.zeros(s.n, dtype=bool)
        self.dt = s.timing.control_dt
        self._last: tuple | None = None        # the last step's near pairs, for the closing error
        self.deficit = self.deficit_max = 0.0
        self.qp_inputs = qp_inputs

    def __call__(self, xi_r_dot: np.ndarray, m) -> np.ndarray:
        p = m.pose[:, :2]
        if not np.all(np.isfinite(p)) or not np.all(np.isfinite(xi_r_dot)):
            return xi_r_dot
        v_max = self.spec.speed_fraction * self.v_top
        if self.image:
            v_max = v_max * np.abs(m.J_v)
        self._note_closing(p)
        if self.qp_inputs is not None:
            self.qp_inputs.append((p.copy(), np.array(xi_r_dot, copy=True), np.array(v_max, copy=True)))
        u, self.stopped = self.qp.filter(p, xi_r_dot, v_max)
        self._remember(u)
        return u

    def _remember(self, u: np.ndarray) -> None:
        """The pairs near the barrier (within distance + 2 margins) at this step,
        from the QP's rows' geometry (a superset), with their normals, distances
        and commanded closing speeds, for the next step's closing error."""
        g = self.qp.last_geometry
        near = g.d < self.keep + self.margin
        i, j, nrm = g.i[near], g.j[near], g.nrm[near]
        rel = u[i] - u[j]
        self._last = (i, j, nrm, g.d[near], nrm[:, 0] * rel[:, 0] + nrm[:, 1] * rel[:, 1])

    def _note_closing(self, p: np.ndarray) -> None:
        """The bound on how far the true robots are inside the QP's barrier: the
        largest amount z by which near pairs closed faster than commanded,
        integrated with the barrier's decay, z' = -gamma z + max_pairs error
        (h_true >= -z; the distance holds while z <= margin)."""
        if self._last is None:
            return
        i, j, nrm, d0, asked = self._last
        err = 0.0
        if len(i):
            diff = p[i] - p[j]             # moved along the last normal: n . (p_i - p_j) - d0
            moved = (nrm[:, 0] * diff[:, 0] + nrm[:, 1] * diff[:, 1] - d0) / self.dt
            err = max(0.0, float(np.max(asked - moved)))
        self.deficit = self.deficit * np.exp(-self.spec.gamma * self.dt) + err * self.dt
        self.deficit_max = max(self.deficit_max, self.deficit)

    def report(self) -> dict:
        r = {"distance": self.spec.distance, "margin": round(self.margin, 6), "gamma": self.spec.gamma,
             "speed_fraction": self.spec.speed_fraction,
             "barrier_deficit_max": round(self.deficit_max, 6)}
        r.update(self.qp.stats.report())
        return r


def plane_obstacles(obstacles, H=None) -> Obstacles:
    """The scenario's obstacles in control-plane units (H: world-to-image homography)."""
    circles = [o for o in obstacles if o.shape == "circle"]
    rects = [o for o in obstacles if o.shape == "rect"]
    if H is None:
        return Obstacles(np.array([o.centre for o in circles]).reshape(-1, 2),
                         np.array([o.radius for o in circles]),
                         np.array([o.centre for o in rects]).reshape(-1, 2),
                         np.array([o.size / 2 for o in rects]).reshape(-1, 2),
                         np.array([o.angle for o in rects]))
    centres = np.array([o.centre for o in circles]).reshape(-1, 2)
    scale = (np.linalg.svd(homography_jacobian(H, centres), compute_uv=False)[:, 0]
             if len(centres) else np.zeros(0))
    boxes = [project(H, o.corners()) for o in rects]
    lo = np.array([b.min(axis=0) for b in boxes]).reshape(-1, 2)
    hi = np.array([b.max(axis=0) for b in boxes]).reshape(-1, 2)
    return Obstacles(project(H, centres) if len(centres) else centres,
                     np.array([o.radius for o in circles]) * scale,
                     (lo + hi) / 2, (hi - lo) / 2, np.zeros(len(rects)))


def check_start_and_slots(s: Scenario, obstacles: Obstacles, where: str, start_known: bool = True) -> None:
    """Bad input, in control-plane units (`obstacles` already in them): robots
    starting closer than the safety distance, or within half of it of an
    obstacle (when `start_known`; on the image plane the start poses are
    mapped through the scenario's camera, the pixels the filter will measure),
    or a formation slot there when its phase ends (slots may pass over an
    obstacle on the way: the robots go around)."""
    D = s.safety.distance
    if start_known:
        start = np.array([r.pose[:2] for r in s.robots])
        unit = "m"
        if s.plane == "image":
            start, unit = project(s.camera.homography(), start), "px"
        pairs = pairs_within(start, D)
        if len(pairs):
            i, j = pairs[0]
            d = np.linalg.norm(start[i] - start[j])
            raise InputError(f"{where}.distance: robots {s.robots[i].id} and {s.robots[j].id} start "
                             f"{d:.4g} {unit} apart, closer than the safety distance {D:g} {unit}")
        if obstacles.count:
            dist, _ = obstacle_distances(start, obstacles)
            if np.any(dist < D / 2):
                i, k = np.argwhere(dist < D / 2)[0]
                raise InputError(f"{where}.obstacles[{_index(s, k)}]: robot {s.robots[i].id} starts "
                                 f"within {D / 2:g} {unit} (half the safety distance) of it")
    if not obstacles.count:
        return
    f = s.formation
    for k, phase in enumerate(f.phases):       # where each phase leaves its slots
        end = min(f.phases[k + 1].start if k + 1 < len(f.phases) else np.inf, s.timing.duration)
        _, slots, _ = f.slots(float(max(end - 1e-9, phase.start)))
        dist, _ = obstacle_distances(slots, obstacles)
        if np.any(dist < D / 2):
            i, o = np.argwhere(dist < D / 2)[0]
            raise InputError(f"{where}.obstacles[{_index(s, o)}]: formation slot {i + 1} "
                             f"({phase.shape}) ends within {D / 2:g} of it (t = {end:.3g} s)")


def _index(s: Scenario, k: int) -> int:
    """The position in safety.obstacles of plane-obstacle k (circles come first)."""
    circles = [i for i, o in enumerate(s.safety.obstacles) if o.shape == "circle"]
    rects = [i for i, o in enumerate(s.safety.obstacles) if o.shape == "rect"]
    return (circles + rects)[int(k)]


def obstacle_outlines(obstacles) -> list[np.ndarray]:
    """Closed outlines (k, 2), world metres, for figures."""
    a = np.linspace(0.0, 2.0 * np.pi, 65)
    return [o.centre + o.radius * np.column_stack([np.cos(a), np.sin(a)]) if o.shape == "circle"
            else o.corners() for o in obstacles]


def body_radius(geometry) -> float:
    """Radius (m) of the circle around a robot's body box."""
    return float(np.hypot(geometry.body_length, geometry.body_width) / 2.0)


def truth_report(truth: np.ndarray, obstacles, body_radius: float, H=None) -> dict:
    """From the true poses (T, n, 3), world metres: the smallest centre-to-centre
    distance over the run (and, with the true camera's homography H, in pixels,
    the image plane's unit of the safety distance), and the smallest clearance
    of a robot's body (its circumscribed circle) from an obstacle (negative: it
    entered)."""
    if len(truth) == 0:
        return {}
    r = {"min_pair_distance_m": round(_min_pair_distance(truth[:, :, :2]), 6)}
    if H is not None:
        px = project(H, truth[:, :, :2].reshape(-1, 2)).reshape(truth.shape[0], -1, 2)
        r["min_pair_distance_px"] = round(_min_pair_distance(px), 4)
    if obstacles:
        obs = plane_obstacles(obstacles)
        dist, _ = obstacle_distances(truth[:, :, :2].reshape(-1, 2), obs)
        r["min_obstacle_clearance_m"] = round(float(dist.min()) - body_radius, 6)
    return r


def _min_pair_distance(points: np.ndarray) -> float:
    """Smallest distance between two of the n points at any of the T instants
    (T, n, 2): for a few robots all pairs of a block of instants at once (about
    a million differences a block), else a KD-tree an instant."""
    T, n = points.shape[:2]
    if n < 2:
        return np.inf
    if n > 64:
        from scipy.spatial import cKDTree     # here: scipy.spatial is slow to load, and few runs have so many robots

        return min(float(cKDTree(p).query(p, k=2)[0][:, 1].min()) for p in points)
    i, j = np.triu_indices(n, 1)
    block = max(1, 1_000_000 // len(i))
    d2 = np.inf
    for k in range(0, T, block):
        diff = points[k:k + block, i] - points[k:k + block, j]
        d2 = min(d2, float(np.min(diff[..., 0] ** 2 + diff[..., 1] ** 2)))
    return float(np.sqrt(d2))
