"""Centroid paths of a formation: the displacement d(t) of the desired
centroid from where it starts, and its velocity d'(t), in control-plane units.

| kind | d(t) | parameters |
|---|---|---|
| ``static`` | 0 | |
| ``velocity`` | v t (the seed's moving formation) | ``velocity`` (2,) |
| ``waypoints`` | along the polyline start -> p1 -> p2 ... at ``speed``, then stays | ``points`` (k, 2) absolute, ``speed`` |
| ``circle`` | r (e(w t + a) - e(a)), e(a) = (cos a, sin a), w = 2 pi / period | ``radius``, ``period`` (s, < 0 clockwise), ``phase`` a (rad) |
| ``lissajous`` | (A_x sin(2 pi f_x t + delta), A_y sin(2 pi f_y t)) - d_raw(0) | ``amplitude`` (2,), ``frequency`` (2,) Hz, ``phase`` delta (rad) |

Displacements, not positions, so that a formation given by its absolute
desired positions (the seed's ``desired``) moves as ``desired + d(t)``: for the
seed's constant velocity this is exactly its ``xi_d(0) + v t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from visform.common.types import Vector2


PATHS = ("static", "velocity", "waypoints", "circle", "lissajous")


@dataclass(frozen=True)
class CentroidPath:
    """One of :data:`PATHS`; unused parameters keep their defaults."""

    kind: str = "static"
    velocity: Vector2 = field(default_factory=lambda: np.zeros(2))
    start: Vector2 = field(default_factory=lambda: np.zeros(2))   # waypoints: the centroid at t = 0
    points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    speed: float = 0.0
    radius: float = 0.0
    period: float = 1.0
    phase: float = 0.0
    amplitude: Vector2 = field(default_factory=lambda: np.zeros(2))
    frequency: Vector2 = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self):
        if self.kind not in PATHS:
            raise ValueError(f"unknown path {self.kind!r} (one of {', '.join(PATHS)})")
        if self.kind == "waypoints" and not (len(self.points) and self.speed > 0):
            raise ValueError("waypoints: need at least one point and speed > 0")
        if self.kind == "circle" and not (self.radius > 0 and self.period != 0):
            raise ValueError("circle: need radius > 0 and period != 0")

    @property
    def moving(self) -> bool:
        return self.kind != "static" and not (self.kind == "velocity" and not np.any(self.velocity))

    def at(self, t: float) -> tuple[Vector2, Vector2]:
        """d(t) and d'(t), each (2,)."""
        k = self.kind
        if k == "static":
            return np.zeros(2), np.zeros(2)
        if k == "velocity":
            return self.velocity * t, self.velocity
        if k == "waypoints":
            return self._waypoints(t)
        if k == "circle":
            w = 2.0 * np.pi / self.period
            a = w * t + self.phase
            e, e0 = np.array([np.cos(a), np.sin(a)]), np.array([np.cos(self.phase), np.sin(self.phase)])
            return self.radius * (e - e0), self.radius * w * np.array([-e[1], e[0]])
        w = 2.0 * np.pi * self.frequency
        arg = w * t + np.array([self.phase, 0.0])
        raw0 = self.amplitude * np.sin(np.array([self.phase, 0.0]))
        return self.amplitude * np.sin(arg) - raw0, self.amplitude * w * np.cos(arg)

    def _waypoints(self, t: float) -> tuple[Vector2, Vector2]:
        route = np.vstack([self.start, self.points])
        seg = np.diff(route, axis=0)
        length = np.linalg.norm(seg, axis=1)
        ends = np.cumsum(length)
        s = self.speed * t
        if s >= ends[-1]:
            return route[-1] - self.start, np.zeros(2)
        i = int(np.searchsorted(ends, s, side="right"))
        if length[i] == 0.0:
            return route[i] - self.start, np.zeros(2)
        direction = seg[i] / length[i]
        begin = ends[i] - length[i]
        return route[i] + direction * (s - begin) - self.start, direction * self.speed
