"""Formation law, seed eqs. (3) and (13): reference velocities of all robots.

``xi_r' = J^-1 (yd' + K(e))`` with ``yd' = J xi_d'`` and the saturating gain
``K(e) = diag(kg_i / (a + |e_i|)) e``.  The desired formation is any function of
time returning positions and velocities (a ``DesiredFormation``), for example
``visform.formation.plan.FormationPlan.at`` (shapes, paths, switches).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from visform.common.types import Outputs, Positions
from visform.formation.error_model import (
    apply_jacobian,
    formation_error,
    solve_jacobian,
)

DesiredFormation = Callable[[float], tuple[Positions, Positions]]   # t -> (xi_d, xi_d') each (n, 2)


def saturating_gain(e: Outputs, kg: ArrayLike, a: float) -> Outputs:
    """K(e) of eq. (13): kg_i e_i / (a + |e_i|); kg (2n,) or scalar, a > 0.

    Linear (kg/a) e for small errors, bounded by kg in magnitude (the seed's Remark 2).
    """
    if not a > 0:
        raise ValueError(f"saturating gain needs a > 0, got {a}")
    return np.multiply(kg, e) / (a + np.abs(e))


def reference_velocity_from_error(e: Outputs, xi_d_dot: ArrayLike, kg: ArrayLike,
                                  a: float) -> Positions:
    """Eq. (3) given the formation error e (2n,) and the desired velocities (n, 2)."""
    return solve_jacobian(apply_jacobian(xi_d_dot) + saturating_gain(e, kg, a))


def reference_velocity(xi: ArrayLike, xi_d: ArrayLike, xi_d_dot: ArrayLike,
                       kg: ArrayLike, a: float) -> Positions:
    """Eq. (3): reference velocities xi_r' (n, 2) for positions xi and desired xi_d, xi_d'."""
    return reference_velocity_from_error(formation_error(xi, xi_d), xi_d_dot, kg, a)
