"""Controllers: what turns a measurement and the desired formation into
voltages. The loop calls ``voltages(t, measurement, desired)`` once a control
step; `desired` is ``(xi_d, xi_d_dot)``, each (n, 2), in control-plane units."""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from visform.common.types import Positions, Voltages
from visform.formation.step import control_step
from visform.formation.error_model import formation_error
from visform.formation.law import reference_velocity_from_error
from visform.formation.robot_laws import RobotLaws
from visform.sim.sensing import Measurement

ReferenceFilter = Callable[[Positions, Measurement], Positions]   # (xi_r' (n, 2), m) -> xi_r'


class Controller(Protocol):
    def voltages(self, t: float, m: Measurement, desired: tuple[Positions, Positions]) -> Voltages:
        """[uR, uL] (n, 2) for the measurement at time t."""


class SeedController:
    """The seed's controller: the formation law (eqs. 3, 13) for all robots,
    then each robot's speed and heading laws (eqs. 7, 9; or 18, 19 on the image
    plane with the measurement's Jacobians). A `reference_filter` (for example a
    safety filter) may change the reference velocities between the two.

    Until every robot has been measured once the robots wait (0 V): the
    formation law couples all of them through J^-1. ``references_changed``
    counts the robots whose reference the filter changed, over all steps."""

    def __init__(self, laws: RobotLaws, kg, a: float, reference_filter: ReferenceFilter | None = None):
        self.laws, self.kg, self.a = laws, kg, a
        self.reference_filter = reference_filter
        self.references_changed = 0
        self._zero = np.zeros((laws.n, 2))

    @classmethod
    def from_scenario(cls, s, reference_filter: ReferenceFilter | None = None) -> "SeedController":
        return cls(RobotLaws.from_scenario(s), s.controller.kg, s.controller.a, reference_filter)

    @property
    def diagnostics(self):
        """v_r, phi_r, the heading error and u+- of the last step (RobotLaws.diagnostics)."""
        return self.laws.diagnostics

    def voltages(self, t: float, m: Measurement, desired: tuple[Positions, Positions]) -> Voltages:
        if not np.all(np.isfinite(m.pose)):
            return self._zero
        xi_d, xi_d_dot = desired
        if self.reference_filter is None:
            return control_step(self.laws, m.pose[:, :2], m.pose[:, 2], m.speed, m.turn_rate,
                                xi_d, xi_d_dot, self.kg, self.a, m.J_v, m.J_phi)[0]
        e = formation_error(m.pose[:, :2], xi_d)
        return self.track(reference_velocity_from_error(e, xi_d_dot, self.kg, self.a), m)

    def track(self, xi_r_dot: Positions, m: Measurement) -> Voltages:
        """Voltages that follow reference velocities xi_r' (n, 2) given from
        outside the formation law: the reference filter, if any, then the robot laws."""
        if self.reference_filter is not None:
            filtered = self.reference_filter(xi_r_dot, m)
            self.references_changed += int(np.count_nonzero(np.any(filtered != xi_r_dot, axis=1)))
            xi_r_dot = filtered
        return self.laws.voltages(xi_r_dot, m.speed, m.pose[:, 2], m.turn_rate, m.J_v, m.J_phi)


class StepSchedule:
    """Open-loop voltages for motor identification (a scenario's ``[step_test]``):
    each ``[t_start, uR, uL]`` held by every robot until the next start."""

    def __init__(self, starts: np.ndarray, u: np.ndarray, n: int):
        self.starts, self.u, self.n = starts, u, n

    def voltages(self, t: float, m: Measurement, desired) -> Voltages:
        k = np.searchsorted(self.starts, t + 1e-9, side="right") - 1
        u = self.u[k] if k >= 0 else np.zeros(2)
        return np.tile(u, (self.n, 1))
