"""Seed eq. (6) as pure array functions: the exact zero-order-hold step of the
two first-order lags

    v + Tv v' = Kv u+,      omega + Tphi omega' = Kphi u-,    omega = phi',

with u+ = uR + uL and u- = uR - uL.  Over a step dt with u held constant,

    v <- v a_v + Kv u+ (1 - a_v),   a_v = exp(-dt / Tv),

and likewise for omega with Tphi, Kphi, u-.  No approximation in dt."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from visform.common.specs import MotorModel
from visform.common.types import Lags, Voltages


def lag_coefficients(motors: Sequence[MotorModel], dt: float) -> Lags:
    """Per-robot ZOH coefficients over dt: a = exp(-dt/T) and b = K (1 - a), so
    that one step is x <- a x + b u for v (u = u+) and omega (u = u-)."""
    c = np.array([[m.Tv, m.Kv, m.Tphi, m.Kphi] for m in motors], dtype=float).reshape(-1, 4)
    a_v, a_w = np.exp(-dt / c[:, 0]), np.exp(-dt / c[:, 2])
    return np.column_stack([a_v, c[:, 1] * (1.0 - a_v), a_w, c[:, 3] * (1.0 - a_w)])


def common_differential(voltages: Voltages) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """u+ = uR + uL and u- = uR - uL, each (n,)."""
    return voltages[:, 0] + voltages[:, 1], voltages[:, 0] - voltages[:, 1]


