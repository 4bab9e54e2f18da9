"""The desired formation that `visform track --formation FILE` judges a
recording against: a scenario (built-in name or TOML path), or a small TOML
file::

    desired = [70, 109, 31, 31, 109, 31]   # x1, y1, x2, y2, ... at t = t0 (or [[x1, y1], ...])
    velocity = [10.0, 8.1]                 # desired centroid velocity, units/s (default 0, 0)
    units = "px"                           # "px": image plane; "m": world plane (needs a homography)
    t0 = 0.0                               # s of the recording at which `desired` holds (default 0)
    robots = [1, 2, 3]                     # optional: the robot ids, in the order of `desired`

The desired positions at time t are ``desired + velocity (t - t0)``, as in the
seed's experiment (a triangle whose centroid moves at a constant velocity). A
scenario gives its whole ``[formation]`` plan (shapes, centroid path,
rotation, switches and its assignment: ``optimal`` assigns the tracked robots
to the slots from their measured positions at the start and at each switch),
its plane's units (image: px, world: m), t0 = 0 and its robots' ids and marker
colours. Without `robots`, a small file's positions are in the order of the
tracked robots.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from visform.common.errors import InputError
from visform.common.tables import Table, check_vector, load_toml
from visform.common.types import Positions, Vector2
from visform.formation.plan import FormationPlan, SlotAssignment
from visform.sim import scenario as scenario_mod
from visform.vision.colours import MarkerColours

UNITS = ("px", "m")


@dataclass(frozen=True)
class DesiredFormation:
    """A formation plan (a small file's: `desired` moving at `velocity`) whose
    time 0 is the recording's `t0`, in `units`; `ids` the robots its slots
    belong to (None: the tracked order); `robots` the marker colours when the
    file is a scenario."""

    plan: FormationPlan
    units: str
    t0: float
    source: str
    ids: tuple[int, ...] | None = None
    robots: tuple[MarkerColours, ...] | None = None

    @property
    def n(self) -> int:
        return self.plan.n

    @property
    def desired(self) -> Positions:
        """The slots (n, 2) at t0, in slot order."""
        return self.plan.desired

    @property
    def velocity(self) -> Vector2:
        return self.plan.velocity

    @property
    def moving(self) -> bool:
        return self.plan.moving

    def at(self, t: float) -> Positions:
        """Desired positions (n, 2) at time t (s) of the recording, in slot order."""
        return self.plan.at(float(t) - self.t0)[0]

    def assignment(self) -> SlotAssignment:
        """Robots to slots over the recording (call ``desired(t - t0, xi)``)."""
        return SlotAssignment(self.plan)

    def for_robots(self, ids: Sequence[int]) -> "DesiredFormation":
        """The formation reordered to the tracked robots `ids`; InputError if
        the formation names other robots or another number of them."""
        ids = tuple(int(i) for i in ids)
        if len(ids) != self.n:
            raise InputError(f"{self.source}: the formation has {self.n} robots, "
                             f"{len(ids)} are tracked ({', '.join(map(str, ids))})")
        if self.ids is None:
            return replace(self, ids=ids)
        missing = [i for i in ids if i not in self.ids]
        if missing:
            raise InputError(f"{self.source}: robots: no robot {missing[0]} in the formation "
                             f"(it names {', '.join(map(str, self.ids))})")
        order = [self.ids.index(i) for i in ids]
        robots = None if self.robots is None else tuple(self.robots[k] for k in order)
        return replace(self, plan=self.plan.reordered(order), ids=ids, robots=robots)


def read_formation(arg: str) -> DesiredFormation:
    """A scenario (built-in name or a TOML file with a ``plane`` key) or a small
    formation file; errors name the file and the field."""
    if arg in scenario_mod.builtin_names():
        return _from_scenario(scenario_mod.load(arg))
    path = Path(arg)
    data = load_toml(path)
    if "plane" in data:
        return _from_scenario(scenario_mod.parse(data, path.name, str(path)))
    top = Table(data, f"{path}:")
    raw = top.raw("desired")
    name = f"{path}: desired"
    if isinstance(raw, list) and raw and all(isinstance(p, list) for p in raw):
        desired = np.stack([check_vector(p, f"{name}[{i}]", 2) for i, p in enumerate(raw)])
    else:
        flat = check_vector(raw, name)
        if len(flat) % 2:
            raise InputError(f"{name}: expected x, y pairs (an even count), got {len(flat)} numbers")
        desired = flat.reshape(-1, 2)
    if len(desired) < 2:
        raise InputError(f"{name}: a formation needs at least 2 robots, got {len(desired)}")
    velocity = top.vector("velocity", 2, [0.0, 0.0])
    units = top.str("units", choices=UNITS)
    t0 = top.float("t0", 0.0)
    ids = None
    if top.has("robots"):
        value = top.raw("robots")
        if (not isinstance(value, list) or len(value) != len(desired)
                or any(isinstance(i, bool) or not isinstance(i, int) or i < 1 for i in value)):
            raise InputError(f"{path}: robots: expected {len(desired)} positive integer robot ids, "
                             f"one per desired position, got {value!r}")
        if len(set(value)) != len(value):
            raise InputError(f"{path}: robots: duplicate robot id")
        ids = tuple(value)
    top.done()
    return DesiredFormation(FormationPlan.from_desired(desired, velocity), units, t0, str(path), ids)


def _from_scenario(s: scenario_mod.Scenario) -> DesiredFormation:
    robots = tuple(MarkerColours(r.id, r.front, r.back) for r in s.robots)
    return DesiredFormation(s.formation, s.units, 0.0, s.source or s.name, tuple(r.id for r in s.robots),
                            robots)
