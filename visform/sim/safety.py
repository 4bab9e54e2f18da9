"""Safety stages between the controller and the motors."""

from __future__ import annotations

import numpy as np

from visform.common.types import Mask, Voltages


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
