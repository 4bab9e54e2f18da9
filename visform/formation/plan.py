"""The desired formation over time (the scenario's ``[formation]`` table), and
the assignment of robots to its slots.

A plan is a list of phases, each a set of n slots about the centroid (the
seed's ``desired`` positions, or a named shape from
:mod:`visform.formation.shapes`), switched at given times; a centroid path
(:mod:`visform.formation.paths`) moves them and the whole formation turns about
its centroid at ``rotation_rate``:

    slots(t) = c0 + d(t) + R(w t) S_k       (phase k active at t)

``SlotAssignment`` maps robots to slots: ``fixed`` keeps the order given (robot
i to slot i, the seed's), ``optimal`` solves the minimum total squared distance
assignment (``scipy.optimize.linear_sum_assignment``) from the measured
positions at the start and at each switch.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from visform.common.errors import InputError
from visform.common.tables import Table, check_number, check_vector, load_csv_rows
from visform.common.types import Positions, Vector
from visform.formation.paths import PATHS, CentroidPath
from visform.formation.shapes import SHAPES, rotate, shape_offsets

ASSIGNMENTS = ("fixed", "optimal")
BOUND = 1e6         # positions, sizes, speeds and rates beyond this are typos (as the scenario's other tables)
MAX_SIDES = 1000


@dataclass(frozen=True)
class Phase:
    start: float          # s: active from here to the next phase's start
    shape: str            # a shape name, or "desired" (positions as given)
    offsets: Positions    # (n, 2) slots about the centroid
    anchor: Positions     # (n, 2) c0 + offsets: the slots at t = 0 (exact for "desired")


@dataclass(frozen=True)
class FormationPlan:
    phases: tuple[Phase, ...]
    path: CentroidPath
    centre: Vector               # (2,) c0, the centroid at t = 0
    rotation_rate: float = 0.0   # rad/s about the centroid, counter-clockwise
    assignment: str = "fixed"

    @property
    def n(self) -> int:
        return len(self.phases[0].offsets)

    @property
    def desired(self) -> Positions:
        """xi_d(0) (n, 2) in slot order."""
        return self.phases[0].anchor

    @property
    def velocity(self) -> Vector:
        """The centroid velocity of a ``velocity`` path (zeros for other paths)."""
        return self.path.velocity if self.path.kind == "velocity" else np.zeros(2)

    @property
    def moving(self) -> bool:
        return self.path.moving or self.rotation_rate != 0.0 or len(self.phases) > 1

    @cached_property
    def starts(self) -> tuple[float, ...]:
        """Each phase's start time (s), in order."""
        return tuple(p.start for p in self.phases)

    def phase_index(self, t: float) -> int:
        return max(0, bisect_right(self.starts, t) - 1)

    def slots(self, t: float) -> tuple[int, Positions, Positions]:
        """Phase index, slot positions (n, 2) and slot velocities (n, 2) at t."""
        k = self.phase_index(t)
        phase = self.phases[k]
        d, d_dot = self.path.at(t)
        if self.rotation_rate == 0.0:
            slot_dot = np.empty_like(phase.anchor)    # every slot moves with the centroid
            slot_dot[:] = d_dot
            return k, phase.anchor + d, slot_dot
        w = self.rotation_rate
        s = rotate(phase.offsets, w * t)
        return k, self.centre + d + s, d_dot + w * np.column_stack([-s[:, 1], s[:, 0]])

    def at(self, t: float) -> tuple[Positions, Positions]:
        """The desired formation (n, 2) and its velocity at t, in slot order (fixed
        assignment): a ``DesiredFormation``."""
        _, xi, xi_dot = self.slots(t)
        return xi, xi_dot

    def switch_times(self) -> list[float]:
        return [p.start for p in self.phases]

    def reordered(self, order: ArrayLike) -> "FormationPlan":
        """The plan with slot i taken from slot order[i] in every phase (the
        robots listed in another order)."""
        order = np.asarray(order, dtype=int)
        phases = tuple(Phase(p.start, p.shape, p.offsets[order], p.anchor[order]) for p in self.phases)
        return FormationPlan(phases, self.path, self.centre, self.rotation_rate, self.assignment)

    @classmethod
    def from_desired(cls, desired: ArrayLike, velocity: ArrayLike = (0.0, 0.0)) -> "FormationPlan":
        """The seed's formation: xi_d(0) (n, 2) moving at the centroid velocity (2,),
        fixed assignment (``desired + velocity t``, exactly)."""
        desired = np.asarray(desired, dtype=float)
        centre = desired.mean(axis=0)
        return cls((Phase(0.0, "desired", desired - centre, desired),),
                   CentroidPath("velocity", velocity=np.asarray(velocity, dtype=float)), centre)

    @classmethod
    def from_table(cls, t: Table, n: int, base: Path | None = None) -> "FormationPlan":
        """The ``[formation]`` table for n robots; `base` is the folder that
        relative CSV paths start from."""
        assignment = t.str("assignment", "fixed", choices=ASSIGNMENTS)
        rate = np.deg2rad(t.float("rotation_rate", 0.0, low=-BOUND, high=BOUND))
        if t.has("desired") and t.has("shape"):
            raise InputError(f"{t.where}.shape: give either desired or shape, not both")
        if t.has("desired"):
            desired = t.vector("desired", 2 * n, bound=BOUND).reshape(n, 2)
            centre = desired.mean(axis=0)
            first = Phase(0.0, "desired", desired - centre, desired)
        else:
            centre = t.vector("centre", 2, [0.0, 0.0], bound=BOUND)
            offsets = _shape(t, n, base)
            first = Phase(0.0, str(t.data["shape"]), offsets, centre + offsets)
        path = _path(t, centre)
        phases = [first]
        if t.has("switch"):
            for s in t.tables("switch"):
                start = s.float("at", positive=True, high=BOUND)
                if start <= phases[-1].start:
                    raise InputError(f"{s.where}.at: switch times must increase, got {start:g}")
                offsets = _shape(s, n, base)
                phases.append(Phase(start, str(s.data["shape"]), offsets, centre + offsets))
                s.done()
        t.done()
        return cls(tuple(phases), path, centre, rate, assignment)


