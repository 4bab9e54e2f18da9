"""World faults as a wrapper around the world's actuation: pushes and motor
changes at their times, and a runaway robot (collision) whose commands are
lost while it drives into another."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from visform.common.types import Corners, Poses, Voltages
from visform.sim.faults.spec import INF, FaultsSpec, active
from visform.world import footprint

CONTACT_GAP = 1e-3               # m: boxes closer than this touch (pymunk's slop is 0.2 mm)


def box_gap(a: Corners, b: Corners) -> float:
    """The largest separation of two convex quadrilaterals along their edge
    normals (separating-axis theorem): <= 0 when they overlap, else a lower
    bound of their distance (exact when a corner or face meets a face)."""
    edges = np.concatenate([np.roll(a, -1, axis=0) - a, np.roll(b, -1, axis=0) - b])
    axes = np.column_stack([-edges[:, 1], edges[:, 0]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    pa, pb = a @ axes.T, b @ axes.T                     # (4, 8) projections
    return float(np.max(np.maximum(pb.min(0) - pa.max(0), pa.min(0) - pb.max(0))))


def pursuit_voltages(me: NDArray, target: NDArray, voltage: float) -> tuple[float, float]:
    """[uR, uL] that turn a robot at pose `me` (3,) toward the point `target` (2,)
    and drive it forward once roughly facing it (a runaway's steering)."""
    d = target - me[:2]
    err = np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - me[2])))
    forward = voltage * max(np.cos(err), 0.0)
    turn = voltage * float(np.clip(err, -1.0, 1.0))
    return (float(np.clip(forward + turn, -voltage, voltage)),
            float(np.clip(forward - turn, -voltage, voltage)))


class FaultyActuation:
    """Wraps a :class:`~visform.sim.actuation.WorldActuation`. World events due at
    a control step's time act before that step is sensed (:meth:`start` for the
    first step, then at the end of each :meth:`apply`)."""

    def __init__(self, inner, spec: FaultsSpec, robots):
        self.inner, self.world = inner, inner.world
        self.true_motors = [r.motor for r in robots]
        self.pushes, self.motors = spec.of("push"), spec.of("motor")
        self.collisions = spec.of("collision")
        self._done: set[int] = set()
        self._closed: set[int] = set()
        self.released: dict[int, float] = {}    # when a collision let its robot go
        self.contact: dict[int, float] = {}
        self.min_gap: dict[int, float] = {}

    def start(self, t: float) -> None:
        self.inner.start(t)
        self._events(t)

    def apply(self, u: Voltages, t: float, t_next: float) -> None:
        self.inner.apply(self._runaways(u, self.world.poses, t), t, t_next)
        self._events(t_next)

    def close(self) -> dict:
        return self.inner.close()

    def _events(self, t: float) -> None:
        """Pushes due at t, and motor changes whose window opens or closes."""
        world = self.world
        for i, f in self.pushes:
            if i not in self._done and t >= f.t_on - 1e-9:
                j = np.asarray(f.params["impulse"])
                if f.params["frame"] == "robot":
                    c, sn = np.cos(world.poses[f.robot, 2]), np.sin(world.poses[f.robot, 2])
                    j = np.array([c * j[0] - sn * j[1], sn * j[0] + c * j[1]])
                world.push(f.robot, (float(j[0]), float(j[1])))
                self._done.add(i)
        for i, f in self.motors:
            true = self.true_motors[f.robot]
            if i not in self._done and t >= f.t_on - 1e-9:
                world.set_motor(f.robot, replace(true, Kv=true.Kv * f.params["kv_scale"],
                                                 Kphi=true.Kphi * f.params["kphi_scale"]))
                self._done.add(i)
            if i not in self._closed and t >= f.t_off - 1e-9:
                world.set_motor(f.robot, true)
                self._closed.add(i)

    def _runaways(self, u: Voltages, poses: Poses, t: float) -> Voltages:
        """The controller's voltages, except for a runaway robot, which drives
        into its target until it has pushed it for `hold` s."""
        out, corners = u, None
        for i, f in self.collisions:
            if not active(f, t) or i in self.released:
                continue
            if corners is None:
                corners = footprint(poses, self.world.geometry)
            gap = box_gap(corners[f.robot], corners[f.params["into"]])
            self.min_gap[i] = min(self.min_gap.get(i, INF), gap)
            if gap <= CONTACT_GAP and i not in self.contact:
                self.contact[i] = t
            if i in self.contact and t >= self.contact[i] + f.params["hold"] - 1e-9:
                self.released[i] = t
                continue
            out = out.copy() if out is u else out
            out[f.robot] = pursuit_voltages(poses[f.robot], poses[f.params["into"], :2],
                                            f.params["voltage"])
        return out
