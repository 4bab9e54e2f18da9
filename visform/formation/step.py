"""One control step of the whole formation: eq. (3) for all robots, then each
robot's speed and heading laws (eqs. 7, 9 or 18, 19)."""

from __future__ import annotations

from numpy.typing import ArrayLike

from visform.common.types import Outputs, Voltages
from visform.formation.error_model import formation_error
from visform.formation.law import reference_velocity_from_error
from visform.formation.robot_laws import RobotLaws


def control_step(laws: RobotLaws, xi: ArrayLike, phi: ArrayLike, v: ArrayLike,
                 phi_dot: ArrayLike, xi_d: ArrayLike, xi_d_dot: ArrayLike, kg: ArrayLike,
                 a: float, J_v: ArrayLike | None = None,
                 J_phi: ArrayLike | None = None) -> tuple[Voltages, Outputs]:
    """Voltages [uR, uL] (n, 2) and the formation error e (2n,) for measured positions
    xi (n, 2), headings, speeds and heading rates (n,), and the desired positions and
    velocities (n, 2) at this instant, e.g. ``xi_d, xi_d_dot = spec.at(t)``.

    ``laws.diagnostics`` then holds v_r, phi_r, the heading error and u+-."""
    e = formation_error(xi, xi_d)
    xi_r_dot = reference_velocity_from_error(e, xi_d_dot, kg, a)
    return laws.voltages(xi_r_dot, v, phi, phi_dot, J_v, J_phi), e