def _shape(t: Table, n: int, base: Path | None) -> Positions:
    name = t.str("shape", choices=SHAPES)
    size = t.float("size", 1.0 if name == "points" else None, positive=True, high=BOUND)
    if size is None:
        raise InputError(f"{t.where}.size: missing")
    rotation = np.deg2rad(t.float("rotation", 0.0, low=-BOUND, high=BOUND))
    sides = t.int("sides", 0, low=3, high=MAX_SIDES) if name == "polygon" else 0
    points = None
    if name == "points":
        if t.has("file") == t.has("points"):
            raise InputError(f"{t.where}.points: give either points or file")
        if t.has("file"):
            points = read_points_csv((base or Path(".")) / t.str("file"), n)
        else:
            raw = t.raw("points")
            if not isinstance(raw, list) or len(raw) != n:
                raise InputError(f"{t.where}.points: expected {n} [x, y] pairs")
            points = np.stack([check_vector(p, f"{t.where}.points[{i}]", 2, bound=BOUND)
                               for i, p in enumerate(raw)])
    elif t.has("file") or t.has("points"):
        raise InputError(f"{t.where}.{'file' if t.has('file') else 'points'}: only for shape = \"points\"")
    if name == "polygon" and not t.has("sides"):
        raise InputError(f"{t.where}.sides: missing (polygon)")
    return shape_offsets(name, n, size, rotation, sides=sides, points=points)


def read_points_csv(path: Path, n: int) -> Positions:
    """n rows ``x,y`` (an optional header row of names first)."""
    rows = [r for r in load_csv_rows(path) if any(c.strip() for c in r)]
    if rows and not _is_number(rows[0][0]):
        rows = rows[1:]
    if len(rows) != n:
        raise InputError(f"{path}: expected {n} rows of x,y (one per robot), got {len(rows)}")
    pts = np.empty((n, 2))
    for i, r in enumerate(rows):
        if len(r) != 2:
            raise InputError(f"{path}: row {i + 1}: expected x,y, got {len(r)} fields")
        for j, c in enumerate(r):
            if not _is_number(c):
                raise InputError(f"{path}: row {i + 1}: {c!r} is not a number")
            pts[i, j] = check_number(float(c), f"{path}: row {i + 1}", low=-BOUND, high=BOUND)
    return pts


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _path(t: Table, centre: Vector) -> CentroidPath:
    velocity = t.vector("velocity", 2, [0.0, 0.0], bound=BOUND)
    if not t.has("path"):
        return CentroidPath("velocity", velocity=velocity)
    if np.any(velocity):
        raise InputError(f"{t.where}.velocity: give either velocity or path, not both")
    p = t.table("path")
    kind = p.str("kind", choices=PATHS)
    kw: dict = {}
    if kind == "velocity":
        kw["velocity"] = p.vector("velocity", 2, bound=BOUND)
    elif kind == "waypoints":
        raw = p.raw("points")
        if not isinstance(raw, list) or not raw:
            raise InputError(f"{p.where}.points: expected a non-empty list of [x, y]")
        kw["points"] = np.stack([check_vector(q, f"{p.where}.points[{i}]", 2, bound=BOUND)
                                 for i, q in enumerate(raw)])
        kw["speed"] = p.float("speed", positive=True, high=BOUND)
        kw["start"] = centre
    elif kind == "circle":
        kw["radius"] = p.float("radius", positive=True, high=BOUND)
        kw["period"] = p.float("period", low=-BOUND, high=BOUND)
        if abs(kw["period"]) < 0.01:
            raise InputError(f"{p.where}.period: must be at least 0.01 s either way, got {kw['period']:g}")
        kw["phase"] = np.deg2rad(p.float("phase", 0.0))
    elif kind == "lissajous":
        kw["amplitude"] = p.vector("amplitude", 2, nonnegative=True, bound=BOUND)
        kw["frequency"] = p.vector("frequency", 2, nonnegative=True, bound=100.0)
        kw["phase"] = np.deg2rad(p.float("phase", 90.0))
    p.done()
    return CentroidPath(kind, **kw)


def optimal_assignment(xi: ArrayLike, slots: ArrayLike) -> np.ndarray:
    """slot_of_robot (n,) minimising the total squared distance from positions
    xi (n, 2) to their slots (n, 2)."""
    from scipy.optimize import linear_sum_assignment   # here: scipy.optimize takes longer to load than a short run
    from scipy.spatial.distance import cdist

    rows, cols = linear_sum_assignment(cdist(xi, slots, "sqeuclidean"))
    slot_of = np.empty(len(rows), dtype=int)
    slot_of[rows] = cols
    return slot_of


class SlotAssignment:
    """The desired formation per robot, assigned at the start of every phase.

    ``desired(t, xi)`` -> (xi_d, xi_d') (n, 2) for robots at measured positions
    xi (n, 2); a phase whose start finds a robot unmeasured (NaN) is assigned at
    the first step that measures all. ``records`` lists every assignment made."""

    def __init__(self, plan: FormationPlan):
        self.plan = plan
        self.phase = -1
        self.slot_of = np.arange(plan.n)
        self.records: list[dict] = []

    def desired(self, t: float, xi: ArrayLike) -> tuple[Positions, Positions]:
        k, slots, slot_dot = self.plan.slots(t)
        if k != self.phase:
            xi = np.asarray(xi, dtype=float)
            if self.plan.assignment == "fixed" or np.all(np.isfinite(xi)):
                if self.plan.assignment == "optimal":
                    self.slot_of = optimal_assignment(xi, slots)
                self.phase = k
                cost = float(np.sum((slots[self.slot_of] - xi) ** 2)) if np.all(np.isfinite(xi)) else None
                self.records.append({"t": round(float(t), 6), "phase": k,
                                     "shape": self.plan.phases[k].shape,
                                     "slot_of_robot": self.slot_of.tolist(),
                                     "total_squared_distance": cost})
        if self.plan.assignment == "fixed":
            return slots, slot_dot
        return slots[self.slot_of], slot_dot[self.slot_of]

    def at(self, t: float) -> tuple[Positions, Positions]:
        """The slots (n, 2) per robot and their velocities at t under the
        assignment made for t's phase (the current one if none yet): for
        figures and recovery measures after the run."""
        k, slots, slot_dot = self.plan.slots(t)
        slot_of = self.slot_of
        for r in self.records:
            if r["phase"] == k:
                slot_of = np.asarray(r["slot_of_robot"])
        return slots[slot_of], slot_dot[slot_of]

    def drawn(self, t: float) -> tuple[Positions, np.ndarray]:
        """For overlays: the slots (n, 2) at t in slot order (the shape's
        outline) and the slot of each robot (n,) as assigned now."""
        return self.plan.slots(t)[1], self.slot_of

    def report(self) -> dict:
        return {"assignment": self.plan.assignment, "assignments": self.records}
